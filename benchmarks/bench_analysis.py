"""Benchmark of the PEPT analysis on 10^7 locations: prints one JSON object and saves it.

Times the occupancy grid, the velocity field (binned mean/std/count of given velocities) and
the u(y) profiles, all on the same synthetic data (40 tracers in rigid rotation plus a sheared
layer, 100 Hz), and separately the local-polynomial differentiation. Memory: the peak of the
arrays the stages allocate (tracemalloc, which sees NumPy's buffers, in a second run of the
stages), and that plus the input against the input (t and pos: 32 bytes per location).

With ``--one-tracer-hour``, instead: the whole ``analyse`` (frame, profiles, δ, u_s, D_z,
turnover, bootstrap, the stationarity and quality checks) on one tracer followed for an hour
at 1 kHz, 3.6·10⁶ locations: the shipped DEM tracers' 50 Hz records, interpolated to 1 kHz and
chained end to end (each join a gap), as one lab's one-tracer record. It is held to the
10⁷-location run's memory (peak RSS over input) and reported with its wall time.

Usage: python benchmarks/bench_analysis.py [--n 10000000] [--one-tracer-hour] [--out FILE]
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


def one_tracer_hour(duration_s=3600.0, rate_hz=1000.0):
    """One large tracer's record of ``duration_s`` at ``rate_hz``: the shipped DEM run's
    large tracers (t >= 8 s) interpolated to the rate and chained, 0.2 s apart."""
    import pandas as pd

    dem = pd.read_csv(ROOT / "data" / "dem_14p87rpm" / "tracers_50hz.csv")
    dem = dem[(dem.t >= 8.0) & (dem.diameter > 2.25e-3)]
    parts, t0 = [], 0.0
    while t0 < duration_s:
        for _, d in dem.groupby("tracer_id"):
            t = np.arange(d.t.iloc[0], d.t.iloc[-1], 1.0 / rate_hz)
            pos = np.stack([np.interp(t, d.t, d[c]) for c in "xyz"], 1)
            parts.append((t - t[0] + t0, pos))
            t0 += t[-1] - t[0] + 0.2
            if t0 >= duration_s:
                break
    t = np.concatenate([p[0] for p in parts])
    pos = np.concatenate([p[1] for p in parts])
    n = t.size
    return Trajectories(t, pos, np.zeros(n, np.int64), np.full(n, np.nan), np.full(n, np.nan))


def run_one_tracer_hour(out):
    from drumjax.pept.pipeline import analyse, config_from_dict

    tr = one_tracer_hour()
    input_bytes = tr.t.nbytes + tr.pos.nbytes
    cfg = config_from_dict(
        {"radius_m": 0.05, "axis": "y", "vertical": "z", "rpm": 14.87},
        None,
        {"species": "large", "max_gap_s": 0.01},
        {"velocity_window": 41},
    )
    t0 = time.perf_counter()
    res = analyse(tr, cfg)
    wall = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    s = res.summary
    emit(
        {
            "benchmark": "analysis_one_tracer_hour",
            "n_points": int(len(tr)),
            "record_s": float(tr.t[-1] - tr.t[0]),
            "analyse_s": round(wall, 2),
            "input_bytes": int(input_bytes),
            "peak_rss_bytes": int(rss),
            "peak_rss_over_input": round(rss / input_bytes, 2),
            "omega_rad_s": s["omega_rad_s"],
            "delta_mid_m": s["delta_m"]["value"][2],
            "Dz_large_m2_s": s["Dz_m2_s"].get("large", {}).get("value"),
            "bootstrap_units": s["errors"]["units"],
            "warnings": len(s["warnings"]),
        },
        out,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--one-tracer-hour", action="store_true")
    ap.add_argument("--out")
    ap.add_argument("--pept-python", help="Python of a side environment with pept installed")
    args = ap.parse_args()
    results = ROOT / "benchmarks" / "results"
    if args.one_tracer_hour:
        run_one_tracer_hour(args.out or str(results / "bench_analysis_one_tracer_hour.json"))
        return
    args.out = args.out or str(results / "bench_analysis.json")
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
            segment=seg,
            s_positions=[0.1, 0.3, 0.5, 0.7, 0.9],
            half_width=0.05,
            y_edges=np.arange(0, 0.05, 0.002),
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
