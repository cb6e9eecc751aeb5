"""Cross-validation: fit all conditions but one, predict the one left out, for each condition.

The left-out condition is predicted with the training fit's shared values (Λ(x), the u_m law,
k_D, k_p) and its own measured drum condition (rpm, fill, repose angle). Each prediction
carries every error it has: the measurement σ, the training fit's model discrepancy τ of its
kind with τ's own error, the parameter uncertainty propagated by the delta method,
sd_par² = g Σ_θ gᵀ, and the left-out condition's measured inputs' errors (rpm, fill, ξ) by
the same method, combined by :func:`~drumjax.fitting.bands.predictive_sd` as predict combines
its bands.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import jax.numpy as jnp
import numpy as np

from ..errors import ComputationError, InputError
from .bands import InputErrors, predictive_sd
from .config import condition_input_errors, fit_options, load_fit_problem, subproblem
from .extrapolation import (
    GROUPS,
    MIN_TAIL_ROWS,
    calibrate,
    interval_half_widths,
    model_coordinates,
    nested_calibrations,
    nested_sd,
)
from .kinds import KINDS
from .objective import Condition, Problem
from .parameters import parameter_name, split_name
from .report import fit_record
from .shared_discrepancy import read_shared

__all__ = [
    "VALIDATE_FILES",
    "run_validate",
    "predict_left_out",
    "validation_metrics",
    "coverage",
    "wilson_interval",
    "fold_params_names",
    "TARGETS",
]

#: The files ``drumjax validate`` writes besides one figure per condition.
VALIDATE_FILES = (
    "validation.json",
    "validation_metrics.csv",
    "validation_rows.csv",
    "extrapolation.json",
    "report.md",
)

#: What a transferable calibration should reach on a left-out condition: δ(x) within 10 % at
#: x/2L = 0.1-0.9, the fines centroid at mid-chord within 0.05 H_w, its peak C within 0.05.
TARGETS = {"delta_error_pct": 10.0, "centroid_error": 0.05, "peak_error": 0.05}


def _check_transferable(problem: Problem, path):
    par = problem.par
    if len(problem.conditions) < 2:
        raise InputError(f"{path}: validate needs two or more [[fit.condition]] tables")
    if par.surface.fitted and not par.surface.carries:
        raise InputError(
            f"{path}: [fit] surface_velocity = {par.surface.name!r} fits u_s per condition, which "
            "cannot be carried to a left-out one; use 'rheology' or 'law' (or 'none')"
        )
    if not par.share_lambda:
        raise InputError(
            f"{path}: [fit] share_lambda = false fits Λ(x) per condition, which cannot be "
            "carried to a left-out one"
        )
    if not par.share_prefactors:
        raise InputError(
            f"{path}: [fit] share_prefactors = false fits k_D and k_p per condition, which "
            "cannot be carried to a left-out one (the Froude laws, group prefactor_froude, can)"
        )
    if not par.share_creep and any(p.group == "creep" for p in par.params):
        raise InputError(
            f"{path}: [fit] share_creep = false fits the creep per condition, which cannot be "
            "carried to a left-out one"
        )


def predict_left_out(
    test: Problem,
    theta_train,
    names,
    cov_theta,
    tau: dict,
    *,
    k: int = 0,
    tau_se=None,
    inputs=None,
    shared=None,
):
    """Predictions at every observation of condition ``k`` of ``test`` from a fit that did not
    see it: ``theta_train``, ``names`` and ``cov_theta`` (θ and its covariance, in ``names``
    order) of the training fit, ``tau`` its discrepancy per kind and ``tau_se`` their errors,
    ``inputs`` the condition's :class:`InputErrors`, ``shared`` the training fit's shared
    misfit (:class:`~drumjax.fitting.shared_discrepancy.SharedDiscrepancy`). Parameters of
    ``test`` the training fit did not have (condition-level ones) stay at their start values
    with no variance.

    Returns (rows dict of numpy columns, held names, Jacobian of the predictions ∂p/∂θ, Σ_θ)."""
    par = test.par
    free = par.names()
    names = list(names)
    held = [n for n in free if n not in names]
    start = par.theta0()
    theta = np.asarray(
        [theta_train[names.index(n)] if n in names else start[i] for i, n in enumerate(free)]
    )
    cov = np.zeros((len(free), len(free)))
    idx = [(i, names.index(n)) for i, n in enumerate(free) if n in names]
    if idx:
        i1, i0 = (np.asarray(a) for a in zip(*idx, strict=True))
        cov[np.ix_(i1, i1)] = np.asarray(cov_theta)[np.ix_(i0, i0)]
    rows, Jp = condition_prediction_rows(
        test, k, theta, cov, tau, tau_se=tau_se, inputs=inputs, shared=shared
    )
    return rows, held, Jp, cov


def condition_prediction_rows(
    problem: Problem, k: int, theta, cov, tau: dict, *, tau_se=None, inputs=None, shared=None
):
    """The prediction rows of condition ``k`` of ``problem`` at ``theta`` (Σ_θ ``cov``, τ per
    kind ``tau`` with errors ``tau_se``, the condition's measured-input errors ``inputs``, the
    training fit's shared misfit ``shared``): the rows dict of numpy columns and the
    predictions' Jacobian ∂p/∂θ. ``predicted`` is the model less the shared misfit's mean
    (``predicted_model`` the model alone), and its sd is in the band (``sd_shared``). The
    residuals and Jacobian are those of the whole problem, so that every fold of one
    structure evaluates one compiled function; the band combines its parts by
    :func:`predictive_sd`, as predict's does."""
    start = sum(c.obs.count() for c in problem.conditions[:k])
    cond = problem.conditions[k]
    part = slice(start, start + cond.obs.count())
    r, J, Jin = (a[part] for a in problem.prediction_jacobians(theta, k))
    inputs = InputErrors() if inputs is None else inputs
    sd_in = inputs.vector()
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J)) and np.all(np.isfinite(Jin))):
        raise ComputationError(
            f"the prediction of condition {cond.name!r} is not finite at the training fit's "
            f"parameters ({int(np.sum(~np.isfinite(r)))} of {r.size} values, "
            f"{int(np.sum(~np.isfinite(J)) + np.sum(~np.isfinite(Jin)))} Jacobian entries): "
            "its model or steady solve failed there"
        )
    sigma = problem.sigmas()[part]
    cols = cond.obs.row_columns(cond.base.geometry)
    rows = {k: cols[k] for k in ("kind", "x_over_2L", "x_m", "y_m", "y_over_Hw")}
    rows["observed"] = cols["value"]
    rows["unit"] = cols["unit"]
    rows["predicted_model"] = rows["observed"] + sigma * r
    mu, sd_shared = _shared_at(shared, rows)
    rows["shared_discrepancy"] = mu
    rows["predicted"] = within_range(rows["kind"], rows["predicted_model"] - mu)
    Jp = sigma[:, None] * J
    rows["sigma"] = sigma
    rows["tau"] = np.asarray([tau.get(k, 0.0) for k in rows["kind"]])
    rows["tau_se"] = np.asarray([(tau_se or {}).get(k, 0.0) for k in rows["kind"]])
    rows["sd_param"] = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", Jp, cov, Jp), 0.0, None))
    rows["sd_inputs"] = np.sqrt(np.einsum("ij,j->i", (sigma[:, None] * Jin) ** 2, sd_in**2))
    rows["sd_shared"] = sd_shared
    rows["sd_model"] = predictive_sd(
        rows["sd_param"], rows["sd_inputs"], rows["tau"], rows["tau_se"], shared=sd_shared
    )
    rows["sd_predictive"] = predictive_sd(rows["sd_model"], sigma=sigma)
    rows["z"] = (rows["predicted"] - rows["observed"]) / rows["sd_predictive"]
    # The band and its z without the shared misfit, for the coverage it had before.
    plain = predictive_sd(
        rows["sd_param"], rows["sd_inputs"], rows["tau"], rows["tau_se"], sigma=sigma
    )
    rows["z_without_shared"] = (rows["predicted_model"] - rows["observed"]) / plain
    return rows, Jp


