"""`drumjax fit` configs: the sections of `drumjax predict` plus [fit] (and [fit.priors],
[[fit.condition]] for several conditions); validation with errors that name the key."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import (
    ConfigError,
    ModelConfig,
    model_from_config,
    read_toml,
    segregation_options,
    validate_config,
)
from ..flow import DELTA_THRESHOLD
from ..schema import CONDITION_SCHEMA, FIT_SCHEMA
from ..schema import validate_sections as _validate
from .bands import InputErrors
from .kinds import KINDS, LayerDepth
from .objective import Condition, Problem
from .observations import (
    DepartureDepth,
    ObservationError,
    Observations,
    read_profiles,
    table_threshold,
)
from .parameters import build_parametrisation, split_name
from .settings import FitSettings, default_groups
from .surfaces import make_surface

__all__ = [
    "FIT_SCHEMA",
    "CONDITION_SCHEMA",
    "load_fit_problem",
    "run_fit_config",
    "subproblem",
    "fit_options",
    "condition_input_errors",
]


def _condition_cfg(cfg, cond) -> ModelConfig:
    """The model config of one condition: the file's, with the drum, material and u_m the
    condition's table gives (a new config; the file's is unchanged)."""
    base = ModelConfig.of(cfg)
    changes = {}
    for key, sec in (
        ("rpm", "drum"),
        ("radius_m", "drum"),
        ("sense", "drum"),
        ("fill", "drum"),
        ("repose_angle_deg", "drum"),
        ("fines_fraction", "material"),
        ("d_small_m", "material"),
        ("d_large_m", "material"),
        ("u_m_m_s", "flow"),
    ):
        if cond.get(key) is not None:
            changes.setdefault(sec, {})[key] = cond[key]
    return base.replace(**{sec: base[sec].replace(**kv) for sec, kv in changes.items()})


def _from_analysis(folder: Path, where: str):
    """The drum condition measured by a ``drumjax analyse`` output folder (rpm, sense, fill,
    repose angle) and the SHA-256 of its summary.json."""
    import hashlib
    import json

    from ..errors import read_text

    f = folder / "summary.json"
    if not folder.is_dir():
        raise ConfigError(f"{where}: analysis = {str(folder)!r}: no such folder")
    text = read_text(f, "analyse summary.json")
    try:
        s = json.loads(text)
        out = {
            "rpm": float(s["rpm_measured"]),
            "sense": str(s["sense"]),
            "fill": float(s["fill"]),
            "repose_angle_deg": float(s["repose_angle_deg"]),
        }
        # Their errors, where the analysis estimated them.
        out.update({k: float(s[k]) for k in InputErrors.KEYS if s.get(k) is not None})
        if s.get("location_noise_m") is not None:
            out["location_noise_m"] = float(s["location_noise_m"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(
            f"{where}: {f}: not the summary.json of `drumjax analyse` ({exc!r})"
        ) from None
    return out, hashlib.sha256(text.encode()).hexdigest()


def _read_priors(path, raw):
    out = {}
    if raw is None:
        return out
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: [fit.priors] must be a table of name = [mean, sd]")
    for name, v in raw.items():
        ok = (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(a, int | float) and not isinstance(a, bool) for a in v)
        )
        if not ok or not (np.isfinite(v[0]) and np.isfinite(v[1]) and v[1] > 0):
            raise ConfigError(
                f"{path}: [fit.priors] {name} = {v!r}: expected [mean, sd] with sd > 0"
            )
        out[name] = (float(v[0]), float(v[1]))
    return out


def _parametrisation(path, conditions, st: FitSettings, priors):
    try:
        return build_parametrisation(
            [(c.name, c.base) for c in conditions], priors=priors, **st.parametrisation_kwargs()
        )
    except ValueError as exc:
        raise ConfigError(f"{path}: [fit] {exc}") from None


def subproblem(problem: Problem, cfg, names, path="<config>") -> Problem:
    """The fit of ``problem`` (loaded with ``cfg``) restricted to the conditions ``names``: the
    same [fit] settings, its own parametrisation. Priors on the other conditions' parameters
    are dropped; with one condition left, its parameter names lose their ``@condition``."""
    conds = tuple(c for c in problem.conditions if c.name in names)
    missing = sorted(set(names) - {c.name for c in conds})
    if missing:
        raise ConfigError(f"{path}: no condition {missing[0]!r} in the fit")
    priors = {}
    for name, v in cfg["fit"]["priors"].items():
        base, cond = split_name(name)
        if cond is None:
            priors[name] = v
        elif cond in names:
            priors[name if len(conds) > 1 else base] = v
    par = _parametrisation(path, conds, FitSettings.from_section(cfg["fit"]), priors)
    return Problem(par, conds)


def load_fit_problem(path):
    """Validate a fit config and read its profiles; returns (Problem, cfg, input hashes)."""
    path = Path(path)
    cfg, priors, conds_raw = _read_fit_config(path)
    f = cfg["fit"]
    conds_raw = _condition_tables(path, cfg, conds_raw)
    options = segregation_options(cfg, str(path))
    st = FitSettings.from_section(f)
    conditions, hashes, cond_cfgs = [], {}, []
    for k, cr in enumerate(conds_raw):
        cond, cc, h = _load_condition(path, k, cr, cfg, (options, st))
        conditions.append(cond)
        cond_cfgs.append(cc)
        hashes.update(h)
    par = _parametrisation(path, conditions, st, priors)
    if f["profile_parameter"] is not None and f["profile_parameter"] not in par.names():
        raise ConfigError(
            f"{path}: [fit] profile_parameter = {f['profile_parameter']!r}: not a free "
            f"parameter ({', '.join(par.names())})"
        )
    cfg = {**cfg, "fit": {**f, "conditions": cond_cfgs}}
    return Problem(par, tuple(conditions)), cfg, hashes


def _read_fit_config(path: Path):
    """The validated config with its [fit] section and its defaults resolved, the priors, and
    the raw [[fit.condition]] tables (or None)."""
    raw = read_toml(path)
    fit_raw = raw.pop("fit", None)
    if fit_raw is None:
        raise ConfigError(f"{path}: missing section [fit]")
    if not isinstance(fit_raw, dict):
        raise ConfigError(f"{path}: fit must be a table [fit]")
    fit_raw = dict(fit_raw)
    priors = _read_priors(path, fit_raw.pop("priors", None))
    conds_raw = fit_raw.pop("condition", None)
    cfg = validate_config(raw, str(path))
    f = _validate({"fit": fit_raw}, {"fit": FIT_SCHEMA}, str(path), ("fit",))["fit"]
    f = {**f, **default_groups(f), "priors": {k: list(v) for k, v in priors.items()}}
    _check_fit_section(path, f)
    return {**cfg, "fit": f, "flow": _fit_flow(cfg["flow"], f)}, priors, conds_raw


def _check_fit_section(path, f):
    """Cross-key rules of [fit], with its free and fixed groups resolved."""
    readable = KINDS.with_tables()
    for u in f["use"]:
        if u not in readable:
            raise ConfigError(
                f"{path}: [fit] use entry {u!r}: must be one of {', '.join(readable)}"
            )
    for key in ("lambda_knots", "us_knots"):
        ks = f[key]
        if any(not 0.0 <= k <= 1.0 for k in ks) or np.any(np.diff(ks) <= 0) or len(ks) < 2:
            raise ConfigError(
                f"{path}: [fit] {key} = {ks}: need two or more increasing values in [0, 1]"
            )
    if {"concentration", "concentration_logit"} <= set(f["use"]):
        raise ConfigError(
            f"{path}: [fit] use = {f['use']}: 'concentration' and 'concentration_logit' read "
            "the same table; fit it once, as fractions or as log-odds"
        )
    if not any(KINDS[u].needs_solve for u in f["use"]):
        acting = ("diffusion_prefactor", "percolation_prefactor", "prefactor_froude")
        bad = [e for e in f["free"] if e in acting]
        if bad:
            raise ConfigError(
                f"{path}: [fit] free = {f['free']}: {bad[0]} only acts on concentration "
                "profiles; add 'concentration' (or 'concentration_logit') to use"
            )


def _fit_flow(flow: dict, f: dict) -> dict:
    """The [flow] the conditions' start models are built from, as a new table: the velocity
    model the fit's surface_velocity implies, and start values of Λ and u_m where ``flow``
    gives none. It is recorded as the config the models were built from, in params.json."""
    out = make_surface(f["surface_velocity"]).start_flow(flow)
    if out["Lambda"] is None and out["Lambda_knots"] is None:
        out["Lambda"] = 0.8  # only the start of Λ; the fit replaces it
    return out


def _condition_tables(path, cfg, conds_raw):
    """The [[fit.condition]] tables, or the one condition of [drum] and [fit] profiles_dir."""
    f = cfg["fit"]
    if conds_raw is None:
        if f["profiles_dir"] is None:
            raise ConfigError(f"{path}: [fit] needs profiles_dir (or [[fit.condition]] tables)")
        conds_raw = [{"name": cfg.get("name") or path.stem, "profiles_dir": f["profiles_dir"]}]
    elif f["profiles_dir"] is not None:
        raise ConfigError(
            f"{path}: [fit] profiles_dir and [[fit.condition]] both given; use one of them"
        )
    if not isinstance(conds_raw, list) or not conds_raw:
        raise ConfigError(f"{path}: [[fit.condition]] must be one or more tables")
    return conds_raw


def _load_condition(path, k, cr, cfg, how):
    """Condition ``k`` of the fit: its validated table, its base model, its observations, the
    δ rule and the sampling (``how`` = (segregation options, FitSettings)). Returns
    (Condition, its resolved table, input hashes)."""
    options, st = how
    rule_cls = st.delta_rule
    where = f"{path}: [[fit.condition]] #{k + 1}"
    cc = _validate({"c": cr}, {"c": CONDITION_SCHEMA}, where, ("c",))["c"]
    if (cc["profiles_dir"] is None) == (cc["analysis"] is None):
        raise ConfigError(f"{where}: give exactly one of profiles_dir and analysis")
    hashes = {}
    sources = {where} if any((cc.get(k) or 0.0) > 0.0 for k in InputErrors.KEYS) else set()
    if cc["analysis"] is not None:
        cc["analysis"] = str((path.parent / cc["analysis"]).resolve())
        measured, h_summary = _from_analysis(Path(cc["analysis"]), where)
        for key, value in measured.items():
            if cc.get(key) is None:
                cc[key] = value
                if key in InputErrors.KEYS and value > 0:
                    sources.add(f"{cc['analysis']}/summary.json")
        cc["profiles_dir"] = cc["analysis"]
        hashes[f"{cc['name']}/summary.json"] = h_summary
    cc["profiles_dir"] = str((path.parent / cc["profiles_dir"]).resolve())
    for k in InputErrors.KEYS:
        if cc.get(k) is None:
            cc[k] = cfg["drum"][k]
            if cc[k] > 0:
                sources.add(f"{path} [drum]")
    cc["input_errors_from"] = ", ".join(sorted(sources)) or "none given"
    base = model_from_config(_condition_cfg(cfg, cc), f"{where} ({cc['name']})")
    # Read by another rule than the analysis', δ carries the threshold's systematic as error.
    interface = rule_cls is not DepartureDepth
    try:
        obs, tables, h = read_profiles(cc["profiles_dir"], st.use, st.species, delta_sys=interface)
        table = Path(cc["profiles_dir"]) / LayerDepth.table.file
        recorded = table_threshold(table, tables.get("delta"))
    except ObservationError as exc:
        raise ConfigError(f"{path}: condition {cc['name']!r}: {exc}") from None
    hashes.update({f"{cc['name']}/{n}": v for n, v in h.items()})
    if cc.get("location_noise_m") is not None:
        obs = Observations(*obs.rows, location_noise=cc["location_noise_m"])
    rule = (
        rule_cls()
        if interface
        else DepartureDepth(_threshold(path, st.delta_threshold, recorded, table))
    )
    return Condition(cc["name"], base, obs, options, rule, st.sampling), cc, hashes


def _threshold(path, given, recorded, table):
    """The departure threshold of a condition's δ data: the table's, the config's, or
    `drumjax analyse`'s default."""
    if given is not None and recorded is not None and abs(given - recorded) > 1e-12:
        raise ConfigError(
            f"{path}: [fit] delta_threshold = {given!r}, but {table} was analysed with "
            f"delta_threshold = {recorded!r}; drop the key or re-analyse"
        )
    # Both are already in (0, 1): the schema bounds the key, table_threshold the column.
    for v in (given, recorded):
        if v is not None:
            return float(v)
    return DELTA_THRESHOLD


