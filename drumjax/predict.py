"""The forward model of one drum condition as files: what ``drumjax predict`` computes and writes.

:func:`run_predict` loads a config (optionally with a fit's params.json applied), evaluates the
flow, the bed turnover and, when asked, the steady segregation solve (Eq. 1).
:func:`write_prediction` writes summary.json, flow_profiles.csv, concentration.csv and figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .errors import ComputationError, InputError

__all__ = [
    "Prediction",
    "run_predict",
    "write_prediction",
    "input_errors",
    "sd_column",
    "expected_column",
    "PREDICT_FILES",
]

#: Every file ``predict`` may write (figures in the default png format).
PREDICT_FILES = (
    "summary.json",
    "flow_profiles.csv",
    "concentration.csv",
    "bed.png",
    "concentration.png",
)


@dataclass
class Prediction:
    """A forward run: ``summary`` (JSON-ready), ``tables`` (name → DataFrame), the model and the
    segregation solution (None when ``[segregation] solve = false``), and a figure title."""

    summary: dict
    tables: dict
    model: object
    solution: object = None
    title: str = ""
    sense: int = 1
    notes: list = field(default_factory=list)


def _say(progress, msg):
    if progress:
        progress(msg)


#: The banded columns of flow_profiles.csv: (stem, unit suffix) of their ±1σ columns.
BANDED = {
    "delta_m": ("delta", "_m"),
    "alpha_m": ("alpha", "_m"),
    "delta_observed_m": ("delta_observed", "_m"),
    "surface_velocity_m_s": ("surface_velocity", "_m_s"),
    "surface_velocity_observed_m_s": ("surface_velocity_observed", "_m_s"),
    "concentration": ("concentration", ""),
}

#: The parts of a band written beside its total, as column-name infixes.
BAND_PARTS = ("parameters", "inputs", "shared", "extrapolation")


def sd_column(col: str, part: str = "total") -> str:
    """The name of the ±1σ column of ``col`` (its ``part``: total, parameters, inputs, shared
    or extrapolation)."""
    stem, unit = BANDED[col]
    return f"{stem}_sd{'' if part == 'total' else '_' + part}{unit}"


#: The central intervals a band claims, by the level in their column names (%).
INTERVALS = ("68", "95")


def interval_column(col: str, level: str) -> str:
    """The name of the column of the half-width of ``col``'s central 68.27 % (``level`` "68")
    or 95.45 % ("95") predictive interval."""
    stem, unit = BANDED[col]
    return f"{stem}_half_width_{level}{unit}"


def expected_column(col: str) -> str:
    """The name of the column that holds what an analysis is expected to measure of ``col``:
    the model less the fit's shared misfit, where its band is centred."""
    stem, unit = BANDED[col]
    return f"{stem}_expected{unit}"


@eqx.filter_jit
def _flow_columns(model, x, half_m, layer_m):
    # Compiled: dispatched op by op, the departure rule's bisection alone takes seconds.
    from .fitting.bands import flow_columns

    return flow_columns(model, x, half_m, layer_m)


def input_errors(cfg, source: str):
    """The measured inputs' ±1σ of a config's [drum] (rpm_sd, fill_sd, repose_angle_sd_deg)."""
    from .config import ModelConfig
    from .fitting.bands import InputErrors

    return InputErrors.from_mapping(ModelConfig.of(cfg).drum, f"{source} [drum]")


def _extrapolation(path, rec, model, notes):
    """(calibration, v, record) of an extrapolation.json at ``model``'s condition, given the
    conditions the params.json ``rec`` was fitted on."""
    from .fitting.extrapolation import (
        GROUPS,
        fitted_coordinates,
        model_coordinates,
        read_extrapolation,
    )

    cal = read_extrapolation(path)
    names, fitted = fitted_coordinates(rec)
    point = model_coordinates(model)
    v = cal.variance(point, fitted)
    near = names[int(np.argmin(np.linalg.norm(fitted - point, axis=1)))]
    notes.append(
        f"bands widened for extrapolation by {path}: v = {v:.3g} at this condition "
        f"(0 at a fitted one, 1 far from all; nearest fitted condition {near})"
    )
    record = {
        "file": str(path),
        "v": v,
        "length": cal.length,
        "amplitude": cal.amplitude,
        "tails": cal.tails,
        "point": dict(zip(GROUPS, point.tolist(), strict=True)),
        "fitted": {
            n: dict(zip(GROUPS, p.tolist(), strict=True))
            for n, p in zip(names, fitted, strict=True)
        },
    }
    return cal, v, record