def within_range(kinds, values):
    """``values`` held to the range each row's kind's measurement lies in (a fraction in
    [0, 1], a depth ≥ 0)."""
    out = np.asarray(values, float).copy()
    kinds = np.asarray(kinds).astype(str)
    for kind in set(kinds.tolist()):
        rng = KINDS[kind].value_range if kind in KINDS else None
        if rng is not None:
            m = kinds == kind
            out[m] = np.clip(out[m], *rng)
    return out


def _shared_at(shared, rows):
    """(μ, sd) of the shared misfit at each row, by kind (zeros without one)."""
    n = len(rows["kind"])
    mu, sd = np.zeros(n), np.zeros(n)
    if shared is None:
        return mu, sd
    kinds = np.asarray(rows["kind"]).astype(str)
    for kind in set(kinds.tolist()):
        m = kinds == kind
        mu[m], sd[m] = shared.at(kind, rows, m)
    return mu, sd


def validation_metrics(rows, Jp, cov):
    """Per kind: n, RMS prediction error against the median measured σ, χ²/n against σ alone,
    σ and τ, and the full predictive sd, and the fraction within ±2 predictive sd; δ(x) errors
    in % at x/2L = 0.1-0.9; the mid-chord peak C and fines centroid (y/H_w), measured and
    predicted, each with the parameter sd of the prediction."""
    out = {}
    kinds = rows["kind"]
    err = rows["predicted"] - rows["observed"]
    for k in KINDS:
        m = kinds == k
        if not m.any():
            continue
        s, t, sp = rows["sigma"][m], rows["tau"][m], rows["sd_predictive"][m]
        out[k] = {
            "n": int(m.sum()),
            "unit": KINDS[k].unit,
            "rms_error": float(np.sqrt(np.mean(err[m] ** 2))),
            "median_sigma": float(np.median(s)),
            "rms_error_over_median_sigma": float(np.sqrt(np.mean(err[m] ** 2)) / np.median(s)),
            "chi2_per_n_sigma": float(np.mean((err[m] / s) ** 2)),
            "chi2_per_n_sigma_tau": float(np.mean(err[m] ** 2 / (s**2 + t**2))),
            "chi2_per_n_predictive": float(np.mean((err[m] / sp) ** 2)),
            "within_2sd": float(np.mean(np.abs(err[m]) <= 2 * sp)),
        }
    for k in out:
        out[k].update(KINDS[k].metrics(rows, kinds == k, Jp, cov))
    return out


