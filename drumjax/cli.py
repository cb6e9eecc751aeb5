"""Command-line interface: ``drumjax predict|analyse CONFIG.toml --out DIR``.

Input errors print one line to stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def _predict(args) -> int:
    import numpy as np
    import pandas as pd

    from ._io import atomic_output_dir, write_json
    from .config import load_model
    from .model import forward_summary
    from .plots import plot_bed, plt

    model, cfg = load_model(args.config)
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
        from .segregation import solve_steady, steady_outputs

        grid_args = {k: seg_cfg[k] for k in ("nx", "n_active", "n_passive", "scheme")}
        sol = solve_steady(model, **grid_args)
        seg = {k: float(v) for k, v in steady_outputs(sol, model).items()}
        seg["solver_iterations"] = int(seg["solver_iterations"])
        summary.update(seg)
        summary["segregation_grid"] = grid_args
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drumjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("predict", help="run the forward model of one drum condition")
    p.add_argument("config", help="TOML config of the drum condition")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_predict)
    p = sub.add_parser("analyse", help="turn PEPT trajectories into bed-frame fields and profiles")
    p.add_argument("config", help="TOML analysis config")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_analyse)
    return parser


def main(argv=None) -> int:
    from .analysis.trajectories import TrajectoryError
    from .config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, TrajectoryError, FileExistsError, RuntimeError, ValueError) as exc:
        print(f"drumjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
