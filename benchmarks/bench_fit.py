"""Calibration benchmark: our Levenberg-Marquardt with implicit gradients against a
gradient-free baseline (scipy Nelder-Mead) on the same objective.

The problem is data/examples/synthetic_fit.toml: 8 parameters (5 Λ knots, u_m, k_D, k_p) fitted
to synthetic velocity, surface-velocity, depth and concentration profiles (the concentration
residuals need a steady segregation solve per evaluation). Both start from the same θ and use
the same jitted χ², compiled with the XLA options of the ``drumjax`` command
(``compile_cache.COMPILE_FLAGS``). ``wall_s`` includes compilation (a fresh process);
``wall_warm_s`` repeats the fit with the compiled code (for Nelder-Mead: without its first,
compiling evaluation). ``evaluations`` counts model runs (for LM, each comes with its Jacobian).
Prints one JSON object {"ours": ..., "baseline": ...} and saves it to
benchmarks/results/bench_fit.json. Usage: python benchmarks/bench_fit.py [--maxfev N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _emit import emit  # noqa: E402

from drumjax.compile_cache import use_compile_flags  # noqa: E402
from drumjax.fitting import fit, load_fit_problem  # noqa: E402

# As `drumjax fit` runs: its XLA options, set before JAX starts its backend.
use_compile_flags()

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--maxfev", type=int, default=4000)
    args = ap.parse_args()
    problem, cfg, _ = load_fit_problem(ROOT / "data" / "examples" / "synthetic_fit.toml")
    th0 = problem.par.theta0()
    fixed = problem.par.fixed_values()

    t = time.perf_counter()
    r = fit(problem, th0)
    cold = time.perf_counter() - t
    # The same fit again: the compiled LM loop is reused, so this is the run time alone.
    t = time.perf_counter()
    fit(problem, th0)
    warm = time.perf_counter() - t
    ours = {
        "method": "Levenberg-Marquardt (optimistix), implicit-function-theorem Jacobians",
        "evaluations": r.evaluations,
        "steps": r.steps,
        "wall_s": cold,
        "wall_warm_s": warm,
        "final_loss": r.chi2,
        "converged": r.converged,
    }

    from scipy.optimize import minimize

    chi2 = jax.jit(lambda th: jnp.sum(problem.residuals(th, fixed) ** 2))
    count = [0]

    def f(th):
        count[0] += 1
        return float(chi2(jnp.asarray(th)))

    t = time.perf_counter()
    f(th0)
    nm_compile = time.perf_counter() - t
    count[0] = 0
    t = time.perf_counter()
    nm = minimize(
        f,
        np.asarray(th0),
        method="Nelder-Mead",
        options={"maxfev": args.maxfev, "xatol": 1e-6, "fatol": 1e-6, "adaptive": True},
    )
    base = {
        "method": "scipy Nelder-Mead (adaptive), gradient-free",
        "evaluations": count[0],
        "wall_s": nm_compile + time.perf_counter() - t,
        "wall_warm_s": time.perf_counter() - t,
        "final_loss": float(nm.fun),
        "converged": bool(nm.success),
        "message": str(nm.message),
    }
    out = {
        "problem": "data/examples/synthetic_fit.toml (8 free parameters)",
        "ours": ours,
        "baseline": base,
        "evaluation_ratio": base["evaluations"] / ours["evaluations"],
        "wall_ratio": base["wall_s"] / ours["wall_s"],
        "wall_ratio_warm": base["wall_warm_s"] / ours["wall_warm_s"],
        "loss_gap_rel": (base["final_loss"] - ours["final_loss"]) / ours["final_loss"],
        "n_observations": problem.n_data,
    }
    emit(out, ROOT / "benchmarks" / "results" / "bench_fit.json")


if __name__ == "__main__":
    main()
