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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..compile_cache import callback_free_checks
from ..errors import ComputationError, InputError
from ..schema import OPTIMIZERS
from .objective import (
    FAILED_SOLVE_RESIDUAL,
    TRACES,
    FitArgs,
    Problem,
    jacobian,
    residuals,
    residuals_with_discrepancy,
)
from .observations import KINDS
from .parameters import Parametrisation
from .uncertainty import (
    ERROR_MODELS,
    gauss_newton_covariance,
    ml_discrepancy,
    weak_directions,
)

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
    ∂r/∂θ of the data and prior residuals at the optimum, and ``decrement`` the fall of Σ r²
    a full Gauss-Newton step from there predicts (LM only)."""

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

    @property
    def reduced_chi2(self):
        return self.chi2 / max(self.dof, 1)


def _print_loss(step, chi2):
    if step % 50 == 0:
        print(
            f"    step {int(step):4d}  chi2 {float(chi2):.6g}  {time.strftime('%H:%M:%S')}",
            file=sys.stderr,
            flush=True,
        )


def _verbose_min(**kw):
    step = kw["num_steps"][1] if "num_steps" in kw else 0
    jax.debug.callback(_print_loss, step, 2.0 * kw["loss_this_step"][1])


def _dense_forward(fn, args):
    """``fn(·, args)`` whose JVP materialises ∂r/∂θ once, by one vmapped forward pass, and
    applies it as a matrix: LM's linearisation, its QR solve, its gradient (a transpose) and
    the final Jacobian then reuse that matrix, instead of each tracing the model's tangent
    (and, for the gradient, its transpose through the implicit solves) again."""

    @jax.custom_jvp
    def f(theta):
        return fn(theta, args)

    @f.defjvp
    def f_jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents

        def both(t):
            r = fn(t, args)
            return r, r

        J, r = jax.jacfwd(both, has_aux=True)(theta)
        return r, J @ dtheta

    return f


class _NoAux(eqx.Module):
    """``fn(θ, args)`` as optimistix's solvers call it, (residuals, aux = None), with the model's
    Jacobian materialised once per step (:func:`_dense_forward`)."""

    fn: object = eqx.field(static=True)

    def __call__(self, theta, args):
        return _dense_forward(self.fn, args)(theta), None


_TAGS = frozenset()


class _Placeholder(eqx.Module):
    """Zeros of the residuals' shape, as a function of θ: a stand-in for the model when only
    the structure of the solver's state is wanted."""

    struct: jax.ShapeDtypeStruct = eqx.field(static=True)

    def __call__(self, theta, args):
        return jnp.zeros(self.struct.shape, self.struct.dtype) + 0.0 * jnp.sum(theta)


def _lm_init_impl(fn, theta0, args, solver):
    f_struct = jax.eval_shape(fn, theta0, args)
    # optimistix's init linearises its function only to learn the structure of the state.
    # Through _dense_forward every linearisation is one (n, p) matrix product, whatever the
    # model, so a stand-in with the residuals' shape gives the same state without tracing the
    # model's forward-mode Jacobian once more (4.5 of a cold fit's 25 s).
    return solver.init(_NoAux(_Placeholder(f_struct)), theta0, args, {}, f_struct, None, _TAGS)


def _lm_step_impl(fn, theta, state, args, solver):
    """One Levenberg-Marquardt step of optimistix's solver, then its termination test on the
    step's start point (as ``optx.least_squares`` runs them), the accepted point's χ², whether
    this step was accepted, and the Jacobian and residuals there."""
    TRACES["lm"] += 1
    g = _NoAux(fn)
    new, state, _ = solver.step(g, theta, args, {}, state, _TAGS)
    done, result = solver.terminate(g, theta, args, {}, state, _TAGS)
    result = optx.RESULTS.where(jnp.all(jnp.isfinite(theta)), result, optx.RESULTS.nonfinite)
    f_info = state.f_info
    chi2 = jnp.sum(f_info.residual**2)
    accepted = state.num_steps_since_acceptance == 0
    return new, state, done, result, chi2, accepted, f_info.jac.as_matrix(), f_info.residual


_lm_init = eqx.filter_jit(_lm_init_impl)
_lm_step = eqx.filter_jit(_lm_step_impl)


