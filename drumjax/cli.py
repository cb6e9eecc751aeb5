"""Command line: ``drumjax predict|analyse|locate|fit|validate|bootstrap|sensitivity ... --out
DIR``.

Every verb follows one contract. An existing non-empty ``--out`` is refused unless ``--force``,
and then only the files drumjax wrote there are replaced. Results appear only when the run
succeeds. Bad input prints one line naming the file, key or value and exits with status 2; a
solve or fit that fails on valid input exits with 3; Ctrl-C exits with 130 and SIGTERM with 143,
leaving earlier results intact. Progress goes to stderr (``--quiet`` silences it), results to
stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

__all__ = ["main", "console_main"]

EXIT_INPUT = 2
EXIT_COMPUTATION = 3


class _Progress:
    """One-line progress messages on stderr, with the time since the verb started."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def _figures(args):
    from .plots import FigureOptions

    return FigureOptions(tuple(args.figure_format), args.dpi)


def _folder(args, verb, names):
    from .outdir import OutputFolder

    expanded = list(names)
    if hasattr(args, "figure_format"):
        figs = _figures(args)
        expanded = []
        for n in names:
            stem, _, ext = n.rpartition(".")
            expanded += figs.names(stem) if ext == "png" else [n]
    return OutputFolder(args.out, verb, force=args.force, names=expanded, quiet=args.quiet)


def _predict(args, say) -> int:
    from .predict import PREDICT_FILES, run_predict, write_prediction

    with _folder(args, "predict", PREDICT_FILES) as folder:
        pred = run_predict(
            args.config,
            args.params,
            args.condition,
            args.segregation_options,
            progress=say,
            extrapolation=args.extrapolation,
        )
        say("writing the results ...")
        written = write_prediction(pred, folder.staging, _figures(args))
    for note in pred.notes:
        print(f"note: {note}")
    print(f"wrote {args.out}/: {', '.join(written)}")
    s = pred.summary
    keys = ["half_chord_m", "h_m", "froude", "delta_mid_m", "turnover_mono_s"]
    if pred.solution is not None:
        keys += ["peak_concentration", "peak_y_over_Hw_mid", "turnover_small_s"]
        keys += ["turnover_large_s", "mass_error"]
    for key in keys:
        print(f"  {key} = {s[key]:.6g}")
    return 0


def _analyse(args, say) -> int:
    from .pept.outputs import OUTPUT_FILES, write_outputs
    from .pept.pipeline import run_config
    from .pept.settings import AnalysisConfig
    from .pept.vtk import VTK_FILE, lab_fields, write_image_data

    with _folder(args, "analyse", [*OUTPUT_FILES, VTK_FILE]) as folder:
        say(f"analysing the trajectories of {args.config} ...")
        result, cfg = run_config(args.config)
        say("writing tables and figures ...")
        written = write_outputs(result, cfg, folder.staging, _figures(args))
        if "vtk" in args.export:
            f = lab_fields(result, AnalysisConfig.of(cfg).species.fines_fraction)
            write_image_data(folder.staging / VTK_FILE, f["edges_m"], f["fields"])
            written.append(VTK_FILE)
    s = result.summary
    print(f"wrote {args.out}/: {', '.join(written)}")
    print(f"  omega = {s['omega_rad_s']:.4f} rad/s ({s['rpm_measured']:.3f} rpm, {s['sense']})")
    print(f"  repose angle = {s['repose_angle_deg']:.2f} deg, fill = {s['fill']:.3f}")
    for note in s["notes"]:
        print(f"  note: {note}")
    for name, d in s["Dz_m2_s"].items():
        print(f"  D_z ({name}) = {d['value']:.3g} +- {d['err']:.2g} m^2/s")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    return 0


