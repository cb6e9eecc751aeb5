"""Diagnostics of a finished fit: the parameter combinations the data pin down where single
parameters are degenerate, how each kind was sampled, and how much the segregation grid's
discretisation moves the fitted concentrations and parameters."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .bands import band
from .objective import Problem
from .optimise import FitResult

__all__ = [
    "identified_combinations",
    "sampling_labels",
    "precompile_outputs",
    "discretisation_check",
    "sigma_total",
    "DISCRETISATION_TOLERANCE",
    "SHIFT_TOLERANCE",
]


def sigma_total(result, sigma):
    """σ_tot of every data row: the fit's own, with its discrepancy, where it has one."""
    return sigma if result.sigma_total is None else np.asarray(result.sigma_total)


def identified_combinations(problem: Problem, result: FitResult, threshold=0.95):
    """For each pair of positive (log-transformed) free parameters with |correlation| above
    ``threshold``: the combination the data do pin down, a/b for a positive correlation and
    a·b for a negative one, with its standard error by the delta method."""
    par = problem.par
    names = result.names
    corr = np.asarray(result.correlation)
    out = []
    logs = [i for i, n in enumerate(names) if par.params[par.index(n)].transform.positive]
    for ii, i in enumerate(logs):
        for j in logs[ii + 1 :]:
            if abs(corr[i, j]) <= threshold:
                continue
            a, b = names[i], names[j]
            sign = -1.0 if corr[i, j] > 0 else 1.0

            def g(v, a=a, b=b, sign=sign):
                return jnp.stack([v[b] * v[a] ** sign])

            val, se = band(problem, result, g)
            out.append(
                {
                    "a": a,
                    "b": b,
                    "correlation": float(corr[i, j]),
                    "combination": f"{b}/{a}" if sign < 0 else f"{b}*{a}",
                    "value": float(val[0]),
                    "stderr": float(se[0]),
                }
            )
    return out


#: A refined-grid change of a fitted observable above this fraction of its data error is
#: reported as not small.
DISCRETISATION_TOLERANCE = 0.2
#: A refined-grid shift of a fitted parameter above this fraction of its standard error is
#: reported as not small.
SHIFT_TOLERANCE = 0.5


def sampling_labels(problem: Problem) -> dict:
    """How the model was sampled for each condition's velocity, surface and concentration
    rows: the sampling's label where the table gave its bins (with the record's location
    noise, where the depth averages are blurred by it), else point values."""
    out = {}
    for c in problem.conditions:
        kinds = {}
        for rows in c.obs.rows:
            label = rows.sampling_label(c.sampling)
            noise = c.obs.location_noise
            if label is not None and noise is not None and c.sampling.reads(rows.depth_bins()):
                label += f", through {1e3 * float(noise):.3g} mm of location noise"
            if label is not None:
                kinds[rows.name] = label
        out[c.name] = kinds
    return out


def precompile_outputs(problem: Problem, factor: int = 2):
    """Start compiling, on a background thread, the steady solves that writing a fit's outputs
    needs: each concentration condition's grid (the figures) and that grid refined
    ``factor`` times (:func:`discretisation_check`), once per model structure and grid. They
    depend on the problem's structure only, so they compile while the fit runs instead of
    after it; so does the fit figure's band program. Returns the thread."""
    from ..compile_cache import compile_in_background
    from ..segregation import lower_steady
    from .report import lower_fit_curves_band

    models = problem.models(jnp.asarray(problem.par.theta0(), float))
    # The fit figure's Λ and u_s bands: traced here (about 2 s), compiled meanwhile (4 s).
    lowered, seen = [lower_fit_curves_band(problem)], set()
    for c in problem.conditions:
        if not c.obs.needs_solve():
            continue
        m = models[c.name]
        for opts in (c.options, c.options.refined(factor)):
            key = (jax.tree.structure(m), opts)
            if key not in seen:
                seen.add(key)
                lowered.append(lower_steady(m, opts))
    return compile_in_background(lowered)


