"""What `drumjax fit` writes: params.json, predicted_profiles.csv, report.md and figures;
and reading a params.json back onto a model (`drumjax predict --params`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError, read_text
from .objective import Problem
from .observations import UNITS
from .optimise import FitResult

__all__ = [
    "fit_record",
    "predicted_table",
    "write_fit_outputs",
    "precompile_outputs",
    "apply_params",
    "read_params",
    "band",
    "prediction_bands",
]


def _sigma_total(result, sigma):
    return sigma if result.sigma_total is None else np.asarray(result.sigma_total)


def band(problem: Problem, result: FitResult, fn):
    """(value, standard error) of a vector function of the physical parameters, ``fn(vals)``,
    by the delta method with the fit's covariance."""
    v, G = _value_and_jacobian(problem.par, fn, jnp.asarray(result.theta))
    v = np.asarray(v)
    G = np.asarray(G).reshape(v.size, -1)
    var = np.einsum("ij,jk,ik->i", G, result.covariance_theta, G)
    return v, np.sqrt(np.clip(var, 0.0, None)).reshape(v.shape)


@eqx.filter_jit
def _value_and_jacobian(par, fn, theta):
    # Compiled: a flow output and its tangents, dispatched op by op, take seconds each.
    def g(t):
        return fn(par.values(t))

    return g(theta), jax.jacfwd(g)(theta)


def identified_combinations(problem: Problem, result: FitResult, threshold=0.95):
    """For each pair of positive (log-transformed) free parameters with |correlation| above
    ``threshold``: the combination the data do pin down, a/b for a positive correlation and
    a·b for a negative one, with its standard error by the delta method."""
    par = problem.par
    names = result.names
    corr = np.asarray(result.correlation)
    out = []
    logs = [i for i, n in enumerate(names) if par.params[par.index(n)].transform == "log"]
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


def fit_record(result: FitResult, problem: Problem, cfg, hashes, config_path, profile=None):
    """The params.json content: values, errors, correlations, χ², evaluations, wall time, the
    drumjax version, input hashes, the parametrisation and the full config."""
    from .. import __version__
    from .._io import provenance

    par = problem.par
    base_dir = Path(config_path).resolve().parent
    cfg = json.loads(json.dumps(cfg, default=str))
    for c in cfg["fit"].get("conditions", []):
        c["profiles_dir"] = os.path.relpath(c["profiles_dir"], base_dir)
    labels = problem.labels()
    sigma = problem.sigmas()
    s_tot = _sigma_total(result, sigma)
    per = {}
    for (cname, kind), r, s0, s1 in zip(
        labels, result.residuals[: len(labels)], sigma, s_tot, strict=True
    ):
        d = per.setdefault(cname, {}).setdefault(
            kind, {"n": 0, "chi2": 0.0, "chi2_measurement_only": 0.0}
        )
        d["n"] += 1
        d["chi2"] += float(r**2)
        d["chi2_measurement_only"] += float((r * s1 / s0) ** 2)
    return {
        "drumjax_version": __version__,
        "names": result.names,
        "values": result.values,
        "stderr": result.stderr,
        "correlation": np.asarray(result.correlation).tolist(),
        "theta": np.asarray(result.theta)[: len(result.names)].tolist(),
        "covariance_theta": np.asarray(result.covariance_theta).tolist(),
        "fixed": result.fixed,
        "chi2": result.chi2,
        "chi2_with_priors": result.chi2_total,
        "dof": result.dof,
        "reduced_chi2": result.reduced_chi2,
        "chi2_by_condition": per,
        "optimizer": result.optimizer,
        "steps": result.steps,
        "model_evaluations": result.evaluations,
        "converged": result.converged,
        "stop_reason": result.stop_reason,
        "gauss_newton_decrement": None if np.isnan(result.decrement) else result.decrement,
        "wall_s": result.wall_s,
        "starts": result.starts,
        "warnings": result.warnings,
        "profile_likelihood": profile,
        "error_model": result.error_model,
        "discrepancy": result.tau,
        "discrepancy_stderr": result.tau_stderr,
        "discrepancy_at_bound": list(result.tau_at_bound),
        "identified_combinations": identified_combinations(problem, result),
        "neg2_log_likelihood": result.neg2_log_likelihood,
        "parametrisation": par.to_dict(),
        "segregation_options": problem.conditions[0].options.to_dict(),
        "delta_rule": {c.name: c.delta_rule.label for c in problem.conditions},
        "sampling": sampling_labels(problem),
        "discretisation_check": discretisation_check(problem, result),
        "input_sha256": hashes,
        "provenance": provenance(config_path, None, problem.conditions[0].options),
        "config": cfg,
    }


