"""Minimising the fit objective and the uncertainties at the optimum.

Optimisers: Levenberg-Marquardt (the default), L-BFGS and Adam, all through optimistix
(``optx.LevenbergMarquardt``, ``optx.minimise`` with ``optx.LBFGS`` and
``optx.OptaxMinimiser``). Levenberg-Marquardt is driven step by step from Python, each step one
compiled function of (θ, solver state, args) whose model Jacobian is materialised once by a
vmapped forward pass; the minimisers run as one compiled loop of (θ₀, args). Either way a new
data set, start point or error-model update of the same problem structure reuses the
compilation. With the ``discrepancy`` error
model, θ and τ_k of each observation kind are fitted jointly by maximum likelihood, as one
least-squares problem (``residuals_with_discrepancy``).
"""

from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ComputationError, InputError
from .error_models import ERROR_MODELS, FitRun, make_error_model
from .kinds import KINDS
from .objective import (
    FAILED_SOLVE_RESIDUAL,
    FitArgs,
    Problem,
)
from .optimisers import DECREMENT_WARN, OPTIMIZERS, make_optimizer, say
from .parameters import Parametrisation
from .uncertainty import weak_directions

__all__ = [
    "FitResult",
    "FitError",
    "fit",
    "fit_multistart",
    "start_points",
    "profile_likelihood",
    "OPTIMIZERS",
    "ERROR_MODELS",
]


class FitError(ComputationError):
    """The fit could not be carried out (non-finite residuals, a failed solve at the optimum)."""


@dataclass(frozen=True)
class FitResult:
    """Fitted parameters (physical) with standard errors and correlations, the weighted
    residuals, χ² (data only, and with priors), the degrees of freedom, the optimiser's steps,
    model evaluations, whether it converged or why it stopped, and warnings. ``tau`` is the
    discrepancy per observation kind (zero for the plain χ² error model), ``sigma_total``
    the error each data residual is divided by, ``tau_at_bound`` the kinds whose
    discrepancy the likelihood puts at its bound, τ = 0 (held there), ``jacobian``
    ∂r/∂θ of the data and prior residuals at the optimum, ``decrement`` the fall of Σ r²
    a full Gauss-Newton step from there predicts (LM only), and ``discrepancy_correlation``
    per kind the fitted correlation ρ of a correlated discrepancy with its error and the
    effective sample size."""

    theta: np.ndarray
    names: list
    values: dict
    stderr: dict
    correlation: np.ndarray
    covariance_theta: np.ndarray
    residuals: np.ndarray
    chi2: float
    chi2_total: float
    dof: int
    steps: int
    evaluations: int
    converged: bool
    stop_reason: str
    optimizer: str
    wall_s: float
    warnings: list
    fixed: dict
    starts: list = field(default_factory=list)
    error_model: str = "chi2"
    tau: dict = field(default_factory=dict)
    sigma_total: np.ndarray | None = None
    tau_stderr: dict = field(default_factory=dict)
    neg2_log_likelihood: float = float("nan")
    tau_at_bound: tuple = ()
    jacobian: np.ndarray | None = None
    decrement: float = float("nan")
    discrepancy_correlation: dict = field(default_factory=dict)

    @property
    def reduced_chi2(self):
        return self.chi2 / max(self.dof, 1)


def _check_finite(problem, th, fixed, r, why):
    """Raise :class:`FitError` for non-finite residuals, or for a steady solve that failed at
    the optimum (re-run eagerly, so that it raises with its residual history)."""
    if not np.all(np.isfinite(r)):
        raise FitError(f"fit produced non-finite residuals ({why}); check the data and the start")
    if np.any(r == FAILED_SOLVE_RESIDUAL):
        from ..segregation import solve_steady

        for c, m in zip(problem.conditions, problem.models(th, fixed).values(), strict=True):
            if c.obs.needs_solve():
                solve_steady(m, c.options)
        raise FitError("the steady segregation solve fails at the fitted parameters")


def _finite_jacobian(J, names, why):
    J = np.asarray(J)
    if not np.all(np.isfinite(J)):
        bad = sorted({names[j] for j in np.flatnonzero(~np.all(np.isfinite(J), axis=0))})
        raise FitError(
            f"the Jacobian at the fitted parameters is not finite in {', '.join(bad)} ({why}): "
            "a tangent solve of the implicit steady state failed there"
        )
    return J


_STRUCTURES: set = set()


