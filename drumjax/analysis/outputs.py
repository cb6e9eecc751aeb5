"""The files ``drumjax analyse`` writes: tables (CSV), ``summary.json`` and figures."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from .pipeline import AnalysisResult

__all__ = ["PROFILE_FILES", "OTHER_FILES", "FIGURE_STEMS", "OUTPUT_FILES", "write_outputs"]

PROFILE_FILES = {
    "velocity_profiles": "velocity_profiles.csv",
    "surface_velocity": "surface_velocity.csv",
    "layer_depths": "layer_depths.csv",
    "concentration_profiles": "concentration_profiles.csv",
}
OTHER_FILES = {
    "occupancy_lab": "occupancy_lab.csv",
    "velocity_field": "velocity_field.csv",
    "dispersion": "dispersion.csv",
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
)
#: Every file ``analyse`` writes (figures in the default png format).
OUTPUT_FILES = (
    *PROFILE_FILES.values(),
    *OTHER_FILES.values(),
    "msd.csv",
    "axial_occupancy.csv",
    "summary.json",
    *(f"{s}.png" for s in FIGURE_STEMS),
)


def write_outputs(result: AnalysisResult, cfg: dict, tmp: Path, figures=None) -> list:
    """Write tables (CSV), summary.json and figures into folder ``tmp``; return file names."""

    from .. import plots
    from .._io import provenance, write_json

    written = []
    for key, name in {**PROFILE_FILES, **OTHER_FILES}.items():
        pd.DataFrame(result.tables[key]).to_csv(tmp / name, index=False)
        written.append(name)
    msd_rows = {"tracer_id": [], "lag_s": [], "msd_m2": [], "pairs": []}
    for tid, d in result.arrays["msd"].items():
        msd_rows["tracer_id"] += [tid] * len(d["lags_s"])
        msd_rows["lag_s"] += list(d["lags_s"])
        msd_rows["msd_m2"] += list(d["msd_m2"])
        msd_rows["pairs"] += list(d["pairs"])
    pd.DataFrame(msd_rows).to_csv(tmp / "msd.csv", index=False)
    e = result.arrays["axial_edges_m"]
    ax_rows = {"z_m": 0.5 * (e[1:] + e[:-1])}
    for k, v in result.arrays["axial_occupancy"].items():
        ax_rows[f"occupancy_{k}"] = v
    pd.DataFrame(ax_rows).to_csv(tmp / "axial_occupancy.csv", index=False)
    written += ["msd.csv", "axial_occupancy.csv"]
    summary = _nan_to_none(dict(result.summary))
    summary["config"] = {k: v for k, v in cfg.items() if k != "source"}
    files = {f"data[{i}]": f for i, f in enumerate(cfg["data"].get("files", []))}
    summary["provenance"] = provenance(cfg.get("source"), files)
    write_json(tmp / "summary.json", summary)
    written.append("summary.json")
    R = result.frame.radius
    figs = {
        "velocity_field": plots.plot_velocity_field(result.tables["velocity_field"], R).figure,
        "occupancy": plots.plot_occupancy_maps(
            result.arrays["lab_edges_m"], result.arrays["occupancy"], R
        ),
        "velocity_profiles": plots.plot_velocity_profiles(
            result.tables["velocity_profiles"], cfg["analysis"]["profile_positions"]
        ),
        "surface_velocity": plots.plot_surface_velocity(result.tables["surface_velocity"]).figure,
        "axial_occupancy": plots.plot_axial_occupancy(e, result.arrays["axial_occupancy"]).figure,
        "msd": plots.plot_msd(
            result.arrays["msd"],
            dict(
                zip(
                    result.tables["dispersion"]["tracer_id"],
                    result.tables["dispersion"]["species"],
                    strict=False,
                )
            ),
        ).figure,
    }
    assert tuple(figs) == FIGURE_STEMS
    run = Path(cfg["source"]).stem if cfg.get("source") else "analysis"
    title = f"{run}: {result.summary['rpm_measured']:.2f} rpm measured"
    for stem, fig in figs.items():
        fig.suptitle(title, fontsize=10)
        written += plots.save_figure(fig, tmp, stem, figures)
    return written
