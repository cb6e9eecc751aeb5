"""The error models of a fit, as objects: plain χ² (the covariance scaled by the reduced χ²)
and the model discrepancy (τ per observation kind fitted jointly with θ by maximum
likelihood, ``residuals_with_discrepancy``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import choice as registry_choice
from .kinds import KINDS
from .objective import jacobian, residuals, residuals_with_discrepancy
from .optimisers import say
from .uncertainty import gauss_newton_covariance, ml_discrepancy

__all__ = [
    "ErrorModel",
    "Chi2",
    "Discrepancy",
    "CorrelatedDiscrepancy",
    "ERROR_MODELS",
    "FitRun",
    "make_error_model",
]


class FitRun(NamedTuple):
    """What an error model reads of the fit in progress: the residual function and its args,
    the kinds with rows, the number of θ parameters and of data rows, and the progress
    switch and label."""

    fn: Callable
    args: object
    kinds: list
    p: int
    n_data: int
    progress: bool = False
    label: str = "fit"


@dataclass(frozen=True)
class ErrorModel:
    """What a fit's errors contain, and so which objective it minimises and how its covariance
    follows from the Jacobian at the optimum."""

    name: ClassVar[str]
    #: Whether it fits a discrepancy τ per kind (whose τ then enters predictive bands).
    fits_discrepancy: ClassVar[bool] = False
    #: What the report says the errors contain.
    summary: ClassVar[str] = ""

    def objective(self):
        """The residual function r(θ, args) the optimiser minimises."""
        return residuals

    def start(self, theta0, kinds):
        """The optimiser's start, from the parameters' θ₀ (``kinds``: those with rows)."""
        return theta0

    def settle(self, run, out, ctx: FitRun):
        """The run after any rule at a bound: (run, kinds held at a bound)."""
        return out, ()

    def watch(self, ctx: FitRun):
        """A test ``(θ, r) -> bool`` that may end the first run early (see ``settle``), or
        None."""
        return None

    def residual_count(self, args) -> int | None:
        """The length of the objective's residual vector for ``args``, or None where only
        tracing it tells."""
        return None

    def linearise(self, out, ctx: FitRun):
        """The run with the Jacobian of the objective at its optimum, where the error model
        needs it for its covariance and the optimiser gave none."""
        return out

    def unpack(self, out, tau, ctx: FitRun):
        """(θ, J or None, data and prior residuals, Σ_θ or None, τ per kind of ``KINDS``, τ's
        standard errors) from the last run; ``tau`` the τ the fit was given."""
        return out.theta, out.jacobian, out.residuals, None, tau, {}

    def covariance(self, J, chi2, dof, cov_theta):
        """Σ_θ at the optimum."""
        return cov_theta

    def warnings(self, tau, kinds, median_sigma):
        return []

    def prepare(self, args):
        """The objective's args from the fit's :class:`FitArgs`."""
        return args

    def details(self, out, tau, ctx: FitRun) -> dict:
        """What the error model adds to the result (``correlation`` per kind, and where the
        objective is not Σ r² + Σ ln(σ_tot²/σ²), ``neg2_log_likelihood``)."""
        return {}


@dataclass(frozen=True)
class Chi2(ErrorModel):
    """Measurement errors only (a given τ held), with the Gauss-Newton covariance scaled by
    χ²/dof."""

    name: ClassVar[str] = "chi2"
    summary: ClassVar[str] = "standard errors are scaled by the reduced χ²"

    def covariance(self, J, chi2, dof, cov_theta):
        return gauss_newton_covariance(J, chi2 / max(dof, 1))

    def residual_count(self, args):
        # Data, then one per prior.
        return args.problem.n_data + int(np.size(args.prior_mean))


@dataclass(frozen=True)
class Discrepancy(ErrorModel):
    """σ_tot² = σ² + τ_k², τ_k fitted by maximum likelihood with θ (τ_k = s_k |sinh t_k|, s_k
    the kind's median error); the covariance is not rescaled."""

    name: ClassVar[str] = "discrepancy"
    fits_discrepancy: ClassVar[bool] = True
    summary: ClassVar[str] = (
        "errors include a model discrepancy per observation kind, fitted by maximum "
        "likelihood; standard errors are not rescaled"
    )

    def objective(self):
        return residuals_with_discrepancy

    def start(self, theta0, kinds):
        # Joint ML in (θ, t), τ_k = |sinh t_k| × the kind's median error: start at that error.
        return jnp.concatenate([theta0, jnp.full(len(kinds), np.arcsinh(1.0))])

    def settle(self, run, out, ctx: FitRun):
        return _bound_rule(run, out, ctx, heading=self.watch(ctx) is not None)

    def residual_count(self, args):
        # Data and priors, then one log-determinant residual per datum.
        return 2 * args.problem.n_data + int(np.size(args.prior_mean))

    def watch(self, ctx: FitRun):
        # A kind heading to τ = 0 crawls there (by about 0.8 a step on the main job) while
        # the other parameters have long settled: the first run ends as soon as its
        # one-dimensional ML value is at the bound, and settle holds it there.
        return lambda theta, r: bool(_heading_to_bound(theta, r, ctx))

    def linearise(self, out, ctx: FitRun):
        if out.jacobian is not None:
            return out
        say(ctx.progress, ctx.label, "the Jacobian at the optimum for the covariance ...")
        return out._replace(jacobian=jacobian(ctx.fn, jnp.asarray(out.theta), ctx.args))

    def unpack(self, out, tau, ctx: FitRun):
        th, r, p = out.theta, out.residuals, ctx.p
        J = np.asarray(out.jacobian)
        cov_aug = gauss_newton_covariance(J)
        tau, tau_se = self._tau(th, cov_aug, ctx)
        # Data and prior residuals; the log-determinant residuals follow them.
        r = np.asarray(r)[: r.size - ctx.n_data]
        return th[:p], J[: r.size, :p], r, cov_aug[:p, :p], tau, tau_se

    def _tau(self, th, cov_aug, ctx: FitRun):
        """τ per kind of :data:`KINDS` and their standard errors from the joint fit."""
        scale = np.asarray(ctx.args.tau_scale)
        tau = np.zeros(len(KINDS))
        tau_se = {}
        for k, kind in enumerate(ctx.kinds):
            i, s_k = ctx.p + k, scale[KINDS.index(kind)]
            tau[KINDS.index(kind)] = abs(np.sinh(th[i])) * s_k
            tau_se[kind] = float(s_k * np.cosh(th[i]) * np.sqrt(max(cov_aug[i, i], 0.0)))
        return tau, tau_se

    def warnings(self, tau, kinds, median_sigma):
        out = []
        for k in kinds:
            t = tau[KINDS.index(k)]
            if t > median_sigma[k]:
                out.append(
                    f"the model cannot follow the {k} data: its fitted discrepancy "
                    f"tau = {t:.3g} is {t / median_sigma[k]:.1f} times their median "
                    "measurement error"
                )
        return out


@dataclass(frozen=True)
class CorrelatedDiscrepancy(Discrepancy):
    """The discrepancy of :class:`Discrepancy`, AR(1)-correlated along each profile
    (:mod:`~drumjax.fitting.correlated`): ρ_k = tanh² a_k per kind, fitted jointly with θ
    and τ. The covariance of θ grows as the effective sample shrinks. ``correlated`` False holds
    ρ = 0: the independent discrepancy, through the same block algebra."""

    name: ClassVar[str] = "correlated"
    summary: ClassVar[str] = (
        "errors include a model discrepancy per observation kind, AR(1)-correlated along each "
        "profile, both fitted by maximum likelihood; standard errors are not rescaled"
    )
    correlated: bool = True

    def objective(self):
        from .correlated import (
            residuals_with_block_discrepancy,
            residuals_with_correlated_discrepancy,
        )

        if self.correlated:
            return residuals_with_correlated_discrepancy
        return residuals_with_block_discrepancy

    def residual_count(self, args):
        return None

    def watch(self, ctx: FitRun):
        # Correlated, its residuals are whitened along each profile, so a kind's misfit is not
        # r σ_tot: the first run goes on until τ itself is below the bound. With ρ held at 0
        # they are the independent discrepancy's, and so is the rule.
        return None if self.correlated else super().watch(ctx)

    def prepare(self, args):
        from .correlated import CorrelatedArgs

        return CorrelatedArgs.of_fit(args)

    def start(self, theta0, kinds):
        base = super().start(theta0, kinds)
        if not self.correlated:
            return base
        from .correlated import RHO_START

        a0 = np.arctanh(np.sqrt(RHO_START))
        return jnp.concatenate([base, jnp.full(len(kinds), a0)])

    def _rho(self, th, cov_aug, ctx: FitRun):
        p, kinds = ctx.p, ctx.kinds
        rho, se = {}, {}
        if not self.correlated:
            return rho, se
        for k, kind in enumerate(kinds):
            i = p + len(kinds) + k
            t = np.tanh(th[i])
            rho[kind] = float(t**2)
            se[kind] = float(abs(2.0 * t * (1.0 - t**2)) * np.sqrt(max(cov_aug[i, i], 0.0)))
        return rho, se

    def unpack(self, out, tau, ctx: FitRun):
        from .correlated import unwhiten

        th, r = np.asarray(out.theta), np.asarray(out.residuals)
        J = np.asarray(out.jacobian)
        cov_aug = gauss_newton_covariance(J)
        tau, tau_se = self._tau(th, cov_aug, ctx)
        rho, _ = self._rho(th, cov_aug, ctx)
        n, p = ctx.n_data, ctx.p
        n_r = r.size - n
        # The report's residuals are per row, (model − data)/σ_tot: the whitened ones undone.
        tau_d = {k: float(t) for k, t in zip(KINDS, tau, strict=True)}
        plain = np.concatenate([unwhiten(ctx.args.problem, r[:n], tau_d, rho), r[n:n_r]])
        return th[:p], J[:n_r, :p], plain, cov_aug[:p, :p], tau, tau_se

    def details(self, out, tau, ctx: FitRun) -> dict:
        from .correlated import effective_sample_size

        th, r = np.asarray(out.theta), np.asarray(out.residuals)
        # The run is linearised (fit calls linearise first): J is the one unpack used.
        cov_aug = gauss_newton_covariance(np.asarray(out.jacobian))
        rho, se = self._rho(th, cov_aug, ctx)
        tau_d = {k: float(t) for k, t in zip(KINDS, tau, strict=True)}
        n_eff = effective_sample_size(ctx.args.problem, tau_d, rho)
        # A kind without a discrepancy has no correlation to speak of.
        none = {k for k in ctx.kinds if tau[KINDS.index(k)] == 0.0}
        corr = {
            k: {
                "rho": None if k in none else rho.get(k, 0.0),
                "rho_stderr": None if k in none else se.get(k, 0.0),
                "n": n_eff[k][0],
                "n_effective": n_eff[k][1],
            }
            for k in ctx.kinds
            if k in n_eff
        }
        return {"correlation": corr, "neg2_log_likelihood": float(np.sum(r**2))}


#: The error models by their config name ([fit] error_model).
ERROR_MODELS = {c.name: c for c in (Chi2, Discrepancy, CorrelatedDiscrepancy)}


def make_error_model(choice) -> ErrorModel:
    """An :class:`ErrorModel` from its config name (or ``choice`` itself)."""
    if isinstance(choice, ErrorModel):
        return choice
    return registry_choice(ERROR_MODELS, choice, "error_model")()


#: A discrepancy below this fraction of its kind's median error is at its bound, τ = 0.
BOUND_FRACTION = 1e-2
#: A discrepancy below this fraction of its unit whose one-dimensional ML value at the current
#: θ is at the bound is heading there (``_heading_to_bound``).
HEADING_FRACTION = 0.25


def _heading_to_bound(theta, r, ctx: FitRun):
    """The kinds whose τ_k (from ``theta``) is below HEADING_FRACTION of its unit and whose
    one-dimensional ML value (``ml_discrepancy``) on the misfit e = r σ_tot of its fitted rows
    at ``theta`` lies at the bound (below BOUND_FRACTION of the unit), with the other
    parameters as they are: the independent discrepancy's residuals ``r``."""
    args, kinds, p, n = ctx.args, ctx.kinds, ctx.p, ctx.n_data
    problem = args.problem
    scale, free = np.asarray(args.tau_scale), np.asarray(args.tau_free)
    t = np.asarray(theta)[p : p + len(kinds)]
    tau = {k: abs(np.sinh(tk)) * scale[KINDS.index(k)] for k, tk in zip(kinds, t, strict=True)}
    sigma, row_kind, fitted = problem.sigmas(), problem.row_kinds(), problem.row_fitted()
    out = []
    for k in kinds:
        s_k = scale[KINDS.index(k)]
        if free[KINDS.index(k)] == 0.0 or tau[k] >= HEADING_FRACTION * s_k:
            continue
        rows = (row_kind == k) & fitted
        e = np.asarray(r)[:n][rows] * np.sqrt(sigma[rows] ** 2 + tau[k] ** 2)
        if ml_discrepancy(e, sigma[rows]) <= BOUND_FRACTION * s_k:
            out.append(k)
    return out


def _bound_rule(run, first, ctx: FitRun, heading=False):
    """The joint fit with each discrepancy at its bound held there. Where the likelihood's
    optimum is τ_k = 0, −2 ln L is flat to fourth order in t_k if the kind's χ²/n is near one,
    and Levenberg–Marquardt crawls there without meeting its step test. So a τ_k below
    ``BOUND_FRACTION`` of its unit is set to zero and held, and the fit is rerun from where it
    stopped; with ``heading``, so is a kind heading to its bound (``_heading_to_bound``), where
    the first run may have stopped for it. A held τ_k whose one-dimensional ML value at the
    rerun's θ (``ml_discrepancy``) lies above the bound after all is released and the fit run
    once more. Returns the last run (steps and evaluations summed over the runs) and the
    kinds held at zero."""
    args, kinds, p, progress, label = ctx.args, ctx.kinds, ctx.p, ctx.progress, ctx.label
    th, steps, evals = first.theta, first.steps, first.evaluations
    t = np.asarray(th)[p : p + len(kinds)]
    heading = _heading_to_bound(th, first.residuals, ctx) if heading else []
    held = [
        k
        for k, tk in zip(kinds, t, strict=True)
        if abs(np.sinh(tk)) < BOUND_FRACTION or k in heading
    ]
    if not held:
        return first, ()
    problem = args.problem
    n_data = problem.n_data
    sigma, row_kind, fitted = problem.sigmas(), problem.row_kinds(), problem.row_fitted()
    scale = np.asarray(args.tau_scale)
    for attempt in range(2):
        mask = np.ones(len(KINDS))
        theta = np.asarray(th).copy()
        for k in held:
            mask[KINDS.index(k)] = 0.0
            theta[p + kinds.index(k)] = 0.0
        held_args = eqx.tree_at(lambda a: a.tau_free, args, jnp.asarray(mask))
        say(
            progress,
            label,
            f"the {', '.join(held)} discrepancy is at its bound tau = 0: held there, and the "
            "fit rerun from where it stopped ...",
        )
        last = run(held_args, jnp.asarray(theta))
        th, steps, evals = last.theta, steps + last.steps, evals + last.evaluations
        # Held kinds have τ = 0, so their data residuals are (model − data)/σ.
        e = np.asarray(last.residuals)[:n_data] * sigma
        release = {}
        for k in held:
            rows = (row_kind == k) & fitted
            tau_k = ml_discrepancy(e[rows], sigma[rows])
            if tau_k > BOUND_FRACTION * scale[KINDS.index(k)]:
                release[k] = tau_k
        if not release or attempt == 1:
            break
        # Its score puts a kind's optimum above the bound: free it again, started there.
        th = np.asarray(th).copy()
        for k, tau_k in release.items():
            th[p + kinds.index(k)] = np.arcsinh(tau_k / scale[KINDS.index(k)])
        held = [k for k in held if k not in release]
        if not held:
            last = run(args, jnp.asarray(th))
            th, steps, evals = last.theta, steps + last.steps, evals + last.evaluations
            break
    why = last.why
    if held:
        why += f"; the {', '.join(held)} discrepancy held at its bound tau = 0"
    say(progress, label, f"{why} after {steps} steps in all")
    return last._replace(steps=steps, evaluations=evals, why=why), tuple(held)
