"""What `drumjax fit` writes: params.json, predicted_profiles.csv, report.md and figures."""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .bands import band
from .correlated import lag1_autocorrelation
from .diagnostics import (
    discretisation_check,
    identified_combinations,
    sampling_labels,
    sigma_total,
)
from .error_models import make_error_model
from .objective import Problem
from .optimise import FitResult
from .parameters import stack_trees, structure_key
from .shared_discrepancy import SharedDiscrepancy, residual_rows

__all__ = ["FIT_FILES", "fit_record", "predicted_table", "write_fit_outputs"]


def _portable_config(cfg: dict, config_path) -> dict:
    """The config as JSON data, its conditions' profiles_dir relative to the config's folder."""
    base_dir = Path(config_path).resolve().parent
    cfg = json.loads(json.dumps(cfg, default=str))
    for c in cfg["fit"].get("conditions", []):
        c["profiles_dir"] = os.path.relpath(c["profiles_dir"], base_dir)
    return cfg


def _chi2_by_condition(result: FitResult, problem: Problem) -> dict:
    """{condition: {kind: {n, χ² with the discrepancy, χ² of the measurement errors only}}}."""
    labels = problem.labels()
    sigma = problem.sigmas()
    s_tot = sigma_total(result, sigma)
    per = {}
    rows = zip(labels, result.residuals[: len(labels)], sigma, s_tot, strict=True)
    for (cname, kind), r, s0, s1 in rows:
        d = per.setdefault(cname, {}).setdefault(
            kind, {"n": 0, "chi2": 0.0, "chi2_measurement_only": 0.0}
        )
        d["n"] += 1
        d["chi2"] += float(r**2)
        d["chi2_measurement_only"] += float((r * s1 / s0) ** 2)
    return per


def fit_record(
    result: FitResult, problem: Problem, cfg, hashes, config_path, *, profile=None, diagnostics=True
):
    """The params.json content: values, errors, correlations, χ², evaluations, wall time, the
    drumjax version, input hashes, the parametrisation and the full config; without
    ``diagnostics``, no identified combinations and no refined-grid check (None: they cost
    solves that a cross-validation fold does not need)."""
    from .. import __version__
    from ..provenance import provenance

    par = problem.par
    cfg = _portable_config(cfg, config_path)
    per = _chi2_by_condition(result, problem)
    shared = _shared(problem, result, cfg)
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
        "discrepancy_correlation": result.discrepancy_correlation,
        "residual_autocorrelation": lag1_autocorrelation(problem, result.residuals),
        "identified_combinations": (
            identified_combinations(problem, result) if diagnostics else None
        ),
        "neg2_log_likelihood": result.neg2_log_likelihood,
        "shared_discrepancy": None if shared is None else shared.to_dict(),
        "effective_rows": effective_rows(problem, result, shared),
        "parametrisation": par.to_dict(),
        "segregation_options": problem.conditions[0].options.to_dict(),
        "delta_rule": {c.name: c.delta_rule.label for c in problem.conditions},
        "sampling": sampling_labels(problem),
        "discretisation_check": discretisation_check(problem, result) if diagnostics else None,
        "input_sha256": hashes,
        "provenance": provenance(config_path, None, problem.conditions[0].options),
        "config": cfg,
    }


def _shared(problem: Problem, result: FitResult, cfg):
    """The fit's shared misfit (:mod:`~drumjax.fitting.shared_discrepancy`), or None where the
    config turns it off."""
    if not cfg["fit"].get("shared_discrepancy", True):
        return None
    return SharedDiscrepancy.fit(residual_rows(problem, result))