def condition_input_errors(cfg, name: str) -> InputErrors:
    """The measured inputs' ±1σ of condition ``name`` of a loaded fit config: its own keys,
    else its analysis' summary.json, else [drum]."""
    for cc in cfg["fit"]["conditions"]:
        if cc["name"] == name:
            return InputErrors.from_mapping(cc, cc.get("input_errors_from", "none given"))
    raise ConfigError(f"no condition {name!r} in the fit")


def fit_options(cfg) -> dict:
    """The keyword arguments of :func:`~drumjax.fitting.fit` that a config's [fit] sets."""
    return FitSettings.from_section(cfg["fit"]).fit_kwargs()


def run_fit_config(path, progress=None):
    """Load a fit config and fit it (multi-start if asked, then the profile likelihood if
    asked), compiling the solves its outputs need meanwhile. Returns (FitResult, Problem,
    cfg, hashes, profile or None)."""
    from .diagnostics import precompile_outputs
    from .optimise import fit_multistart, profile_likelihood

    problem, cfg, hashes = load_fit_problem(path)
    st = FitSettings.from_section(cfg["fit"])
    show = st.progress if progress is None else progress
    kw = st.fit_kwargs()
    # The outputs' solves compile on the second core while the fit compiles and runs.
    precompile_outputs(problem)
    res = fit_multistart(problem, starts=st.starts, progress=show, **kw)
    prof = None
    if st.profile_parameter is not None:
        prof = profile_likelihood(
            problem,
            res,
            st.profile_parameter,
            n=st.profile_points,
            span=st.profile_span,
            progress=show,
            **kw,
        )
    return res, problem, cfg, hashes, prof
