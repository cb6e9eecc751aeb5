"""End-to-end coverage of validate's predictive bands with no inverse crime: tracers simulated
from a truth richer than the fitted model, run through `drumjax analyse`, the fit and the
prediction of a left-out condition, over many seeds.

    python scripts/synthetic_coverage.py [--seeds 20] [--json out/synthetic_coverage.json]

The truth, per seed, is three conditions of the paper's drum (R = 120 mm, 26 % fill) at 6, 9.6
and 13 rpm with repose angles 25°, 27° and 29°. Its flowing layer has the μ(I) rheology of the
fit (μ_s 0.38, μ_2 0.80, β 1/2) but differs from any model the fit can make in three ways:
- a creeping bed (ε = 0.15, λ = 0.25: under δ the bed lags rigid rotation by up to 15 %),
  which the fitted rigid bed cannot represent;
- u_s(x) is the rheology's times 1 + 0.15 sin(2π x/2L), a skew the law cannot make;
- Λ(x) = 0.70, 0.80, 0.86, 0.82, 0.72 at x/2L = 0.1-0.9 on a cubic spline, the fitted knots'
  places but a shape the fit must find.
The "measurement" is what a lab has: N tracers followed for T seconds (finite visits), with
diffusion across streamlines (Eq. 8's D), drop-outs, and heavy-tailed location noise
(Student t with 3 degrees of freedom, scaled to 1 mm sd, stated as 1 mm). Each condition is
analysed as `drumjax analyse` would (frame, rpm, fill and ξ measured, bootstrap errors), and
the fit is `drumjax validate`'s leave-one-out over the three: fitted to velocity, u_s and δ
with the μ(I) law, a discrepancy per kind by maximum likelihood and priors on μ_s and μ_2 that
are not the truth (0.40 ± 0.05, 0.75 ± 0.10), and as input errors the analysis' own RMS
errors of rpm, fill and ξ on other seeds (:data:`INPUT_SD`), ω read over the wall band's
middle (:data:`OMEGA_BAND`). The tracers carry no diameter
(the analysis infers it from the wall gap) and 200 tracers are followed for 20 s per
condition, 2-4 revolutions.

Coverage is pooled over seeds and folds per kind. Rows of one fold share its fit's errors, so
the pooled binomial interval is too narrow; the interval given is over seeds (each seed's
fraction, their mean ± 1.96 standard errors), beside the pooled Wilson interval.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAPER_TOML = ROOT / "data" / "examples" / "ding2002_9p6rpm.toml"

#: (name, rpm, repose angle in degrees) of the three simulated conditions.
CONDITIONS = (("rpm6", 6.0, 25.0), ("rpm9p6", 9.6, 27.0), ("rpm13", 13.0, 29.0))
LAMBDA_KNOTS = (0.1, 0.3, 0.5, 0.7, 0.9)
LAMBDA_TRUE = (0.70, 0.80, 0.86, 0.82, 0.72)
MU_S, MU_2, BETA = 0.38, 0.80, 0.5
CREEP = (0.15, 0.25)
SKEW = 0.15
NOISE_M = 1e-3
KINDS = ("velocity", "surface", "delta")

FIT_TOML = """\
[drum]
radius_m = 0.12
fill = 0.26
rpm = 9.6
repose_angle_deg = 27.0
sense = "ccw"
rpm_sd = {rpm_sd}
fill_sd = {fill_sd}
repose_angle_sd_deg = {xi_sd}

[material]
d_small_m = 1.5e-3
d_large_m = 3.0e-3
fines_fraction = 0.20
particle_density_kg_m3 = 2900.0
restitution = 0.9
friction = 0.15

[flow]
profile = "surface_velocity"
Lambda = 0.8

[fit]
use = ["velocity", "surface", "delta"]
error_model = "{error_model}"
lambda_knots = [0.1, 0.3, 0.5, 0.7, 0.9]
share_lambda = true
surface_velocity = "mu_i"
{free}

