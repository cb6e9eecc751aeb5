"""pept's ResidenceDistribution2D on locations saved by bench_analysis.py: run it with the
side environment's Python (pept 0.5.1 needs NumPy < 2; see benchmarks/README.md). Prints JSON.

Usage: PEPT_PYTHON benchmarks/pept_side/occupancy_pept.py POINTS.npy [--cells 40]
"""

import argparse
import json
import time

import numpy as np
import pept
from pept.processing import ResidenceDistribution2D


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("points", help="(n, 4) t, x, y, z in s and m, from bench_analysis.py")
    ap.add_argument("--cells", type=int, default=40)
    ap.add_argument("--half-width-m", type=float, default=0.05)
    ap.add_argument("--diameter-m", type=float, default=1.5e-3)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    pts = np.load(args.points)
    # pept works in mm and ms.
    data = pept.PointData(pts * 1e3, columns=["t", "x", "y", "z"])
    lim = (-1e3 * args.half_width_m, 1e3 * args.half_width_m)
    t0 = time.perf_counter()
    pix = ResidenceDistribution2D(
        diameter=1e3 * args.diameter_m,
        dimensions="xz",
        resolution=(args.cells, args.cells),
        xlim=lim,
        ylim=lim,
        max_workers=args.workers,
        verbose=False,
    ).fit(data)
    wall = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "pept_version": pept.__version__,
                "n_points": int(pts.shape[0]),
                "residence_2d_s": round(wall, 3),
                "workers": args.workers,
                "sum": float(np.asarray(getattr(pix, "pixels", pix)).sum()),
            }
        )
    )


if __name__ == "__main__":
    main()
