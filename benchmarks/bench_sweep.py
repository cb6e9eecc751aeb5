"""Sweep benchmark: a 64-condition sweep (rpm x fill x C_f0 = 4 x 4 x 4) of the
headline outputs with their Jacobians in all 18 inputs, on the paper's 9.6 rpm drum with a
32 x (8 + 8) segregation grid.

Reports the batched (vmapped) sweep against 64 separate calls of the same jitted function, and
the batched sweep on 1, 2 and 4 host devices (each in a fresh process with
XLA_FLAGS=--xla_force_host_platform_device_count=N; the batch axis is sharded across them).
Times exclude compilation (each is the second of two runs). Prints one JSON object with keys
batched_s, separate_calls_s and by_devices, and saves it to benchmarks/results/bench_sweep.json.
Usage: python benchmarks/bench_sweep.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _emit import emit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
import numpy as np
import jax, jax.numpy as jnp
import drumjax as dj
from drumjax import sensitivity as sn

base, _ = dj.load_model(sys.argv[1])
R, F, C = np.meshgrid([6.0, 8.0, 9.6, 12.0], [0.2, 0.23, 0.26, 0.29], [0.1, 0.15, 0.2, 0.3],
                      indexing="ij")
cond = {"rpm": R.ravel(), "fill": F.ravel(), "fines_fraction": C.ravel()}
grid = dj.DEFAULT_OPTIONS.replace(nx=32, n_active=8, n_passive=8)
out = {"devices": len(jax.devices())}
sn.sweep(base, cond, options=grid)
t = time.perf_counter()
res = sn.sweep(base, cond, options=grid)
out["batched_s"] = time.perf_counter() - t
if sys.argv[2] == "separate":
    x = sn.base_inputs(base)
    names = tuple(x)
    f = sn.make_output_fn(base, names, (0.1, 0.3, 0.5, 0.7, 0.9), grid)
    both = jax.jit(lambda v: (f(v, {}), jax.jacrev(f)(v, {})))
    V = np.tile(np.asarray([x[k] for k in names]), (64, 1))
    for k, v in cond.items():
        V[:, names.index(k)] = v
    jax.block_until_ready(both(jnp.asarray(V[0])))
    t = time.perf_counter()
    ys = [jax.block_until_ready(both(jnp.asarray(v))) for v in V]
    out["separate_calls_s"] = time.perf_counter() - t
    y = np.stack([np.asarray(a)[:-1] for a, _ in ys])
    out["max_abs_diff_batched_vs_separate"] = float(np.abs(y - res["y"]).max())
print(json.dumps(out))
"""


def run(n_devices, separate):
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={n_devices}",
    }
    cfg = str(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    p = subprocess.run(
        [sys.executable, "-c", CHILD, cfg, "separate" if separate else "-"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    one = run(1, True)
    by = {"1": one["batched_s"]}
    for n in (2, 4):
        by[str(n)] = run(n, False)["batched_s"]
    out = {
        "conditions": 64,
        "inputs": 18,
        "grid": "32x16",
        "batched_s": one["batched_s"],
        "separate_calls_s": one["separate_calls_s"],
        "batching_speedup": one["separate_calls_s"] / one["batched_s"],
        "max_abs_diff_batched_vs_separate": one["max_abs_diff_batched_vs_separate"],
        "by_devices": by,
        "cpu_cores": os.cpu_count(),
        "note": "host devices share the machine's cores, so more devices cannot beat the "
        "core count; on GPUs or hosts the same sharded code spreads the batch over hardware",
    }
    emit(out, ROOT / "benchmarks" / "results" / "bench_sweep.json")


if __name__ == "__main__":
    main()
