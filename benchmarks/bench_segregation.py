"""Benchmark of the steady segregation solve: prints one JSON object and saves it.

For each case (the paper's 9.6 rpm example; the DEM 14.87 rpm drum) and closure family
(Savage-Lun + Ding; Schlick + Fan), on grids refined by 2 in every direction from the default's
coarsening: forward time, value-and-gradient time (a scalar loss against k_p, k_D, Λ, fill, ω,
C_f0, implicit adjoint), Newton steps, mass error, the mid-chord peak, its y/H_w, (t_br)_S and
(t_br)_L, and their distances from converged: a reference run on the finest level (the default
refined 4x), with the observed order of the peak from the three finest levels where the
sequence is monotone (Richardson), shown beside it.
Beside each drumjax forward: a scipy baseline, Newton with ``scipy.sparse.linalg.splu`` on the
same residual and the same Jacobian (its band read by the same probes, plus the mass row).

Usage: python benchmarks/bench_segregation.py [--levels 4] [--cases paper,dem] [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from _emit import emit

import drumjax as dj
from drumjax.config import model_from_config, read_toml, validate_config
from drumjax.linsolve import probe_band
from drumjax.segregation import DEFAULT_OPTIONS, make_residual, solve_steady, steady_outputs

ROOT = Path(__file__).resolve().parents[1]
CASES = {
    "paper_9p6rpm": ROOT / "data" / "examples" / "ding2002_9p6rpm.toml",
    "dem_14p87rpm": ROOT / "data" / "examples" / "dem_14p87rpm_fit.toml",
}
CLOSURES = ("savage_lun+ding", "schlick+fan")
QUANTITIES = (
    "peak_concentration_mid",
    "peak_y_over_Hw_mid",
    "turnover_small_s",
    "turnover_large_s",
)


def load_case(path, closures):
    raw = read_toml(path)
    raw.pop("fit", None)
    raw.setdefault("closures", {})
    perc, diff = closures.split("+")
    raw["closures"]["percolation"], raw["closures"]["diffusion"] = perc, diff
    return model_from_config(validate_config(raw, str(path)), str(path))


def build(base, p):
    kp, kd, lam, fill, omega, cf0 = p
    flow = dj.make_flow(
        dj.DrumGeometry(base.geometry.radius, fill), omega, lam, base.flow.surface_velocity
    )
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
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


@eqx.filter_jit
def _residual(c, model, opts):
    return make_residual(opts)(c, model)


@eqx.filter_jit
def _jacobian_parts(c, model, opts):
    """The band (by the same cross-coloured probes) and the dense mass row of the Jacobian."""
    p = opts.scheme.halfwidth

    def mv(v):
        return jax.jvp(lambda w: make_residual(opts)(w, model), (c,), (v,))[1]

    band = probe_band(mv, opts.shape, p, p, cross=True)
    e = jnp.zeros(opts.shape).at[-1, -1].set(1.0)
    last = jax.vjp(lambda w: make_residual(opts)(w, model), c)[1](e)[0]
    return band, last


def scipy_newton(model, opts, tol):
    """Newton with SuperLU on the same residual and Jacobian; returns (C, steps)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    nx, ny = opts.shape
    p = opts.scheme.halfwidth

    def res(c):
        return _residual(c, model, opts)

    def jac_parts(c):
        return _jacobian_parts(c, model, opts)

    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    rows, cols, keys = [], [], []
    for di in range(-p, p + 1):
        for dj_ in range(-p, p + 1):
            if di and dj_:
                continue
            ok = (ii + di >= 0) & (ii + di < nx) & (jj + dj_ >= 0) & (jj + dj_ < ny)
            ok[-1, -1] = False  # the mass row is dense: added below
            rows.append((ii * ny + jj)[ok])
            cols.append(((ii + di) * ny + jj + dj_)[ok])
            keys.append((di + p, dj_ + p, ok))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    N = nx * ny
    c = np.full(N, float(model.material.fines_fraction))
    steps = 0
    for steps in range(1, 41):  # noqa: B007
        r = np.asarray(res(jnp.asarray(c.reshape(nx, ny)))).ravel()
        if np.max(np.abs(r)) < tol:
            break
        band, last = (np.asarray(a) for a in jac_parts(jnp.asarray(c.reshape(nx, ny))))
        vals = np.concatenate([band[a, b][ok] for a, b, ok in keys])
        A = sp.csc_matrix(
            (
                np.concatenate([vals, last.ravel()]),
                (np.concatenate([rows, np.full(N, N - 1)]), np.concatenate([cols, np.arange(N)])),
            ),
            shape=(N, N),
        )
        c = c + splu(A).solve(-r)
    return c.reshape(nx, ny), steps