def effective_rows(problem: Problem, result: FitResult, shared=None) -> dict:
    """Per kind: the fitted rows n, the lag-1 autocorrelation ρ of their standardised
    residuals along each profile and the effective rows n(1 − ρ)/(1 + ρ) of an AR(1) with it;
    with a shared misfit, the same for the residuals less its mean at the rows
    (``*_less_shared``)."""
    kinds = problem.row_kinds()
    fitted = problem.row_fitted()
    z = np.asarray(result.residuals, float)[: kinds.size]
    rho = lag1_autocorrelation(problem, z)
    after = {}
    if shared is not None:
        rows = residual_rows(problem, result)
        less = np.zeros(kinds.size)
        mu = np.zeros(rows["residual"].size)
        for kind in set(rows["kind"].tolist()):
            m = rows["kind"] == kind
            mu[m] = shared.at(kind, rows, m)[0]
        less[fitted] = (rows["residual"] - mu) / rows["sigma_total"]
        after = lag1_autocorrelation(problem, less)

    def n_eff(n, r):
        return float(n * (1.0 - r) / (1.0 + r)) if -1.0 < r < 1.0 else None

    out = {}
    for kind, r in rho.items():
        n = int(np.sum((kinds == kind) & fitted))
        out[kind] = {"rows": n, "lag1": r, "n_effective": n_eff(n, r)}
        if kind in after:
            out[kind]["lag1_less_shared"] = after[kind]
            out[kind]["n_effective_less_shared"] = n_eff(n, after[kind])
    return out