def _repose_angle(cfg, config, params, rec, notes):
    """(the config with a repose angle, the record of where it came from): [drum]'s measured
    ξ, or where it is omitted, ξ predicted from the μ(I) fit ``params`` at this drum's
    ω√(d/g) (:func:`~drumjax.fitting.repose.predict_repose_angle`), its ±1σ as the input error;
    ``rec`` is that params.json as read."""
    from .config import repose_angle_deg
    from .geometry import rpm_to_omega
    from .rheology import mixture_diameter

    drum, mat = cfg.drum, cfg.material
    if drum.repose_angle_deg is not None:
        return cfg, {
            "value_deg": drum.repose_angle_deg,
            "sd_deg": drum.repose_angle_sd_deg,
            "source": f"measured: {config} [drum]",
        }
    if not params:
        repose_angle_deg(cfg, str(config))
    if drum.repose_angle_sd_deg > 0:
        raise InputError(
            f"{config}: [drum] repose_angle_sd_deg = {drum.repose_angle_sd_deg} without "
            "repose_angle_deg: a predicted ξ carries its own error; give both or neither"
        )
    from .fitting.repose import predict_repose_angle

    d = mixture_diameter(mat.d_small_m, mat.d_large_m, mat.fines_fraction)
    pred = predict_repose_angle(rec, rpm_to_omega(drum.rpm), d)
    predicted = drum.replace(repose_angle_deg=pred.value_deg, repose_angle_sd_deg=pred.sd_deg)
    out = cfg.replace(drum=predicted)
    rec = pred.record
    notes.append(
        f"[drum] gives no repose angle: ξ = {pred.value_deg:.2f} ± {pred.sd_deg:.2f}° is "
        f"predicted from {params}'s μ(I) law at ω√(d/g) = {rec['rotation_number']:.4g} "
        f"(I = {rec['inertial_number']:.3g}), and its ±1σ is carried into the bands"
        + ("" if rec["within_fitted_range"] else "; this ω√(d/g) lies outside the fitted range")
    )
    return out, rec


def _with_params(model, rec, condition, options, options_from, notes):
    """The model with a fit's params.json (its record ``rec`` as read) applied at ``condition``,
    and whose segregation options solve it: (model, the config's model, names applied,
    options)."""
    from .fitting import apply_params
    from .segregation import SegregationOptions

    fill_config = float(model.geometry.fill)
    base = model
    model, applied = apply_params(model, rec, condition)
    if abs(float(model.geometry.fill) - fill_config) > 1e-12:
        notes.append(
            f"the fill of the fitted condition, {float(model.geometry.fill):.4g}, replaces "
            f"the config's {fill_config:.4g} (a condition's fitted values define it)"
        )
    d = rec.get("segregation_options")
    if options is not None and d is not None:
        try:
            fitted = SegregationOptions.from_dict(d)
        except (ValueError, TypeError) as exc:
            raise InputError(f"{rec['_path']}: segregation_options = {d!r}: {exc}") from None
        if fitted != options:
            used = fitted if options_from == "fit" else options
            notes.append(
                f"the fit used segregation options {fitted.label}; the config gives "
                f"{options.label}; solving on {used.label} "
                f"(--segregation-options {options_from})"
            )
            options = used
    return model, base, applied, options


#: The chord positions x/2L of flow_profiles.csv.
PROFILE_S = np.linspace(0.0, 1.0, 41)


