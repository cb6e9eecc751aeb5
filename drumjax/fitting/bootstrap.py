"""Whole-fit bootstrap over tracers: each replicate resamples every run's tracers (whole
records, or blocks of a few revolutions for a record of few tracers, as the analysis' own
bootstrap cuts them), re-analyses each run from its `drumjax analyse` config (the frame, the
tables and their errors), refits, and the spread of the refitted values is set beside the fit's
delta-method standard errors.

A replicate's tables are laid onto the full data's rows by their stations and bins (the
tables' ``row_key``): a row the replicate's tracers leave empty keeps its place with the full
data's value and an error 10⁶ times the table's largest, so it carries no weight and every
replicate has the shapes of the first, whose compiled fit the others reuse.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from ..errors import ComputationError, InputError
from ..schema import ConfigError
from .kinds import KINDS

__all__ = [
    "BOOTSTRAP_FILES",
    "align_table",
    "run_bootstrap",
    "summarise",
    "write_bootstrap",
]

#: The files ``drumjax bootstrap`` writes.
BOOTSTRAP_FILES = ("bootstrap.json", "bootstrap_replicates.csv", "report.md")
#: A row a replicate leaves empty gets this many times the table's largest error.
ABSENT_ERROR_FACTOR = 1e6
#: The percentiles reported of each parameter's replicates (a 95 % and a 68 % interval).
PERCENTILES = (2.5, 16.0, 50.0, 84.0, 97.5)


def _keys(df, cols):
    return [
        tuple(np.round(v, 9) if isinstance(v, float) else v for v in row)
        for row in df[list(cols)].itertuples(index=False, name=None)
    ]


def align_table(full, rep, table):
    """``rep``'s rows (a replicate's table, a DataFrame) in the order of ``full``'s, matched by
    ``table.row_key``: where ``rep`` has no finite value for a row that ``full`` has, the row
    is ``full``'s with its error set to :data:`ABSENT_ERROR_FACTOR` times the largest; a row
    ``full`` has no value for stays empty. Returns (the aligned DataFrame, the number of
    absent rows)."""
    import pandas as pd

    key, val, err = table.row_key, table.value, table.error
    missing = [c for c in (*key, val) if c not in full or c not in rep]
    if missing:
        raise InputError(f"{table.file}: no column {missing[0]!r} to align a replicate by")
    index = {k: i for i, k in enumerate(_keys(rep, key))}
    rows, absent = [], 0
    big = ABSENT_ERROR_FACTOR * float(np.nanmax(np.abs(full[err]))) if err in full else None
    for i, k in enumerate(_keys(full, key)):
        j = index.get(k)
        # The full data's rows are the layout: a row it has no value for stays empty.
        if not np.isfinite(full[val].iloc[i]):
            rows.append(full.iloc[i])
            continue
        if j is not None and np.isfinite(rep[val].iloc[j]):
            rows.append(rep.iloc[j])
            continue
        row = full.iloc[i].copy()
        if big is not None:
            row[err] = big
        rows.append(row)
        absent += 1
    out = pd.DataFrame(rows, columns=full.columns).reset_index(drop=True)
    return out, absent


def _analyse_configs(cfg, path) -> list[dict]:
    """Each condition's validated `drumjax analyse` config (``analyse_config`` of its
    [[fit.condition]] table, relative to the fit config)."""
    from ..pept.pipeline import load_analysis_config

    out = []
    for c in cfg["fit"]["conditions"]:
        given = c.get("analyse_config")
        if given is None:
            raise ConfigError(
                f"{path}: [[fit.condition]] {c['name']!r} has no analyse_config: the bootstrap "
                "re-analyses each run, so each condition names the `drumjax analyse` TOML that "
                "made its tables"
            )
        out.append(load_analysis_config((Path(path).parent / given).resolve()))
    return out


def _runs_of(rec) -> tuple:
    """The records of one condition's data (`read_data` gives one, or a tuple per run)."""
    return rec if isinstance(rec, tuple) else (rec,)


