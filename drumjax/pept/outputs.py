"""The files ``drumjax analyse`` writes: tables (CSV), ``summary.json`` and figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..tables import ANALYSIS_TABLES, MSD, PROFILE_TABLES
from .dispersion import fit_dz, species_msd
from .pipeline import IN_MEMORY, AnalysisResult
from .settings import AnalysisConfig

__all__ = ["PROFILE_FILES", "OTHER_FILES", "FIGURE_STEMS", "OUTPUT_FILES", "write_outputs"]

PROFILE_FILES = {k: t.file for k, t in PROFILE_TABLES.items()}
OTHER_FILES = {
    k: t.file for k, t in ANALYSIS_TABLES.items() if k not in PROFILE_FILES and t is not MSD
}


def _nan_to_none(obj):
    """JSON has no NaN: quantities that could not be measured are written as null."""
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


FIGURE_STEMS = (
    "velocity_field",
    "occupancy",
    "velocity_profiles",
    "surface_velocity",
    "axial_occupancy",
    "msd",
    "visits",
)
#: Every file ``analyse`` writes (figures in the default png format).
OUTPUT_FILES = (
    *PROFILE_FILES.values(),
    *OTHER_FILES.values(),
    MSD.file,
    "axial_occupancy.csv",
    "summary.json",
    *(f"{s}.png" for s in FIGURE_STEMS),
)


def msd_curves(msd: dict, species_of: dict) -> dict:
    """Each species' mean MSD over its tracers, its standard error and its fitted line
    2 D_z τ + b (Eq. 12), for the MSD figure."""
    out = {}
    for name in dict.fromkeys(species_of[t] for t in msd):
        ids = [t for t in msd if species_of[t] == name]
        lag, mean, se = species_msd(msd, ids)
        dz, b = fit_dz(lag, mean) if np.isfinite(mean).any() else (np.nan, np.nan)
        out[name] = {
            "lag_s": lag,
            "msd_m2": mean,
            "msd_se_m2": se,
            "Dz_m2_s": dz,
            "intercept_m2": b,
            "tracers": len(ids),
        }
    return out


def _write_msd_and_axial(result: AnalysisResult, tmp: Path) -> list:
    """msd.csv (each tracer's MSD against lag) and axial_occupancy.csv into ``tmp``."""
    msd_rows = {"tracer_id": [], "lag_s": [], "msd_m2": [], "pairs": []}
    for tid, d in result.arrays["msd"].items():
        msd_rows["tracer_id"] += [tid] * len(d["lags_s"])
        msd_rows["lag_s"] += list(d["lags_s"])
        msd_rows["msd_m2"] += list(d["msd_m2"])
        msd_rows["pairs"] += list(d["pairs"])
    MSD.check_written(msd_rows)
    pd.DataFrame(msd_rows).to_csv(tmp / MSD.file, index=False)
    e = result.arrays["axial_edges_m"]
    ax_rows = {"z_m": 0.5 * (e[1:] + e[:-1])}
    for k, v in result.arrays["axial_occupancy"].items():
        ax_rows[f"occupancy_{k}"] = v
    pd.DataFrame(ax_rows).to_csv(tmp / "axial_occupancy.csv", index=False)
    return [MSD.file, "axial_occupancy.csv"]


def write_outputs(result: AnalysisResult, cfg, tmp: Path, figures=None) -> list:
    """Write tables (CSV), summary.json and figures into folder ``tmp``; return file names.
    ``cfg``: the :class:`~drumjax.pept.settings.AnalysisConfig` analysed, or its table."""

    from .. import plots
    from ..provenance import provenance, write_json

    cfg = AnalysisConfig.of(cfg)
    written = []
    for key, name in {**PROFILE_FILES, **OTHER_FILES}.items():
        if key not in result.tables:
            continue  # the concentration of data with one species
        df = pd.DataFrame(result.tables[key])
        ANALYSIS_TABLES[key].check_written(df.columns)
        df.to_csv(tmp / name, index=False)
        written.append(name)
    written += _write_msd_and_axial(result, tmp)
    summary = _nan_to_none(dict(result.summary))
    summary["config"] = cfg.to_dict()
    given = [f for run in cfg.runs for f in run.files]
    # Data handed over in memory have no file to hash: the record says so instead.
    files = {f"data[{i}]": f for i, f in enumerate(given) if f != IN_MEMORY}
    summary["provenance"] = provenance(cfg.source, files)
    if IN_MEMORY in given:
        summary["provenance"]["data_in_memory"] = True
    write_json(tmp / "summary.json", summary)
    written.append("summary.json")
    R = result.frame.radius
    disp = result.tables["dispersion"]
    species_of = dict(zip(disp["tracer_id"], disp["species"], strict=False))
    figs = {
        "velocity_field": plots.plot_velocity_field(result.tables["velocity_field"], R).figure,
        "occupancy": plots.plot_occupancy_maps(
            result.arrays["lab_edges_m"], result.arrays["occupancy"], R
        ),
        "velocity_profiles": plots.plot_velocity_profiles(
            result.tables["velocity_profiles"], cfg.analysis.profile_positions
        ),
        "surface_velocity": plots.plot_surface_velocity(result.tables["surface_velocity"]).figure,
        "axial_occupancy": plots.plot_axial_occupancy(
            result.arrays["axial_edges_m"], result.arrays["axial_occupancy"]
        ).figure,
        "msd": plots.plot_msd(
            result.arrays["msd"], species_of, msd_curves(result.arrays["msd"], species_of)
        ).figure,
        "visits": plots.plot_bed_visits(result.arrays["bed_visits"]).figure,
    }
    assert tuple(figs) == FIGURE_STEMS
    run = Path(cfg.source).stem if cfg.source else "analysis"
    title = f"{run}: {result.summary['rpm_measured']:.2f} rpm measured"
    for stem, fig in figs.items():
        fig.suptitle(title, fontsize=10)
        written += plots.save_figure(fig, tmp, stem, figures)
    return written
