"""Weighted least squares through the forward model, its optimisers and the uncertainties.

The objective is χ² = Σ ((model - data)/σ)² over every condition's observations, plus
Σ ((p - μ)/s)² for each Gaussian prior. Concentration residuals go through the implicit
steady solve of Eq. 1 (``drumjax.segregation.solve_steady``), so their Jacobian is exact.
Optimisers: Levenberg-Marquardt (optimistix, the default), L-BFGS and Adam (optax).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..errors import ComputationError, InputError
from ..model import DrumModel
from ..schema import OPTIMIZERS
from ..segregation.options import DEFAULT_OPTIONS, SegregationOptions
from .observations import Observations
from .parameters import Parametrisation

__all__ = [
    "Condition",
    "Problem",
    "FitResult",
    "FitError",
    "fit",
    "fit_multistart",
    "start_points",
    "profile_likelihood",
    "OPTIMIZERS",
]

# A residual for observations whose steady solve failed at a trial point: large, finite, with a
# zero gradient, so the optimiser rejects the step instead of being poisoned by NaN.
FAILED_SOLVE_RESIDUAL = 1e3
_COMPILED: dict = {}


class FitError(ComputationError):
    """The fit could not be carried out (non-finite residuals, a failed solve at the optimum)."""


@dataclass(frozen=True)
class Condition:
    """One measured condition: its name, base model (geometry, ω, material, closures), its
    observations and the segregation solver options for C(x, y)."""

    name: str
    base: DrumModel
    obs: Observations
    options: SegregationOptions = DEFAULT_OPTIONS


def _rotate_into_model(x, y, L, phi):
    """Bed-frame points of the analysis, expressed in the model's frame turned by ``phi``
    (rad) about the mid-chord surface point (L, 0)."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    dx = x - L
    return L + c * dx - s * y, s * dx + c * y


def condition_residuals(
    model: DrumModel, obs: Observations, options: SegregationOptions = DEFAULT_OPTIONS, offset=0.0
):
    """Weighted residuals (model - data)/σ of one condition, in the order of ``obs.parts()``.

    With a repose-angle offset φ, velocity data are compared with the model velocity at the
    rotated point, projected back onto the analysis' x direction."""
    flow = model.flow
    out = []
    if obs.velocity:
        x, y, u, s = obs.velocity
        L = model.geometry.half_chord
        xm, ym = _rotate_into_model(jnp.asarray(x), jnp.asarray(y), L, offset)
        um, vm = flow.u(xm, ym), flow.v(xm, ym)
        u_data_frame = jnp.cos(offset) * um + jnp.sin(offset) * vm
        out.append((u_data_frame - u) / s)
    if obs.surface:
        x, us, s = obs.surface
        out.append((flow.surface_velocity_at(jnp.asarray(x)) - us) / s)
    if obs.delta:
        x, d, s = obs.delta
        out.append((flow.delta(jnp.asarray(x)) - d) / s)
    if obs.concentration:
        from ..segregation import column_profiles, solve_steady

        sv, eta, c, s = obs.concentration
        sol = solve_steady(model, options, throw=False)
        su, eu = np.unique(sv), np.unique(eta)
        prof = column_profiles(sol, model, jnp.asarray(su), jnp.asarray(eu))
        r = (prof[np.searchsorted(su, sv), np.searchsorted(eu, eta)] - c) / s
        ok = sol.result == optx.RESULTS.successful
        out.append(jnp.where(ok, r, FAILED_SOLVE_RESIDUAL))
    return jnp.concatenate(out)


@dataclass(frozen=True)
class Problem:
    """A fit problem: the parametrisation and the conditions it is fitted to."""

    par: Parametrisation
    conditions: tuple

    def models(self, theta):
        vals = self.par.values(theta)
        return {c.name: self.par.model(vals, c.name, c.base) for c in self.conditions}

    def residuals(self, theta, fixed=None):
        """All weighted residuals: each condition's data, then one per prior."""
        vals = self.par.values(theta, fixed)
        out = []
        for c in self.conditions:
            m = self.par.model(vals, c.name, c.base)
            out.append(
                condition_residuals(m, c.obs, c.options, self.par.repose_offset(vals, c.name))
            )
        for p in self.par.params:
            if p.prior is not None:
                out.append(jnp.atleast_1d((vals[p.name] - p.prior[0]) / p.prior[1]))
        return jnp.concatenate(out)

    def compiled(self):
        """(residual fn(θ, fixed), its jitted Jacobian), made once per problem so that repeated
        fits (multi-start, profile likelihood) reuse the compiled code."""
        key = id(self)
        if key not in _COMPILED or _COMPILED[key][0] is not self:
            fn = lambda th, fixed: self.residuals(th, fixed)  # noqa: E731
            _COMPILED[key] = (self, fn, jax.jit(jax.jacfwd(fn)))
        return _COMPILED[key][1:]

    @property
    def n_data(self):
        return sum(c.obs.count() for c in self.conditions)

    def labels(self):
        """(condition, kind) for each data residual, in order."""
        out = []
        for c in self.conditions:
            for kind, part in c.obs.parts():
                out += [(c.name, kind)] * len(part[0])
        return out

    def physical(self, theta, fixed=None):
        """Physical values of the free parameters, as a vector (for the delta method)."""
        vals = self.par.values(theta, fixed)
        return jnp.stack([vals[n] for n in self.par.names()])


