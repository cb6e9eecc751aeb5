"""Benchmark of the steady segregation solve (issue 3): prints one JSON object and saves it.

Rows per grid (nx x (n_active + n_passive)): compile, forward, gradient (value and gradient of
a scalar loss with respect to all n_params parameters, implicit adjoint), the same gradient by
central finite differences, mass error and Newton steps. The 256 x 128 row carries ``accuracy``:
the relative distance of its mid-chord peak concentration from a Richardson extrapolation of
the 64/128/256 peaks. A ``convergence`` block gives the peaks and observed orders for the
default scheme and the paper's first-order upwind scheme.

Usage: python benchmarks/bench_segregation.py [--grids 32x16,64x32] [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
from _emit import emit

import drumjax as dj
from drumjax.segregation import midchord_peak, solve_steady

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "data" / "examples" / "ding2002_9p6rpm.toml"
PARAMS = ("percolation_prefactor", "diffusion_prefactor", "Lambda", "fill", "omega", "C_f0")


def build(base, p):
    kp, kd, lam, fill, omega, cf0 = p
    flow = dj.make_flow(dj.DrumGeometry(base.geometry.radius, fill), omega, lam)
    return eqx.tree_at(
        lambda m: (
            m.percolation.prefactor,
            m.diffusion.prefactor,
            m.flow,
            m.material.fines_fraction,
        ),
        base,
        (kp, kd, flow, cf0),
    )


def timed(fn, repeat=3):
    best = math.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_grid(base, p0, nx, ny, scheme="hybrid"):
    grid = dict(nx=nx, n_active=ny // 2, n_passive=ny // 2, scheme=scheme)

    def forward():
        return solve_steady(build(base, p0), **grid)

    def loss(p):
        m = build(base, p)
        sol = solve_steady(m, **grid)
        return jnp.sum(sol.grid.area * sol.concentration**2) / jnp.sum(sol.grid.area)

    t = time.perf_counter()
    sol = jax.block_until_ready(forward())
    first = time.perf_counter() - t
    fwd, sol = timed(forward)
    vg = jax.value_and_grad(loss)
    t = time.perf_counter()
    jax.block_until_ready(vg(p0))
    grad_first = time.perf_counter() - t
    grad_s, (_, g) = timed(lambda: vg(p0), repeat=2)
    t = time.perf_counter()
    fd = []
    for i in range(len(p0)):
        e = jnp.zeros_like(p0).at[i].set(1e-5 * max(abs(float(p0[i])), 1e-3))
        fd.append((float(loss(p0 + e)) - float(loss(p0 - e))) / (2 * float(e[i])))
    fd_s = time.perf_counter() - t
    # ω has an exactly zero gradient (the steady C does not depend on speed), so errors are
    # relative to max(|FD|, 1e-6 × the largest FD component).
    scale = 1e-6 * max(abs(b) for b in fd)
    rel = max(abs(float(a) - b) / max(abs(b), scale) for a, b in zip(g, fd, strict=True))
    peak, _ = midchord_peak(sol, build(base, p0))
    return {
        "grid": f"{nx}x{ny}",
        "scheme": scheme,
        "compile_s": round(first - fwd, 3),
        "forward_s": round(fwd, 4),
        "gradient_s": round(grad_s, 4),
        "gradient_compile_s": round(grad_first - grad_s, 3),
        "gradient_over_forward": round(grad_s / fwd, 2),
        "fd_gradient_s": round(fd_s, 3),
        "fd_over_gradient": round(fd_s / grad_s, 2),
        "n_params": len(p0),
        "params": list(PARAMS),
        "gradient_vs_fd_max_rel": float(f"{rel:.3g}"),
        "mass_error": float(f"{float(sol.mass_error):.3g}"),
        "iterations": int(sol.steps),
        "peak_concentration_mid": float(peak),
        "concentration_min": float(jnp.min(sol.concentration)),
        "concentration_max": float(jnp.max(sol.concentration)),
    }


def richardson(c1, c2, c3):
    """Observed order and extrapolated value from three grids refined by 2."""
    d1, d2 = c2 - c1, c3 - c2
    if d1 == 0 or d2 == 0 or d1 / d2 <= 0:
        return None, None
    p = math.log2(d1 / d2)
    return p, c3 + d2 / (2**p - 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="32x16,64x32,128x64,256x128")
    ap.add_argument(
        "--out", default=str(ROOT / "benchmarks" / "results" / "bench_segregation.json")
    )
    args = ap.parse_args()
    base, _ = dj.load_model(CONFIG)
    p0 = jnp.array([1.0, 1.0, 0.8, float(base.geometry.fill), float(base.flow.omega), 0.2])
    grids = [tuple(int(v) for v in g.split("x")) for g in args.grids.split(",")]
    rows = [bench_grid(base, p0, nx, ny) for nx, ny in grids]
    conv = {}
    for scheme in ("hybrid", "kappa", "upwind"):
        peaks = {}
        for nx, ny in grids:
            m = build(base, p0)
            sol = solve_steady(m, nx=nx, n_active=ny // 2, n_passive=ny // 2, scheme=scheme)
            peaks[f"{nx}x{ny}"] = float(midchord_peak(sol, m)[0])
        vals = list(peaks.values())
        entry = {"peak_concentration_mid": peaks}
        if len(vals) >= 3:
            p, ext = richardson(*vals[-3:])
            entry["observed_order"] = p
            entry["richardson_peak"] = ext
            if ext is not None:
                entry["finest_relative_error"] = abs(vals[-1] - ext) / ext
        conv[scheme] = entry
    if rows and "richardson_peak" in conv["hybrid"] and conv["hybrid"]["richardson_peak"]:
        rows[-1]["accuracy"] = conv["hybrid"]["finest_relative_error"]
    for small, big in zip(rows, rows[1:], strict=False):
        big["time_ratio_vs_previous_grid"] = round(big["forward_s"] / small["forward_s"], 2)
    result = {
        "benchmark": "segregation",
        "device": str(jax.devices()[0]),
        "config": str(CONFIG.relative_to(ROOT)),
        "results": rows,
        "convergence": conv,
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