def _batch(args, say) -> int:
    import pandas as pd

    from .outdir import write_manifest
    from .pept.batch import RUN_ERRORS, SUMMARY_COLUMNS, load_manifest, summary_row
    from .pept.outputs import write_outputs
    from .pept.settings import AnalysisConfig
    from .provenance import provenance, write_json

    runs = load_manifest(args.manifest)
    names = [r.name for r in runs]
    rows, failed = [], []
    with _folder(args, "batch", [*names, "runs.csv", "summary.json"]) as folder:
        for k, run in enumerate(runs):
            say(
                f"run {k + 1}/{len(runs)} ({run.name}): analysing "
                f"{sum(len(r.files) for r in AnalysisConfig.of(run.cfg).runs)} file(s) ..."
            )
            try:
                result = run.analyse()
            except RUN_ERRORS as exc:
                print(f"error: run {run.name!r}: {exc}", file=sys.stderr)
                rows.append(summary_row(run.name, None, exc))
                failed.append(exc)
                continue
            sub = folder.staging / run.name
            sub.mkdir()
            write_outputs(result, run.cfg, sub, _figures(args))
            write_manifest(sub, "analyse")
            rows.append(summary_row(run.name, result.summary))
        pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS)).to_csv(
            folder.staging / "runs.csv", index=False
        )
        write_json(
            folder.staging / "summary.json",
            {
                "runs": [
                    {"run": r["run"], "status": r["status"], "message": r["message"]} for r in rows
                ],
                "provenance": provenance(args.manifest, {}),
            },
        )
    print(f"wrote {args.out}/: runs.csv, summary.json and {len(runs) - len(failed)} run folder(s)")
    for r in rows:
        print(f"  {r['run']}: {r['status']}")
    if failed:
        from .errors import InputError

        return 2 if any(isinstance(e, InputError) for e in failed) else 3
    return 0


def _locate(args, say) -> int:
    from .pept.locate import LOCATE_FILES, LocateSettings, run_locate, write_pept_points
    from .provenance import write_json

    settings = LocateSettings(
        fmt=args.format,
        separation=args.separation,
        time_unit=args.time_unit,
        length_unit=args.length_unit,
        n_tracers=args.tracers,
        sample_size=args.sample_size,
        overlap=args.overlap,
        fopt=args.fopt,
        removal_radius=args.removal_radius_mm * 1e-3,
        max_speed=args.max_speed,
        max_gap=args.max_gap,
        max_error_factor=args.max_error_factor,
        min_points=args.min_points,
    )
    with _folder(args, "locate", LOCATE_FILES) as folder:
        traj, summary = run_locate(args.lors, settings, progress=say)
        traj.to_csv(folder.staging / "trajectories.csv", index=False)
        written = ["trajectories.csv", "summary.json"]
        if args.pept_output:
            write_pept_points(traj, folder.staging / "trajectories_pept.csv")
            written.append("trajectories_pept.csv")
        write_json(folder.staging / "summary.json", summary)
    print(f"wrote {args.out}/: {', '.join(written)}")
    print(
        f"  {summary['lors']} LoRs -> {summary['located']} locations, {summary['kept']} in "
        f"{len(summary['trajectories'])} trajectories; median error "
        f"{1e3 * summary['median_error_m']:.2f} mm"
    )
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    return 0


def _fit(args, say) -> int:
    from .fitting import FIT_FILES, run_fit_config, write_fit_outputs

    with _folder(args, "fit", FIT_FILES) as folder:
        say(f"fitting {args.config} (the first model evaluation compiles) ...")
        res, problem, cfg, hashes, prof = run_fit_config(
            args.config, progress=False if args.quiet else None
        )
        say("writing params.json, the report and figures ...")
        written, _ = write_fit_outputs(
            folder.staging,
            res,
            problem,
            cfg,
            hashes,
            args.config,
            profile=prof,
            figure_options=_figures(args),
        )
    print(f"wrote {args.out}/: {', '.join(written)}")
    for n in res.names:
        print(f"  {n} = {res.values[n]:.5g} +- {res.stderr[n]:.2g}")
    print(
        f"  reduced chi2 = {res.reduced_chi2:.3g} (chi2 {res.chi2:.4g}, dof {res.dof}); "
        f"{res.optimizer}: {res.steps} steps, {res.evaluations} model evaluations; "
        f"{res.stop_reason}; {time.perf_counter() - say.t0:.1f} s"
    )
    from .fitting.error_models import make_error_model

    if make_error_model(res.error_model).fits_discrepancy:
        taus = [
            f"{k} {t:.3g} +- {res.tau_stderr.get(k, 0.0):.2g}" for k, t in res.tau.items() if t > 0
        ]
        print("  model discrepancy tau (SI): " + (", ".join(taus) or "none needed"))
        if res.tau_at_bound:
            print(f"  at its bound tau = 0 (held there): {', '.join(res.tau_at_bound)}")
        for k, c in res.discrepancy_correlation.items():
            if c["rho"] is not None:
                print(
                    f"  {k} discrepancy correlation rho = {c['rho']:.3f} +- "
                    f"{c['rho_stderr']:.2g}: {c['n_effective']:.1f} effective of {c['n']} rows"
                )
    for w in res.warnings:
        print(f"  warning: {w}")
    if not res.converged:
        print("  warning: the fit did not converge ([fit] max_steps, rtol, atol)")
    return 0


