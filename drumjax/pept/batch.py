"""Many PEPT runs in one go: a manifest of runs, one analysis each, and a table across them.

A manifest is TOML::

    [batch]
    base = "dem_14p87rpm_analyse.toml"   # optional: an analyse config that runs inherit

    [[run]]
    name = "r14"                          # the run's output folder
    config = "dem_14p87rpm_analyse.toml"  # a complete analyse config, or:

    [[run]]
    name = "r14-late"
    files = ["../dem_14p87rpm/tracers_50hz.csv"]   # the base config with these files
    [run.data]                                     # and any section keys overridden
    t_start_s = 20.0

Paths are relative to the manifest. Every run is validated before any is analysed.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ComputationError, InputError
from ..schema import ConfigError, read_toml, validate_analysis
from .pipeline import analyse, read_data

__all__ = ["BatchRun", "load_manifest", "summary_row", "SUMMARY_COLUMNS", "RUN_ERRORS"]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_SECTIONS = ("data", "drum", "species", "analysis")


@dataclass(frozen=True)
class BatchRun:
    """One run of a manifest: its name (the output folder) and its validated config."""

    name: str
    cfg: dict

    def analyse(self):
        return analyse(read_data(self.cfg), self.cfg)


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for sec, keys in over.items():
        if isinstance(keys, dict) and isinstance(out.get(sec), dict):
            out[sec].update(keys)
        else:
            out[sec] = copy.deepcopy(keys)
    return out


def _absolute(files, folder: Path, where: str) -> list[str]:
    if isinstance(files, str):
        files = [files]
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise ConfigError(f"{where}: files = {files!r}: expected a list of file names")
    return [str((folder / f).resolve()) for f in files]


def _absolute_data(data: dict, folder: Path, where: str) -> None:
    """Make a raw ``[data]`` table's file names absolute: ``files`` and each run's."""
    if "files" in data:
        data["files"] = _absolute(data["files"], folder, where)
    if isinstance(data.get("run"), list):
        data["run"] = [
            {**r, "files": _absolute(r["files"], folder, where)}
            if isinstance(r, dict) and "files" in r
            else r
            for r in data["run"]
        ]


def _run_name(path, k: int, run, seen: set):
    """(the name of [[run]] number ``k``, where it is in the manifest), checked: a table whose
    name is a folder name not used before (added to ``seen``)."""
    where = f"{path}: run {k + 1}"
    if not isinstance(run, dict):
        raise ConfigError(f"{where}: expected a table")
    name = run.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigError(
            f"{where}: name = {name!r}: needs a folder name of letters, digits, '.', '_' and '-'"
        )
    if name in seen:
        raise ConfigError(f"{where}: name {name!r} is used twice")
    seen.add(name)
    return name, f"{path}: run {name!r}"


def _run_config(path: Path, where: str, run: dict, base) -> dict:
    """A run's validated analyse config: its own config or the [batch] ``base``, completed by
    the run's files and sections; every trajectory file must exist."""
    bad = set(run) - {"name", "config", "files", *_SECTIONS}
    if bad:
        raise ConfigError(
            f"{where}: unknown keys {sorted(bad)!r}; a run takes name, config or files, "
            f"and the sections {', '.join(_SECTIONS)}"
        )
    if "config" not in run and base is None:
        raise ConfigError(
            f"{where}: give config = an analyse config, or a [batch] base config that the "
            "run's files and sections complete"
        )
    if "config" in run:
        cpath = (path.parent / run["config"]).resolve()
        cfg_raw = read_toml(cpath)
        cfg_raw["data"] = dict(cfg_raw.get("data", {}))
        _absolute_data(cfg_raw["data"], cpath.parent, str(cpath))
        source = str(cpath)
    else:
        cfg_raw, source = copy.deepcopy(base), str(path)
    over = {s: run[s] for s in _SECTIONS if s in run}
    for sec, keys in over.items():
        if not isinstance(keys, dict):
            raise ConfigError(f"{where}: {sec} must be a table of keys")
    cfg_raw = _merge(cfg_raw, over)
    if "files" in over.get("data", {}):
        cfg_raw["data"]["files"] = _absolute(over["data"]["files"], path.parent, where)
    if "files" in run:
        cfg_raw.setdefault("data", {})["files"] = _absolute(run["files"], path.parent, where)
    cfg = validate_analysis(cfg_raw, where)
    missing = [f for r in cfg["runs"] for f in r["files"] if not Path(f).is_file()]
    if missing:
        raise ConfigError(f"{where}: no such trajectory file: {', '.join(missing)}")
    return {**cfg, "source": source}