#: A refined-grid change of a fitted observable above this fraction of its data error is
#: reported as not small.
DISCRETISATION_TOLERANCE = 0.2
#: A refined-grid shift of a fitted parameter above this fraction of its standard error is
#: reported as not small.
SHIFT_TOLERANCE = 0.5


def sampling_labels(problem: Problem) -> dict:
    """How the model was sampled for each condition's velocity, surface and concentration
    rows: the sampling's label where the table gave its bins, else point values."""
    out = {}
    for c in problem.conditions:
        kinds = {}
        for kind, _ in c.obs.parts():
            if kind == "delta":
                continue
            bins = getattr(c.obs, f"{kind}_bins")
            kinds[kind] = (
                c.sampling.label if c.sampling.reads(bins) else "point values at the bin centres"
            )
        out[c.name] = kinds
    return out


def precompile_outputs(problem: Problem, factor: int = 2):
    """Start compiling, on a background thread, the steady solves that writing a fit's outputs
    needs: each concentration condition's grid (the figures) and that grid refined
    ``factor`` times (:func:`discretisation_check`), once per model structure and grid. They
    depend on the problem's structure only, so they compile while the fit runs instead of
    after it. Returns the thread, or None where nothing needs a solve."""
    from ..compile_cache import compile_in_background
    from ..segregation import lower_steady

    models = problem.models(jnp.asarray(problem.par.theta0(), float))
    lowered, seen = [], set()
    for c in problem.conditions:
        if not c.obs.concentration:
            continue
        m = models[c.name]
        for opts in (c.options, c.options.refined(factor)):
            key = (jax.tree.structure(m), opts)
            if key not in seen:
                seen.add(key)
                lowered.append(lower_steady(m, opts))
    return compile_in_background(lowered) if lowered else None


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
    s_tot = _sigma_total(result, problem.sigmas())
    dr = np.zeros(np.asarray(result.residuals).size)
    out = {}
    for c in problem.conditions:
        if not c.obs.concentration:
            continue
        m = models[c.name]
        mine = np.array([lab == (c.name, "concentration") for lab in labels])
        # On the fit's own grid the model values are in the residuals, (C - data)/σ.
        here = np.asarray(c.obs.concentration[2]) + r[mine] * s_tot[mine]
        sol = solve_steady(m, c.options.refined(factor))
        there = np.asarray(
            c.sampling.concentration(sol, m, c.obs.concentration_cells, c.obs.concentration_bins)
        )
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