def _flow_table(model, summary, layer_m, cols=None):
    """flow_profiles.csv at x/2L = :data:`PROFILE_S`: δ, α, Λ, δ as the analysis reads it, the
    bed depth and the rest of :func:`_flow_columns` (``cols`` where already evaluated); u_s
    observed over the top ``layer_m``."""
    import pandas as pd

    s = PROFILE_S
    x = s * 2.0 * summary["half_chord_m"]
    if cols is None:
        half, layer = jnp.asarray(summary["half_chord_m"] / 40.0), jnp.asarray(layer_m, float)
        cols = _flow_columns(model, jnp.asarray(x), half, layer)
    cols = {k: np.asarray(v) for k, v in cols.items()}
    order = ("delta_m", "alpha_m", "Lambda", "delta_observed_m", "bed_depth_m")
    cols = {k: cols[k] for k in (*order, *sorted(set(cols) - set(order)))}
    return pd.DataFrame({"x_over_2L": s, "x_m": x, **cols})


def _add_bands(bands, prof, summary, inputs, ext) -> None:
    """The ±1σ columns of each banded flow profile (total and parts), the scalars' errors
    and what the bands contain, into ``prof`` and ``summary``."""
    from .fitting.bands import OBSERVED_COLUMNS
    from .fitting.validate import within_range

    for k, part in bands.flow.items():
        if np.ndim(part["total"]) == 1:
            if k in OBSERVED_COLUMNS:
                kinds = np.full(len(prof), OBSERVED_COLUMNS[k])
                prof[expected_column(k)] = within_range(kinds, prof[k] - part["shared_mean"])
            prof[sd_column(k)] = part["total"]
            for p in BAND_PARTS:
                prof[sd_column(k, p)] = part[p]
            for lev in INTERVALS:
                prof[interval_column(k, lev)] = part[f"half_width_{lev}"]
    both = {**bands.flow, **(bands.segregation or {})}
    scalars = {k: v for k, v in both.items() if np.ndim(v["total"]) == 0}
    summary["stderr"] = {k: float(v["total"]) for k, v in scalars.items()}
    summary["stderr_parameters"] = {k: float(v["parameters"]) for k, v in scalars.items()}
    summary["delta_m"]["sd"] = prof["delta_sd_m"][::5].tolist()
    summary["bands"] = {
        "contains": {sd_column(k) if k in BANDED else k: v for k, v in bands.contents.items()},
        "input_errors": inputs.to_dict(),
        "rule": "sd² = (sd_parameters² + sd_inputs² + τ² + se(τ)² + sd_shared²)(1 + a² v); "
        "the *_sd_parameters, *_sd_inputs and *_sd_shared columns hold those parts alone, "
        "*_sd_extrapolation the widening (0 without --extrapolation); *_half_width_68 and "
        "*_half_width_95 are the half-widths of the central 68.27 % and 95.45 % intervals "
        "(sd and 2 sd, or the calibration's tails with --extrapolation); for what an analysis "
        "measures the band is centred on the *_expected column, the model less the misfit "
        "the fitted conditions share",
    }
    if ext is not None:
        summary["bands"]["extrapolation"] = ext[2]


def _concentration_table(sol, geo, half_chord_m, bands):
    """concentration.csv: the steady C per cell with its position, area and layer, and its
    ±1σ (total and parts) where there are bands."""
    import pandas as pd

    g = sol.grid
    nx, ny = g.xc.shape
    table = pd.DataFrame(
        {
            "column": np.repeat(np.arange(nx), ny),
            "row": np.tile(np.arange(ny), nx),
            "x_m": np.asarray(g.xc).ravel(),
            "y_m": np.asarray(g.yc).ravel(),
            "x_over_2L": np.asarray(g.xc).ravel() / (2.0 * half_chord_m),
            "y_over_Hw": np.asarray(g.yc / geo.bed_depth(g.xc)).ravel(),
            "area_m2": np.asarray(g.area).ravel(),
            "active": np.tile(np.arange(ny) < g.n_active, nx),
            "concentration": np.asarray(sol.concentration).ravel(),
        }
    )
    if bands is not None and bands.segregation is not None:
        part = bands.segregation["concentration"]
        expected = table["concentration"] - np.asarray(part["shared_mean"]).ravel()
        table[expected_column("concentration")] = np.clip(expected, 0.0, 1.0)
        for p in ("total", *BAND_PARTS):
            table[sd_column("concentration", p)] = np.asarray(part[p]).ravel()
        for lev in INTERVALS:
            col = interval_column("concentration", lev)
            table[col] = np.asarray(part[f"half_width_{lev}"]).ravel()
    return table