@dataclass(frozen=True)
class FitResult:
    """Fitted parameters (physical) with standard errors and correlations, the weighted
    residuals, χ² (data only, and with priors), the degrees of freedom, the optimiser's steps,
    model evaluations, whether it converged or why it stopped, and warnings."""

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

    @property
    def reduced_chi2(self):
        return self.chi2 / max(self.dof, 1)


class _Progress:
    """Prints iteration, χ², step norm and elapsed time (stderr) from inside a jitted solve.
    Rejected steps are counted, not printed: they repeat the last χ²."""

    def __init__(self, enabled, label):
        self.enabled, self.label, self.t0 = enabled, label, time.perf_counter()
        self.last = None
        self.rejected = 0

    def __call__(self, step, chi2, y, accepted):
        if not accepted:
            self.rejected += 1
            return
        y = np.asarray(y)
        step_norm = 0.0 if self.last is None else float(np.linalg.norm(y - self.last))
        self.last = y
        if self.enabled:
            extra = f"  ({self.rejected} rejected before)" if self.rejected else ""
            print(
                f"  [{self.label}] step {int(step):4d}  chi2 {float(chi2):.6g}  "
                f"|step| {float(step_norm):.3e}  {time.perf_counter() - self.t0:7.1f} s{extra}",
                file=sys.stderr,
                flush=True,
            )
        self.rejected = 0


def _dispatch(*args):
    # Looked up when the step runs, not when the solve is traced: a compiled solve reused by a
    # later start or profile point reports to that run's printer.
    if _PROGRESS:
        _PROGRESS[-1](*args)


def _verbose(**kw):
    jax.debug.callback(
        _dispatch,
        kw["num_steps"][1],
        2.0 * kw["loss_this_step"][1],
        kw["y"][1],
        kw["steps_since_acceptance"][1] == 0,
    )


_PROGRESS: list = []


@eqx.filter_jit
def _as_matrix(operator):
    return operator.as_matrix()


def _lm(problem, theta0, fixed, rtol, atol, max_steps, progress):
    """Levenberg–Marquardt; returns (θ, steps, evaluations, converged, why, J): J is the
    Jacobian at θ, materialised from the solver's own linearisation there (so the covariance
    needs no second compiled Jacobian)."""
    fn, _ = problem.compiled()
    _PROGRESS.append(progress)
    try:
        sol = optx.least_squares(
            fn,
            optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=_verbose),
            theta0,
            args=fixed,
            max_steps=max_steps,
            throw=False,
        )
    finally:
        _PROGRESS.pop()
    steps = int(sol.stats["num_steps"])
    J = _as_matrix(sol.state.f_info.jac)
    if sol.result == optx.RESULTS.successful:
        why = "converged (optimistix Cauchy test on θ and χ²)"
        return sol.value, steps, steps + 1, True, why, J
    if sol.result == optx.RESULTS.nonlinear_max_steps_reached:
        why = f"hit the iteration limit (max_steps = {max_steps})"
        return sol.value, steps, steps + 1, False, why, J
    return sol.value, steps, steps + 1, False, f"stopped: {optx.RESULTS[sol.result]!s}", J


