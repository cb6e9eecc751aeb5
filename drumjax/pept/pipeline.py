"""The `drumjax analyse` pipeline: the config, the trajectories read, and :func:`analyse`, which
runs the stages of :mod:`drumjax.pept.stages` in order (:func:`prepare`: checks, species, the
drum frame, the bootstrap units; then one stage per output table, each taking the
:class:`Bed`) and assembles the summary. Files are written by :mod:`drumjax.pept.outputs`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..schema import ANALYSIS_SCHEMA, read_toml, validate_analysis
from .files import (
    DEFAULT_COLUMNS,
    LENGTH_UNITS,
    TIME_UNITS,
    _first_line,
    _validate_frame,
    read_trajectories,
)
from .frame import DrumFrame
from .settings import AnalysisConfig, AnalysisSettings, DataSettings
from .stages.bed import (
    DEFAULT_BLOCK_REVOLUTIONS,
    MIN_TRACERS_FOR_RECORDS,
    Bed,
    binned_error,
    bootstrap_block_s,
    prepare,
    species_binned,
)
from .stages.concentration import N_ETA, concentration_table
from .stages.dispersion import dispersion_table
from .stages.layer import THRESHOLD_SCAN, layer_depth_table
from .stages.occupancy import bed_visits, occupancy_table, velocity_field_table
from .stages.profiles import (
    check_block_length,
    depth_edges,
    profile_statistics,
    velocity_profile_table,
)
from .stages.stationarity import (
    frame_headline,
    headline_of,
    precision,
    stationarity,
    transient_end,
)
from .stages.surface import surface_velocity_table
from .stages.turnover import turnover_summary
from .trajectories import (
    Trajectories,
)

__all__ = [
    "ANALYSIS_SCHEMA",
    "load_analysis_config",
    "config_from_dict",
    "AnalysisResult",
    "analyse",
    "run_config",
    "read_data",
    "resolve_files",
    "all_files",
    # The stages, re-exported from drumjax.pept.stages: each is one module there.
    "Bed",
    "prepare",
    "bootstrap_block_s",
    "species_binned",
    "binned_error",
    "MIN_TRACERS_FOR_RECORDS",
    "DEFAULT_BLOCK_REVOLUTIONS",
    "occupancy_table",
    "velocity_field_table",
    "depth_edges",
    "profile_statistics",
    "check_block_length",
    "velocity_profile_table",
    "THRESHOLD_SCAN",
    "layer_depth_table",
    "surface_velocity_table",
    "N_ETA",
    "concentration_table",
    "dispersion_table",
    "turnover_summary",
    "IN_MEMORY",
]

#: The [data] files entry of a config whose data are handed over in memory (a DataFrame or
#: Trajectories): written outputs record it as data_in_memory, with no file to hash.
IN_MEMORY = "<DataFrame>"


def load_analysis_config(path) -> dict:
    """Read and validate an analysis TOML; file paths become absolute."""
    path = Path(path)
    cfg = validate_analysis(read_toml(path), str(path))
    resolve_files(cfg, path.parent)
    cfg["source"] = str(path)
    return cfg


def resolve_files(cfg: dict, folder: Path) -> None:
    """Make every run's file names absolute, relative to ``folder`` (the config's)."""
    for run in cfg["runs"]:
        run["files"] = [str((folder / f).resolve()) for f in run["files"]]
    if cfg["data"]["files"] is not None:
        cfg["data"]["files"] = list(cfg["runs"][0]["files"])


def all_files(cfg: dict) -> list[str]:
    """Every trajectory file of a validated config, run after run."""
    return [f for run in cfg["runs"] for f in run["files"]]


@dataclass
class AnalysisResult:
    """Everything `drumjax analyse` computes: the frame, the summary, tables (name →
    DataFrame, the CSV files' contents) and arrays for the figures."""

    frame: DrumFrame
    summary: dict
    tables: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)


def config_from_dict(
    drum: dict, species: dict | None, data: dict | None = None, analysis: dict | None = None
) -> dict:
    """A validated ``analyse`` config from Python dicts of the TOML sections (the same keys
    and checks; ``[data] files`` is not needed when the data are given directly).
    ``species`` may be None for data of one species."""
    raw = {"data": dict(data or {}), "drum": dict(drum)}
    if species is not None:
        raw["species"] = dict(species)
    if analysis:
        raw["analysis"] = dict(analysis)
    if "run" not in raw["data"]:
        raw["data"].setdefault("files", [IN_MEMORY])
    return validate_analysis(raw, "<config>")


def _frame_to_trajectories(df, cfg: AnalysisConfig) -> Trajectories:
    d = cfg.data
    cols = dict(DEFAULT_COLUMNS)
    cols.update(t=d.t_column, x=d.x_column, y=d.y_column, z=d.z_column)
    for k, v in (("id", d.id_column), ("diameter", d.diameter_column), ("error", d.error_column)):
        if v:
            cols[k] = v
    t, pos, ids, diam, err = _validate_frame(
        df, IN_MEMORY, cols, TIME_UNITS[d.time_unit], LENGTH_UNITS[d.length_unit], 0
    )
    order = np.lexsort((t, ids))
    return Trajectories(t[order], pos[order], ids[order], diam[order], err[order])


