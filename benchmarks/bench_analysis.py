"""Benchmark of the PEPT analysis on 10^7 locations: prints one JSON object and saves it.

Times the occupancy grid, the velocity field (binned mean/std/count of given velocities) and
the u(y) profiles, all on the same synthetic data (40 tracers in rigid rotation plus a sheared
layer, 100 Hz), and separately the local-polynomial differentiation. Reports peak resident
memory against the size of the input arrays (t and pos: 32 bytes per location).

Usage: python benchmarks/bench_analysis.py [--n 10000000] [--out FILE]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np
from _emit import emit

from drumjax.analysis import fields, structure
from drumjax.analysis.trajectories import Trajectories, local_polynomial_velocity, segments

ROOT = Path(__file__).resolve().parents[1]


def synthetic(n, n_tracers=40, seed=0):
    rng = np.random.default_rng(seed)
    per = n // n_tracers
    t = np.tile(np.arange(per) * 0.01, n_tracers)
    ids = np.repeat(np.arange(n_tracers), per)
    r = np.repeat(rng.uniform(0.005, 0.049, n_tracers), per)
    ph = np.repeat(rng.uniform(0, 2 * np.pi, n_tracers), per) + 1.5 * t
    pos = np.stack([r * np.cos(ph), rng.normal(0, 1e-3, t.size).cumsum() * 1e-2, r * np.sin(ph)], 1)
    pos += rng.normal(0, 5e-4, pos.shape)
    return Trajectories(t, pos, ids, np.full(t.size, np.nan), np.full(t.size, np.nan))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_analysis.json"))
    args = ap.parse_args()
    tr = synthetic(args.n)
    input_bytes = tr.t.nbytes + tr.pos.nbytes
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    vel = 1.5 * np.stack([-tr.pos[:, 2], 0 * tr.t, tr.pos[:, 0]], 1)  # given velocities
    timings = {}
    t0 = time.perf_counter()
    seg = segments(tr, 0.05)
    dt = np.diff(tr.t)
    ok = (tr.tracer[1:] == tr.tracer[:-1]) & (dt <= 0.05)
    w = np.zeros(tr.t.size)
    w[:-1] += np.where(ok, 0.5 * dt, 0)
    w[1:] += np.where(ok, 0.5 * dt, 0)
    timings["weights_s"] = time.perf_counter() - t0
    edges = np.linspace(-0.05, 0.05, 41)
    t1 = time.perf_counter()
    X, Z = tr.pos[:, 0], tr.pos[:, 2]
    occ = fields.occupancy(X, Z, edges, edges, w)
    timings["occupancy_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    flat = fields.flat_index(fields.bin_index(X, edges), fields.bin_index(Z, edges), 40)
    st = fields.binned_stats(flat, 1600, vel[:, [0, 2]], w, fields.visits(flat, tr.tracer, seg))
    timings["velocity_field_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    s = (X + 0.05) / 0.1
    y = 0.05 - Z
    structure.velocity_profiles(
        s,
        y,
        vel[:, 0],
        vel[:, 2],
        w,
        tr.tracer,
        seg,
        [0.1, 0.3, 0.5, 0.7, 0.9],
        0.05,
        np.arange(0, 0.05, 0.002),
    )
    timings["profiles_s"] = time.perf_counter() - t1
    total = time.perf_counter() - t0
    t1 = time.perf_counter()
    local_polynomial_velocity(tr, window=7, max_gap=0.05)
    diff_s = time.perf_counter() - t1
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    result = {
        "benchmark": "analysis",
        "n_points": int(tr.t.size),
        "total_s": round(total, 3),
        **{k: round(v, 3) for k, v in timings.items()},
        "differentiation_s": round(diff_s, 3),
        "input_bytes": int(input_bytes),
        "peak_rss_bytes": int(rss),
        "peak_rss_before_bytes": int(rss0),
        "peak_rss_over_input": round(rss / input_bytes, 2),
        "occupancy_sum": float(occ.sum()),
        "cells_with_data": int(np.sum(st["count"] > 0)),
        "pept_total_s": 9.2,
        "pept_note": "pept 0.5.1 ResidenceDistribution2D alone on the same 1e7 locations, "
        "2 workers, side env with numpy<2; VectorGrid2D not timed; see docs/analysis.md",
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