class _Runs:
    """What every replicate reads: the problem and config, each condition's analysis config,
    its trajectories and its full-data tables (by kind)."""

    def __init__(self, config, loaded=None):
        from ..pept.pipeline import read_data
        from .config import load_fit_problem
        from .observations import read_profiles

        self.config = str(config)
        self.problem, self.cfg, self.hashes = load_fit_problem(config) if loaded is None else loaded
        from ..pept.stages.bed import bootstrap_block_s

        self.analysis = _analyse_configs(self.cfg, config)
        self.records = [read_data(a) for a in self.analysis]
        # Per condition, each record's resampling unit (s; inf: whole tracer records).
        self.blocks = [
            tuple(
                bootstrap_block_s(
                    a["analysis"]["bootstrap_block_revolutions"],
                    r.tracer_ids.size,
                    60.0 / float(a["drum"]["rpm"]),
                )
                for r in _runs_of(rec)
            )
            for a, rec in zip(self.analysis, self.records, strict=True)
        ]
        f = self.cfg["fit"]
        self.use, self.species = f["use"], f["species"]
        self.delta_sys = f["delta_definition"] != "departure"
        self.tables = [
            read_profiles(c["profiles_dir"], self.use, self.species, self.delta_sys)[1]
            for c in f["conditions"]
        ]

    def replicate(self, b: int, seed: int):
        """Replicate ``b``'s problem (every run resampled and re-analysed), and the rows it
        left empty per condition and kind."""
        import equinox as eqx

        from ..pept.bootstrap import resample_records
        from ..pept.pipeline import analyse
        from .observations import Observations, observations_from_tables

        problem, absent = self.problem, {}
        for k, (acfg, rec) in enumerate(zip(self.analysis, self.records, strict=True)):
            name = problem.conditions[k].name
            drawn = tuple(
                resample_records(r, blk, (seed, b, k, i))
                for i, (r, blk) in enumerate(zip(_runs_of(rec), self.blocks[k], strict=True))
            )
            res = analyse(drawn if isinstance(rec, tuple) else drawn[0], acfg)
            tables, absent[name] = {}, {}
            for kind in self.use:
                t = KINDS[kind].table
                if t.key not in res.tables:
                    raise ComputationError(
                        f"replicate {b}: the re-analysis of {name} wrote no {t.file}"
                    )
                tables[kind], absent[name][kind] = align_table(
                    self.tables[k][kind], res.tables[t.key], t
                )
            obs = observations_from_tables(tables, species=self.species, delta_sys=self.delta_sys)
            old = problem.conditions[k].obs
            # The record's location noise is the instrument's: the full data's stands.
            obs = Observations(*obs.rows, location_noise=old.location_noise)
            if [r.n for r in obs.rows] != [r.n for r in old.rows]:
                raise ComputationError(
                    f"replicate {b}: {name}'s rows ({[r.n for r in obs.rows]}) do not match the "
                    f"full data's ({[r.n for r in old.rows]})"
                )
            problem = eqx.tree_at(lambda p, k=k: p.conditions[k].obs, problem, obs)
        return problem, absent


def _one(runs: _Runs, b: int, seed: int, theta0, verbose: bool) -> dict:
    """Replicate ``b``: resample, re-analyse, refit from ``theta0``; plain data only (it may
    cross a process boundary)."""
    from .config import fit_options
    from .optimise import FitError, fit

    t0 = time.perf_counter()
    try:
        problem, absent = runs.replicate(b, seed)
        t1 = time.perf_counter()
        res = fit(
            problem,
            np.asarray(theta0),
            progress=verbose,
            label=f"replicate {b + 1}",
            **fit_options(runs.cfg),
        )
    except (FitError, ComputationError, InputError) as exc:
        return {"replicate": b, "ok": False, "error": str(exc), "wall_s": time.perf_counter() - t0}
    return {
        "replicate": b,
        "ok": True,
        "converged": bool(res.converged),
        "steps": int(res.steps),
        "values": {k: float(v) for k, v in res.values.items()},
        "tau": {k: float(v) for k, v in res.tau.items()},
        "neg2_log_likelihood": float(res.neg2_log_likelihood),
        "absent_rows": absent,
        "analyse_s": t1 - t0,
        "wall_s": time.perf_counter() - t0,
    }


_WORKER = {}


def _worker_start(config, cache):
    from .validate import _worker_start as start_cache

    start_cache(*cache)
    _WORKER["runs"] = _Runs(config)


def _in_worker(b, seed, theta0, verbose):
    return _one(_WORKER["runs"], b, seed, theta0, verbose)