def _optax(problem, theta0, fixed, method, rtol, atol, max_steps, learning_rate, progress):
    import optax

    def loss(th):
        r = problem.residuals(th, fixed)
        return 0.5 * jnp.sum(r**2)

    opt = optax.lbfgs() if method == "lbfgs" else optax.adam(learning_rate)
    vg = optax.value_and_grad_from_state(loss) if method == "lbfgs" else jax.value_and_grad(loss)

    @jax.jit
    def step(th, state):
        if method == "lbfgs":
            value, grad = vg(th, state=state)
            upd, state = opt.update(grad, state, th, value=value, grad=grad, value_fn=loss)
        else:
            value, grad = vg(th)
            upd, state = opt.update(grad, state, th)
        return optax.apply_updates(th, upd), state, value, grad, jnp.linalg.norm(upd)

    th, state = theta0, opt.init(theta0)
    evals = 0
    prev = np.inf
    calm = 0
    patience = 3 if method == "lbfgs" else 25
    for k in range(max_steps):
        th_new, state, value, grad, unorm = step(th, state)
        evals += 1
        value = float(value)
        progress(k, 2 * value, th_new, True)
        if not np.isfinite(value):
            raise FitError(f"{method}: the objective became non-finite at step {k}")
        small_step = float(unorm) <= atol + rtol * float(jnp.linalg.norm(th))
        small_change = abs(prev - value) <= rtol * abs(value) + atol
        calm = calm + 1 if (small_step or small_change) else 0
        prev = value
        th = th_new
        if calm >= patience or float(jnp.linalg.norm(grad)) <= atol:
            return (
                th,
                k + 1,
                evals,
                True,
                (
                    f"converged ({method}: step or relative change of χ² below rtol = {rtol:g} "
                    f"for {patience} steps)"
                ),
            )
    return th, max_steps, evals, False, f"hit the iteration limit (max_steps = {max_steps})"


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
) -> FitResult:
    """Minimise χ² from ``theta0`` (default: the parametrisation's start values) and compute
    the Gauss-Newton covariance (JᵀJ)⁻¹ χ²_red at the optimum, carried to the physical
    parameters through the Jacobian of θ -> parameters."""
    if optimizer not in OPTIMIZERS:
        raise InputError(f"optimizer must be one of {', '.join(OPTIMIZERS)}; got {optimizer!r}")
    par = problem.par
    names = par.names()
    n_data = problem.n_data
    if n_data <= len(names):
        raise InputError(f"{n_data} observations cannot pin down {len(names)} parameters")
    theta0 = par.theta0() if theta0 is None else jnp.asarray(theta0, float)
    fixed = par.fixed_values() if fixed is None else jnp.asarray(fixed, float)
    first = id(problem) not in _COMPILED
    fn, jac = problem.compiled()
    if progress and first:
        print(
            f"  [{label}] compiling the residuals of {n_data} observations in {len(names)} "
            "parameters (seconds for flow data; 1-2 min with concentration on 2 cores) ...",
            file=sys.stderr,
            flush=True,
        )
    tc = time.perf_counter()
    r0 = jax.jit(fn)(theta0, fixed)
    if progress and first:
        print(
            f"  [{label}] residuals compiled in {time.perf_counter() - tc:.1f} s; compiling the "
            f"{optimizer} loop and its Jacobian (about as long again), then fitting ...",
            file=sys.stderr,
            flush=True,
        )
    if not bool(jnp.all(jnp.isfinite(r0))):
        raise FitError("non-finite residuals at the start; check the data and start values")
    prog = _Progress(progress, label)
    t0 = time.perf_counter()
    if optimizer == "lm":
        th, steps, evals, ok, why, J = _lm(problem, theta0, fixed, rtol, atol, max_steps, prog)
    else:
        J = None
        th, steps, evals, ok, why = _optax(
            problem, theta0, fixed, optimizer, rtol, atol, max_steps, learning_rate, prog
        )
    r = jax.jit(fn)(th, fixed)
    if not bool(jnp.all(jnp.isfinite(r))):
        raise FitError(f"fit produced non-finite residuals ({why}); check the data and the start")
    if bool(jnp.any(r == FAILED_SOLVE_RESIDUAL)):
        # Eagerly, so that the failed steady solve raises with its residual history.
        problem.residuals(th, fixed)
        raise FitError("the steady segregation solve fails at the fitted parameters")
    if J is None:
        if progress:
            print(
                f"  [{label}] {why} after {steps} steps; the Jacobian at the optimum for the "
                "covariance (compiled once per problem, about half a minute) ...",
                file=sys.stderr,
                flush=True,
            )
        J = jac(th, fixed)
    elif progress:
        print(
            f"  [{label}] {why} after {steps} steps; the covariance from the solver's "
            "Jacobian at the optimum ...",
            file=sys.stderr,
            flush=True,
        )
    J = np.asarray(J)
    wall = time.perf_counter() - t0
    r = np.asarray(r)
    chi2 = float(np.sum(r[:n_data] ** 2))
    dof = n_data - len(names)
    JTJ = J.T @ J
    w, V = np.linalg.eigh(JTJ)
    warnings = []
    if w.min() <= 1e-10 * w.max():
        for k in np.flatnonzero(w <= 1e-10 * w.max()):
            v = V[:, k]
            involved = [names[i] for i in np.argsort(-np.abs(v)) if abs(v[i]) > 0.2][:4]
            warnings.append(
                f"near-singular direction (eigenvalue ratio {w[k] / w.max():.1e}): the data do "
                f"not pin down the combination of {', '.join(involved)}"
            )
    cov_theta = np.linalg.pinv(JTJ) * chi2 / max(dof, 1)
    G = np.asarray(jax.jacfwd(lambda t: problem.physical(t, fixed))(th))
    cov = G @ cov_theta @ G.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    safe = np.where(se > 0, se, 1.0)
    corr = cov / np.outer(safe, safe)
    vals = np.asarray(problem.physical(th, fixed))
    fixed_d = dict(
        zip([p.name for p in par.params if not p.free], np.asarray(fixed).tolist(), strict=True)
    )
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
    best = min(good, key=lambda r: r.chi2_total)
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
    red = result.reduced_chi2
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