#: The fraction of a normal variable within ±1 and ±2 standard deviations.
NOMINAL = {"within_1sd": 0.6826894921370859, "within_2sd": 0.9544997361036416}


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k/n (95 % for the default z)."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (float(max(0.0, mid - half)), float(min(1.0, mid + half)))


def coverage(folds, z_key: str = "z", intervals=None) -> dict:
    """Per kind, pooled over the folds' held-out rows: n, the fractions within ±1 and ±2
    predictive sd, their Wilson 95 % intervals, the mean z (predicted − observed)/sd_pred (the
    rows' column ``z_key``), and whether each nominal rate (68.3 %, 95.4 %) lies inside its
    interval; and, since a fold's rows share its fit's errors, each fold's mean z and a
    Student-t 95 % interval of their mean over the folds (``mean_z_fold_ci95``). With
    ``intervals``, a pair of the rows' columns, "within 1 sd" and "within 2 sd" mean within
    those half-widths of the central 68.27 % and 95.45 % intervals instead."""
    from .repose import t_quantile

    def pooled(key):
        return np.concatenate([np.asarray(f["rows"][key], float) for f in folds])

    z = pooled(z_key) if folds else []
    kinds = np.concatenate([np.asarray(f["rows"]["kind"], str) for f in folds]) if folds else []
    # |error| / half-width for each claim: ≤ 1 is inside it.
    if intervals is None:
        ratio = {"within_1sd": np.abs(z), "within_2sd": np.abs(z) / 2.0}
    else:
        err = pooled("predicted") - pooled("observed")
        ratio = {
            "within_1sd": np.abs(err) / pooled(intervals[0]),
            "within_2sd": np.abs(err) / pooled(intervals[1]),
        }
    out = {}
    for k in KINDS:
        mk = np.asarray(kinds) == k
        zk = np.asarray(z)[mk]
        if zk.size == 0:
            continue
        n = int(zk.size)
        row = {"n": n, "mean_z": float(np.mean(zk))}
        for key in ("within_1sd", "within_2sd"):
            hits = int(np.sum(ratio[key][mk] <= 1.0))
            lo, hi = wilson_interval(hits, n)
            row[key] = hits / n
            row[f"ci95_{key[-3:]}"] = [lo, hi]
            row[f"{key}_covers"] = bool(lo <= NOMINAL[key] <= hi)
        per = {}
        for i, f in enumerate(folds):
            zf = np.asarray(f["rows"][z_key], float)[np.asarray(f["rows"]["kind"], str) == k]
            if zf.size:
                per[str(f.get("left_out", i))] = float(np.mean(zf))
        row["mean_z_by_fold"] = per
        if len(per) > 1:
            m = np.asarray(list(per.values()))
            half = t_quantile(0.975, m.size - 1) * float(np.std(m, ddof=1)) / np.sqrt(m.size)
            row["mean_z_fold_ci95"] = [float(m.mean() - half), float(m.mean() + half)]
        out[k] = row
    return out


def concentration_metrics(metrics) -> dict:
    """A fold's mid-chord peak and centroid metrics, from whichever kind of concentration it
    fitted ({} for none)."""
    return next((m for m in metrics.values() if "centroid_error" in m), {})


def _targets(metrics):
    got = {}
    d = metrics.get("delta", {})
    if "delta_error_pct_max" in d:
        got["delta_error_pct"] = d["delta_error_pct_max"] <= TARGETS["delta_error_pct"]
    c = concentration_metrics(metrics)
    if "centroid_error" in c:
        got["centroid_error"] = abs(c["centroid_error"]) <= TARGETS["centroid_error"]
        got["peak_error"] = abs(c["peak_error"]) <= TARGETS["peak_error"]
    return got