def _bands(rec, base, model, condition, options, inputs, *, s, layer_m, ext, progress, check):
    """The predictive bands of ``model`` (``base`` with the fit applied at ``condition``) on
    x/2L = ``s``, widened by the extrapolation ``ext`` where given; None without a covariance."""
    from .fitting.bands import prediction_bands
    from .fitting.params_file import default_condition

    _say(
        progress,
        "evaluating the flow and bed turnover, with the fit's covariance and the inputs' errors "
        "propagated to them (one program; the first compiles, 20-60 s) ...",
    )
    return prediction_bands(
        rec,
        base,
        condition=condition or default_condition(rec),
        options=options,
        progress=progress,
        inputs=inputs,
        s=s,
        layer_m=jnp.asarray(layer_m, float),
        extrapolation=ext[:2] if ext else None,
        check=check,
    )


def _check_arguments(params, condition, options_from, extrapolation) -> None:
    """Refuse predict's option combinations that cannot work, by name."""
    if condition and not params:
        raise InputError("--condition needs --params")
    if extrapolation and not params:
        raise InputError("--extrapolation needs --params")
    if options_from not in ("fit", "config"):
        raise InputError(f"--segregation-options {options_from!r}: must be 'fit' or 'config'")


def _segregation(model, options, summary, tables, bands, progress):
    """The steady segregation solve (Eq. 1) of ``model``: its outputs into ``summary``, its
    concentration.csv (with ``bands``' columns) into ``tables``; returns the solution. With
    bands, the solve is the one their program made."""
    from .fitting.bands import band_solution
    from .segregation import solve_steady, steady_outputs

    sol = band_solution(bands.values, options) if bands is not None else None
    if sol is not None:
        out = bands.values["steady"]
    else:
        _say(
            progress,
            f"solving the steady segregation balance on {options.label} "
            "(the first solve compiles, 20-60 s) ...",
        )
        sol = solve_steady(model, options)
        out = steady_outputs(sol, model)
    seg = {k: float(v) for k, v in out.items()}
    seg["solver_iterations"] = int(seg["solver_iterations"])
    summary.update(seg)
    summary["segregation_options"] = options.to_dict()
    tables["concentration.csv"] = _concentration_table(
        sol, model.geometry, summary["half_chord_m"], bands
    )
    return sol


def _nonfinite_check(config):
    """A check that refuses, naming ``config``, a summary with a non-finite value."""

    def check(summary):
        bad = [k for k, v in summary.items() if not np.isfinite(v)]
        if bad:
            raise ComputationError(
                f"{config}: the model gives non-finite {', '.join(bad)}; check [drum] and [flow]"
            )

    return check