def summarise(full, reps: list[dict]) -> dict:
    """Per fitted parameter and discrepancy: the full fit's value and delta-method standard
    error beside the replicates' mean, sd, percentiles (:data:`PERCENTILES`) and sd over the
    standard error."""
    good = [r for r in reps if r["ok"]]
    out = {"parameters": {}, "discrepancy": {}}

    def stats(vals, value, se):
        v = np.asarray(vals, float)
        sd = float(np.std(v, ddof=1)) if v.size > 1 else math.nan
        # A discrepancy held at its bound has no delta-method error: the ratio is undefined.
        ratio = sd / float(se) if se and np.isfinite(sd) else None
        return {
            "value": float(value),
            "stderr": float(se),
            "bootstrap_mean": float(np.mean(v)) if v.size else math.nan,
            "bootstrap_sd": sd,
            "sd_over_stderr": ratio,
            "percentiles": dict(
                zip(
                    [f"p{p:g}" for p in PERCENTILES],
                    np.percentile(v, PERCENTILES).tolist()
                    if v.size
                    else [math.nan] * len(PERCENTILES),
                    strict=True,
                )
            ),
        }

    for name in full.names:
        out["parameters"][name] = stats(
            [r["values"][name] for r in good], full.values[name], full.stderr[name]
        )
    for kind, t in full.tau.items():
        if kind in full.tau_stderr:
            out["discrepancy"][kind] = stats(
                [r["tau"][kind] for r in good], t, full.tau_stderr[kind]
            )
    return out


def _replicates(config, runs, replicates, seed, theta0, workers, *, progress, verbose) -> list:
    """Each replicate resampled, re-analysed and refitted from ``theta0``: in this process,
    sharing one compiled fit, or in ``workers`` spawned processes."""
    reps = []
    if workers == 1:
        for b in range(replicates):
            reps.append(_one(runs, b, seed, theta0, verbose))
            _report(progress, reps[-1], replicates)
        return reps
    from .validate import _cache_settings

    with ProcessPoolExecutor(
        workers,
        mp_context=get_context("spawn"),
        initializer=_worker_start,
        initargs=(str(config), _cache_settings()),
    ) as pool:
        futs = [pool.submit(_in_worker, b, seed, theta0, verbose) for b in range(replicates)]
        for f in futs:
            reps.append(f.result())
            _report(progress, reps[-1], replicates)
    return reps


def _resampled(runs) -> list:
    """What each run's resampling unit is: whole tracer records, or blocks of a length."""
    return [
        {
            "analysis": acfg["source"],
            "tracers": int(r.tracer_ids.size),
            "unit": "record" if math.isinf(blk) else f"blocks of {blk:.4g} s",
        }
        for acfg, rec, blocks in zip(runs.analysis, runs.records, runs.blocks, strict=True)
        for r, blk in zip(_runs_of(rec), blocks, strict=True)
    ]


def run_bootstrap(
    config, replicates: int, workers=None, seed: int = 0, progress=print, verbose=False
) -> dict:
    """The whole-fit bootstrap of the fit ``config`` over ``replicates`` resamples of its runs'
    tracers (``seed`` fixes them): the full fit, then each replicate re-analysed and refitted
    from the full fit's θ, one after another in this process (``workers`` None or 1: one
    compiled fit for all) or in ``workers`` processes."""
    from .config import fit_options
    from .optimise import fit_multistart

    if replicates < 2:
        raise InputError(f"--replicates {replicates}: need 2 or more")
    t0 = time.perf_counter()
    runs = _Runs(config)
    names = [c.name for c in runs.problem.conditions]
    if progress:
        progress(f"fitting {config} on the full data ({', '.join(names)}) ...")
    full = fit_multistart(
        runs.problem, starts=runs.cfg["fit"]["starts"], progress=verbose, **fit_options(runs.cfg)
    )
    theta0 = np.asarray(full.theta)[: len(full.names)]
    workers = 1 if workers is None else max(1, min(int(workers), replicates))
    if progress:
        how = "one after another" if workers == 1 else f"in {workers} processes"
        progress(
            f"{replicates} replicates: each resamples the tracers of every run, re-analyses the "
            f"{len(names)} runs and refits ({how}) ..."
        )
    reps = _replicates(
        config, runs, replicates, seed, theta0, workers, progress=progress, verbose=verbose
    )
    good = [r for r in reps if r["ok"]]
    if len(good) < 2:
        why = "; ".join(r["error"] for r in reps if not r["ok"])[:2000]
        raise ComputationError(f"{config}: fewer than 2 of {replicates} replicates refitted: {why}")
    return {
        "config": str(config),
        "conditions": names,
        "replicates": replicates,
        "seed": seed,
        "workers": workers,
        "resampled": _resampled(runs),
        "refitted": len(good),
        "failed": [{"replicate": r["replicate"], "error": r["error"]} for r in reps if not r["ok"]],
        "not_converged": [r["replicate"] for r in good if not r["converged"]],
        "full_fit": {
            "values": full.values,
            "stderr": full.stderr,
            "tau": full.tau,
            "tau_stderr": full.tau_stderr,
            "steps": full.steps,
            "neg2_log_likelihood": full.neg2_log_likelihood,
        },
        "summary": summarise(full, reps),
        "replicate_fits": reps,
        "wall_s": time.perf_counter() - t0,
    }


