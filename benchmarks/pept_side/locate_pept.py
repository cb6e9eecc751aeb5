"""pept's Birmingham method on LoRs saved by bench_locate.py: run it with the side environment's
Python (pept 0.5.1 needs NumPy < 2; see benchmarks/README.md). Prints JSON.

Usage: PEPT_PYTHON benchmarks/pept_side/locate_pept.py LORS.npy OUT.npy [--fopt 0.5]
"""

import argparse
import json
import time

import numpy as np
import pept
from pept.tracking import BirminghamMethod


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("lors", help="(n, 7) LoRs in s and m, from bench_locate.py")
    ap.add_argument("out", help="where to save pept's locations (t, x, y, z, error) in s and m")
    ap.add_argument("--fopt", type=float, default=0.5)
    ap.add_argument("--sample-size", type=int, default=250)
    args = ap.parse_args()
    lors = np.load(args.lors)
    # pept works in mm and ms.
    lines = np.column_stack([lors[:, 0] * 1e3, lors[:, 1:] * 1e3])
    data = pept.LineData(lines, sample_size=args.sample_size, overlap=0)
    result = {"pept_version": pept.__version__, "n_lors": int(lors.shape[0])}
    for executor in ("sequential", "joblib"):
        t0 = time.perf_counter()
        pts = BirminghamMethod(fopt=args.fopt).fit(data, executor=executor, verbose=False)
        result[f"{executor}_s"] = round(time.perf_counter() - t0, 3)
    if isinstance(pts, list):
        pts = pept.PointData(pts)
    p = pts.points[:, :5].copy()
    p[:, 0] *= 1e-3
    p[:, 1:5] *= 1e-3
    np.save(args.out, p)
    result["locations"] = int(p.shape[0])
    print(json.dumps(result))


if __name__ == "__main__":
    main()