def _lm_run(fn, theta0, args, solver, max_steps, progress):
    """optimistix's Levenberg-Marquardt driven step by step from Python: each step is one
    compiled call (without host callbacks, so the compilation cache can store it), and the
    progress line is printed between them. Returns (θ, result, steps, J, r) at the stop."""
    with callback_free_checks():
        state = _lm_init(fn, theta0, args, solver)
        theta, steps, rejected = theta0, 0, 0
        result, done = optx.RESULTS.successful, False
        J = r = None
        while steps < max_steps:
            theta, state, done, result, chi2, accepted, J, r = _lm_step(
                fn, theta, state, args, solver
            )
            steps += 1
            rejected += not bool(accepted)
            if progress and bool(accepted):
                print(
                    f"    step {steps - 1:4d}  chi2 {float(chi2):.6g}  ({rejected} rejected so far)"
                    f"  {time.strftime('%H:%M:%S')}",
                    file=sys.stderr,
                    flush=True,
                )
            if bool(done) or result != optx.RESULTS.successful:
                break
    if result == optx.RESULTS.successful and not bool(done):
        result = optx.RESULTS.nonlinear_max_steps_reached
    return theta, result, steps, J, r


def _min_impl(fn, theta0, args, solver, max_steps):
    TRACES["minimise"] += 1

    def loss(theta, args):
        return 0.5 * jnp.sum(fn(theta, args) ** 2)

    sol = optx.minimise(loss, solver, theta0, args=args, max_steps=max_steps, throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


def _residuals_impl(fn, theta, args):
    TRACES["residuals"] += 1
    return fn(theta, args)


_min_solve = eqx.filter_jit(_min_impl)
_residuals = eqx.filter_jit(_residuals_impl)


@functools.lru_cache(maxsize=8)
def _adam(learning_rate):
    # One transformation object per learning rate: optax builds closures, and a new closure
    # would make the compiled minimiser a new function.
    import optax

    return optax.adam(learning_rate)


def _why(result, max_steps, method):
    if result == optx.RESULTS.successful:
        return True, f"converged ({method}: optimistix Cauchy test on θ and χ²)"
    if result == optx.RESULTS.nonlinear_max_steps_reached:
        return False, f"hit the iteration limit (max_steps = {max_steps})"
    return False, f"stopped: {optx.RESULTS[result]!s}"


#: A Levenberg-Marquardt run that reaches its step limit counts as converged if a full
#: Gauss-Newton step from there would lower Σ r² by no more than this (θ within about 0.01
#: standard errors of the optimum along every direction).
DECREMENT_TOL = 1e-4
#: A converged fit whose Gauss-Newton decrement is above this gets a warning.
DECREMENT_WARN = 1.0


def newton_decrement(J, r):
    """rᵀJ (JᵀJ)⁺ Jᵀr: the decrease of Σ r² that a full Gauss-Newton step predicts."""
    J, r = np.asarray(J), np.asarray(r)
    g = J.T @ r
    return float(g @ np.linalg.lstsq(J.T @ J, g, rcond=None)[0])


class _Run(NamedTuple):
    """One optimiser run: θ at the stop, steps, model evaluations, whether it converged and
    why, and (LM only; None and NaN for the minimisers) the Jacobian and residuals of its last
    linearisation, at θ, with their Gauss-Newton decrement."""

    theta: np.ndarray
    steps: int
    evaluations: int
    converged: bool
    why: str
    jacobian: np.ndarray | None
    residuals: np.ndarray
    decrement: float = float("nan")


def _optimise(fn, args, theta0, optimizer, rtol, atol, max_steps, learning_rate, progress):
    """One run of the optimiser at fixed args (a :class:`_Run`): LM's Jacobian comes from its
    own last step, so the covariance and the report need no second compiled function."""
    if optimizer == "lm":
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
        th, res, steps, J, r = _lm_run(fn, theta0, args, solver, max_steps, progress)
        ok, why = _why(res, max_steps, "Levenberg-Marquardt")
        dec = newton_decrement(J, r)
        if res == optx.RESULTS.nonlinear_max_steps_reached and dec <= DECREMENT_TOL:
            # The last steps fell below the objective's round-off (χ² resolves θ to about
            # 1e-8), where the per-residual Cauchy test cannot pass; the decrement says the
            # stop is the optimum all the same.
            ok, why = (
                True,
                (
                    f"converged (Levenberg-Marquardt: Gauss-Newton decrement {dec:.2g} <= "
                    f"{DECREMENT_TOL:g} at the step limit, where the Cauchy test is below the "
                    "objective's round-off)"
                ),
            )
        return _Run(np.asarray(th), steps, steps + 1, ok, why, np.asarray(J), np.asarray(r), dec)
    verbose = _verbose_min if progress else False
    if optimizer == "lbfgs":
        solver = optx.LBFGS(rtol=rtol, atol=atol, verbose=verbose)
    else:
        solver = optx.OptaxMinimiser(_adam(float(learning_rate)), rtol, atol, verbose=verbose)
    th, res, steps = _min_solve(fn, theta0, args, solver, max_steps)
    ok, why = _why(res, max_steps, optimizer)
    r = np.asarray(_residuals(fn, th, args))
    return _Run(np.asarray(th), int(steps), int(steps) + 1, ok, why, None, r)


def _say(progress, label, msg):
    if progress:
        print(f"  [{label}] {msg}", file=sys.stderr, flush=True)


#: A discrepancy below this fraction of its kind's median error is at its bound, τ = 0.
BOUND_FRACTION = 1e-2


def _bound_rule(run, args, first, kinds, p, progress, label):
    """The joint fit with each discrepancy at its bound held there. Where the likelihood's
    optimum is τ_k = 0, −2 ln L is flat to fourth order in t_k if the kind's χ²/n is near one,
    and Levenberg–Marquardt crawls there without meeting its step test. So a τ_k below
    ``BOUND_FRACTION`` of its unit is set to zero and held, and the fit is rerun from where it
    stopped; a held τ_k whose one-dimensional ML value at the rerun's θ (``ml_discrepancy``)
    lies above the bound after all is released and the fit run once more. Returns the last
    run (steps and evaluations summed over the runs) and the kinds held at zero."""
    th, steps, evals = first.theta, first.steps, first.evaluations
    t = np.asarray(th)[p:]
    held = [k for k, tk in zip(kinds, t, strict=True) if abs(np.sinh(tk)) < BOUND_FRACTION]
    if not held:
        return first, ()
    problem = args.problem
    n_data = problem.n_data
    sigma, row_kind = problem.sigmas(), problem.row_kinds()
    scale = np.asarray(args.tau_scale)
    for attempt in range(2):
        mask = np.ones(len(KINDS))
        theta = np.asarray(th).copy()
        for k in held:
            mask[KINDS.index(k)] = 0.0
            theta[p + kinds.index(k)] = 0.0
        held_args = eqx.tree_at(lambda a: a.tau_free, args, jnp.asarray(mask))
        _say(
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
            rows = row_kind == k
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
    _say(progress, label, f"{why} after {steps} steps in all")
    return last._replace(steps=steps, evaluations=evals, why=why), tuple(held)


def fit(
    problem: Problem,
    theta0=None,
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
    Jacobian of θ -> parameters. ``error_model`` "chi2" scales the covariance by χ²/dof (with
    a given ``tau``, the discrepancy is held there); "discrepancy" fits τ per observation kind
    jointly with θ and does not rescale."""
    if optimizer not in OPTIMIZERS:
        raise InputError(f"optimizer must be one of {', '.join(OPTIMIZERS)}; got {optimizer!r}")
    if error_model not in ERROR_MODELS:
        raise InputError(
            f"error_model must be one of {', '.join(ERROR_MODELS)}; got {error_model!r}"
        )
    par = problem.par
    names = par.names()
    n_data = problem.n_data
    if n_data <= len(names):
        raise InputError(f"{n_data} observations cannot pin down {len(names)} parameters")
    theta0 = par.theta0() if theta0 is None else jnp.asarray(theta0, float)
    tau = np.zeros(len(KINDS)) if tau is None else np.asarray(tau, float)
    args = FitArgs.of(problem, fixed, tau)
    fixed = args.fixed
    _say(
        progress,
        label,
        f"{n_data} observations, {len(names)} parameters, {optimizer}, error model "
        f"{error_model}; the first fit of a problem structure compiles its optimiser step "
        "(0.5-1.5 min on 2 cores; a later run loads it from the compilation cache) ...",
    )
    t0 = time.perf_counter()
    p = len(names)
    kinds = problem.kinds()
    # The discrepancy's unit per kind is the kind's median measurement error (FitArgs).
    median_sigma = {k: float(args.tau_scale[KINDS.index(k)]) for k in kinds}
    sigma = problem.sigmas()
    fn = residuals
    if error_model == "discrepancy":
        # Joint ML in (θ, t), τ_k = |sinh t_k| × the kind's median error: start at that error.
        fn = residuals_with_discrepancy
        theta0 = jnp.concatenate([theta0, jnp.full(len(kinds), np.arcsinh(1.0))])
    run = functools.partial(
        _optimise,
        fn,
        optimizer=optimizer,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        learning_rate=learning_rate,
        progress=progress,
    )
    out = run(args, theta0)
    _say(progress, label, f"{out.why} after {out.steps} steps ({time.perf_counter() - t0:.1f} s)")
    held = ()
    if error_model == "discrepancy":
        out, held = _bound_rule(run, args, out, kinds, p, progress, label)
    th, steps, evals, ok, why, J, r, decrement = out
    tau_se = {}
    if error_model == "discrepancy":
        if J is None:
            _say(progress, label, "the Jacobian at the optimum for the covariance ...")
            J = jacobian(fn, jnp.asarray(th), args)
        J = np.asarray(J)
        cov_aug = gauss_newton_covariance(J)
        scale = np.asarray(args.tau_scale)
        tau = np.zeros(len(KINDS))
        for k, kind in enumerate(kinds):
            s_k = scale[KINDS.index(kind)]
            tau[KINDS.index(kind)] = abs(np.sinh(th[p + k])) * s_k
            se_t = np.sqrt(max(cov_aug[p + k, p + k], 0.0))
            tau_se[kind] = float(s_k * np.cosh(th[p + k]) * se_t)
        # Data and prior residuals; the log-determinant residuals follow them.
        r = np.asarray(r)[: r.size - n_data]
        th = th[:p]
        cov_theta = cov_aug[:p, :p]
        J = J[: r.size, :p]
    if not np.all(np.isfinite(r)):
        raise FitError(f"fit produced non-finite residuals ({why}); check the data and the start")
    if np.any(r == FAILED_SOLVE_RESIDUAL):
        from ..segregation import solve_steady

        # Eagerly, so that the failed steady solve raises with its residual history.
        for c, m in zip(problem.conditions, problem.models(th, fixed).values(), strict=True):
            if c.obs.concentration:
                solve_steady(m, c.options)
        raise FitError("the steady segregation solve fails at the fitted parameters")
    if J is None:
        _say(progress, label, "the Jacobian at the optimum for the covariance ...")
        J = problem.jacobian(th, fixed, tau)
    J = np.asarray(J)
    if not np.all(np.isfinite(J)):
        bad = sorted({names[j] for j in np.flatnonzero(~np.all(np.isfinite(J), axis=0))})
        raise FitError(
            f"the Jacobian at the fitted parameters is not finite in {', '.join(bad)} ({why}): "
            "a tangent solve of the implicit steady state failed there"
        )
    wall = time.perf_counter() - t0
    chi2 = float(np.sum(r[:n_data] ** 2))
    dof = n_data - len(names)
    warnings = weak_directions(J.T @ J, names)
    if ok and decrement > DECREMENT_WARN:
        warnings.append(
            f"LM stopped where a full Gauss-Newton step still predicts a fall of {decrement:.2g} "
            "in chi2 (its Cauchy test passed on a heavily damped step): the optimum may be up "
            f"to about {np.sqrt(decrement):.1g} standard errors away along its weakest direction"
        )
    if error_model == "chi2":
        cov_theta = gauss_newton_covariance(J, chi2 / max(dof, 1))
    vals, G = problem.physical_and_jacobian(th, fixed)
    cov = G @ cov_theta @ G.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    safe = np.where(se > 0, se, 1.0)
    corr = cov / np.outer(safe, safe)
    fixed_d = dict(
        zip([p.name for p in par.params if not p.free], np.asarray(fixed).tolist(), strict=True)
    )
    if error_model == "discrepancy":
        for k in kinds:
            t = tau[KINDS.index(k)]
            if t > median_sigma[k]:
                warnings.append(
                    f"the model cannot follow the {k} data: its fitted discrepancy "
                    f"tau = {t:.3g} is {t / median_sigma[k]:.1f} times their median "
                    "measurement error"
                )
    sigma_total = problem.sigma_total(tau)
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
        steps=steps,
        evaluations=evals,
        converged=ok,
        stop_reason=why,
        optimizer=optimizer,
        wall_s=wall,
        warnings=warnings,
        fixed=fixed_d,
        error_model=error_model,
        tau={k: float(t) for k, t in zip(KINDS, tau, strict=True)},
        sigma_total=sigma_total,
        tau_stderr=tau_se,
        tau_at_bound=held,
        jacobian=J,
        decrement=decrement,
        # −2 ln L up to a constant: χ² plus the discrepancy's log-determinant term, which is
        # what the discrepancy fit maximises and what multi-start compares.
        neg2_log_likelihood=float(np.sum(r**2) + np.sum(np.log(sigma_total**2 / sigma**2))),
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
    grid = v0 + se * np.linspace(-span, span, n)
    if p.transform == "log":
        grid = v0 * np.exp((se / v0) * np.linspace(-span, span, n))
    if p.transform == "logit":
        grid = np.clip(grid, p.low + 1e-6 * (p.high - p.low), p.high - 1e-6 * (p.high - p.low))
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
