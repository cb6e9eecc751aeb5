"""The all-particle truth of each shared DEM run's bed geometry: dynamic repose angle and fill.

From ``snapshots.npz`` (every particle every 0.5 s), after the first two revolutions, per
snapshot:

- the repose angle ξ: a straight line through the tops of the topmost particles (centre plus
  radius) in 20 bins over the middle 70 % of the chord, refitted until its slope vanishes in
  the rotated frame (the dynamic angle of the middle of the surface, the usual convention);
- the fill: the bed surface sits where the solids fraction, in slabs 1 mm thick parallel to
  that line, falls to half its bulk value (the median of the slabs denser than 0.4); the
  chord at that depth h below the centre gives the segment, fill = (θ − sin θ) / 2π with
  θ = 2 acos(h / R).

Usage: python scripts/bed_truth_from_snapshots.py [--shared ../shared/data] [--out FILE]
Prints JSON (mean and standard deviation over the snapshots, per run) and writes it to
``benchmarks/results/bed_truth.json`` unless ``--out`` says otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _rotate(X, Z, xi):
    # u along the surface (downhill to +u for any sense), w along the upward normal.
    c, s = math.cos(xi), math.sin(xi)
    return c * X + s * Z, -s * X + c * Z


def surface_angle(X, Z, r, R, xi0, n_bins=20, span=0.7, n_iter=8):
    """Inclination (rad, signed) of the free surface through the particle tops."""
    xi = xi0
    for _ in range(n_iter):
        u, w = _rotate(X, Z, xi)
        top = w + r
        h = -np.median(np.sort(top)[-max(5, top.size // 50) :])  # rough chord depth
        half = math.sqrt(max(R**2 - h**2, 1e-12))
        edges = np.linspace(-span * half, span * half, n_bins + 1)
        k = np.digitize(u, edges) - 1
        uc, wt = [], []
        for b in range(n_bins):
            m = k == b
            if m.sum() >= 3:
                uc.append(0.5 * (edges[b] + edges[b + 1]))
                wt.append(top[m].max())
        slope = np.polyfit(uc, wt, 1)[0]
        xi = xi + math.atan(slope)
        if abs(slope) < 1e-5:
            break
    return xi


def fill_from_slabs(X, Z, r, R, width, xi, dw=1e-3):
    """Fill from the half-bulk solids-fraction crossing along the surface normal."""
    _, w = _rotate(X, Z, xi)
    edges = np.arange(-R, R + dw, dw)
    vol, _ = np.histogram(w, bins=edges, weights=4.0 / 3.0 * np.pi * r**3)
    mid = 0.5 * (edges[1:] + edges[:-1])
    chord = 2.0 * np.sqrt(np.clip(R**2 - mid**2, 0.0, None))
    nu = np.where(chord > 0, vol / np.maximum(chord * dw * width, 1e-300), 0.0)
    bulk = np.median(nu[nu > 0.4]) if np.any(nu > 0.4) else nu.max()
    # The surface is the highest crossing of half the bulk value from below.
    inside = np.flatnonzero(nu >= 0.5 * bulk)
    k = int(inside[-1])
    f0, f1 = nu[k], nu[k + 1]
    w_s = mid[k] + (f0 - 0.5 * bulk) / (f0 - f1) * (mid[k + 1] - mid[k])
    h = -w_s
    theta = 2.0 * math.acos(min(max(h / R, -1.0), 1.0))
    return (theta - math.sin(theta)) / (2.0 * math.pi)


def run_truth(folder: Path) -> dict:
    meta = json.loads((folder / "meta.json").read_text())
    snap = np.load(folder / "snapshots.npz")
    R, width = meta["drum_radius"], meta["slice_width"]
    axis = int(np.argmax(np.abs(meta["rotation_axis"])))
    up = int(np.argmax(np.abs(meta["gravity"])))
    horiz = ({0, 1, 2} - {axis, up}).pop()
    t0 = 2 * 60.0 / meta["rpm"]
    xis, fills = [], []
    for k, t in enumerate(snap["t"]):
        if t < t0:
            continue
        pos, r = snap["pos"][k], snap["radius"][k]
        X, Z = pos[:, horiz], pos[:, up]
        # Start from the bed centroid: for a flat surface it lies on the chord's normal.
        cx, cz = X.mean(), Z.mean()
        xi0 = math.atan2(cx, -cz)  # tilt of the normal from the downward vertical
        xi = surface_angle(X, Z, r, R, xi0)
        xis.append(xi)
        fills.append(fill_from_slabs(X, Z, r, R, width, xi))
    xis, fills = np.degrees(np.asarray(xis)), np.asarray(fills)
    return {
        "snapshots": int(xis.size),
        "repose_angle_deg": float(np.mean(np.abs(xis))),
        "repose_angle_sd_deg": float(np.std(np.abs(xis), ddof=1)),
        "fill": float(np.mean(fills)),
        "fill_sd": float(np.std(fills, ddof=1)),
        "rpm": meta["rpm"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bed_truth.json"))
    args = ap.parse_args()
    runs = sorted(Path(args.shared).glob("dem_drum_*"))
    if not runs:
        print(f"no dem_drum_* folders under {args.shared}", file=sys.stderr)
        return 2
    out = {}
    for folder in runs:
        print(f"{folder.name}: reading snapshots ...", file=sys.stderr, flush=True)
        out[folder.name] = run_truth(folder)
    text = json.dumps(out, indent=2)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