def predicted_table(problem: Problem, result: FitResult):
    """One row per observation: condition, kind, position, measured, σ, predicted (SI, the
    unit in the ``unit`` column) and the weighted residual."""
    import pandas as pd

    models = problem.models(jnp.asarray(result.theta))
    s_tot = sigma_total(result, problem.sigmas())
    frames = []
    i = 0
    for c in problem.conditions:
        cols = c.obs.row_columns(models[c.name].geometry)
        n = cols["value"].size
        r, st = result.residuals[i : i + n], s_tot[i : i + n]
        i += n
        frames.append(
            pd.DataFrame(
                {
                    "condition": c.name,
                    "observation": cols["kind"],
                    "unit": cols["unit"],
                    **{k: cols[k] for k in ("x_m", "y_m", "x_over_2L", "y_over_Hw")},
                    "measured": cols["value"],
                    "sigma": cols["sigma"],
                    "sigma_total": st,
                    "predicted": cols["value"] + r * st,
                    "weighted_residual": r,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def _figures(tmp, problem, result, table, profile, options=None):
    from ..plots import (
        plot_fit_curves,
        plot_profile_likelihood,
        plot_residuals,
        save_figure,
    )

    written = []
    models = problem.models(jnp.asarray(result.theta))
    multi = len(problem.conditions) > 1
    for c in problem.conditions:
        t = table[(table.condition == c.name)]
        for rows in c.obs.rows:
            made = rows.fit_figure(t[t.observation == rows.name], models[c.name], c)
            if made is not None:
                stem, fig = made
                written += save_figure(fig, tmp, f"{stem}_{c.name}" if multi else stem, options)
    curves_fn = FitCurves.of(problem)
    s, with_us = np.asarray(curves_fn.s), curves_fn.with_us
    values, errors = band(problem, result, curves_fn)
    curves = {}
    per = 2 if with_us else 1
    for k, c in enumerate(problem.conditions):
        entry = {"Lambda": (values[per * k], errors[per * k])}
        if with_us:
            entry["u_s"] = (values[per * k + 1], errors[per * k + 1])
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


class FitCurves(eqx.Module):
    """Every condition's Λ(s) and, where u_s is fitted, u_s(s) (m/s, the u_s the model uses,
    on its own chord) at s = x/2L, stacked as one vector function of the physical values: the
    fit figure's bands from one compiled program, which :func:`lower_fit_curves_band` can
    start compiling before the fit ends."""

    problem: Problem
    s: jax.Array
    with_us: bool = eqx.field(static=True)

    @classmethod
    def of(cls, problem: Problem, n: int = 101) -> FitCurves:
        return cls(problem, jnp.linspace(0.0, 1.0, n), problem.par.surface.fitted)

    def __call__(self, v):
        problem, par, s = self.problem, self.problem.par, self.s
        lams = [par.lambda_profile(v, c.name)(s) for c in problem.conditions]
        if not self.with_us:
            return jnp.stack(lams)
        flows = [par.apply(v, c.base, c.name, anchor=False)[0].flow for c in problem.conditions]
        us = surface_curves(flows, s)
        return jnp.stack([a for pair in zip(lams, us, strict=True) for a in pair])


def lower_fit_curves_band(problem: Problem):
    """The fit figure's band program (:class:`FitCurves` and its Jacobian) lowered at the
    parametrisation's start, for a background compile while the fit runs."""
    from .bands import lower_band

    return lower_band(problem, FitCurves.of(problem))


def surface_curves(flows, s):
    """u_s(x) (m/s) of each flow at x = 2L s on its own chord: one ``vmap`` over the flows
    where they share a structure (one copy of the layer's root in the compiled program, not
    one per condition), else one by one."""

    def one(flow):
        return flow.surface_velocity_at(s * 2.0 * flow.geometry.half_chord)

    if len(flows) < 2 or len({structure_key(f) for f in flows}) > 1:
        return [one(f) for f in flows]
    return list(jax.vmap(one)(stack_trees(flows)))


def _report_md(config_path, record, figures):
    """report.md: the parameters, the fit's summary, discrepancies, χ² per condition and kind,
    the starts, the profile likelihood, the refined-grid check, correlations and warnings."""
    r = record
    lines = [f"# Fit of `{config_path}`", ""]
    for section in (
        _md_parameters,
        _md_summary,
        _md_discrepancies,
        _md_shared,
        _md_chi2,
        _md_starts,
        _md_profile,
        _md_discretisation,
        _md_correlations,
    ):
        lines += section(r)
    shown = [f for f in figures if f.endswith((".png", ".svg"))] or figures
    lines += [""] + [f"![{f}]({f})" for f in shown]
    return "\n".join(lines) + "\n"


def _md_parameters(r):
    lines = ["| parameter | value | standard error |", "|---|---|---|"]
    lines += [f"| {n} | {r['values'][n]:.5g} | {r['stderr'][n]:.2g} |" for n in r["names"]]
    if r["fixed"]:
        lines += ["", "Fixed: " + ", ".join(f"{k} = {v:.4g}" for k, v in r["fixed"].items()) + "."]
    return lines


def _md_summary(r):
    text = (
        f"χ² = {r['chi2']:.4g} for {r['dof']} degrees of freedom (reduced χ² "
        f"{r['reduced_chi2']:.3g}); "
        + f"{make_error_model(r['error_model']).summary}. "
        + f"Optimiser {r['optimizer']}: {r['steps']} steps, {r['model_evaluations']} model "
        f"evaluations, {r['wall_s']:.1f} s; {r['stop_reason']}."
    )
    if np.isfinite(r.get("neg2_log_likelihood") or np.nan):
        text += f" −2 ln L = {r['neg2_log_likelihood']:.2f}."
    rules = set(r.get("delta_rule", {}).values())
    if rules and any(k == "delta" for kinds in r["chi2_by_condition"].values() for k in kinds):
        text += " The model's δ is read as " + " / ".join(sorted(rules)) + "."
    how = {v for kinds in r.get("sampling", {}).values() for v in kinds.values()}
    if how:
        text += " The model is sampled in the data's bins by " + " / ".join(sorted(how)) + "."
    return ["", text]


def _md_shared(r):
    shared = r.get("shared_discrepancy")
    if not shared:
        return []
    lines = [
        "",
        "The misfit the fitted conditions share, per kind (a Gaussian process over the bed "
        "coordinates, fitted to the residuals; predict and validate take its mean off a "
        "prediction and add its sd to the band):",
        "",
        "| observation | coordinates | length | amplitude (SI) | RMS of its mean at the rows |",
        "|---|---|---|---|---|",
    ]
    for k, m in shared["kinds"].items():
        if m["amplitude"] == 0.0:
            lines.append(f"| {k} | {', '.join(m['coordinates'])} | – | 0 (none) | 0 |")
            continue
        misfit = SharedDiscrepancy.from_dict({"kinds": {k: m}}).kinds[k]
        mu, _ = misfit.mean_sd(misfit.points)
        lines.append(
            f"| {k} | {', '.join(m['coordinates'])} | {m['length']:.3g} | "
            f"{m['amplitude']:.3g} | {np.sqrt(np.mean(mu**2)):.3g} |"
        )
    return lines


def _md_discrepancies(r):
    if not make_error_model(r["error_model"]).fits_discrepancy:
        return []
    se = r["discrepancy_stderr"]
    lines = ["", "| observation | discrepancy τ (SI) | standard error |", "|---|---|---|"]
    lines += [
        f"| {k} | {t:.3g} | {se.get(k, 0.0):.2g} |" for k, t in r["discrepancy"].items() if t > 0
    ]
    lines += [
        f"| {k} | 0 (at its bound: the data need none) | – |"
        for k in r.get("discrepancy_at_bound", [])
    ]
    corr = r.get("discrepancy_correlation") or {}
    if corr:
        lines += [
            "",
            "| observation | correlation ρ of neighbouring rows | rows | effective rows |",
            "|---|---|---|---|",
        ]
        for k, c in corr.items():
            rho = "–" if c["rho"] is None else f"{c['rho']:.3f} ± {c['rho_stderr']:.2g}"
            lines.append(f"| {k} | {rho} | {c['n']} | {c['n_effective']:.1f} |")
    ac = r.get("residual_autocorrelation") or {}
    if ac:
        text = ", ".join(f"{k} {v:.2f}" for k, v in ac.items())
        lines += [
            "",
            f"Lag-1 autocorrelation of the standardised residuals along each profile: {text}.",
        ]
    eff = r.get("effective_rows") or {}
    if eff:

        def one(k, e):
            text = f"{k} {e['n_effective']:.0f} of {e['rows']}"
            if e.get("n_effective_less_shared") is not None:
                text += f" ({e['n_effective_less_shared']:.0f} less the shared misfit)"
            return text

        shown = [one(k, e) for k, e in eff.items() if e["n_effective"] is not None]
        lines += [
            "",
            "Effective rows n(1 − ρ)/(1 + ρ) of an AR(1) with that ρ: " + ", ".join(shown) + ".",
        ]
    return lines


def _md_chi2(r):
    lines = [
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
    return lines


def _md_starts(r):
    if len(r["starts"]) <= 1:
        return []
    lines = ["", "| start | χ² | steps | stop |", "|---|---|---|---|"]
    for s in r["starts"]:
        chi = "failed" if s["chi2"] is None else f"{s['chi2']:.6g}"
        lines.append(f"| {s['start']} | {chi} | {s['steps']} | {s['stop_reason']} |")
    return lines


def _md_profile(r):
    p = r["profile_likelihood"]
    if p is None:
        return []
    iv = p["interval_1sigma"]
    return [
        "",
        f"Profile likelihood of {p['parameter']}: "
        + (
            f"Δχ²/χ²_red = 1 at [{iv[0]:.5g}, {iv[1]:.5g}]."
            if iv
            else "Δχ²/χ²_red stays below 1 over the profiled range."
        ),
    ]


def _md_discretisation(r):
    chk = r.get("discretisation_check")
    if not chk:
        return []
    lines = [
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
    return lines


def _md_correlations(r):
    names = r["names"]
    corr = np.asarray(r["correlation"])
    big = [
        (names[i], names[j], corr[i, j])
        for i in range(len(names))
        for j in range(i + 1, len(names))
        if abs(corr[i, j]) > 0.8
    ]
    lines = []
    if big:
        lines += ["", "Strong correlations: " + "; ".join(f"{a}–{b} {c:+.2f}" for a, b, c in big)]
    for c in r.get("identified_combinations", []):
        lines.append(
            f"- {c['a']} and {c['b']} are not identified separately (correlation "
            f"{c['correlation']:+.2f}); their {c['combination']} is: {c['value']:.4g} ± "
            f"{c['stderr']:.2g}"
        )
    return lines + [f"- warning: {w}" for w in r["warnings"]]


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
    tmp, result, problem, cfg, hashes, config_path, *, profile=None, figure_options=None
):
    """Write params.json, predicted_profiles.csv, report.md and the figures into ``tmp``."""
    from ..provenance import write_json

    tmp = Path(tmp)
    # The record's refined-grid solves and shared-misfit fit run in XLA, mostly without the
    # GIL, on a second thread while matplotlib draws the figures on this one (the main job's
    # outputs: 7.3-8.4 s against 8.7-10.2 s one after the other).
    with ThreadPoolExecutor(1, thread_name_prefix="drumjax-record") as pool:
        pending = pool.submit(
            fit_record, result, problem, cfg, hashes, config_path, profile=profile
        )
        table = predicted_table(problem, result)
        table.to_csv(tmp / "predicted_profiles.csv", index=False)
        figures = _figures(tmp, problem, result, table, profile, figure_options)
        record = pending.result()
    write_json(tmp / "params.json", record)
    (tmp / "report.md").write_text(_report_md(config_path, record, figures))
    return ["params.json", "predicted_profiles.csv", "report.md", *figures], record