def discretisation_check(problem: Problem, result: FitResult, factor: int = 2):
    """Re-solve each condition with concentration data at the fitted values on the grid
    refined ``factor`` times in each direction. Returns ``conditions``: per condition, the
    change of every fitted concentration against the error the fit weighs it with, σ_tot (σ
    with the fitted discrepancy; max and rms of |ΔC|/σ_tot); and ``parameters``: per fitted
    parameter, the shift a fit on the refined grid would make, Δθ = −(JᵀJ)⁻¹ JᵀΔr to first
    order (Δr the residuals' change, J their Jacobian at the optimum, τ held), as the refined
    estimate (physical units) and the shift over the standard error. Many small changes of
    one sign can move a parameter by more than its error although none is large itself, so
    both are checked, with a warning when either is not small. None when no condition fits
    concentrations."""
    from ..segregation import solve_steady

    models = problem.models(jnp.asarray(result.theta))
    labels = problem.labels()
    r = np.asarray(result.residuals)[: len(labels)]
    s_tot = sigma_total(result, problem.sigmas())
    dr = np.zeros(np.asarray(result.residuals).size)
    out = {}
    solved = [(c, k) for c in problem.conditions for k in c.obs.rows if k.needs_solve]
    for c, rows in solved:
        m = models[c.name]
        mine = np.array([lab == (c.name, rows.name) for lab in labels])
        # On the fit's own grid the model values are in the residuals, (C - data)/σ.
        here = np.asarray(rows.value) + r[mine] * s_tot[mine]
        sol = solve_steady(m, c.options.refined(factor))
        there = np.asarray(_observe(rows, sol, m, c.sampling))
        dr[: len(labels)][mine] = (there - here) / s_tot[mine]
        z = np.abs(there - here) / s_tot[mine]
        out[c.name] = {
            "options": c.options.label,
            "refined": c.options.refined(factor).label,
            "max_change_over_sigma": float(z.max()),
            "rms_change_over_sigma": float(np.sqrt(np.mean(z**2))),
            "max_change": float(np.abs(there - here).max()),
        }
        if z.max() > DISCRETISATION_TOLERANCE:
            out[c.name]["warning"] = _warn(
                result,
                f"condition {c.name!r}: refining the segregation grid {c.options.label} -> "
                f"{c.options.refined(factor).label} changes a fitted concentration by "
                f"{z.max():.2g} sigma (more than {DISCRETISATION_TOLERANCE}); the fitted k_D, "
                "k_p partly absorb discretisation error: use a finer [segregation] grid",
            )
    if not out:
        return None
    return {"conditions": out, "parameters": _refined_shift(problem, result, dr, factor)}


@eqx.filter_jit
def _observe(rows, sol, model, sampling):
    # Compiled: dispatched op by op, the bin quadrature runs a few hundred small programs, each
    # compiled on first use (about 1.6 s a condition).
    return rows.observe(sol, model, sampling)


def _warn(result, msg):
    if msg not in result.warnings:
        result.warnings.append(msg)
    return msg


def _refined_shift(problem: Problem, result: FitResult, dr, factor):
    """First-order shift of the fitted parameters under a change ``dr`` of the residuals
    (see ``discretisation_check``); empty without the fit's Jacobian."""
    if result.jacobian is None:
        return {}
    J = np.asarray(result.jacobian)
    dth = -np.linalg.pinv(J.T @ J) @ (J.T @ dr[: J.shape[0]])
    theta = np.asarray(result.theta)
    vals = np.asarray(problem.physical(jnp.asarray(theta + dth)))
    se_theta = np.sqrt(np.clip(np.diag(result.covariance_theta), 0.0, None))
    out = {}
    for k, name in enumerate(result.names):
        z = float(dth[k] / se_theta[k]) if se_theta[k] > 0 else 0.0
        out[name] = {
            "value": result.values[name],
            "refined_estimate": float(vals[k]),
            "shift_over_stderr": z,
        }
        if abs(z) > SHIFT_TOLERANCE:
            _warn(
                result,
                f"{name}: a fit on the {factor}x refined segregation grid would move it by "
                f"{z:+.2g} standard errors, to about {vals[k]:.4g} (the fitted "
                f"{result.values[name]:.4g} carries that discretisation bias): use a finer "
                "[segregation] grid",
            )
    return out
