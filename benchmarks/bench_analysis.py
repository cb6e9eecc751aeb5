"""Benchmark of the PEPT analysis on 10^7 locations: prints one JSON object and saves it.

Times the occupancy grid, the velocity field (binned mean/std/count of given velocities) and
the u(y) profiles, all on the same synthetic data (40 tracers in rigid rotation plus a sheared
layer, 100 Hz), and separately the local-polynomial differentiation. Memory: the peak of the
arrays the stages allocate (tracemalloc, which sees NumPy's buffers, in a second run of the
stages), and that plus the input against the input (t and pos: 32 bytes per location).

Usage: python benchmarks/bench_analysis.py [--n 10000000] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
from _emit import emit

from drumjax.pept import fields, structure
from drumjax.pept.trajectories import (
    Trajectories,
    local_polynomial_velocity,
    segments,
    steps_ok,
    time_weights,
)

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
    ap.add_argument("--pept-python", help="Python of a side environment with pept installed")
    args = ap.parse_args()
    tr = synthetic(args.n)
    input_bytes = tr.t.nbytes + tr.pos.nbytes
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    vel = 1.5 * np.stack([-tr.pos[:, 2], 0 * tr.t, tr.pos[:, 0]], 1)  # given velocities

    def stages(timings):
        t0 = time.perf_counter()
        ok = steps_ok(tr, 0.05)
        seg = segments(tr, 0.05, ok)
        w = time_weights(tr, 0.05, ok)
        timings["weights_s"] = time.perf_counter() - t0
        edges = np.linspace(-0.05, 0.05, 41)
        t1 = time.perf_counter()
        X, Z = tr.pos[:, 0], tr.pos[:, 2]
        flat = fields.flat_bins(X, edges, Z, edges)
        occ = fields.occupancy_of(flat, 40, 40, w)
        timings["occupancy_s"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        st = fields.binned_stats(
            flat, 1600, (vel[:, 0], vel[:, 2]), w, fields.visits(flat, tr.tracer, seg)
        )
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
        timings["total_s"] = time.perf_counter() - t0
        return occ, st

    timings = {}
    occ, st = stages(timings)
    tracemalloc.start()
    stages({})
    _, extra = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    total = timings.pop("total_s")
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
        "stage_peak_alloc_bytes": int(extra),
        "input_plus_stage_peak_over_input": round((input_bytes + extra) / input_bytes, 2),
        "occupancy_sum": float(occ.sum()),
        "cells_with_data": int(np.sum(st["count"] > 0)),
    }
    if args.pept_python:
        with tempfile.TemporaryDirectory() as tmp:
            np.save(Path(tmp) / "points.npy", np.column_stack([tr.t, tr.pos]))
            side = Path(__file__).parent / "pept_side" / "occupancy_pept.py"
            run = subprocess.run(
                [args.pept_python, str(side), f"{tmp}/points.npy"],
                capture_output=True,
                text=True,
                check=True,
            )
        pept = json.loads(run.stdout.strip().splitlines()[-1])
        ours = timings["weights_s"] + timings["occupancy_s"]
        result.update(
            pept_version=pept["pept_version"],
            pept_residence_2d_s=pept["residence_2d_s"],
            pept_workers=pept["workers"],
            drumjax_weights_and_occupancy_s=round(ours, 3),
            occupancy_speed_vs_pept=round(pept["residence_2d_s"] / ours, 2),
        )
    emit(result, args.out)


if __name__ == "__main__":
    main()