def _flow_outputs(
    model,
    cfg,
    rec,
    *,
    base,
    condition,
    options,
    inputs,
    config,
    params,
    extrapolation,
    notes,
    progress,
):
    """(summary.json's flow scalars, flow_profiles.csv, the bands or None) of ``model``; with a
    fit's ``rec`` the values and their bands come from one compiled program."""
    from .model import forward_summary

    check = _nonfinite_check(config)
    layer = cfg.prediction.surface_layer_m
    bands = ext = None
    if rec is not None:
        ext = _extrapolation(extrapolation, rec, model, notes) if extrapolation else None
        bands = _bands(
            rec,
            base,
            model,
            condition,
            options,
            inputs,
            s=PROFILE_S,
            layer_m=layer,
            ext=ext,
            progress=progress,
            check=check,
        )
        if bands is None:
            notes.append(f"{params} has no covariance (an older drumjax wrote it): no ±1σ bands")
    if bands is None:
        _say(progress, "evaluating the flow and bed turnover ...")
        summary = {k: float(v) for k, v in forward_summary(model).items()}
        check(summary)
        prof = _flow_table(model, summary, layer)
    else:
        summary = {k: float(v) for k, v in bands.values["summary"].items()}
        prof = _flow_table(model, summary, layer, bands.values["columns"])
    s = PROFILE_S
    summary["delta_m"] = {"x_over_2L": s[::5].tolist(), "value": prof["delta_m"][::5].tolist()}
    if bands is not None:
        _add_bands(bands, prof, summary, inputs, ext)
    return summary, prof, bands


def run_predict(
    config, params=None, condition=None, options_from="fit", progress=print, extrapolation=None
):
    """Evaluate the model of ``config`` (a TOML path), with a fit's ``params`` (params.json path)
    applied to ``condition`` when given. ``options_from`` ("fit" or "config") picks whose
    segregation options solve it when the two differ. ``extrapolation`` (an extrapolation.json
    of ``drumjax validate``) widens the bands by how far the condition lies from the fitted
    ones. ``progress`` gets one-line messages."""
    from .config import ModelConfig, load_config, model_from_config, segregation_options
    from .fitting import read_params
    from .provenance import provenance

    _check_arguments(params, condition, options_from, extrapolation)
    applied, base, notes = None, None, []
    given = ModelConfig.of(load_config(config))
    rec = read_params(params) if params else None
    cfg, repose = _repose_angle(given, config, params, rec, notes)
    model = model_from_config(cfg, str(config))
    options = segregation_options(cfg, str(config)) if cfg.segregation.solve else None
    if params:
        model, base, applied, options = _with_params(
            model, rec, condition, options, options_from, notes
        )
    geo = model.geometry
    inputs = input_errors(cfg, str(config))
    if cfg is not given:
        inputs = replace(inputs, source=f"{inputs.source}, ξ's from its prediction by {params}")

    summary, prof, bands = _flow_outputs(
        model,
        cfg,
        rec,
        base=base,
        condition=condition,
        options=options,
        inputs=inputs,
        config=config,
        params=params,
        extrapolation=extrapolation,
        notes=notes,
        progress=progress,
    )
    tables = {"flow_profiles.csv": prof}
    sol = None
    if options is not None:
        sol = _segregation(model, options, summary, tables, bands, progress)
    summary["repose_angle"] = repose
    summary["config"] = given.to_dict()
    if applied is not None:
        summary["params_from"] = {"file": str(params), "applied": applied}
    summary["provenance"] = provenance(config, {"params": params}, options)
    summary["notes"] = notes
    sense = 1 if cfg.drum.sense == "ccw" else -1
    title = f"{Path(config).stem}: {cfg.drum.rpm:g} rpm, fill {float(geo.fill):.2f}"
    return Prediction(summary, tables, model, sol, title, sense, notes)


def write_prediction(pred: Prediction, folder, figures=None) -> list[str]:
    """Write ``pred`` into ``folder``: summary.json, the tables and the figures; returns the
    file names."""
    from .plots import plot_bed, plot_concentration_map, save_figure
    from .provenance import write_json

    folder = Path(folder)
    write_json(folder / "summary.json", pred.summary)
    written = ["summary.json"]
    for name, table in pred.tables.items():
        table.to_csv(folder / name, index=False)
        written.append(name)
    ax = plot_bed(pred.model, sense=pred.sense)
    ax.set_title(pred.title)
    written += save_figure(ax.figure, folder, "bed", figures)
    if pred.solution is not None:
        ax = plot_concentration_map(pred.solution, pred.model)
        ax.set_title(pred.title)
        written += save_figure(ax.figure, folder, "concentration", figures)
    return written
