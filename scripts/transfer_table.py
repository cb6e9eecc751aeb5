"""Compare transfer laws fold by fold from `drumjax validate` folders: the issue-style aims per
left-out run (u_s RMS error, δ mean and worst |error| at x/2L = 0.1-0.9, peak C and centroid)
and each fold's shared constants with their standard errors.

    python scripts/transfer_table.py fits/dem_main_cv fits/dem_main_kinematic_cv \
        --labels rheology,kinematic --json out/transfer.json

Prints markdown tables; ``--json`` also saves the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

#: Per-kind parameters that are not the law's own constants.
NOT_CONSTANTS = ("Lambda[",)


def fold_aims(folder: Path) -> list[dict]:
    """One dict per fold: the aims' numbers, read from validation_rows.csv and validation.json."""
    rows = pd.read_csv(folder / "validation_rows.csv")
    val = json.loads((folder / "validation.json").read_text())
    out = []
    for fold in val["folds"]:
        name = fold["left_out"]
        r = rows[(rows.left_out == name) & rows.x_over_2L.between(0.099, 0.901)]
        us = r[r.kind == "surface"]
        dl = r[r.kind == "delta"]
        us_err = (us.predicted - us.observed) / us.observed
        d_err = (dl.predicted - dl.observed) / dl.observed
        m = fold["metrics"]
        seg = m.get("concentration", {})
        out.append(
            {
                "left_out": name,
                "drum": fold["drum"],
                "surface_rms_error_pct": float(100 * np.sqrt(np.mean(us_err**2))),
                "surface_mean_error_pct": float(100 * us_err.mean()),
                "delta_mean_abs_error_pct": float(100 * np.abs(d_err).mean()),
                "delta_worst_error_pct": float(100 * d_err.iloc[np.argmax(np.abs(d_err))]),
                "peak_error": seg.get("peak_error"),
                "centroid_error": seg.get("centroid_error"),
                "constants": {
                    k: [v, fold["fit"]["stderr"].get(k)]
                    for k, v in fold["fit"]["values"].items()
                    if not k.startswith(NOT_CONSTANTS)
                },
            }
        )
    return out


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def markdown(label: str, folds: list[dict]) -> str:
    lines = [
        f"**{label}**",
        "",
        "| left out | u_s RMS error | u_s mean error | δ mean abs. error | δ worst | peak C error "
        "| centroid error (H_w) |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in folds:
        lines.append(
            f"| {f['left_out']} | {f['surface_rms_error_pct']:.1f} % | "
            f"{f['surface_mean_error_pct']:+.1f} % | {f['delta_mean_abs_error_pct']:.1f} % | "
            f"{f['delta_worst_error_pct']:+.1f} % | {_fmt(f['peak_error'], '+.3f')} | "
            f"{_fmt(f['centroid_error'], '+.3f')} |"
        )
    names = list(folds[0]["constants"])
    lines += ["", "| left out | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for f in folds:
        cells = [f"{v:.4g} ± {_fmt(s, '.2g')}" for v, s in (f["constants"][n] for n in names)]
        lines.append(f"| {f['left_out']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--labels", help="comma-separated, one per folder")
    ap.add_argument("--json", type=Path, help="also save the numbers here")
    a = ap.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [str(f) for f in a.folders]
    if len(labels) != len(a.folders):
        print("--labels: give one label per folder", file=sys.stderr)
        return 2
    res = {}
    for label, folder in zip(labels, a.folders, strict=True):
        if not (folder / "validation.json").is_file():
            print(
                f"{folder}: not a `drumjax validate` folder (no validation.json)", file=sys.stderr
            )
            return 2
        res[label] = fold_aims(folder)
        print(markdown(label, res[label]), end="\n\n")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