def _report(progress, r, n):
    if not progress:
        return
    if not r["ok"]:
        progress(f"replicate {r['replicate'] + 1}/{n}: failed: {r['error']}")
        return
    progress(
        f"replicate {r['replicate'] + 1}/{n}: re-analysed in {r['analyse_s']:.0f} s, refitted "
        f"in {r['steps']} steps ({r['wall_s']:.0f} s in all)"
        + ("" if r["converged"] else "; not converged")
    )


def _ratio(r) -> str:
    return "— (se 0: at its bound)" if r is None else f"{r:.2f}"


def _report_md(res) -> str:
    s = res["summary"]
    b = res["refitted"]
    lines = [
        f"# Whole-fit bootstrap of `{res['config']}`",
        "",
        f"{res['replicates']} replicates (seed {res['seed']}), {b} refitted. Each resamples, "
        "within each run, "
        + "; ".join(
            f"{u['tracers']} tracers of {Path(u['analysis']).name} as {u['unit']}s"
            for u in res["resampled"]
        )
        + ", re-analyses the run (frame, tables, their errors) and refits from the full fit. "
        f"With B = {b}, a bootstrap sd has a relative error of about "
        f"{1.0 / math.sqrt(2.0 * max(b - 1, 1)):.0%}.",
        "",
        "| parameter | value | delta-method se | bootstrap sd | sd / se | 68 % (p16–p84) | "
        "95 % (p2.5–p97.5) |",
        "|---|---|---|---|---|---|---|",
    ]
    for part in ("parameters", "discrepancy"):
        for name, st in s[part].items():
            p = st["percentiles"]
            label = name if part == "parameters" else f"τ {name}"
            lines.append(
                f"| {label} | {st['value']:.5g} | {st['stderr']:.3g} | "
                f"{st['bootstrap_sd']:.3g} | {_ratio(st['sd_over_stderr'])} | "
                f"{p['p16']:.5g}–{p['p84']:.5g} | {p['p2.5']:.5g}–{p['p97.5']:.5g} |"
            )
    if res["failed"]:
        lines += ["", "Failed replicates:", ""]
        lines += [f"- {f['replicate']}: {f['error']}" for f in res["failed"]]
    if res["not_converged"]:
        lines += ["", f"Not converged (kept): {res['not_converged']}"]
    return "\n".join(lines) + "\n"


def write_bootstrap(res, folder) -> list[str]:
    """Write bootstrap.json, bootstrap_replicates.csv (one row per replicate) and report.md
    into ``folder``; returns the file names."""
    import pandas as pd

    from ..provenance import write_json

    folder = Path(folder)
    write_json(folder / "bootstrap.json", res)
    rows = []
    for r in res["replicate_fits"]:
        row = {"replicate": r["replicate"], "ok": r["ok"]}
        if r["ok"]:
            row.update({"converged": r["converged"], "steps": r["steps"], "wall_s": r["wall_s"]})
            row.update(r["values"])
            row.update({f"tau_{k}": v for k, v in r["tau"].items()})
            row["absent_rows"] = sum(n for c in r["absent_rows"].values() for n in c.values())
        rows.append(row)
    pd.DataFrame(rows).to_csv(folder / "bootstrap_replicates.csv", index=False)
    (folder / "report.md").write_text(_report_md(res))
    return list(BOOTSTRAP_FILES)
