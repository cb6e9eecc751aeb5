"""Command-line interface: ``drumjax predict|analyse CONFIG.toml --out DIR``, ``drumjax locate``.

Input errors print one line to stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def _fit_options(params_path):
    """The segregation options a params.json records, or None (older files)."""
    import json

    from .segregation import SegregationOptions

    try:
        rec = json.loads(Path(params_path).read_text())
    except (OSError, json.JSONDecodeError):
        return None  # apply_params has already reported an unreadable file
    d = rec.get("segregation_options") if isinstance(rec, dict) else None
    if d is None:
        return None
    try:
        return SegregationOptions.from_dict(d)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{params_path}: segregation_options {d!r}: {exc}") from None


def _predict(args) -> int:
    import numpy as np
    import pandas as pd

    from ._io import atomic_output_dir, write_json
    from .config import load_model
    from .model import forward_summary
    from .plots import plot_bed, plt

    model, cfg = load_model(args.config)
    applied = None
    if args.params:
        from .fitting import apply_params

        model, applied = apply_params(model, args.params, args.condition)
    elif args.condition:
        raise ValueError("--condition needs --params")
    flow, geo = model.flow, model.geometry
    summary = {k: float(v) for k, v in forward_summary(model).items()}
    bad = [k for k, v in summary.items() if not np.isfinite(v)]
    if bad:
        raise RuntimeError(f"model produced non-finite outputs for {', '.join(bad)}")
    s = np.linspace(0.0, 1.0, 41)
    x = s * 2.0 * summary["half_chord_m"]
    prof = pd.DataFrame(
        {
            "x_over_2L": s,
            "x_m": x,
            "delta_m": np.asarray(flow.delta(x)),
            "alpha_m": np.asarray(flow.alpha(x)),
            "Lambda": np.asarray(flow.Lambda_at(x)),
            "bed_depth_m": np.asarray(geo.bed_depth(x)),
            "surface_velocity_m_s": np.asarray(flow.surface_velocity_at(x)),
        }
    )
    summary["delta_m"] = {"x_over_2L": s[::5].tolist(), "value": prof["delta_m"][::5].tolist()}
    seg_cfg = cfg["segregation"]
    conc = None
    if seg_cfg["solve"]:
        from .config import segregation_options
        from .segregation import solve_steady, steady_outputs

        options = segregation_options(cfg, str(args.config))
        if args.params:
            fitted = _fit_options(args.params)
            if fitted is not None and fitted != options:
                used = fitted if args.segregation_options == "fit" else options
                print(
                    f"note: the fit used segregation options {fitted.label} "
                    f"({fitted.to_dict()}); the config gives {options.label}; solving on "
                    f"{used.label} (--segregation-options {args.segregation_options})"
                )
                options = used
        print(f"solving the steady segregation balance on {options.label} ...", flush=True)
        sol = solve_steady(model, options)
        seg = {k: float(v) for k, v in steady_outputs(sol, model).items()}
        seg["solver_iterations"] = int(seg["solver_iterations"])
        summary.update(seg)
        summary["segregation_options"] = options.to_dict()
        g = sol.grid
        eta = np.asarray(g.yc / geo.bed_depth(g.xc))
        conc = pd.DataFrame(
            {
                "column": np.repeat(np.arange(g.xc.shape[0]), g.xc.shape[1]),
                "row": np.tile(np.arange(g.xc.shape[1]), g.xc.shape[0]),
                "x_m": np.asarray(g.xc).ravel(),
                "y_m": np.asarray(g.yc).ravel(),
                "x_over_2L": np.asarray(g.xc).ravel() / (2.0 * summary["half_chord_m"]),
                "y_over_Hw": eta.ravel(),
                "area_m2": np.asarray(g.area).ravel(),
                "active": np.tile(np.arange(g.xc.shape[1]) < g.n_active, g.xc.shape[0]),
                "concentration": np.asarray(sol.concentration).ravel(),
            }
        )
    summary["config"] = cfg
    if applied is not None:
        summary["params_from"] = {"file": str(args.params), "applied": applied}
    sense = 1 if cfg["drum"]["sense"] == "ccw" else -1
    title = f"{Path(args.config).stem}: {cfg['drum']['rpm']:g} rpm, fill {geo.fill:.2f}"
    written = ["summary.json", "flow_profiles.csv", "bed.png"]
    with atomic_output_dir(args.out) as tmp:
        write_json(tmp / "summary.json", summary)
        prof.to_csv(tmp / "flow_profiles.csv", index=False)
        ax = plot_bed(model, sense=sense)
        ax.set_title(title)
        ax.figure.savefig(tmp / "bed.png", dpi=150)
        plt.close(ax.figure)
        if conc is not None:
            from .plots import plot_concentration_map

            conc.to_csv(tmp / "concentration.csv", index=False)
            ax = plot_concentration_map(sol, model)
            ax.set_title(title)
            ax.figure.savefig(tmp / "concentration.png", dpi=150)
            plt.close(ax.figure)
            written += ["concentration.csv", "concentration.png"]
    print(f"wrote {args.out}/: {', '.join(written)}")
    keys = ["half_chord_m", "h_m", "froude", "delta_mid_m", "turnover_mono_s"]
    if conc is not None:
        keys += ["peak_concentration", "peak_y_over_Hw_mid", "turnover_small_s"]
        keys += ["turnover_large_s", "mass_error"]
    for key in keys:
        print(f"  {key} = {summary[key]:.6g}")
    return 0


def _analyse(args) -> int:
    from ._io import atomic_output_dir
    from .analysis.pipeline import run_config, write_outputs

    result, cfg = run_config(args.config)
    with atomic_output_dir(args.out) as tmp:
        written = write_outputs(result, cfg, tmp)
    s = result.summary
    print(f"wrote {args.out}/: {', '.join(written)}")
    print(f"  omega = {s['omega_rad_s']:.4f} rad/s ({s['rpm_measured']:.3f} rpm, {s['sense']})")
    print(f"  repose angle = {s['repose_angle_deg']:.2f} deg, fill = {s['fill']:.3f}")
    for name, d in s["Dz_m2_s"].items():
        print(f"  D_z ({name}) = {d['value']:.3g} +- {d['err']:.2g} m^2/s")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    return 0


def _locate(args) -> int:
    import numpy as np
    import pandas as pd

    from . import locate as lc
    from ._io import atomic_output_dir, write_json

    if args.format == "adac":
        lors = lc.read_adac(args.lors, args.separation)
    else:
        lors = lc.read_lors(args.lors, args.time_unit, args.length_unit)
    pts = lc.locate_tracers(
        lors, args.tracers, args.sample_size, args.overlap, args.fopt, args.removal_radius_mm * 1e-3
    )
    if pts.shape[0] == 0:
        raise ValueError(
            f"{args.lors}: fewer LoRs ({lors.shape[0]}) than one sample ({args.sample_size})"
        )
    med = float(np.median(pts[:, 4]))
    max_err = args.max_error_factor * med
    ids = lc.link_trajectories(pts, args.max_speed, args.max_gap, max_err)
    keep = ids >= 0
    # Renumber tracks by size, dropping fragments shorter than --min-points.
    uniq, counts = np.unique(ids[keep], return_counts=True)
    order = [u for _, u in sorted(zip(counts, uniq, strict=True), reverse=True)]
    new = {u: k for k, u in enumerate([u for u in order if np.sum(ids == u) >= args.min_points])}
    tid = np.array([new.get(i, -1) for i in ids])
    m = tid >= 0
    traj = pd.DataFrame(
        {
            "t_s": pts[m, 0],
            "x_m": pts[m, 1],
            "y_m": pts[m, 2],
            "z_m": pts[m, 3],
            "error_m": pts[m, 4],
            "tracer_id": tid[m],
        }
    )
    traj = traj.sort_values(["tracer_id", "t_s"], kind="stable")
    tracks = {}
    for k in sorted(new.values()):
        sel = traj.tracer_id == k
        tracks[str(k)] = {
            "points": int(sel.sum()),
            "t_start_s": float(traj.t_s[sel].min()),
            "t_end_s": float(traj.t_s[sel].max()),
            "median_error_m": float(traj.error_m[sel].median()),
        }
    summary = {
        "lors": int(lors.shape[0]),
        "duration_s": float(lors[-1, 0] - lors[0, 0]),
        "sample_size": args.sample_size,
        "overlap": args.overlap,
        "fopt": args.fopt
        if args.fopt is not None
        else (lc.DEFAULT_FOPT if args.tracers == 1 else 0.6 / args.tracers),
        "tracers_per_sample": args.tracers,
        "located": int(pts.shape[0]),
        "kept": int(m.sum()),
        "median_error_m": med,
        "max_error_m": max_err,
        "trajectories": tracks,
    }
    with atomic_output_dir(args.out) as tmp:
        traj.to_csv(tmp / "trajectories.csv", index=False)
        write_json(tmp / "summary.json", summary)
    print(f"wrote {args.out}/: trajectories.csv, summary.json")
    print(
        f"  {summary['lors']} LoRs -> {summary['located']} locations, {summary['kept']} in "
        f"{len(tracks)} trajectories; median error {1e3 * med:.2f} mm"
    )
    return 0


def _fit(args) -> int:
    import time

    from ._io import atomic_output_dir
    from .fitting import run_fit_config, write_fit_outputs

    out = Path(args.out)
    if out.exists() and not args.force and any(out.iterdir()):
        raise FileExistsError(f"{out}: folder exists and is not empty (use --force)")
    t0 = time.perf_counter()
    res, problem, cfg, hashes, prof = run_fit_config(
        args.config, progress=False if args.quiet else None
    )
    with atomic_output_dir(out, force=args.force) as tmp:
        written, record = write_fit_outputs(tmp, res, problem, cfg, hashes, args.config, prof)
    print(f"wrote {out}/: {', '.join(written)}")
    for n in res.names:
        print(f"  {n} = {res.values[n]:.5g} +- {res.stderr[n]:.2g}")
    print(
        f"  reduced chi2 = {res.reduced_chi2:.3g} (chi2 {res.chi2:.4g}, dof {res.dof}); "
        f"{res.optimizer}: {res.steps} steps, {res.evaluations} model evaluations; "
        f"{res.stop_reason}; {time.perf_counter() - t0:.1f} s"
    )
    for w in res.warnings:
        print(f"  warning: {w}")
    if not res.converged:
        print("  warning: the fit did not converge ([fit] max_steps, rtol, atol)")
    return 0


def _sensitivity(args) -> int:
    import numpy as np
    import pandas as pd

    from . import sensitivity as sn
    from ._io import atomic_output_dir, write_json
    from .config import ConfigError, load_model
    from .plots import plot_tornado, plot_turnover_ratio_sweep, plt
    from .turnover import turnover_ratio_eq22a

    model, cfg = load_model(args.config)
    sc = cfg["sensitivity"]
    where = f"{args.config}: [sensitivity]"
    from .config import segregation_options

    options = segregation_options(cfg, str(args.config))
    knots = tuple(sc["lambda_knots"])
    x = sn.base_inputs(model, knots)
    names = sc["inputs"] or list(x)
    bad = [n for n in names if n not in x]
    if bad:
        raise ConfigError(f"{where} inputs entry {bad[0]!r}: must be one of {', '.join(x)}")
    s = sn.sensitivities(model, names, knots, options)
    rows = pd.DataFrame(s["elasticity"].T, index=list(names), columns=list(s["outputs"]))
    rows.insert(0, "value_si", s["values"])
    rows.index.name = "input"
    rpm0 = cfg["drum"]["rpm"]
    rpms = sc["sweep_rpm"] or [0.5 * rpm0, rpm0, 1.5 * rpm0]
    cf = np.asarray(sc["sweep_fines_fraction"], float)
    if np.any((cf <= 0) | (cf >= 1)):
        raise ConfigError(f"{where} sweep_fines_fraction = {cf.tolist()}: values in (0, 1)")
    R, C = np.meshgrid(np.asarray(rpms, float), cf, indexing="ij")
    sw = sn.sweep(
        model,
        {"rpm": R.ravel(), "fines_fraction": C.ravel()},
        knots,
        options,
        gradients=False,
        inputs=x,
    )
    y = sw["y"]
    o = list(sn.OUTPUTS)
    ratio = y[:, o.index("turnover_ratio")].reshape(R.shape)
    peak = y[:, o.index("peak_concentration")].reshape(R.shape)
    r22a = np.asarray(turnover_ratio_eq22a(C, peak))
    sweep_df = pd.DataFrame({"rpm": R.ravel(), "fines_fraction": C.ravel()})
    for k in o:
        sweep_df[k] = y[:, o.index(k)]
    sweep_df["turnover_ratio_eq22a"] = r22a.ravel()
    spread = {
        f"{r:g}": float((ratio[i].max() - ratio[i].min()) / ratio[i].mean())
        for i, r in enumerate(rpms)
    }
    summary = {
        "outputs": dict(zip(s["outputs"], s["y"].tolist(), strict=True)),
        "inputs": dict(zip(names, s["values"].tolist(), strict=True)),
        "turnover_ratio_relative_spread_over_fines_fraction": spread,
        "segregation_options": options.to_dict(),
        "config": cfg,
    }
    with atomic_output_dir(args.out, force=args.force) as tmp:
        rows.to_csv(tmp / "elasticities.csv")
        md = ["| input | value (SI) | " + " | ".join(o) + " |", "|---|---|" + "---|" * len(o)]
        for n, r in rows.iterrows():
            md.append(
                f"| {n} | {r['value_si']:.4g} | " + " | ".join(f"{r[k]:+.3f}" for k in o) + " |"
            )
        (tmp / "elasticities.md").write_text(
            "Elasticities d ln(output) / d ln(input) at the configured point.\n\n"
            + "\n".join(md)
            + "\n"
        )
        sweep_df.to_csv(tmp / "sweep.csv", index=False)
        write_json(tmp / "summary.json", summary)
        fig = plot_tornado(list(names), s["elasticity"], s["outputs"])
        fig.savefig(tmp / "tornado.png", dpi=130)
        plt.close(fig)
        fig = plot_turnover_ratio_sweep(cf, rpms, ratio, r22a)
        fig.savefig(tmp / "turnover_ratio_sweep.png", dpi=130)
        plt.close(fig)
    print(
        f"wrote {args.out}/: elasticities.csv, elasticities.md, sweep.csv, summary.json, "
        "tornado.png, turnover_ratio_sweep.png"
    )
    for r, v in spread.items():
        print(
            f"  {r} rpm: turnover ratio varies by {100 * v:.1f} % over C_f0 = "
            f"{cf.min():g}-{cf.max():g}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drumjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("predict", help="run the forward model of one drum condition")
    p.add_argument("config", help="TOML config of the drum condition")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--params", help="params.json of a fit: apply its fitted values")
    p.add_argument("--condition", help="which fitted condition's u_s, Λ and fill to apply")
    p.add_argument(
        "--segregation-options",
        choices=("fit", "config"),
        default="fit",
        help="with --params: solve on the fit's grid and scheme (default) or on the config's",
    )
    p.set_defaults(func=_predict)
    p = sub.add_parser("analyse", help="turn PEPT trajectories into bed-frame fields and profiles")
    p.add_argument("config", help="TOML analysis config")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_analyse)
    p = sub.add_parser("locate", help="locate tracers from PEPT lines of response")
    p.add_argument("lors", help="LoR file: ADAC 't x1 y1 x2 y2' (ms, mm) or 't x1 y1 z1 x2 y2 z2'")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--format", choices=("adac", "3d"), default="adac")
    p.add_argument("--separation", type=float, help="ADAC screen separation (mm); else header")
    p.add_argument("--time-unit", choices=("s", "ms"), default="ms", help="for --format 3d")
    p.add_argument("--length-unit", choices=("m", "mm"), default="mm", help="for --format 3d")
    p.add_argument("--sample-size", type=int, default=250, help="LoRs per location (250)")
    p.add_argument("--overlap", type=int, default=0, help="LoRs shared by successive samples")
    p.add_argument("--fopt", type=float, help="fraction of LoRs kept (0.5; 0.6/tracers)")
    p.add_argument("--tracers", type=int, default=1, help="tracers located per sample")
    p.add_argument(
        "--removal-radius-mm",
        type=float,
        default=10.0,
        help="LoRs this close to a located tracer are removed before the next",
    )
    p.add_argument("--max-speed", type=float, default=2.0, help="linking speed limit (m/s)")
    p.add_argument("--max-gap", type=float, default=0.1, help="linking time gap (s)")
    p.add_argument(
        "--max-error-factor",
        type=float,
        default=2.0,
        help="drop locations with error above this times the median",
    )
    p.add_argument("--min-points", type=int, default=10, help="shortest trajectory kept")
    p.set_defaults(func=_locate)
    p = sub.add_parser("fit", help="fit the model to measured profiles (one or more conditions)")
    p.add_argument("config", help="TOML: the drum sections of predict plus [fit]")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no per-step progress on stderr")
    p.set_defaults(func=_fit)
    p = sub.add_parser("sensitivity", help="elasticities of the outputs and a C_f0 x rpm sweep")
    p.add_argument("config", help="TOML config of the drum condition (predict sections)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    p.set_defaults(func=_sensitivity)
    return parser


def main(argv=None) -> int:
    from .analysis.trajectories import TrajectoryError
    from .config import ConfigError
    from .locate import LoRError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (
        ConfigError,
        TrajectoryError,
        LoRError,
        FileExistsError,
        RuntimeError,
        ValueError,
    ) as exc:
        print(f"drumjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
