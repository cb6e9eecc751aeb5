"""The whole chain as a new user runs it, timed stage by stage: locate the real LoRs, analyse
every shipped DEM run, fit the main job to what those analyses measured (their profiles,
speeds, fills and repose angles), validate it (leave-one-run-out), and predict one new
condition from the fit.

Every stage is one ``drumjax`` command in a fresh process, timed from its start to its exit,
so imports, reading, compilation and writing all count. The chain runs twice:

- ``cold``: the compilation cache points at a new, empty folder, so every program compiles
  (as with the cache off; storing the executables costs about 1 % of the time, measured on
  the fit, see docs/fitting.md);
- ``warm``: the same commands again, loading the executables that the cold pass stored.

Prints one JSON object {stages: {locate, analyse, fit, validate, predict}: {cold_s, warm_s},
total_cold_s, total_warm_s, host, yardstick_forward_solve_s} and saves it to
benchmarks/results/bench_chain.json. The yardstick is bench_segregation's headline, the
forward solve of the paper's case on the default grid, measured in the same run, so that
numbers from days of different host speed can be compared.

Usage: python benchmarks/bench_chain.py [--stages locate,analyse,...] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _emit import emit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data" / "examples"
LORS = ROOT.parent / "shared" / "data" / "pept_lors_2p_42rpm" / "sample_2p_42rpm.csv"
RUNS = ("dem_14p87rpm", "dem_7p4rpm", "dem_f18_10rpm", "dem_r75_10rpm")
STAGES = ("locate", "analyse", "fit", "validate", "predict")
FIT = EXAMPLES / "dem_main_fit.toml"

#: The new condition predicted from the fit: the main job's drum and beads at 12 rpm and 30 %
#: fill, between and beyond the fitted speeds and fills.
NEW_CONDITION = """\
[drum]
radius_m = 0.05
fill = 0.30
rpm = 12.0
repose_angle_deg = 26.5
sense = "cw"

[material]
d_small_m = 1.5e-3
d_large_m = 3.0e-3
fines_fraction = 0.20
particle_density_kg_m3 = 2900.0
restitution = 0.9
friction = 0.3