def _renamed(priors, local):
    out = {}
    for name, v in priors.items():
        base, cond = split_name(name)
        out[parameter_name(base, local[cond]) if cond in local else name] = v
    return out


def _cache_settings():
    import jax

    from ..compile_cache import cache_in_use

    return cache_in_use(), jax.config.jax_persistent_cache_min_compile_time_secs


def _worker_start(cache_dir, min_compile_s):
    """A fold worker uses the parent's compilation cache: a spawned process starts with JAX's
    defaults, and without this every validate run would compile each fold's fit afresh."""
    if cache_dir:
        from ..compile_cache import enable_compilation_cache

        enable_compilation_cache(cache_dir, min_compile_s)


def shares_one_structure(problem: Problem) -> bool:
    """Whether every fold can be the whole ``problem`` with its left-out condition's weight
    at zero: no free parameter belongs to one condition, and every kind is observed in every
    condition (so each training fit has the same parameters and discrepancies as the whole).
    Then all folds are one structure, compiled once."""
    if any(split_name(n)[1] is not None for n in problem.par.names()):
        return False
    kinds = set(problem.kinds())
    return all(set(c.obs.names()) == kinds for c in problem.conditions)


def _fold_problems(problem, cfg, config, left):
    """(training problem, prediction problem, index of ``left`` in it, the function that gives
    a training parameter's name as reported, the config the training fit runs with)."""
    names = [c.name for c in problem.conditions]
    if shares_one_structure(problem):
        train = Problem(
            problem.par,
            tuple(
                Condition(c.name, c.base, c.obs, c.options, c.delta_rule, c.sampling, w)
                for c, w in zip(problem.conditions, (float(n != left) for n in names), strict=True)
            ),
        )
        return train, problem, names.index(left), (lambda n: n), cfg
    # Fold-local condition names: the training fits of all folds then have one structure, so
    # folds whose data have the same shapes share one compiled fit (in one process).
    others = [n for n in names if n != left]
    local = {n: f"train{i}" for i, n in enumerate(others)} | {left: "test"}
    problem = Problem(
        problem.par,
        tuple(
            Condition(local[c.name], c.base, c.obs, c.options, c.delta_rule, c.sampling)
            for c in problem.conditions
        ),
    )
    cfg = {**cfg, "fit": {**cfg["fit"], "priors": _renamed(cfg["fit"]["priors"], local)}}
    train = subproblem(problem, cfg, [local[n] for n in others], config)
    test = subproblem(problem, cfg, ["test"], config)
    back = {v: k for k, v in local.items() if k != left}

    def named(k):
        base, cond = split_name(k)
        return parameter_name(base, back.get(cond, cond))

    return train, test, 0, named, cfg


def _precompile_predictions(problem: Problem):
    """Start compiling, on a background thread, the whole problem's residuals and Jacobians
    (in θ and in the measured inputs) that every fold's predictions evaluate
    (:func:`condition_prediction_rows`), so that it compiles while the first fold fits;
    returns the thread."""
    from ..compile_cache import callback_free_checks, compile_in_background
    from .objective import FitArgs, residuals, residuals_and_jacobians

    theta = jnp.asarray(problem.par.theta0(), float)
    # Traced as Problem.prediction_jacobians traces it, so that the call finds this program.
    with callback_free_checks():
        lowered = residuals_and_jacobians.lower(
            residuals, theta, FitArgs.of(problem), problem._which(0)
        )
    return compile_in_background([lowered])


def _repose_fold(record: dict, left: str, base) -> dict:
    """The left-out condition's ξ as the fold's μ(I) law predicts it (degrees, ±1σ), against
    its measured ξ; or why the fold cannot predict it."""
    from .repose import predict_repose_angle
    from .surfaces import mean_diameter

    measured = float(np.degrees(base.repose_angle))
    try:
        pred = predict_repose_angle(
            {**record, "_path": f"the fold without {left}"},
            float(base.flow.omega),
            float(mean_diameter(base.material)),
        )
    except InputError as exc:
        return {"measured_deg": measured, "not_predicted": str(exc)}
    return {
        "measured_deg": measured,
        "predicted_deg": pred.value_deg,
        "sd_deg": pred.sd_deg,
        "half_width_95_deg": pred.record["half_width_95_deg"],
        # As the rows' z: negative where the prediction is low.
        "z": (pred.value_deg - measured) / pred.sd_deg,
    }