def _validate(args, say) -> int:
    from .fitting import load_fit_problem
    from .fitting.validate import (
        VALIDATE_FILES,
        concentration_metrics,
        figure_names,
        fold_params_names,
        run_validate,
        write_validation,
    )

    problem, _, _ = load_fit_problem(args.config)
    names = [c.name for c in problem.conditions]
    figs = [f"{s}.png" for s in figure_names(names)]
    files = [*VALIDATE_FILES, *fold_params_names(names), *figs]
    with _folder(args, "validate", files) as folder:
        res = run_validate(args.config, args.workers, progress=say, verbose=not args.quiet)
        say("writing the tables, the report and figures ...")
        written = write_validation(res, folder.staging, _figures(args))
    print(f"wrote {args.out}/: {', '.join(written)}")
    for f in res["folds"]:
        parts = []
        for kind, m in f["metrics"].items():
            parts.append(f"{kind} chi2/n {m['chi2_per_n_predictive']:.2g}")
        d = f["metrics"].get("delta", {})
        c = concentration_metrics(f["metrics"])
        if "delta_error_pct_max" in d:
            parts.append(f"delta error max {d['delta_error_pct_max']:.0f} %")
        if "peak_error" in c:
            parts.append(
                f"peak C {c['peak_predicted']:.2f} vs {c['peak_observed']:.2f}, centroid "
                f"{c['centroid_predicted_y_over_Hw']:.3f} vs {c['centroid_observed_y_over_Hw']:.3f}"
            )
        print(f"  left out {f['left_out']}: " + "; ".join(parts))
    return 0


def _bootstrap(args, say) -> int:
    from .fitting.bootstrap import BOOTSTRAP_FILES, run_bootstrap, write_bootstrap

    with _folder(args, "bootstrap", BOOTSTRAP_FILES) as folder:
        res = run_bootstrap(
            args.config,
            args.replicates,
            args.workers,
            args.seed,
            progress=say,
            verbose=not args.quiet,
        )
        say("writing the tables and the report ...")
        written = write_bootstrap(res, folder.staging)
    print(f"wrote {args.out}/: {', '.join(written)}")
    for name, st in res["summary"]["parameters"].items():
        print(
            f"  {name}: {st['value']:.5g} ± {st['stderr']:.3g} (delta method), bootstrap sd "
            f"{st['bootstrap_sd']:.3g}"
            + (f" ({st['sd_over_stderr']:.2f} x)" if st["sd_over_stderr"] is not None else "")
        )
    if res["failed"]:
        print(f"  {len(res['failed'])} of {res['replicates']} replicates failed; see report.md")
    return 0


def _sensitivity(args, say) -> int:
    from .sensitivity import SENSITIVITY_FILES, run_sensitivity, write_sensitivity

    with _folder(args, "sensitivity", SENSITIVITY_FILES) as folder:
        res = run_sensitivity(args.config, progress=say)
        say("writing tables and figures ...")
        written = write_sensitivity(res, folder.staging, _figures(args))
    print(f"wrote {args.out}/: {', '.join(written)}")
    cf = res["fines_fraction"]
    spread = res["summary"]["turnover_ratio_relative_spread_over_fines_fraction"]
    for r, v in spread.items():
        print(
            f"  {r} rpm: turnover ratio varies by {100 * v:.1f} % over C_f0 = "
            f"{cf.min():g}-{cf.max():g}"
        )
    return 0


def _int_at_least(low):
    """An argparse type: a whole number of at least ``low``."""

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {low} or more")
        return v

    return parse


_positive_int = _int_at_least(1)
_nonnegative_int = _int_at_least(0)


def _positive_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive finite number")
    return v


def _fraction(text):
    v = _positive_float(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must lie in (0, 1]")
    return v


def _formats(text):
    from .plots import FIGURE_FORMATS

    out = [f.strip().lower() for f in text.split(",") if f.strip()]
    bad = [f for f in out if f not in FIGURE_FORMATS]
    if bad or not out:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give one or more of {', '.join(FIGURE_FORMATS)}, comma-separated"
        )
    return out