def load_manifest(path) -> list[BatchRun]:
    """Read and validate a batch manifest; every run's config is checked here, before any
    run is analysed."""
    path = Path(path)
    raw = read_toml(path)
    extra = set(raw) - {"batch", "run"}
    if extra:
        raise ConfigError(f"{path}: unknown tables {sorted(extra)!r}; expected [batch] and [[run]]")
    batch = raw.get("batch", {})
    if not isinstance(batch, dict) or set(batch) - {"base"}:
        raise ConfigError(f"{path}: [batch] takes one key, base (an analyse config)")
    base, base_dir = None, path.parent
    if "base" in batch:
        bpath = (path.parent / batch["base"]).resolve()
        base, base_dir = read_toml(bpath), bpath.parent
        base["data"] = dict(base.get("data", {}))
        _absolute_data(base["data"], base_dir, str(bpath))
    runs = raw.get("run")
    if not isinstance(runs, list) or not runs:
        raise ConfigError(f"{path}: no [[run]] entries")
    out, seen = [], set()
    for k, run in enumerate(runs):
        name, where = _run_name(path, k, run, seen)
        out.append(BatchRun(name, _run_config(path, where, run, base)))
    return out


#: Columns of the table across runs (``runs.csv``).
SUMMARY_COLUMNS = (
    "run",
    "status",
    "message",
    "rpm_measured",
    "sense",
    "fill",
    "repose_angle_deg",
    "u_m_m_s",
    "u_m_err_m_s",
    "delta_mid_m",
    "delta_mid_err_m",
    "delta_mid_sys_m",
    "Lambda_mid",
    "Lambda_mid_err",
    "Dz_small_m2_s",
    "Dz_small_err_m2_s",
    "Dz_large_m2_s",
    "Dz_large_err_m2_s",
    "turnover_small_s",
    "turnover_small_err_s",
    "turnover_large_s",
    "turnover_large_err_s",
    "n_locations",
    "n_tracers",
    "n_warnings",
)


def _num(v):
    return np.nan if v is None else float(v)


def summary_row(name: str, summary: dict | None, error: Exception | None = None) -> dict:
    """One row of ``runs.csv``: the run's main results (mid-chord values at the station
    nearest x/2L = 0.5), or its failure."""
    row = dict.fromkeys(SUMMARY_COLUMNS, np.nan)
    row.update(run=name, status="ok", message="")
    if summary is None:
        kind = "input" if isinstance(error, InputError) else "computation"
        row.update(status=f"failed ({kind})", message=str(error))
        return row
    s = summary
    xs = np.asarray(s["delta_m"]["x_over_2L"], float)
    k = int(np.argmin(np.abs(xs - 0.5))) if xs.size else None
    row.update(
        rpm_measured=s["rpm_measured"],
        sense=s["sense"],
        fill=s["fill"],
        repose_angle_deg=s["repose_angle_deg"],
        u_m_m_s=_num(s["u_m_m_s"]),
        u_m_err_m_s=_num(s.get("u_m_err_m_s")),
        n_locations=s["n_locations"],
        n_tracers=s["n_tracers"],
        n_warnings=len(s["warnings"]),
    )
    if k is not None:
        row.update(
            delta_mid_m=_num(s["delta_m"]["value"][k]),
            delta_mid_err_m=_num(s["delta_m"]["err"][k]),
            delta_mid_sys_m=_num(s["delta_m"]["sys"][k]),
            Lambda_mid=_num(s["Lambda"]["value"][k]),
            Lambda_mid_err=_num(s["Lambda"]["err"][k]),
        )
    for sp in ("small", "large"):
        dz = s["Dz_m2_s"].get(sp)
        if dz:
            row[f"Dz_{sp}_m2_s"], row[f"Dz_{sp}_err_m2_s"] = dz["value"], _num(dz["err"])
        to = s["turnover_s"].get(sp)
        if to:
            row[f"turnover_{sp}_s"], row[f"turnover_{sp}_err_s"] = to["value"], _num(to["err"])
    return row


#: The errors a run may fail with while the batch goes on: bad input or a failed computation.
#: Anything else is a bug, and stops the batch.
RUN_ERRORS = (InputError, ComputationError)