def _repose_md(res) -> list[str]:
    """report.md's table of each fold's predicted ξ, where its fit has a μ(I) law."""
    folds = [f for f in res["folds"] if "predicted_deg" in f.get("repose_angle", {})]
    if not folds:
        return []
    lines = [
        "",
        "The repose angle ξ each fold's μ(I) law predicts for the condition it left out "
        "(`drumjax predict --params` where NEW.toml omits it), against the measured ξ:",
        "",
        "| left out | measured ξ (°) | predicted (°) | ±1σ | 95 % half-width | z |",
        "|---|---|---|---|---|---|",
    ]
    for f in folds:
        r = f["repose_angle"]
        lines.append(
            f"| {f['left_out']} | {r['measured_deg']:.2f} | {r['predicted_deg']:.2f} | "
            f"{r['sd_deg']:.2f} | {r['half_width_95_deg']:.2f} | {r['z']:+.2f} |"
        )
    return lines


def _fold_fit(res, of_training) -> dict:
    """A fold's training fit in validation.json: its values and errors (``of_training`` keeps
    the training conditions' names), τ, convergence and its u_m law, if any."""
    return {
        "values": of_training(res.values),
        "stderr": of_training(res.stderr),
        "fixed": of_training(res.fixed),
        "tau": res.tau,
        "tau_stderr": res.tau_stderr,
        "converged": res.converged,
        "reduced_chi2": res.reduced_chi2,
        "steps": res.steps,
        "wall_s": res.wall_s,
        "warnings": res.warnings,
        "u_law": {n: v for n, v in res.values.items() if n.startswith("u_law")},
    }


def _fold_place(base, train) -> dict:
    """Where a fold's left-out drum lies: its model coordinates against the training
    conditions' (the extrapolation check's groups) and its rpm, fill and radius."""
    geo, flow = base.geometry, base.flow
    training = [model_coordinates(c.base).tolist() for c in train.conditions if float(c.weight) > 0]
    return {
        "groups": {"point": model_coordinates(base).tolist(), "training": training},
        "drum": {
            "rpm": float(flow.omega) * 60.0 / (2.0 * np.pi),
            "fill": float(geo.fill),
            "radius_m": float(geo.radius),
        },
    }


def _left_out(config, left, progress, loaded=None):
    """One fold: fit every condition but ``left``, then predict ``left``. Runs in a worker
    process or in this one (``loaded``: the config's ``load_fit_problem``, read once for all
    folds); returns plain data only (it crosses a process boundary)."""
    from .optimise import fit_multistart

    t0 = time.perf_counter()
    problem, cfg, hashes = load_fit_problem(config) if loaded is None else loaded
    names = [c.name for c in problem.conditions]
    others = [n for n in names if n != left]
    train, test, k, named, cfg = _fold_problems(problem, cfg, config, left)
    if progress:
        print(f"  [without {left}] fitting {', '.join(others)} ...", file=sys.stderr)
    res = fit_multistart(train, starts=cfg["fit"]["starts"], progress=progress, **fit_options(cfg))
    theta = np.asarray(res.theta)[: len(res.names)]
    inputs = condition_input_errors(cfg, left)
    record = fit_record(res, train, cfg, hashes, config, diagnostics=False)
    rows, held, Jp, cov = predict_left_out(
        test,
        theta,
        res.names,
        res.covariance_theta,
        res.tau,
        k=k,
        tau_se=res.tau_stderr,
        inputs=inputs,
        shared=read_shared(record),
    )
    metrics = validation_metrics(rows, Jp, cov)
    if progress:
        print(
            f"  [without {left}] predicted {left} ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
        )
    cond = test.conditions[k]

    def of_training(d):
        renamed = {named(n): v for n, v in d.items()}
        return {n: v for n, v in renamed.items() if split_name(n)[1] != left}

    record["validation_fold"] = {
        "left_out": left,
        "trained_on": others,
        "note": f"the training fit of `drumjax validate`'s fold that left out {left}: "
        f"`drumjax predict --params` with it at {left}'s drum condition gives that fold's "
        "predictive bands",
    }
    return {
        "left_out": left,
        "trained_on": others,
        **_fold_place(cond.base, train),
        "fit": _fold_fit(res, of_training),
        "held_at_start": held,
        "input_errors": inputs.to_dict(),
        "repose_angle": _repose_fold(record, left, cond.base),
        "metrics": metrics,
        "targets_met": _targets(metrics),
        "rows": {k: v.tolist() for k, v in rows.items()},
        "wall_s": time.perf_counter() - t0,
        "params": record,
    }


