"""Benchmark of the Birmingham-method locator on 10^6 synthetic LoRs: prints JSON and saves it.

One static tracer plus 20 % random lines, 1 mm scatter; samples of 250 LoRs, f_opt = 0.5.
Reports the locate time (best of three), LoRs per second and the location error. With
``--pept-python`` (the Python of a side environment holding pept 0.5.1, which needs
NumPy < 2: see benchmarks/README.md) it also runs pept's BirminghamMethod on the same LoRs,
sequentially and with its default joblib executor, and reports the ratios and the
location-by-location agreement.

Usage: python benchmarks/bench_locate.py [--n 1000000] [--pept-python PY] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from _emit import emit

from drumjax.pept import locate as lc

ROOT = Path(__file__).resolve().parents[1]


def synthetic(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-5
    a = np.stack([rng.uniform(0, 0.6, n), rng.uniform(0, 0.45, n), np.zeros(n)], 1)
    p = np.array([0.3, 0.2, 0.35]) + rng.normal(0, 1e-3, (n, 3))
    b = a + (p - a) * (0.712 / (p - a)[:, 2:3])
    rand = rng.random(n) < 0.2
    b[rand] = np.stack(
        [
            rng.uniform(0, 0.6, rand.sum()),
            rng.uniform(0, 0.45, rand.sum()),
            np.full(rand.sum(), 0.712),
        ],
        1,
    )
    return np.concatenate([t[:, None], a, b], 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_locate.json"))
    ap.add_argument("--pept-python", help="Python of a side environment with pept installed")
    args = ap.parse_args()
    lors = synthetic(args.n)
    truth = np.array([0.3, 0.2, 0.35])
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        loc = lc.birmingham(lors)
        walls.append(time.perf_counter() - t0)
    wall = min(walls)
    err = np.linalg.norm(loc[:, 1:4] - truth, axis=1)
    result = {
        "benchmark": "locate",
        "n_lors": int(args.n),
        "sample_size": lc.DEFAULT_SAMPLE_SIZE,
        "fopt": lc.DEFAULT_FOPT,
        "trim_steps": lc.trim_steps(lc.DEFAULT_FOPT),
        "locations": int(loc.shape[0]),
        "locate_s": round(wall, 3),
        "locate_runs_s": [round(w, 3) for w in walls],
        "lors_per_s": round(args.n / wall),
        "median_error_to_truth_m": float(np.median(err)),
    }
    if args.pept_python:
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "lors.npy", lors)
            side = Path(__file__).parent / "pept_side" / "locate_pept.py"
            run = subprocess.run(
                [args.pept_python, str(side), f"{tmp}/lors.npy", f"{tmp}/pept.npy"],
                capture_output=True,
                text=True,
                check=True,
            )
            pept = json.loads(run.stdout.strip().splitlines()[-1])
            pts = np.load(Path(tmp) / "pept.npy")
        # Both locate the same samples, in the same order.
        gap = np.linalg.norm(loc[:, 1:4] - pts[:, 1:4], axis=1)
        result.update(
            pept_version=pept["pept_version"],
            pept_sequential_s=pept["sequential_s"],
            pept_joblib_s=pept["joblib_s"],
            speed_vs_pept_sequential=round(pept["sequential_s"] / wall, 2),
            speed_vs_pept_joblib=round(pept["joblib_s"] / wall, 2),
            pept_median_error_to_truth_m=float(
                np.median(np.linalg.norm(pts[:, 1:4] - truth, axis=1))
            ),
            median_distance_to_pept_m=float(np.median(gap)),
            p90_distance_to_pept_m=float(np.percentile(gap, 90)),
        )
    emit(result, args.out)


if __name__ == "__main__":
    main()