def analyse(data, cfg: dict | None = None, /, *, drum=None, species=None, units=None, **sections):
    """Run the whole analysis. ``data``: :class:`Trajectories` (SI) or a pandas DataFrame
    (columns t, x, y, z, and optionally id, diameter, error, or as ``sections["data"]`` maps
    them). ``cfg``: a validated config; or build it from ``drum`` and ``species`` dicts (the
    TOML sections' keys), ``units`` = {"time": "s"|"ms", "length": "m"|"mm"|"cm"} and optional
    ``data=``/``analysis=`` dicts. Returns an :class:`AnalysisResult` whose tables are
    DataFrames."""
    if cfg is None:
        if drum is None:
            raise InputError("analyse needs a config, or drum= (and species=) dicts")
        dsec = dict(sections.pop("data", None) or {})
        if units:
            bad = set(units) - {"time", "length"}
            if bad:
                raise InputError(f"units keys {sorted(bad)!r}: use 'time' and 'length'")
            dsec.setdefault("time_unit", units.get("time", "s"))
            dsec.setdefault("length_unit", units.get("length", "m"))
        extra = set(sections) - {"analysis"}
        if extra:
            raise InputError(f"unknown sections {sorted(extra)!r}: data, analysis")
        cfg = config_from_dict(drum, species, dsec, sections.get("analysis"))
    cfg = AnalysisConfig.of(cfg)
    if isinstance(data, pd.DataFrame):
        data = _frame_to_trajectories(data, cfg)
    elif not isinstance(data, Trajectories):
        data = tuple(
            t if isinstance(t, Trajectories) else _frame_to_trajectories(t, cfg) for t in data
        )
    return _analyse(data, cfg)


def _finite_or_none(v):
    return float(v) if math.isfinite(v) else None


def _curve(depths: pd.DataFrame, col: str) -> dict:
    return {
        "x_over_2L": depths["x_over_2L"].tolist(),
        "value": depths[col].tolist(),
        "err": depths[f"{col}_err" if col == "Lambda" else col.replace("_m", "_err_m")].tolist(),
    }


def _concentration_note(bed) -> str:
    if bed.two_species:
        runs = {r["name"] for r in bed.runs}
        how = "one record" if len(runs) == 1 else f"the runs {', '.join(sorted(runs))}"
        return f"from the occupancies of both species ({how})"
    which = " and ".join(bed.masks) if bed.masks else "one species, not named"
    return (
        f"not computed: the data hold {which} tracers only; the concentration needs both "
        "species, in one record or in [[data.run]] records of each"
    )


def _prepare(tr, cfg: AnalysisConfig):
    """The :class:`Bed`, after the start-up transient where ``t_start_s = "auto"`` (found on
    the whole record, then cut): (bed, what was found or None)."""
    if cfg.data.t_start_s != "auto":
        return prepare(tr, cfg), None
    whole = cfg.replace(data=cfg.data.replace(t_start_s=0.0))
    found = transient_end(prepare(tr, whole), cfg.analysis)
    cut = cfg.replace(data=cfg.data.replace(t_start_s=found["t_start_s"]))
    bed = prepare(tr, cut)
    bed.notes.append(
        f"t_start_s = 'auto': the start-up transient ends after {found['revolution']} "
        f"revolution(s), at t = {found['t_start_s']:.4g} s; the record is analysed from there"
    )
    return bed, found


def _record_checks(bed, a: AnalysisSettings, fines, tables: dict, dz: dict) -> dict:
    """summary["stationarity"] and summary["precision"] (empty with [analysis] stationarity
    = false), warnings into the bed's."""
    if not a.stationarity:
        return {}
    full = headline_of(
        tables["layer_depths"],
        tables["surface_velocity"],
        tables.get("concentration_profiles"),
        dz,
    )
    full.update(frame_headline(bed, np.ones(len(bed.tr), bool)))
    stat, parts, warnings = stationarity(bed, a, fines)
    bed.warnings.extend(warnings)
    duration = float(np.mean([np.ptp(bed.tr.t[bed.run == k]) for k in np.unique(bed.run)]))
    target = a.target_rel_error
    prec = precision(full, parts, duration, target, int(bed.tr.tracer_ids.size))
    short = [k for k, v in prec.items() if not v["enough"]]
    if short:
        bed.warnings.append(
            f"a relative error of {100 * target:g} % ([analysis] "
            f"target_rel_error) needs a longer record for {', '.join(short)}: see summary "
            "precision"
        )
    return {"stationarity": stat, "precision": prec}