def run_validate(config, workers=None, progress=print, verbose=False) -> dict:
    """Leave-one-out cross-validation of the fit ``config``: for each condition, fit the
    others and predict it. By default (``workers`` None or 1) the folds run here, one after
    another, and share one compiled fit where :func:`shares_one_structure`; ``workers`` > 1
    runs that many worker processes, each compiling its own."""
    loaded = load_fit_problem(config)
    problem, cfg, _ = loaded
    _check_transferable(problem, config)
    names = [c.name for c in problem.conditions]
    # XLA already compiles and runs one fit on every core: on 2 cores two folds at once took
    # 2.6 times as long each as one alone, so processes pay only with many cores.
    workers = 1 if workers is None else max(1, min(workers, len(names)))
    shared = workers == 1 and shares_one_structure(problem)
    t0 = time.perf_counter()
    if progress:
        how = (
            "one after another, sharing one compiled fit (the first fold compiles it: a minute "
            "or two with concentration)"
            if shared
            else f"{workers} at a time (each fold compiles its own fit first: minutes with "
            "concentration)"
        )
        progress(
            f"cross-validating {len(names)} conditions ({', '.join(names)}): one fit of the "
            f"others per condition, {how} ..."
        )
    if shared:
        _precompile_predictions(problem)
    if workers == 1:
        folds = []
        for n in names:
            folds.append(_left_out(str(config), n, verbose, loaded))
            if progress:
                progress(f"left out {n}: done")
    else:
        cache = _cache_settings()
        with ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_worker_start, initargs=cache
        ) as pool:
            futs = [pool.submit(_left_out, str(config), n, verbose) for n in names]
            folds = []
            for n, f in zip(names, futs, strict=True):
                folds.append(f.result())
                if progress:
                    progress(f"left out {n}: done")
    extrapolation = extrapolate(folds)
    return {
        "config": str(config),
        "conditions": names,
        "targets": TARGETS,
        "folds": folds,
        "coverage": coverage(folds),
        "coverage_without_shared": coverage(folds, "z_without_shared"),
        "coverage_extrapolating": coverage(folds, "z_extrapolating"),
        "coverage_intervals": coverage(
            folds,
            "z_extrapolating",
            ("half_width_68_extrapolating", "half_width_95_extrapolating"),
        ),
        "extrapolation": extrapolation,
        "workers": workers,
        "one_structure": shared,
        "wall_s": time.perf_counter() - t0,
        "fit": {k: cfg["fit"][k] for k in ("use", "surface_velocity", "error_model", "free")},
    }


def _evidence(f) -> dict:
    rows = f["rows"]
    return {
        "name": f["left_out"],
        "point": np.asarray(f["groups"]["point"], float),
        "training": np.asarray(f["groups"]["training"], float),
        "kind": np.asarray(rows["kind"]).astype(str),
        "residual": np.asarray(rows["predicted"], float) - np.asarray(rows["observed"], float),
        "sigma": np.asarray(rows["sigma"], float),
        "sd_model": np.asarray(rows["sd_model"], float),
    }


def extrapolate(folds) -> dict:
    """Fit the extrapolation discrepancy (:mod:`~drumjax.fitting.extrapolation`) to all folds'
    held-out rows, for predict; and give each fold's rows the band it widens to by a
    calibration on the other folds alone (columns ``sd_extrapolation``,
    ``sd_predictive_extrapolating``, ``z_extrapolating`` and its intervals'
    ``half_width_68_extrapolating``, ``half_width_95_extrapolating``), whose coverage is then
    measured on rows no part of its band was fitted to. Returns the calibration's dict."""
    evidence = [_evidence(f) for f in folds]
    cals = nested_calibrations(evidence)
    for f, ext, cal in zip(folds, nested_sd(evidence, calibrations=cals), cals, strict=True):
        rows = f["rows"]
        sd = predictive_sd(rows["sd_predictive"], ext)
        err = np.asarray(rows["predicted"]) - np.asarray(rows["observed"])
        rows["sd_extrapolation"] = ext.tolist()
        rows["sd_predictive_extrapolating"] = sd.tolist()
        rows["z_extrapolating"] = (err / sd).tolist()
        kinds = np.asarray(rows["kind"]).astype(str)
        h68, h95 = np.empty_like(sd), np.empty_like(sd)
        for k in set(kinds.tolist()):
            m = kinds == k
            h68[m], h95[m] = interval_half_widths(cal, k, sd[m])
        rows["half_width_68_extrapolating"] = h68.tolist()
        rows["half_width_95_extrapolating"] = h95.tolist()
    cal = calibrate(evidence).to_dict()
    cal["points"] = {
        f["left_out"]: dict(zip(GROUPS, f["groups"]["point"], strict=True)) for f in folds
    }
    return cal


def metrics_table(res):
    """One row per (left-out condition, kind) of the fold metrics (a DataFrame)."""
    import pandas as pd

    out = []
    for f in res["folds"]:
        for kind, m in f["metrics"].items():
            out.append({"left_out": f["left_out"], "kind": kind, **m})
    return pd.DataFrame(out)


def _unit(u):
    return "" if u == "1" else f" {u}"