def _common(p, figures=True):
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out, replacing only the files drumjax wrote there",
    )
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    if figures:
        p.add_argument(
            "--figure-format",
            type=_formats,
            default=["png"],
            help="figure formats, comma-separated: png, svg, pdf (default png)",
        )
        p.add_argument(
            "--dpi", type=_positive_int, default=150, help="resolution of png figures (150)"
        )


def _predict_parser(sub) -> None:
    """The ``predict`` verb and its arguments."""
    p = sub.add_parser("predict", help="run the forward model of one drum condition")
    p.add_argument("config", help="TOML config of the drum condition")
    _common(p)
    p.add_argument("--params", help="params.json of a fit: apply its fitted values")
    p.add_argument("--condition", help="which fitted condition's u_s, Λ and fill to apply")
    p.add_argument(
        "--segregation-options",
        choices=("fit", "config"),
        default="fit",
        help="with --params: solve on the fit's grid and scheme (default) or on the config's",
    )
    p.add_argument(
        "--extrapolation",
        help="with --params: the extrapolation.json of `drumjax validate` on that fit's config; "
        "widens the bands by how far this condition lies from the fitted ones, and gives "
        "their 68.27 %% and 95.45 %% intervals the held-out misfit's tails",
    )
    p.set_defaults(func=_predict)


def _analyse_parser(sub) -> None:
    """The ``analyse`` verb and its arguments."""
    p = sub.add_parser("analyse", help="turn PEPT trajectories into bed-frame fields and profiles")
    p.add_argument("config", help="TOML analysis config")
    p.add_argument(
        "--export",
        choices=("vtk",),
        action="append",
        default=[],
        help="also write the lab-plane fields for ParaView (vtk: fields.vti)",
    )
    _common(p)
    p.set_defaults(func=_analyse)


def _batch_parser(sub) -> None:
    """The ``batch`` verb and its arguments."""
    p = sub.add_parser(
        "batch", help="analyse many PEPT runs from a manifest, with a table across them"
    )
    p.add_argument("manifest", help="TOML manifest: [batch] base and [[run]] entries")
    _common(p)
    p.set_defaults(func=_batch)


def _locate_parser(sub) -> None:
    """The ``locate`` verb and its arguments."""
    p = sub.add_parser("locate", help="locate tracers from PEPT lines of response")
    p.add_argument("lors", help="LoR file: ADAC 't x1 y1 x2 y2' (ms, mm) or 't x1 y1 z1 x2 y2 z2'")
    _common(p, figures=False)
    p.add_argument("--format", choices=("adac", "3d"), default="adac")
    p.add_argument(
        "--separation", type=_positive_float, help="ADAC screen separation (mm); else header"
    )
    p.add_argument("--time-unit", choices=("s", "ms"), default="ms", help="for --format 3d")
    p.add_argument("--length-unit", choices=("m", "mm"), default="mm", help="for --format 3d")
    p.add_argument("--sample-size", type=_positive_int, default=250, help="LoRs per location (250)")
    p.add_argument(
        "--overlap", type=_nonnegative_int, default=0, help="LoRs shared by successive samples"
    )
    p.add_argument("--fopt", type=_fraction, help="fraction of LoRs kept (0.5; 0.6/tracers)")
    p.add_argument("--tracers", type=_positive_int, default=1, help="tracers located per sample")
    p.add_argument(
        "--removal-radius-mm",
        type=_positive_float,
        default=10.0,
        help="LoRs this close to a located tracer are removed before the next",
    )
    p.add_argument(
        "--max-speed", type=_positive_float, default=2.0, help="linking speed limit (m/s)"
    )
    p.add_argument("--max-gap", type=_positive_float, default=0.1, help="linking time gap (s)")
    p.add_argument(
        "--max-error-factor",
        type=_positive_float,
        default=2.0,
        help="drop locations with error above this times the median",
    )
    p.add_argument("--min-points", type=_positive_int, default=10, help="shortest trajectory kept")
    p.add_argument(
        "--pept-output",
        action="store_true",
        help="also write trajectories_pept.csv in pept's PointData layout (ms, mm, label)",
    )
    p.set_defaults(func=_locate)