def predicted_table(problem: Problem, result: FitResult):
    """One row per observation: condition, kind, position, measured, σ, predicted (SI, the
    unit in the ``unit`` column) and the weighted residual."""
    import pandas as pd

    models = problem.models(jnp.asarray(result.theta))
    s_tot = _sigma_total(result, problem.sigmas())
    rows = []
    i = 0
    for c in problem.conditions:
        m = models[c.name]
        L = float(m.geometry.half_chord)
        for kind, part in c.obs.parts():
            n = len(part[0])
            r = result.residuals[i : i + n]
            st = s_tot[i : i + n]
            i += n
            if kind == "velocity":
                x, y, val, s = part
                s_, eta = x / (2 * L), y / np.asarray(m.geometry.bed_depth(x))
            elif kind == "concentration":
                s_, eta, val, s = part
                x = s_ * 2 * L
                y = eta * np.asarray(m.geometry.bed_depth(x))
            else:
                x, val, s = part
                s_, y, eta = x / (2 * L), np.full(n, np.nan), np.full(n, np.nan)
            rows.append(
                pd.DataFrame(
                    {
                        "condition": c.name,
                        "observation": kind,
                        "unit": UNITS[kind],
                        "x_m": x,
                        "y_m": y,
                        "x_over_2L": s_,
                        "y_over_Hw": eta,
                        "measured": val,
                        "sigma": s,
                        "sigma_total": st,
                        "predicted": val + r * st,
                        "weighted_residual": r,
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


def _figures(tmp, problem, result, table, profile, options=None):
    from ..plots import (
        plot_concentration_profiles,
        plot_fit_curves,
        plot_profile_likelihood,
        plot_residuals,
        plot_velocity_profiles,
        save_figure,
    )

    written = []
    models = problem.models(jnp.asarray(result.theta))
    multi = len(problem.conditions) > 1
    for c in problem.conditions:
        m = models[c.name]
        sfx = f"_{c.name}" if multi else ""
        L = float(m.geometry.half_chord)
        t = table[(table.condition == c.name)]
        tv = t[t.observation == "velocity"]
        if len(tv):
            pos = sorted({round(float(v), 6) for v in tv.x_over_2L})
            rows = {
                "x_over_2L": tv.x_over_2L.round(6).to_numpy(),
                "y_m": tv.y_m.to_numpy(),
                "species": np.array(["all"] * len(tv)),
                "u_m_s": tv.measured.to_numpy(),
                "u_err_m_s": tv.sigma.to_numpy(),
            }
            mp = {}
            for p in pos:
                yy = np.linspace(0.0, float(m.geometry.bed_depth(2 * L * p)), 80)
                mp[p] = (yy, np.asarray(m.flow.u(2 * L * p, yy)))
            fig = plot_velocity_profiles(rows, pos, model_profiles=mp, data_style="o")
            fig.suptitle(f"{c.name}: u(y), measured and fitted")
            written += save_figure(fig, tmp, f"velocity_profiles_fit{sfx}", options)
        tc = t[t.observation == "concentration"]
        if len(tc):
            from ..segregation import column_profiles, solve_steady

            sol = solve_steady(m, c.options)
            pos = sorted({round(float(v), 6) for v in tc.x_over_2L})
            eta = np.linspace(0.0, 1.0, 101)
            prof = np.asarray(column_profiles(sol, m, jnp.asarray(pos), jnp.asarray(eta)))
            fig = plot_concentration_profiles(
                {
                    "x_over_2L": tc.x_over_2L.to_numpy(),
                    "y_over_Hw": tc.y_over_Hw.to_numpy(),
                    "concentration": tc.measured.to_numpy(),
                    "concentration_err": tc.sigma.to_numpy(),
                },
                pos,
                model=(eta, prof),
            )
            fig.suptitle(f"{c.name}: fines concentration C(y/H_w), measured and fitted")
            written += save_figure(fig, tmp, f"concentration_profiles_fit{sfx}", options)
    s = np.linspace(0.0, 1.0, 101)
    curves = {}
    par = problem.par
    for c in problem.conditions:
        lam, lam_se = band(problem, result, lambda v, c=c: par.lambda_profile(v, c.name)(s))
        entry = {"Lambda": (lam, lam_se)}
        if par.surface != "none":
            # The u_s the model uses (after any law and floor), on its own chord.
            def us_of(v, c=c):
                flow = par.apply(v, c.base, c.name)[0].flow
                return flow.surface_velocity_at(s * 2.0 * flow.geometry.half_chord)

            us, us_se = band(problem, result, us_of)
            entry["u_s"] = (us, us_se)
        t = table[table.condition == c.name]
        su = t[t.observation == "surface"]
        entry["u_s_data"] = (su.x_over_2L.to_numpy(), su.measured.to_numpy(), su.sigma.to_numpy())
        curves[c.name] = entry
    fig = plot_fit_curves(s, curves)
    written += save_figure(fig, tmp, "lambda_us_fit", options)
    fig = plot_residuals(table)
    written += save_figure(fig, tmp, "residuals", options)
    if profile is not None:
        fig = plot_profile_likelihood(profile)
        written += save_figure(fig, tmp, "profile_likelihood", options)
    return written


def _report_md(config_path, record, figures):
    r = record
    lines = [f"# Fit of `{config_path}`", ""]
    lines += ["| parameter | value | standard error |", "|---|---|---|"]
    lines += [f"| {n} | {r['values'][n]:.5g} | {r['stderr'][n]:.2g} |" for n in r["names"]]
    if r["fixed"]:
        lines += ["", "Fixed: " + ", ".join(f"{k} = {v:.4g}" for k, v in r["fixed"].items()) + "."]
    lines += [
        "",
        f"χ² = {r['chi2']:.4g} for {r['dof']} degrees of freedom (reduced χ² "
        f"{r['reduced_chi2']:.3g}); "
        + (
            "standard errors are scaled by the reduced χ². "
            if r["error_model"] == "chi2"
            else "errors include a model discrepancy per observation kind, fitted by maximum "
            "likelihood; standard errors are not rescaled. "
        )
        + f"Optimiser {r['optimizer']}: {r['steps']} steps, {r['model_evaluations']} model "
        f"evaluations, {r['wall_s']:.1f} s; {r['stop_reason']}.",
    ]
    if np.isfinite(r.get("neg2_log_likelihood") or np.nan):
        lines[-1] += f" −2 ln L = {r['neg2_log_likelihood']:.2f}."
    rules = set(r.get("delta_rule", {}).values())
    if rules and any(k == "delta" for kinds in r["chi2_by_condition"].values() for k in kinds):
        lines[-1] += " The model's δ is read as " + " / ".join(sorted(rules)) + "."
    how = {v for kinds in r.get("sampling", {}).values() for v in kinds.values()}
    if how:
        lines[-1] += " The model is sampled in the data's bins by " + " / ".join(sorted(how)) + "."
    if r["error_model"] == "discrepancy":
        se = r["discrepancy_stderr"]
        lines += ["", "| observation | discrepancy τ (SI) | standard error |", "|---|---|---|"]
        lines += [
            f"| {k} | {t:.3g} | {se.get(k, 0.0):.2g} |"
            for k, t in r["discrepancy"].items()
            if t > 0
        ]
        lines += [
            f"| {k} | 0 (at its bound: the data need none) | – |"
            for k in r.get("discrepancy_at_bound", [])
        ]
    lines += [
        "",
        "| condition | observation | n | χ² | χ²/n | χ²/n, measurement errors only |",
        "|---|---|---|---|---|---|",
    ]
    for c, kinds in r["chi2_by_condition"].items():
        for k, d in kinds.items():
            lines.append(
                f"| {c} | {k} | {d['n']} | {d['chi2']:.4g} | {d['chi2'] / d['n']:.3g} | "
                f"{d['chi2_measurement_only'] / d['n']:.3g} |"
            )
    if len(r["starts"]) > 1:
        lines += ["", "| start | χ² | steps | stop |", "|---|---|---|---|"]
        for s in r["starts"]:
            chi = "failed" if s["chi2"] is None else f"{s['chi2']:.6g}"
            lines.append(f"| {s['start']} | {chi} | {s['steps']} | {s['stop_reason']} |")
    p = r["profile_likelihood"]
    if p is not None:
        iv = p["interval_1sigma"]
        lines += [
            "",
            f"Profile likelihood of {p['parameter']}: "
            + (
                f"Δχ²/χ²_red = 1 at [{iv[0]:.5g}, {iv[1]:.5g}]."
                if iv
                else "Δχ²/χ²_red stays below 1 over the profiled range."
            ),
        ]
    chk = r.get("discretisation_check")
    if chk:
        lines += [
            "",
            "Refined-grid check (the fit's grid against one refined 2× each way): "
            + "; ".join(
                f"{c} {d['options']} -> {d['refined']}, |ΔC|/σ_tot max "
                f"{d['max_change_over_sigma']:.2g}, rms {d['rms_change_over_sigma']:.2g}"
                for c, d in chk["conditions"].items()
            )
            + ".",
        ]
        if chk["parameters"]:
            lines += [
                "",
                "| parameter | fitted | refined grid (first order) | shift / standard error |",
                "|---|---|---|---|",
            ]
            lines += [
                f"| {n} | {d['value']:.5g} | {d['refined_estimate']:.5g} | "
                f"{d['shift_over_stderr']:+.2f} |"
                for n, d in chk["parameters"].items()
            ]
    names = r["names"]
    corr = np.asarray(r["correlation"])
    big = [
        (names[i], names[j], corr[i, j])
        for i in range(len(names))
        for j in range(i + 1, len(names))
        if abs(corr[i, j]) > 0.8
    ]
    if big:
        lines += ["", "Strong correlations: " + "; ".join(f"{a}–{b} {c:+.2f}" for a, b, c in big)]
    for c in r.get("identified_combinations", []):
        lines.append(
            f"- {c['a']} and {c['b']} are not identified separately (correlation "
            f"{c['correlation']:+.2f}); their {c['combination']} is: {c['value']:.4g} ± "
            f"{c['stderr']:.2g}"
        )
    lines += [f"- warning: {w}" for w in r["warnings"]]
    shown = [f for f in figures if f.endswith((".png", ".svg"))] or figures
    lines += [""] + [f"![{f}]({f})" for f in shown]
    return "\n".join(lines) + "\n"


#: The files every ``fit`` writes (figures in the default png format); per-condition figures
#: add ``velocity_profiles_fit_<name>`` and ``concentration_profiles_fit_<name>``.
FIT_FILES = (
    "params.json",
    "predicted_profiles.csv",
    "report.md",
    "lambda_us_fit.png",
    "residuals.png",
    "profile_likelihood.png",
    "velocity_profiles_fit.png",
    "concentration_profiles_fit.png",
)


def write_fit_outputs(
    tmp, result, problem, cfg, hashes, config_path, profile=None, figure_options=None
):
    """Write params.json, predicted_profiles.csv, report.md and the figures into ``tmp``."""
    from .._io import write_json

    tmp = Path(tmp)
    record = fit_record(result, problem, cfg, hashes, config_path, profile)
    table = predicted_table(problem, result)
    write_json(tmp / "params.json", record)
    table.to_csv(tmp / "predicted_profiles.csv", index=False)
    figures = _figures(tmp, problem, result, table, profile, figure_options)
    (tmp / "report.md").write_text(_report_md(config_path, record, figures))
    return ["params.json", "predicted_profiles.csv", "report.md", *figures], record


def read_params(path) -> dict:
    """A params.json written by ``drumjax fit``, checked for the keys ``predict`` needs; its
    path is kept under ``"_path"``."""
    path = Path(path)
    text = read_text(path, "params.json")
    try:
        rec = json.loads(text)
        for key in ("parametrisation", "fixed", "values"):
            if key not in rec:
                raise KeyError(key)
        pz = rec["parametrisation"]
        for key in (
            "conditions",
            "lambda_knots",
            "lambda_min",
            "surface_velocity",
            "us_knots",
            "share_lambda",
        ):
            if key not in pz:
                raise KeyError(f"parametrisation.{key}")
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    except (KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a drumjax params.json (no key {exc})") from None
    rec["_path"] = str(path)
    return rec


def apply_params(model, params_path, condition=None):
    """``model`` with the fitted values of a params.json applied by the fit's own parameter
    map (:meth:`Parametrisation.apply`): the material-level ones (k_D, k_p, shared Λ) always,
    the condition-level ones (u_s, Λ, fill) of ``condition`` when given (or of the only
    condition, unless u_s comes from a law: then ``model``'s own drum condition is predicted).
    Returns (model, names applied)."""
    from .parameters import Parametrisation

    rec = read_params(params_path) if not isinstance(params_path, dict) else params_path
    path = rec["_path"]
    par = Parametrisation.from_dict(rec["parametrisation"])
    conds = par.conditions
    if condition is None and len(conds) == 1 and par.surface != "law":
        condition = conds[0]
    if condition is not None and condition not in conds:
        raise InputError(
            f"{path}: --condition {condition!r}: no such condition in the fit ({', '.join(conds)})"
        )
    vals = {k: jnp.asarray(v) for k, v in {**rec["fixed"], **rec["values"]}.items()}
    return par.apply(vals, model, condition)


def prediction_bands(rec: dict, model, condition=None, options=None, progress=None):
    """±1σ of a prediction from a params.json ``rec`` applied to ``model`` (the drum condition
    to predict, fitted or not), by the delta method with the fit's θ covariance: sd² = g Σ_θ gᵀ
    with g = ∂output/∂θ by forward-mode autodiff (through the implicit steady solve when
    ``options`` is given). Returns (flow sds: dict of arrays on x/2L = linspace(0, 1, 41) and
    scalars, segregation sds: dict or None); None when the file has no covariance."""
    from .parameters import Parametrisation

    if "covariance_theta" not in rec or not rec["parametrisation"].get("params"):
        return None
    par = Parametrisation.from_dict(rec["parametrisation"])
    names = par.names()
    if names != list(rec["names"]):
        raise InputError(f"{rec['_path']}: names do not match its parametrisation")
    # θ itself where recorded: a value at a bound does not survive the round trip through it.
    theta = jnp.asarray(rec["theta"], float) if "theta" in rec else par.theta_of(rec["values"])
    cov = np.asarray(rec["covariance_theta"], float)
    fixed = par.fixed_values()

    def sd(J):
        G = np.asarray(J).reshape(-1, len(names))
        return np.sqrt(np.clip(np.einsum("ij,jk,ik->i", G, cov, G), 0.0, None))

    Jf = _flow_jacobian(par, condition, theta, fixed, model)
    flow = {k: sd(v).reshape(np.shape(v)[:-1]) for k, v in Jf.items()}
    seg = None
    if options is not None:
        if progress:
            progress(
                "propagating the fit's covariance through the steady solve (forward-mode "
                f"derivatives in {len(names)} directions; the first compiles, 1-3 min) ..."
            )
        Js = _segregation_jacobian(par, condition, options, theta, fixed, model)
        seg = {k: sd(v).reshape(np.shape(v)[:-1]) for k, v in Js.items()}
    return flow, seg


_BAND_SCALARS = ("delta_mid_m", "alpha_mid_m", "surface_velocity_mid_m_s", "turnover_mono_s")
_BAND_SEGREGATION = (
    "peak_concentration",
    "peak_y_over_Hw_mid",
    "turnover_small_s",
    "turnover_large_s",
    "turnover_ratio",
    "segregation_index",
)


@eqx.filter_jit
def _flow_jacobian(par, condition, theta, fixed, model):
    """∂(flow outputs on x/2L = linspace(0, 1, 41), headline scalars)/∂θ, compiled once per
    parametrisation and model structure (a new drum condition reuses it)."""
    from ..model import forward_summary

    s = jnp.linspace(0.0, 1.0, 41)

    def outputs(th):
        m = par.apply(par.values(th, fixed), model, condition)[0]
        x = s * 2.0 * m.geometry.half_chord
        head = forward_summary(m)
        return {
            "delta_m": m.flow.delta(x),
            "alpha_m": m.flow.alpha(x),
            "delta_observed_m": m.flow.departure_depth(x),
            "surface_velocity_m_s": m.flow.surface_velocity_at(x),
            **{k: head[k] for k in _BAND_SCALARS},
        }

    return jax.jacfwd(outputs)(theta)


@eqx.filter_jit
def _segregation_jacobian(par, condition, options, theta, fixed, model):
    """∂(C field, headline segregation outputs)/∂θ through the implicit steady solve."""
    from ..segregation import solve_steady, steady_outputs

    def outputs(th):
        m = par.apply(par.values(th, fixed), model, condition)[0]
        sol = solve_steady(m, options)
        out = steady_outputs(sol, m)
        return {"concentration": sol.concentration, **{k: out[k] for k in _BAND_SEGREGATION}}

    return jax.jacfwd(outputs)(theta)