def bench(base, p0, opts, with_scipy):
    def forward():
        return solve_steady(build(base, p0), opts)

    def loss(p):
        m = build(base, p)
        sol = solve_steady(m, opts)
        return jnp.sum(sol.grid.area * sol.concentration**2) / jnp.sum(sol.grid.area)

    t = time.perf_counter()
    jax.block_until_ready(forward())
    first = time.perf_counter() - t
    fwd, sol = timed(forward)
    vg = jax.jit(jax.value_and_grad(loss))
    jax.block_until_ready(vg(p0))
    grad_s, _ = timed(lambda: vg(p0), repeat=2)
    m = build(base, p0)
    out = steady_outputs(sol, m)
    row = {
        "grid": opts.label,
        "compile_s": round(first - fwd, 2),
        "forward_s": round(fwd, 4),
        "gradient_s": round(grad_s, 4),
        "gradient_over_forward": round(grad_s / fwd, 2),
        "iterations": int(sol.steps),
        "mass_error": float(f"{float(sol.mass_error):.3g}"),
        "peak_concentration_mid": float(out["peak_concentration"]),
        "peak_y_over_Hw_mid": float(out["peak_y_over_Hw_mid"]),
        "turnover_small_s": float(out["turnover_small_s"]),
        "turnover_large_s": float(out["turnover_large_s"]),
        "concentration_min": float(out["concentration_min"]),
    }
    if with_scipy:
        c_sp, n_sp = scipy_newton(m, opts, float(sol.residual_norm) * 10 + 1e-14)
        t = time.perf_counter()
        c_sp, n_sp = scipy_newton(m, opts, float(sol.residual_norm) * 10 + 1e-14)
        row["scipy_splu_s"] = round(time.perf_counter() - t, 4)
        row["scipy_splu_steps"] = n_sp
        row["scipy_vs_drumjax_max_abs_diff"] = float(
            np.abs(c_sp - np.asarray(sol.concentration)).max()
        )
        row["drumjax_speedup_vs_scipy"] = round(row["scipy_splu_s"] / fwd, 2)
    return row


def richardson(c1, c2, c3):
    d1, d2 = c2 - c1, c3 - c2
    if d1 == 0 or d2 == 0 or d1 / d2 <= 0:
        return None, None
    p = math.log2(d1 / d2)
    return p, c3 + d2 / (2**p - 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--levels", type=int, default=4, help="grids: d/2^(levels-3), ..., d/2, d, 2d, 4d"
    )
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--closures", default=",".join(CLOSURES))
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument(
        "--out", default=str(ROOT / "benchmarks" / "results" / "bench_segregation.json")
    )
    args = ap.parse_args()
    d = DEFAULT_OPTIONS

    # The default refined twice and coarsened by 2 per further level: (..., d/2, d, 2d, 4d).
    def scaled(f):
        return d.replace(
            nx=int(d.nx * f), n_active=int(d.n_active * f), n_passive=int(d.n_passive * f)
        )

    levels = [scaled(2.0 ** (k - args.levels + 3)) for k in range(args.levels)]
    rows, conv = [], {}
    for case in args.cases.split(","):
        for closures in args.closures.split(","):
            base = load_case(CASES[case], closures)
            p0 = jnp.array(
                [
                    1.0,
                    1.0,
                    0.8,
                    float(base.geometry.fill),
                    float(base.flow.omega),
                    float(base.material.fines_fraction),
                ]
            )
            peaks = []
            for n, opts in enumerate(levels):
                print(f"{case} {closures} {opts.label} ...", file=sys.stderr, flush=True)
                # The reference level is too large for SuperLU to be worth the wait.
                scipy_here = not args.no_scipy and n < len(levels) - 1
                row = {"case": case, "closures": closures, **bench(base, p0, opts, scipy_here)}
                rows.append(row)
                peaks.append(row["peak_concentration_mid"])
            order, ext = richardson(*peaks[-3:]) if len(peaks) >= 3 else (None, None)
            ref = rows[-1]
            conv[f"{case}/{closures}"] = {
                "reference_grid": ref["grid"],
                "reference": {k: ref[k] for k in QUANTITIES},
                "observed_order": order,
                "richardson_peak": ext,
            }
            for row in rows[-len(levels) :]:
                errs = {k: abs(row[k] - ref[k]) / abs(ref[k]) for k in QUANTITIES}
                row["accuracy"] = errs["peak_concentration_mid"]
                row["accuracy_all"] = errs
    paper = [r for r in rows if r["case"] == "paper_9p6rpm" and r["closures"] == CLOSURES[0]]
    # The cheapest grid, below the reference, with all four quantities within 1 %.
    ok = [r for r in paper[:-1] if max(r["accuracy_all"].values()) <= 0.01]
    ttp = {"drumjax": None, "scipy_splu": None}
    if ok:
        ttp = {"drumjax": ok[0]["forward_s"], "scipy_splu": ok[0].get("scipy_splu_s")}
    result = {
        "benchmark": "segregation",
        "device": str(jax.devices()[0]),
        "default_grid": d.label,
        "time_to_1pct_s": ttp,
        "results": rows,
        "convergence": conv,
    }
    emit(result, args.out)


if __name__ == "__main__":
    main()