def _fit_parser(sub) -> None:
    """The ``fit`` verb and its arguments."""
    p = sub.add_parser("fit", help="fit the model to measured profiles (one or more conditions)")
    p.add_argument("config", help="TOML: the drum sections of predict plus [fit]")
    _common(p)
    p.set_defaults(func=_fit)


def _validate_parser(sub) -> None:
    """The ``validate`` verb and its arguments."""
    p = sub.add_parser(
        "validate", help="cross-validate a fit: leave each condition out, fit the rest, predict it"
    )
    p.add_argument("config", help="TOML fit config with two or more [[fit.condition]] tables")
    _common(p)
    p.add_argument(
        "--workers",
        type=_positive_int,
        help="left-out fits run at once, in separate processes (default 1: the folds run one "
        "after another in this process and share one compiled fit; more pays only on many "
        "cores, since XLA already uses every core for one fit)",
    )
    p.set_defaults(func=_validate)


def _bootstrap_parser(sub) -> None:
    """The ``bootstrap`` verb and its arguments."""
    p = sub.add_parser(
        "bootstrap",
        help="whole-fit bootstrap: resample each run's tracers, re-analyse, refit, compare the "
        "spread with the fit's errors",
    )
    p.add_argument(
        "config",
        help="TOML fit config whose [[fit.condition]] tables name their analyse_config",
    )
    _common(p)
    p.add_argument("--replicates", type=_int_at_least(2), default=20, help="resamples (default 20)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of the resampling")
    p.add_argument(
        "--workers",
        type=_positive_int,
        help="replicates run at once, in separate processes (default 1: one after another, "
        "sharing one compiled fit)",
    )
    p.set_defaults(func=_bootstrap)


def _sensitivity_parser(sub) -> None:
    """The ``sensitivity`` verb and its arguments."""
    p = sub.add_parser("sensitivity", help="elasticities of the outputs and a C_f0 x rpm sweep")
    p.add_argument("config", help="TOML config of the drum condition (predict sections)")
    _common(p)
    p.set_defaults(func=_sensitivity)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="drumjax",
        description=__doc__.splitlines()[0],
        epilog=(
            "Compiled fits are cached in ~/.cache/drumjax/jax ($XDG_CACHE_HOME respected); "
            "DRUMJAX_CACHE_DIR=PATH moves the cache, DRUMJAX_CACHE_DIR=off turns it off."
        ),
    )
    parser.add_argument("--version", action="version", version=f"drumjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _predict_parser(sub)
    _analyse_parser(sub)
    _batch_parser(sub)
    _locate_parser(sub)
    _fit_parser(sub)
    _validate_parser(sub)
    _bootstrap_parser(sub)
    _sensitivity_parser(sub)
    return parser


def main(argv=None) -> int:
    """Run one verb; returns the exit status (0, 2 for bad input, 3 for a failed computation)."""
    from .compile_cache import default_cache_dir, enable_compilation_cache, use_compile_flags
    from .errors import ComputationError, InputError

    use_compile_flags()

    parser = build_parser()
    args = parser.parse_args(argv)
    say = _Progress(args.quiet)
    # The verbs write figures to files and never show one: no display backend, in this
    # process or in its workers, whatever display the user has.
    if "matplotlib" not in sys.modules:
        os.environ.setdefault("MPLBACKEND", "Agg")
    # A second run of the same problem structure loads its compiled fit instead of recompiling.
    wanted = default_cache_dir()
    if wanted is not None and enable_compilation_cache(wanted) is None:
        print(
            f"drumjax {args.command}: note: the compilation cache folder {wanted} cannot be made "
            "or written; compiling without it (set DRUMJAX_CACHE_DIR to another folder, or to "
            "off)",
            file=sys.stderr,
        )
    try:
        return args.func(args, say)
    except InputError as exc:
        print(f"drumjax {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except ComputationError as exc:
        print(f"drumjax {args.command}: failed: {exc}", file=sys.stderr)
        return EXIT_COMPUTATION
    except OSError as exc:
        # The disk, not the input: full, read-only or vanished while writing.
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"drumjax {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_INPUT


def console_main() -> None:
    """The ``drumjax`` command: :func:`main` with prompt, clean Ctrl-C and SIGTERM handling."""
    from . import interrupts

    interrupts.install()
    sys.exit(main())


if __name__ == "__main__":
    console_main()