def _errors_note(bed, growth, delta_threshold) -> dict:
    """summary.json's "errors": how the tables' errors were estimated (the bootstrap's
    replicates and blocks, or the visits), the block-doubling check and the δ threshold scan."""
    r = bed.resampler
    return {
        "method": "bootstrap" if r is not None else "visits",
        "replicates": 0 if r is None else r.replicates,
        "block_s": None if r is None else _finite_or_none(r.block_s),
        "unit": None if r is None else "record" if bed.records_resampled else "block",
        "units": 0 if r is None else r.n_units,
        "u_err_growth_when_blocks_double": growth,
        "delta_threshold_scan": [f * delta_threshold for f in THRESHOLD_SCAN],
    }


def _analyse(tr, cfg: AnalysisConfig) -> AnalysisResult:
    dr, a, fines = cfg.drum, cfg.analysis, cfg.species.fines_fraction
    bed, transient = _prepare(tr, cfg)
    frame, L = bed.frame, bed.half_chord
    tables, arrays = {}, {}
    tables["occupancy_lab"], occ = occupancy_table(bed, a, cfg.data.max_gap_s)
    tables["velocity_field"] = velocity_field_table(
        bed, occ.pop("_flat_lab"), occ.pop("_cell_centres")
    )
    arrays.update(occ)
    prof = profile_statistics(bed, a)
    growth = check_block_length(bed, a, prof)
    tables["velocity_profiles"] = velocity_profile_table(prof, L, a, tuple(bed.masks))
    depths = layer_depth_table(bed, prof, a)
    tables["layer_depths"] = depths
    arrays["pooled_profiles"] = prof["all"]
    tables["surface_velocity"], u_m, u_m_err = surface_velocity_table(bed, a)
    if bed.two_species:
        tables["concentration_profiles"] = concentration_table(bed, a, fines)
    tables["dispersion"], dz, arrays["msd"], tau = dispersion_table(bed, a)
    turnover = turnover_summary(bed, depths, a, fines)
    checks = _record_checks(bed, a, fines, tables, dz)
    arrays["bed_visits"] = bed_visits(bed, a)
    summary = {
        "omega_rad_s": frame.omega,
        "rpm_measured": frame.omega * 60 / (2 * math.pi),
        "rpm_stated": dr.rpm,
        "sense": "ccw" if frame.sense > 0 else "cw",
        "centre_m": list(frame.centre),
        "centre_method": frame.centre_method,
        "location_noise_m": _finite_or_none(frame.location_noise),
        "repose_angle_deg": math.degrees(frame.repose_angle),
        "fill": frame.fill,
        "h_m": float(bed.geometry.h),
        "half_chord_m": L,
        "delta_m": {**_curve(depths, "delta_m"), "sys": depths["delta_sys_m"].tolist()},
        "alpha_m": _curve(depths, "alpha_m"),
        "Lambda": {**_curve(depths, "Lambda"), "sys": depths["Lambda_sys"].tolist()},
        "u_m_m_s": u_m,
        "u_m_err_m_s": u_m_err,
        "Dz_m2_s": dz,
        "Dz_lag_window_s": list(tau),
        "turnover_s": turnover,
        "errors": _errors_note(bed, growth, a.delta_threshold),
        "n_locations": int(len(bed.tr)),
        "n_tracers": int(bed.tr.tracer_ids.size),
        "tracking_time_s": float(bed.w.sum()),
        "axis": bed.axes[0],
        "vertical": bed.axes[1],
        "species": sorted(bed.masks) or None,
        "concentration": _concentration_note(bed),
        "runs": bed.runs,
        "transient": transient,
        "quality": bed.quality,
        **checks,
        "notes": bed.notes,
        "warnings": bed.warnings,
    }
    return AnalysisResult(frame, summary, tables, arrays)


def _pept_label(d: DataSettings, files) -> str | None:
    """pept files number their tracers in a ``label`` column, when they have several."""
    if d.format != "pept":
        return None
    heads = [_first_line(Path(f)).lstrip("#").split() for f in files if Path(f).is_file()]
    return "label" if heads and all("label" in h for h in heads) else None


def _read_run(d: DataSettings, files) -> Trajectories:
    columns = {
        "t": d.t_column,
        "x": d.x_column,
        "y": d.y_column,
        "z": d.z_column,
        "id": d.id_column or _pept_label(d, files) or None,
        "diameter": d.diameter_column or None,
        "error": d.error_column or None,
    }
    tr = read_trajectories(files, columns, d.time_unit, d.length_unit)
    if columns["id"] == "label":
        # pept labels points it could not cluster -1: they belong to no tracer.
        tr = tr.select(tr.tracer >= 0)
    return tr


def read_data(cfg):
    """Read the trajectory files of a validated config into SI trajectories: one
    :class:`Trajectories` for a config of one run, else a tuple of them, one per
    ``[[data.run]]`` (which :func:`analyse` takes as they are)."""
    cfg = AnalysisConfig.of(cfg)
    trs = tuple(_read_run(cfg.data, run.files) for run in cfg.runs)
    return trs[0] if len(trs) == 1 else trs


def run_config(path):
    """Load an analysis config, read its trajectories and analyse them."""
    cfg = load_analysis_config(path)
    return analyse(read_data(cfg), cfg), cfg