def _tau_vector(tau) -> np.ndarray:
    """τ per kind as the vector in KINDS order: from None (all 0), a mapping of kind names, or
    a sequence of one value per kind."""
    if tau is None:
        return np.zeros(len(KINDS))
    if isinstance(tau, dict):
        unknown = sorted(set(tau) - set(KINDS))
        if unknown:
            raise InputError(f"tau: no kind {unknown[0]!r}; the kinds are {', '.join(KINDS)}")
        return np.asarray([float(tau.get(k, 0.0)) for k in KINDS])
    out = np.asarray(tau, float)
    if out.shape != (len(KINDS),):
        raise InputError(
            f"tau: {out.size} values; give one per kind ({', '.join(KINDS)}) or a mapping "
            "of kind names"
        )
    return out


def _seen_structure(how, args) -> bool:
    """Whether a fit of this structure (``how`` and the pytree and leaf shapes of ``args``) ran
    before in this process, so its compiled step is reused; records it."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    try:
        key = (how, tree, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
        hash(key)
    except TypeError:
        return False
    seen = key in _STRUCTURES
    _STRUCTURES.add(key)
    return seen


def _start_message(n_fitted, n_params, opt, em, compiled: bool) -> str:
    """What a fit says as it starts: its size, its choices, and whether it compiles."""
    head = f"{n_fitted} observations, {n_params} parameters, {opt.name}, error model {em.name}; "
    if compiled:
        return head + "its optimiser step is compiled already in this process ..."
    return head + (
        "the first fit of a problem structure compiles its optimiser step "
        "(0.5-1.5 min on 2 cores; a later run loads it from the compilation cache) ..."
    )


def _at_optimum(problem: Problem, em, out, ctx: FitRun, how):
    """The fit's :class:`_Optimum` at the optimiser's stop ``out`` (with ``how`` = (the τ
    given, the kinds whose τ was held, the start time)) and the error model's details;
    refused where the residuals or the Jacobian are not finite."""
    tau, held, t0 = how
    names, fixed = problem.par.names(), ctx.args.fixed
    if out.jacobian is not None and not np.all(np.isfinite(np.asarray(out.jacobian))):
        raise FitError(f"no covariance at the stop: {out.why}")
    th, J, r, cov_theta, tau, tau_se = em.unpack(out, tau, ctx)
    extra = em.details(out, tau, ctx)
    _check_finite(problem, th, fixed, r, out.why)
    if J is None:
        say(ctx.progress, ctx.label, "the Jacobian at the optimum for the covariance ...")
        J = problem.jacobian(th, fixed, tau)
    J = _finite_jacobian(J, names, out.why)
    wall = time.perf_counter() - t0
    chi2 = float(np.sum(r[: ctx.n_data] ** 2))
    dof = problem.n_fitted - len(names)
    cov_theta = em.covariance(J, chi2, dof, cov_theta)
    # The discrepancy's unit per kind is the kind's median measurement error (FitArgs).
    median_sigma = {k: float(ctx.args.tau_scale[KINDS.index(k)]) for k in ctx.kinds}
    warnings = _warnings(J, names, out) + em.warnings(tau, ctx.kinds, median_sigma)
    return _Optimum(th, J, r, cov_theta, tau, tau_se, held, wall, chi2, warnings), extra


def fit(
    problem: Problem,
    theta0=None,
    *,
    optimizer="lm",
    rtol=1e-8,
    atol=1e-10,
    max_steps=200,
    learning_rate=0.02,
    progress=False,
    label="fit",
    fixed=None,
    error_model="chi2",
    tau=None,
) -> FitResult:
    """Minimise χ² from ``theta0`` (default: the parametrisation's start values) and compute
    the Gauss-Newton covariance at the optimum, carried to the physical parameters through the
    Jacobian of θ -> parameters. ``optimizer`` is an :class:`Optimizer` or its name (then
    built with ``rtol``, ``atol``, ``learning_rate``); ``error_model`` an :class:`ErrorModel`
    or its name; ``tau`` (per kind: a mapping of kind names or one value per kind in KINDS
    order) the discrepancy: "chi2" scales the covariance by χ²/dof (with a given ``tau``, the
    discrepancy is held there); "discrepancy" fits τ per observation kind jointly with θ and
    does not rescale."""
    opt = make_optimizer(optimizer, rtol, atol, learning_rate)
    em = make_error_model(error_model)
    par = problem.par
    names = par.names()
    n_data = problem.n_data
    n_fitted = problem.n_fitted
    if n_fitted <= len(names):
        raise InputError(f"{n_fitted} observations cannot pin down {len(names)} parameters")
    theta0 = par.theta0() if theta0 is None else jnp.asarray(theta0, float)
    tau = _tau_vector(tau)
    args = em.prepare(FitArgs.of(problem, fixed, tau))
    compiled = _seen_structure((opt.name, em.name, max_steps), args)
    say(progress, label, _start_message(n_fitted, len(names), opt, em, compiled))
    t0 = time.perf_counter()
    kinds = problem.kinds()
    fn = em.objective()
    ctx = FitRun(fn, args, kinds, len(names), n_data, progress, label)
    run = functools.partial(
        opt.run, fn, max_steps=max_steps, progress=progress, size=em.residual_count(args)
    )
    out = run(args, em.start(theta0, kinds), watch=em.watch(ctx))
    say(progress, label, f"{out.why} after {out.steps} steps ({time.perf_counter() - t0:.1f} s)")
    out, held = em.settle(run, out, ctx)
    out = em.linearise(out, ctx)
    at, extra = _at_optimum(problem, em, out, ctx, (tau, held, t0))
    return _result(problem, (opt, em), out, ctx, at, extra)


def _warnings(J, names, out):
    """Weak directions of JᵀJ, and an LM stop still short of the Gauss-Newton optimum."""
    warnings = weak_directions(J.T @ J, names)
    if out.converged and out.decrement > DECREMENT_WARN:
        warnings.append(
            f"LM stopped where a full Gauss-Newton step still predicts a fall of "
            f"{out.decrement:.2g} in chi2 (its Cauchy test passed on a heavily damped step): "
            f"the optimum may be up to about {np.sqrt(out.decrement):.1g} standard errors "
            "away along its weakest direction"
        )
    return warnings


class _Optimum(NamedTuple):
    """Where a fit stopped: θ, the Jacobian and residuals there, Σ_θ, τ and its errors, the
    kinds held at τ = 0, wall time, χ² of the data and the warnings."""

    theta: np.ndarray
    jacobian: np.ndarray
    residuals: np.ndarray
    cov_theta: np.ndarray
    tau: np.ndarray
    tau_se: dict
    held: tuple
    wall: float
    chi2: float
    warnings: list


def _result(problem, methods, out, ctx, at: _Optimum, extra=None):
    """The :class:`FitResult`: Σ_θ carried to the physical parameters through the Jacobian of
    θ -> parameters, and −2 ln L with the discrepancy's log-determinant term."""
    opt, em = methods
    th, J, r, cov_theta, tau, tau_se, held, wall, chi2, warnings = at
    extra = extra or {}
    par = problem.par
    names = par.names()
    fixed = ctx.args.fixed
    vals, G = problem.physical_and_jacobian(th, fixed)
    cov = G @ cov_theta @ G.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    safe = np.where(se > 0, se, 1.0)
    corr = cov / np.outer(safe, safe)
    fixed_d = dict(
        zip([p.name for p in par.params if not p.free], np.asarray(fixed).tolist(), strict=True)
    )
    sigma = problem.sigmas()
    sigma_total = problem.sigma_total(tau)
    fitted = problem.row_fitted()
    dof = problem.n_fitted - len(names)
    return FitResult(
        theta=np.asarray(th),
        names=names,
        values=dict(zip(names, vals.tolist(), strict=True)),
        stderr=dict(zip(names, se.tolist(), strict=True)),
        correlation=corr,
        covariance_theta=cov_theta,
        residuals=r,
        chi2=chi2,
        chi2_total=float(np.sum(r**2)),
        dof=dof,
        steps=out.steps,
        evaluations=out.evaluations,
        converged=out.converged,
        stop_reason=out.why,
        optimizer=opt.name,
        wall_s=wall,
        warnings=warnings,
        fixed=fixed_d,
        error_model=em.name,
        tau={k: float(t) for k, t in zip(KINDS, tau, strict=True)},
        sigma_total=sigma_total,
        tau_stderr=tau_se,
        tau_at_bound=held,
        jacobian=J,
        decrement=out.decrement,
        # −2 ln L up to a constant: χ² plus the discrepancy's log-determinant term, which is
        # what the discrepancy fit maximises and what multi-start compares.
        neg2_log_likelihood=extra.get(
            "neg2_log_likelihood",
            float(np.sum(r**2) + np.sum(np.log(sigma_total[fitted] ** 2 / sigma[fitted] ** 2))),
        ),
        discrepancy_correlation=extra.get("correlation", {}),
    )


# The documented multi-start set: start k scales the start values of each group by these factors
# (Λ knots are moved in the unconstrained coordinate instead, so they stay inside (Λ_min, 1)).
START_LAMBDA_SHIFT = (0.0, -1.0, 1.0, -0.5, 0.5)
START_SCALE = (1.0, 0.7, 1.4, 0.85, 1.2)


def start_points(par: Parametrisation, n: int):
    """The first ``n`` (≤ 5) documented starting points θ_k: start 0 is the configured start;
    start k shifts the Λ knots by START_LAMBDA_SHIFT[k] in θ and scales u_m, u_s, k_D and k_p by
    START_SCALE[k] (and the prefactors by its inverse)."""
    if not 1 <= n <= len(START_SCALE):
        raise InputError(f"starts must be between 1 and {len(START_SCALE)}; got {n}")
    th0 = np.asarray(par.theta0())
    out = []
    for k in range(n):
        th = th0.copy()
        for i, p in enumerate(par.free):
            if p.group == "Lambda":
                th[i] += START_LAMBDA_SHIFT[k]
            elif p.group == "u_s":
                th[i] += np.log(START_SCALE[k])
            elif p.group in ("diffusion_prefactor", "percolation_prefactor"):
                th[i] -= np.log(START_SCALE[k])
        out.append(jnp.asarray(th))
    return out


def fit_multistart(problem: Problem, starts=1, progress=False, **kw) -> FitResult:
    """Fit from each of the documented start points; return the lowest-χ² result, with every
    start's χ², steps and stop reason in ``result.starts``."""
    results = []
    for k, th0 in enumerate(start_points(problem.par, starts)):
        try:
            r = fit(problem, th0, progress=progress, label=f"start {k}", **kw)
        except FitError as exc:
            results.append((None, str(exc)))
            continue
        results.append((r, r.stop_reason))
    good = [r for r, _ in results if r is not None]
    if not good:
        raise FitError("every start failed: " + "; ".join(m for _, m in results))
    best = min(good, key=lambda r: r.neg2_log_likelihood)
    summary = [
        {
            "start": k,
            "chi2": None if r is None else r.chi2,
            "steps": None if r is None else r.steps,
            "converged": False if r is None else r.converged,
            "stop_reason": m,
        }
        for k, (r, m) in enumerate(results)
    ]
    return FitResult(**{**best.__dict__, "starts": summary})


def profile_likelihood(
    problem: Problem, result: FitResult, name: str, n=11, span=3.0, progress=False, **kw
):
    """Profile of χ² in one free parameter: at ``n`` values across ±``span`` standard errors
    the others are refitted. Returns {values, chi2, delta_chi2, scaled (Δχ²/χ²_red),
    interval_1sigma (where the scaled profile crosses 1, or None)}."""
    par = problem.par
    if name not in result.names:
        raise InputError(f"profile parameter {name!r} is not a free parameter: {result.names}")
    p = par.params[par.index(name)]
    v0, se = result.values[name], result.stderr[name]
    grid = p.transform.profile_grid(v0, se, np.linspace(-span, span, n), p.low, p.high)
    # The discrepancy stays at its fitted value along the profile.
    kw = {**kw, "error_model": "chi2", "tau": [result.tau.get(k, 0.0) for k in KINDS]}
    sub = Problem(par.with_values(result.values).with_fixed(name, v0), problem.conditions)
    k = [q.name for q in sub.par.params if not q.free].index(name)
    base_fixed = np.asarray(sub.par.fixed_values())
    th0 = jnp.asarray(np.delete(result.theta, result.names.index(name)))
    chi2 = []
    for i, v in enumerate(grid):
        if progress:
            print(
                f"  profile likelihood of {name}: refit {i + 1}/{n} at {name} = {v:.5g}",
                file=sys.stderr,
                flush=True,
            )
        fixed = base_fixed.copy()
        fixed[k] = v
        chi2.append(fit(sub, th0, fixed=jnp.asarray(fixed), **kw).chi2)
    chi2 = np.asarray(chi2)
    red = result.reduced_chi2 if result.error_model == "chi2" else 1.0
    scaled = (chi2 - result.chi2) / red
    interval = None
    lo_side, hi_side = grid < v0, grid > v0
    try:
        lo = np.interp(1.0, scaled[lo_side][::-1], grid[lo_side][::-1])
        hi = np.interp(1.0, scaled[hi_side], grid[hi_side])
        if scaled[lo_side].max() >= 1 and scaled[hi_side].max() >= 1:
            interval = [float(lo), float(hi)]
    except ValueError:
        interval = None
    return {
        "parameter": name,
        "values": grid.tolist(),
        "chi2": chi2.tolist(),
        "delta_chi2": (chi2 - result.chi2).tolist(),
        "scaled_delta_chi2": scaled.tolist(),
        "interval_1sigma": interval,
    }