def _coverage_md(cov, band="sd_pred"):
    """The report's coverage table, pooled over folds, and a line per kind and width where the
    nominal rate falls outside the binomial 95 % interval or |mean z| exceeds 0.3."""
    lines = [
        "",
        f"Coverage of the predictive band {band}, pooled over the folds (Wilson 95 % intervals; "
        "nominal 68.3 % within 1 sd, 95.4 % within 2 sd):",
        "",
        "| kind | n | within 1 sd | 95 % interval | within 2 sd | 95 % interval | mean z | "
        "mean of the folds' mean z (t 95 %) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    fails = []
    for kind, c in cov.items():
        lo1, hi1 = c["ci95_1sd"]
        lo2, hi2 = c["ci95_2sd"]
        lines.append(
            f"| {kind} | {c['n']} | {c['within_1sd']:.1%} | {lo1:.1%}–{hi1:.1%} | "
            f"{c['within_2sd']:.1%} | {lo2:.1%}–{hi2:.1%} | {c['mean_z']:+.2f} | {_fold_ci(c)} |"
        )
        for key, label in (("within_1sd", "1 sd"), ("within_2sd", "2 sd")):
            if not c[f"{key}_covers"]:
                side = "too narrow" if c[key] < NOMINAL[key] else "too wide"
                fails.append(
                    f"- {kind}: {c[key]:.1%} within {label}, against {NOMINAL[key]:.1%}: the "
                    f"band is {side}"
                )
        if abs(c["mean_z"]) > 0.3:
            sign = "over" if c["mean_z"] > 0 else "under"
            ci = c.get("mean_z_fold_ci95")
            within = (
                ""
                if ci is None
                else f"; over the folds' own means, t 95 % ({ci[0]:+.2f}, {ci[1]:+.2f}), which "
                + ("holds 0" if ci[0] <= 0.0 <= ci[1] else "excludes 0")
            )
            fails.append(
                f"- {kind}: mean z {c['mean_z']:+.2f}: the predictions are biased ({sign})" + within
            )
    lines += ["", "Where coverage fails:" if fails else "Coverage holds for every kind.", ""]
    return lines + fails


def _fold_ci(c) -> str:
    ci = c.get("mean_z_fold_ci95")
    return "–" if ci is None else f"{np.mean(ci):+.2f} ({ci[0]:+.2f}, {ci[1]:+.2f})"


def _extrapolation_md(res):
    ext = res["extrapolation"]
    amp = ", ".join(f"{k} {v:.3g}" for k, v in ext["amplitude"].items())
    vs = ", ".join(f"{e['left_out']} {e['v']:.3g}" for e in ext["evidence"])
    bound = ", at the end of the range tried" if ext["length_at_bound"] else ""
    lines = [
        "",
        "## Widened for extrapolation",
        "",
        "Each left-out condition lies away from the ones its fold was fitted on, in the groups "
        f"{', '.join(ext['groups'])}. A Gaussian process over these groups (length "
        f"ℓ = {ext['length']:.3g}{bound}) gives each fold a variance v ({vs}) that widens the "
        f"band's model part to sd_model √(1 + a² v); fitted to all folds, a = {amp}. "
        "extrapolation.json holds this calibration for `drumjax predict --extrapolation`.",
        "",
        "The coverage below uses, for each fold, a and ℓ fitted to the other folds alone.",
    ]
    lines += _coverage_md(res["coverage_extrapolating"], "widened for extrapolation")
    if "coverage_intervals" not in res:
        return lines
    tails = ", ".join(
        f"{k} c = {t['scale']:.3g}, ν = " + ("∞" if t["dof"] is None else f"{t['dof']:.3g}")
        for k, t in ext.get("tails", {}).items()
    )
    lines += [
        "",
        "## Intervals with the held-out misfit's tails",
        "",
        "The held-out misfit, standardised by the widened band, is fitted per kind by c·t_ν "
        f"(on all folds: {tails}; Gaussian for a kind with fewer than {MIN_TAIL_ROWS} rows). "
        "The bands' claims are its central 68.27 % and 95.45 % intervals, predict's "
        "*_half_width_68 and *_half_width_95 columns. Below, each fold's tails are fitted to "
        'the other folds alone; "within 1 sd" and "within 2 sd" mean within those intervals.',
    ]
    return lines + _coverage_md(res["coverage_intervals"], "as 68.27 % and 95.45 % intervals")


def _report_md(res):
    lines = [
        f"# Cross-validation of `{res['config']}`",
        "",
        "Each condition was left out in turn, the others fitted, and the left-out one predicted "
        "from the shared values and its own drum condition. "
        "sd_pred² = σ² + τ² + se(τ)² + sd_par² + sd_in² + sd_shared², and the prediction is the "
        "model less the misfit the training conditions share at the row's place in the bed "
        "(its posterior sd is sd_shared).",
        "",
        "| left out | rpm | fill | kind | n | RMS error | median σ | χ²/n (σ) | χ²/n (σ, τ) | "
        "χ²/n (pred) | within 2 sd |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in res["folds"]:
        for kind, m in f["metrics"].items():
            lines.append(
                f"| {f['left_out']} | {f['drum']['rpm']:.2f} | {f['drum']['fill']:.3f} | {kind} | "
                f"{m['n']} | {m['rms_error']:.3g}{_unit(m['unit'])} | {m['median_sigma']:.3g} | "
                f"{m['chi2_per_n_sigma']:.3g} | {m['chi2_per_n_sigma_tau']:.3g} | "
                f"{m['chi2_per_n_predictive']:.3g} | {m['within_2sd']:.0%} |"
            )
    lines += [
        "",
        "| left out | δ error max (%) | at x/2L | δ error RMS (%) | peak C meas. | peak C pred. "
        "| centroid meas. (y/H_w) | centroid pred. | targets met |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in res["folds"]:
        d = f["metrics"].get("delta", {})
        c = concentration_metrics(f["metrics"])

        def num(dct, k, fmt=".3g"):
            return format(dct[k], fmt) if k in dct else "–"

        met = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in f["targets_met"].items())
        lines.append(
            f"| {f['left_out']} | {num(d, 'delta_error_pct_max', '.1f')} | "
            f"{num(d, 'delta_error_pct_max_at_x_over_2L', '.2f')} | "
            f"{num(d, 'delta_error_pct_rms', '.1f')} | {num(c, 'peak_observed')} | "
            f"{num(c, 'peak_predicted')} ± {num(c, 'peak_predicted_sd_param', '.2g')} | "
            f"{num(c, 'centroid_observed_y_over_Hw')} | "
            f"{num(c, 'centroid_predicted_y_over_Hw')} ± "
            f"{num(c, 'centroid_predicted_sd_param', '.2g')} | {met or '–'} |"
        )
    lines += _coverage_md(res["coverage"])
    if "coverage_without_shared" in res:
        lines += ["", "Without the shared misfit (the model itself, its band without sd_shared):"]
        lines += _coverage_md(res["coverage_without_shared"], "without the shared misfit")
    lines += _extrapolation_md(res)
    lines += _repose_md(res)
    lines += ["", "Training fits:", ""]
    for f in res["folds"]:
        v = f["fit"]["values"]
        shown = (*f["fit"]["u_law"], "diffusion_prefactor", "percolation_prefactor")
        fitted = ", ".join(f"{n} = {v[n]:.4g}" for n in shown if n in v)
        lines.append(
            f"- without {f['left_out']} (on {', '.join(f['trained_on'])}): {fitted}; "
            f"converged {f['fit']['converged']}, {f['fit']['steps']} steps, "
            f"{f['wall_s']:.0f} s"
            + (f"; held at start: {', '.join(f['held_at_start'])}" if f["held_at_start"] else "")
        )
    return "\n".join(lines) + "\n"


def figure_names(conditions):
    """The figure stems ``write_validation`` draws, one per condition."""
    return [f"validate_{c}" for c in conditions]


def fold_params_names(conditions) -> list[str]:
    """The params.json of each fold's training fit, by left-out condition."""
    return [f"params_without_{c}.json" for c in conditions]


def write_validation(res, folder, figures=None) -> list[str]:
    """Write the cross-validation into ``folder``: validation.json, the metrics and rows
    tables, report.md and one figure per left-out condition; returns the file names."""
    from pathlib import Path

    import pandas as pd

    from ..plots import plot_left_out, save_figure
    from ..provenance import write_json

    folder = Path(folder)
    drop = ("rows", "params")
    slim = {**res, "folds": [{k: v for k, v in f.items() if k not in drop} for f in res["folds"]]}
    write_json(folder / "validation.json", slim)
    for f, name in zip(res["folds"], fold_params_names(res["conditions"]), strict=True):
        write_json(folder / name, f["params"])
    metrics_table(res).to_csv(folder / "validation_metrics.csv", index=False)
    rows = pd.concat(
        [pd.DataFrame(f["rows"]).assign(left_out=f["left_out"]) for f in res["folds"]],
        ignore_index=True,
    )
    rows.to_csv(folder / "validation_rows.csv", index=False)
    write_json(folder / "extrapolation.json", {"validation": res["config"], **res["extrapolation"]})
    (folder / "report.md").write_text(_report_md(res))
    written = [*VALIDATE_FILES, *fold_params_names(res["conditions"])]
    for f, stem in zip(res["folds"], figure_names(res["conditions"]), strict=True):
        fig = plot_left_out(f)
        written += save_figure(fig, folder, stem, figures)
    return written
