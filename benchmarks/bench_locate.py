"""Benchmark of the Birmingham-method locator on 10^6 synthetic LoRs: prints JSON and saves it.

One static tracer plus 20 % random lines, 1 mm scatter; samples of 250 LoRs, f_opt = 0.5.
Reports compile time, locate time (after compilation), LoRs per second and the location error.
pept's BirminghamMethod needs NumPy < 2, so it runs in a side environment; the comparison
(0.58 s sequential on the same LoRs, agreement 0.044 mm) is recorded in docs/validation.md.

Usage: python benchmarks/bench_locate.py [--n 1000000] [--out FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _emit import emit

from drumjax.analysis import locate as lc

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
    args = ap.parse_args()
    lors = synthetic(args.n)
    t0 = time.perf_counter()
    lc.birmingham(lors[: 250 * 4096])
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    loc = lc.birmingham(lors)
    wall = time.perf_counter() - t0
    err = np.linalg.norm(loc[:, 1:4] - np.array([0.3, 0.2, 0.35]), axis=1)
    result = {
        "benchmark": "locate",
        "n_lors": int(args.n),
        "sample_size": lc.DEFAULT_SAMPLE_SIZE,
        "fopt": lc.DEFAULT_FOPT,
        "locations": int(loc.shape[0]),
        "compile_and_first_chunk_s": round(first, 3),
        "locate_s": round(wall, 3),
        "lors_per_s": round(args.n / wall),
        "median_error_to_truth_m": float(np.median(err)),
        "pept_total_s": 0.58,
        "pept_note": "pept 0.5.1 BirminghamMethod, sequential, side env with numpy<2; "
        "see docs/validation.md",
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
