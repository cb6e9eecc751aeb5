"""How predict's bands widen away from the fitted conditions: the main job's params.json with
its cross-validation's extrapolation.json, predicted along the drum speed (R = 50 mm, 26 %
fill), at the 18 % fill, and in larger drums with other beads; flow outputs only.

    python scripts/extrapolation_bands.py [--params fits/dem_main/params.json] \
        [--extrapolation fits/dem_main_cv/extrapolation.json] [--json out/bands.json]

Prints a markdown table of v and the mid-chord observed u_s and δ with their bands; ``--json``
also saves the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "data" / "examples" / "dem_main_fit.toml"

#: (label, rpm, fill, repose angle in degrees, radius in m, d_small, d_large in m). The repose
#: angles of the fitted runs are theirs; elsewhere None: predict takes ξ from the fit's μ(I)
#: and carries its ±1σ into the bands.
CONDITIONS = (
    ("7.24 rpm (fitted)", 7.24, 0.2595, 25.21, 0.05, 1.5e-3, 3.0e-3),
    ("10 rpm", 10.0, 0.26, None, 0.05, 1.5e-3, 3.0e-3),
    ("14.51 rpm (fitted)", 14.509, 0.2631, 26.91, 0.05, 1.5e-3, 3.0e-3),
    ("20 rpm", 20.0, 0.26, None, 0.05, 1.5e-3, 3.0e-3),
    ("30 rpm", 30.0, 0.26, None, 0.05, 1.5e-3, 3.0e-3),
    ("9.25 rpm, 18 % fill (fitted)", 9.253, 0.1852, 26.13, 0.05, 1.5e-3, 3.0e-3),
    ("9.25 rpm, 22 % fill", 9.253, 0.22, None, 0.05, 1.5e-3, 3.0e-3),
    ("R = 150 mm, 6 rpm, 2/4 mm beads", 6.0, 0.30, None, 0.15, 2e-3, 4e-3),
)


def _toml(base: str, rpm, fill, xi, radius, ds, dl) -> str:
    import re

    text = base[: base.index("[fit]")]
    for key, v in (("rpm", rpm), ("fill", fill), ("repose_angle_deg", xi), ("radius_m", radius)):
        line = "" if v is None else f"{key} = {v!r}"
        text = re.sub(
            rf"^{key} = [^\n#]*(#[^\n]*)?\n", line and line + "\n", text, count=1, flags=re.M
        )
    if xi is None:
        text = re.sub(r"^repose_angle_sd_deg = [^\n]*\n", "", text, count=1, flags=re.M)
    for key, v in (("d_small_m", ds), ("d_large_m", dl)):
        text = re.sub(rf"^{key} = [^\n#]*", f"{key} = {v!r}", text, count=1, flags=re.M)
    return text + "\n[segregation]\nsolve = false\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", default=str(ROOT / "fits" / "dem_main" / "params.json"))
    p.add_argument(
        "--extrapolation", default=str(ROOT / "fits" / "dem_main_cv" / "extrapolation.json")
    )
    p.add_argument("--json", help="also save the numbers here")
    a = p.parse_args(argv)
    from drumjax.predict import run_predict

    base = CONFIG.read_text()
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, *cond in CONDITIONS:
            print(f"predicting {label} ...", file=sys.stderr)
            toml = Path(tmp) / "new.toml"
            toml.write_text(_toml(base, *cond))
            pred = run_predict(toml, a.params, progress=None, extrapolation=a.extrapolation)
            prof = pred.tables["flow_profiles.csv"]
            mid = prof.iloc[(prof.x_over_2L - 0.5).abs().argmin()]
            out.append(
                {
                    "condition": label,
                    "v": pred.summary["bands"]["extrapolation"]["v"],
                    "repose_angle_deg": pred.summary["repose_angle"]["value_deg"],
                    "repose_angle_sd_deg": pred.summary["repose_angle"]["sd_deg"],
                    "repose_angle_predicted": cond[2] is None,
                    "surface_velocity_observed_m_s": float(mid.surface_velocity_observed_m_s),
                    "surface_velocity_expected_m_s": float(
                        mid.surface_velocity_observed_expected_m_s
                    ),
                    "surface_sd_m_s": float(mid.surface_velocity_observed_sd_m_s),
                    "surface_sd_shared_m_s": float(mid.surface_velocity_observed_sd_shared_m_s),
                    "surface_sd_extrapolation_m_s": float(
                        mid.surface_velocity_observed_sd_extrapolation_m_s
                    ),
                    "delta_observed_m": float(mid.delta_observed_m),
                    "delta_expected_m": float(mid.delta_observed_expected_m),
                    "delta_sd_m": float(mid.delta_observed_sd_m),
                    "delta_sd_shared_m": float(mid.delta_observed_sd_shared_m),
                    "delta_sd_extrapolation_m": float(mid.delta_observed_sd_extrapolation_m),
                }
            )
    print(
        "| condition | ξ (°) | v | u_s expected (model) (m/s) | ± total | of which shared "
        "| of which widening | δ expected (model) (mm) | ± total | of which shared "
        "| of which widening |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in out:
        xi = f"{r['repose_angle_deg']:.2f}" + (
            f" ± {r['repose_angle_sd_deg']:.2f} (predicted)" if r["repose_angle_predicted"] else ""
        )
        print(
            f"| {r['condition']} | {xi} | {r['v']:.3f} | "
            f"{r['surface_velocity_expected_m_s']:.4f} ({r['surface_velocity_observed_m_s']:.4f}) "
            f"| {r['surface_sd_m_s']:.4f} | {r['surface_sd_shared_m_s']:.4f} | "
            f"{r['surface_sd_extrapolation_m_s']:.4f} | {1e3 * r['delta_expected_m']:.2f} "
            f"({1e3 * r['delta_observed_m']:.2f}) | {1e3 * r['delta_sd_m']:.2f} | "
            f"{1e3 * r['delta_sd_shared_m']:.2f} | {1e3 * r['delta_sd_extrapolation_m']:.2f} |"
        )
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"params": a.params, "rows": out}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