[fit.priors]
friction_static = [0.40, 0.05]
friction_dynamic = [0.75, 0.10]
"""


def truth_model(rpm: float, xi_deg: float):
    """The truth's DrumModel at ``rpm`` and repose angle ``xi_deg``: the μ(I) layer's u_s
    skewed by 1 + SKEW sin(2π s), Λ(s) on LAMBDA_TRUE, and a creeping bed."""
    import equinox as eqx
    import jax.numpy as jnp

    import drumjax as dj
    from drumjax.flow import check_flow, make_flow
    from drumjax.geometry import rpm_to_omega
    from drumjax.rheology import FrictionLaw, LayerRheology, mixture_diameter

    base = dj.load_model(PAPER_TOML)[0]
    geo, mat = base.geometry, base.material
    xi = math.radians(xi_deg)
    omega = rpm_to_omega(rpm)
    lam = (LAMBDA_KNOTS, LAMBDA_TRUE)
    d = mixture_diameter(mat.d_small, mat.d_large, mat.fines_fraction)
    law = LayerRheology.with_friction(FrictionLaw(MU_S, MU_2), BETA, d, xi)
    flow = make_flow(geo, omega, lam, law, True)
    if law.anchored:
        flow = eqx.tree_at(lambda f: f.surface_velocity, flow, law.local(flow))
    s = np.linspace(0.0, 1.0, 21)
    L2 = 2.0 * float(geo.half_chord)
    us = np.asarray(flow.surface_velocity_at(jnp.asarray(L2 * s))) * (
        1.0 + SKEW * np.sin(2.0 * np.pi * s)
    )
    truth = make_flow(geo, omega, lam, (s, us), True, CREEP)
    check_flow(truth)
    return eqx.tree_at(
        lambda m: (m.flow, m.repose_angle), base, (truth, jnp.asarray(xi, dtype=float))
    )


def heavy_tailed(tr, noise: float, seed):
    """``tr`` with Student-t (3 degrees of freedom) location noise of sd ``noise`` (m), stated
    as ``noise`` in its error column."""
    from drumjax.pept.trajectories import Trajectories

    rng = np.random.default_rng(seed)
    pos = tr.pos + noise * rng.standard_t(3, tr.pos.shape) / math.sqrt(3.0)
    return Trajectories(tr.t, pos, tr.tracer, tr.diameter, np.full(len(tr), noise), tr.sources)


def simulate(model, seed, n_tracers, duration_s):
    """Lab-frame tracers of ``model`` (one species, no percolation) with drop-outs and heavy
    tails."""
    from drumjax.pept import synthetic as synth

    p = synth.uniform_bed_points(model, n_tracers, seed=seed)
    t, x, y, z = synth.simulate_bed(
        model, p[:, 0], p[:, 1], duration_s, 2e-3, seed=seed, percolate=False, save_every=5
    )
    tr = synth.to_lab(model, t, x, y, z, sense=1)
    tr = synth.add_pept_effects(tr, dropout_rate=0.5, dropout_mean=0.05, seed=seed)
    return heavy_tailed(tr, NOISE_M, (seed, 7))


def analysis_config(rpm: float, replicates: int, omega_band: str = "middle"):
    """The `drumjax analyse` config of a simulated condition (its rpm as the lab states it;
    the frame, fill and ξ measured)."""
    from drumjax.pept.pipeline import config_from_dict

    return config_from_dict(
        {"radius_m": 0.12, "rpm": rpm, "axis": "y", "vertical": "z", "omega_band": omega_band},
        None,
        {"species": "large"},
        {
            "profile_positions": [0.2, 0.35, 0.5, 0.65, 0.8],
            "profile_dy_m": 0.003,
            "min_visits": 5,
            "bootstrap_replicates": replicates,
            "bootstrap_seed": 0,
        },
    )


#: The input errors the fit is given (rpm, fill, ξ in degrees): the analysis' RMS errors of the
#: measured rpm, fill and ξ against the truth on seeds 100-104 of these simulations (not the
#: seeds scored), with ω from the wall band's middle, which a lab would take from such a
#: calibration of its analysis. (Over the whole band they are 0.19 rpm, 0.0011 and 0.033°;
#: before the frame took a noisy record's centre from the bed's rotation, 0.35 rpm, 0.0124
#: and 0.034°.)
INPUT_SD = (0.030, 0.0011, 0.033)

#: Where the analyses read ω: the middle of the wall band, which location noise leaves alone.
OMEGA_BAND = "middle"


def one_seed(
    seed: int,
    folder: Path,
    n_tracers=200,
    duration_s=20.0,
    replicates=40,
    error_model="discrepancy",
    input_sd=INPUT_SD,
    fit_creep=False,
    omega_band=OMEGA_BAND,
    say=None,
):
    """Simulate, analyse and cross-validate one seed's three conditions; returns its folds'
    held-out rows (kind, z, sd parts) and the wall times."""
    from drumjax.fitting.validate import run_validate
    from drumjax.pept.outputs import write_outputs
    from drumjax.pept.pipeline import analyse

    t0 = time.perf_counter()
    text = FIT_TOML.format(
        error_model=error_model,
        rpm_sd=input_sd[0],
        fill_sd=input_sd[1],
        xi_sd=input_sd[2],
        free='free = ["Lambda", "u_s", "creep"]' if fit_creep else "",
    )
    measured = []
    for k, (name, rpm, xi) in enumerate(CONDITIONS):
        model = truth_model(rpm, xi)
        tr = simulate(model, 1000 * seed + k, n_tracers, duration_s)
        cfg = analysis_config(rpm, replicates, omega_band)
        res = analyse(tr, cfg)
        sm = res.summary
        measured.append(
            {
                "rpm_error": sm["rpm_measured"] - rpm,
                "fill_error": sm["fill"] - float(model.geometry.fill),
                "repose_angle_error_deg": sm["repose_angle_deg"] - xi,
            }
        )
        out = folder / name
        out.mkdir(parents=True, exist_ok=True)
        write_outputs(res, cfg, out)
        text += f'\n[[fit.condition]]\nname = "{name}"\nanalysis = "{name}"\n'
    t1 = time.perf_counter()
    config = folder / "fit.toml"
    config.write_text(text)
    val = run_validate(config, progress=None)
    for f in val["folds"]:
        r = f["rows"]
        err = np.abs(np.asarray(r["predicted"]) - np.asarray(r["observed"]))
        # |error| over each interval's half-width, as "z" whose 1 and 2 are the claims.
        r["interval_68"] = err / np.asarray(r["half_width_68_extrapolating"])
        r["interval_95"] = 2.0 * err / np.asarray(r["half_width_95_extrapolating"])
    rows = {
        k: np.concatenate([np.asarray(f["rows"][k]) for f in val["folds"]])
        for k in (
            "kind",
            "z",
            "z_extrapolating",
            "z_without_shared",
            "interval_68",
            "interval_95",
            "sd_shared",
            "sigma",
            "tau",
            "sd_param",
            "sd_inputs",
            "sd_predictive",
        )
    }
    if say:
        say(
            f"seed {seed}: simulated and analysed in {t1 - t0:.0f} s, cross-validated in "
            f"{time.perf_counter() - t1:.0f} s"
        )
    return {
        "seed": seed,
        "rows": rows,
        "tau": [f["fit"]["tau"] for f in val["folds"]],
        "measured_input_errors": measured,
        "converged": [f["fit"]["converged"] for f in val["folds"]],
        "analyse_s": t1 - t0,
        "validate_s": time.perf_counter() - t1,
    }


def summarise(seeds: list[dict], z_key: str = "z", intervals=None) -> dict:
    """Per kind: pooled n, within 1 and 2 sd with the pooled Wilson interval, and over seeds
    the mean fraction with its 95 % interval (1.96 standard errors of the seeds' fractions);
    the mean z, and whether each nominal rate falls inside the seed interval. With
    ``intervals`` (two row keys, scaled so that 1 and 2 are the 68.27 % and 95.45 % intervals'
    edges), "within" counts those instead of |z|."""
    from drumjax.fitting.validate import NOMINAL, wilson_interval

    def of(key, s, kind):
        return np.asarray(s["rows"][key])[np.asarray(s["rows"]["kind"]) == kind]

    out = {}
    for kind in KINDS:
        per = [of(z_key, s, kind) for s in seeds]
        z = np.concatenate(per)
        row = {"n": int(z.size), "seeds": len(per), "mean_z": float(np.mean(z))}
        for i, (key, w) in enumerate((("within_1sd", 1.0), ("within_2sd", 2.0))):
            if intervals is not None:
                per_w = [of(intervals[i], s, kind) for s in seeds]
            else:
                per_w = per
            frac = np.array([np.mean(np.abs(p) <= w) for p in per_w if p.size])
            hits = int(np.sum(np.abs(np.concatenate(per_w)) <= w))
            se = float(np.std(frac, ddof=1) / np.sqrt(frac.size)) if frac.size > 1 else math.nan
            lo, hi = float(frac.mean() - 1.96 * se), float(frac.mean() + 1.96 * se)
            row[key] = hits / z.size
            row[f"{key}_pooled_ci95"] = list(wilson_interval(hits, int(z.size)))
            row[f"{key}_seed_mean"] = float(frac.mean())
            row[f"{key}_seed_ci95"] = [lo, hi]
            row[f"{key}_covers"] = bool(lo <= NOMINAL[key] <= hi)
        zs = np.array([np.mean(p) for p in per if p.size])
        row["mean_z_seed_ci95"] = [
            float(zs.mean() - 1.96 * zs.std(ddof=1) / np.sqrt(zs.size)),
            float(zs.mean() + 1.96 * zs.std(ddof=1) / np.sqrt(zs.size)),
        ]
        out[kind] = row
    return out


def run(n_seeds=20, first_seed=0, say=print, **kw) -> dict:
    """The coverage of ``n_seeds`` seeds (see the module docstring)."""
    import jax

    from drumjax.fitting.optimise import FitError

    t0 = time.perf_counter()
    seeds, failed = [], []
    with tempfile.TemporaryDirectory(prefix="drumjax_coverage_") as tmp:
        for s in range(first_seed, first_seed + n_seeds):
            if say:
                say(f"seed {s}: simulating, analysing and cross-validating 3 conditions ...")
            try:
                seeds.append(one_seed(s, Path(tmp) / f"seed{s}", say=say, **kw))
            except FitError as exc:
                # A fold whose fit fails is a finding, not a reason to lose the other seeds.
                failed.append({"seed": s, "error": str(exc)})
                if say:
                    say(f"seed {s}: a fold's fit failed: {exc}")
            # Each seed's tables have their own shapes, so its fits compile their own
            # programs: dropped, or a process of many seeds runs out of mapped memory.
            jax.clear_caches()
    return {
        "truth": {
            "conditions": [{"name": n, "rpm": r, "repose_angle_deg": x} for n, r, x in CONDITIONS],
            "Lambda": dict(zip(map(str, LAMBDA_KNOTS), LAMBDA_TRUE, strict=True)),
            "friction_static": MU_S,
            "friction_dynamic": MU_2,
            "rheology_exponent": BETA,
            "creep_slip_depth_fraction": list(CREEP),
            "surface_skew": SKEW,
            "location_noise": f"Student t, 3 dof, sd {NOISE_M} m",
        },
        "settings": kw,
        "coverage": summarise(seeds),
        "coverage_extrapolating": summarise(seeds, "z_extrapolating"),
        "coverage_without_shared": summarise(seeds, "z_without_shared"),
        "coverage_intervals": summarise(seeds, "z_extrapolating", ("interval_68", "interval_95")),
        "sd_parts_median": {
            kind: {
                part: float(
                    np.median(
                        np.concatenate(
                            [
                                np.asarray(s["rows"][part])[np.asarray(s["rows"]["kind"]) == kind]
                                for s in seeds
                            ]
                        )
                    )
                )
                for part in ("sigma", "tau", "sd_param", "sd_inputs", "sd_shared", "sd_predictive")
            }
            for kind in KINDS
        },
        "fold_tau": [s["tau"] for s in seeds],
        "not_converged": sum(not c for s in seeds for c in s["converged"]),
        "failed_seeds": failed,
        "analysis_input_errors_rms": {
            k: float(
                np.sqrt(np.mean([m[k] ** 2 for s in seeds for m in s["measured_input_errors"]]))
            )
            for k in ("rpm_error", "fill_error", "repose_angle_error_deg")
        },
        "wall_s": time.perf_counter() - t0,
        "per_seed_s": [s["analyse_s"] + s["validate_s"] for s in seeds],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--json", default=str(ROOT / "benchmarks/results/synthetic_coverage.json"))
    ap.add_argument("--error-model", default="discrepancy", help="[fit] error_model")
    ap.add_argument(
        "--input-sd",
        type=float,
        nargs=3,
        default=INPUT_SD,
        metavar=("RPM", "FILL", "XI_DEG"),
        help="the input errors the fit is given (default the main job's)",
    )
    ap.add_argument(
        "--fit-creep", action="store_true", help="fit a shared creep (slip and depth) too"
    )
    ap.add_argument("--omega-band", default=OMEGA_BAND, help="[drum] omega_band of the analyses")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _emit import emit

    res = run(
        args.seeds,
        args.first_seed,
        say=lambda m: print(m, file=sys.stderr, flush=True),
        error_model=args.error_model,
        input_sd=tuple(args.input_sd),
        fit_creep=args.fit_creep,
        omega_band=args.omega_band,
    )
    emit(res, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