[flow]
profile = "surface_velocity"
u_m_m_s = 0.12
Lambda = 0.8
"""


def _host():
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "python": platform.python_version()}


def _run(cmd, env, log):
    """Run one drumjax command; returns its wall time (s). Its stderr goes to ``log``."""
    t = time.perf_counter()
    with open(log, "ab") as fh:
        fh.write(f"\n$ {' '.join(map(str, cmd))}\n".encode())
        fh.flush()
        done = subprocess.run(cmd, env=env, stdout=fh, stderr=fh, check=False)
    wall = time.perf_counter() - t
    if done.returncode != 0:
        line = " ".join(map(str, cmd))
        raise SystemExit(f"bench_chain: {line} exited {done.returncode}; see {log}")
    return wall


def _fit_config(work: Path, analysed: dict) -> Path:
    """The main job's config, written into ``work``. Each condition that the chain analysed
    reads that analysis (``analysis = FOLDER``: its profiles, and the rpm, fill and repose
    angle it measured); the others keep the shipped profiles and values."""
    import tomllib

    text = FIT.read_text()
    head = text[: text.index("[[fit.condition]]")]
    blocks = []
    for c in tomllib.loads(text)["fit"]["condition"]:
        run = c["profiles_dir"].split("/")[1]
        if run in analysed:
            # The analysis measures the speed, fill and ξ; the drum's radius is the config's.
            keep = {k: c[k] for k in ("radius_m",) if k in c}
            c = {
                "name": c["name"],
                "analysis": analysed[run].as_posix(),
                "u_m_m_s": c["u_m_m_s"],
                **keep,
            }
        else:
            c = {**c, "profiles_dir": (FIT.parent / c["profiles_dir"]).resolve().as_posix()}
        lines = [f"{k} = {v!r}" if isinstance(v, float) else f'{k} = "{v}"' for k, v in c.items()]
        blocks.append("[[fit.condition]]\n" + "\n".join(lines) + "\n")
    out = work / "fit.toml"
    out.write_text(head + "\n".join(blocks))
    return out


def _analyse_config(work: Path, run: str) -> Path:
    """The shipped analyse config of ``run`` with its data paths made absolute."""
    src = EXAMPLES / f"{run}_analyse.toml"

    def absolute(m):
        return f'"{(EXAMPLES.parent / m.group(1)).as_posix()}"'

    text = re.sub(r'"\.\./([^"]+)"', absolute, src.read_text())
    out = work / f"{run}_analyse.toml"
    out.write_text(text)
    return out


def chain(work: Path, env, stages, log) -> dict:
    """One pass of the chain in ``work``; returns {stage: seconds}."""
    dj = [sys.executable, "-m", "drumjax"]
    times = {}
    if "locate" in stages:
        if not LORS.exists():
            raise SystemExit(f"bench_chain: the LoR file {LORS} is absent (../shared)")
        cmd = [*dj, "locate", LORS, "--tracers", "2", "--out", work / "locate", "--quiet"]
        times["locate"] = _run(cmd, env, log)
    profiles = {}
    if "analyse" in stages:
        total = 0.0
        for run in RUNS:
            cfg = _analyse_config(work, run)
            total += _run([*dj, "analyse", cfg, "--out", work / run, "--quiet"], env, log)
            profiles[run] = work / run
        times["analyse"] = total
    fit_cfg = _fit_config(work, profiles)
    if "fit" in stages:
        times["fit"] = _run([*dj, "fit", fit_cfg, "--out", work / "fit", "--quiet"], env, log)
    if "validate" in stages:
        cmd = [*dj, "validate", fit_cfg, "--out", work / "cv", "--quiet"]
        times["validate"] = _run(cmd, env, log)
    if "predict" in stages:
        params = work / "fit" / "params.json"
        if not params.exists():
            raise SystemExit("bench_chain: predict needs the fit stage's params.json")
        new = work / "new.toml"
        new.write_text(NEW_CONDITION)
        cmd = [*dj, "predict", new, "--params", params, "--out", work / "predict", "--quiet"]
        times["predict"] = _run(cmd, env, log)
    return times


def _yardstick():
    """The host's speed now: the median forward time (s) of the steady solve of the paper's
    9.6 rpm case on the default grid, bench_segregation's headline, compiled first."""
    import jax

    from drumjax.config import model_from_config, read_toml, validate_config
    from drumjax.segregation import DEFAULT_OPTIONS, solve_steady

    src = EXAMPLES / "ding2002_9p6rpm.toml"
    model = model_from_config(validate_config(read_toml(src), str(src)), str(src))
    solve = jax.jit(lambda m: solve_steady(m, DEFAULT_OPTIONS).concentration)
    jax.block_until_ready(solve(model))
    runs = []
    for _ in range(7):
        t = time.perf_counter()
        jax.block_until_ready(solve(model))
        runs.append(time.perf_counter() - t)
    return sorted(runs)[len(runs) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--keep", type=Path, help="keep the chain's outputs in this new folder")
    args = ap.parse_args()
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise SystemExit(f"bench_chain: unknown stage(s) {bad}; choose from {list(STAGES)}")
    base = Path(tempfile.mkdtemp(prefix="drumjax-chain-"))
    log = base / "chain.log"
    cache = base / "cache"
    env = {**os.environ, "DRUMJAX_CACHE_DIR": str(cache), "PYTHONUNBUFFERED": "1"}
    result = {"stages": {}, "host": _host()}
    try:
        passes = {}
        for name in ("cold", "warm"):
            work = base / name
            work.mkdir()
            say = f"bench_chain: {name} pass ({', '.join(stages)}) ..."
            print(say, file=sys.stderr, flush=True)
            passes[name] = chain(work, env, stages, log)
            print(f"bench_chain: {name} pass {passes[name]}", file=sys.stderr, flush=True)
        for s in stages:
            result["stages"][s] = {"cold_s": passes["cold"][s], "warm_s": passes["warm"][s]}
        result["total_cold_s"] = sum(passes["cold"].values())
        result["total_warm_s"] = sum(passes["warm"].values())
        result["yardstick_forward_solve_s"] = _yardstick()
        result["cold_means"] = "a fresh process per stage and an empty compilation cache"
        if args.keep is not None:
            shutil.copytree(base, args.keep)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    emit(result, ROOT / "benchmarks" / "results" / "bench_chain.json")


if __name__ == "__main__":
    main()
