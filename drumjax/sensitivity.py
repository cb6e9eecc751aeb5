"""Sensitivities of the model's headline outputs, by autodiff through the implicit solve.

Inputs (a flat dict of scalars, SI): Λ knots ``Lambda[s]``, ``u_m_m_s``, the prefactors
``diffusion_prefactor`` and ``percolation_prefactor``, the packing constants ``m_over_n``,
``k_av``, ``k_lt``, ``e_bar`` (closure constants of Eq. 8c/7b), and the operating conditions
``rpm``, ``fill``, ``size_ratio`` d_s/d_l (d_l held), ``fines_fraction`` C_f0,
``restitution`` e_p and ``friction`` μ_p. Outputs: δ at mid-chord (m), the mid-chord peak fines
concentration and its y/H_w, (t_br)_S and (t_br)_L (s, Eq. 15-17 with the passive-side
interface concentration), their ratio, and the segregation index.

Elasticities are d ln y / d ln θ. Sweeps evaluate the outputs (and their Jacobians) over a
batch of input sets with ``vmap``, the batch axis sharded across devices (``jax.sharding``).
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .closures import Material, PackingConstants
from .errors import ComputationError, InputError
from .fitting.parameters import LAW_NAMES, Parametrisation
from .model import DrumModel
from .segregation.options import SegregationOptions, as_options

__all__ = [
    "PARAMETERS",
    "CONDITIONS",
    "OUTPUTS",
    "base_inputs",
    "model_at",
    "headline_outputs",
    "make_output_fn",
    "sensitivities",
    "fd_jacobian",
    "fit_influence",
    "sweep",
    "run_sensitivity",
    "write_sensitivity",
]

PARAMETERS = (
    "u_m_m_s",
    "diffusion_prefactor",
    "percolation_prefactor",
    "m_over_n",
    "k_av",
    "k_lt",
    "e_bar",
)
CONDITIONS = ("rpm", "fill", "size_ratio", "fines_fraction", "restitution", "friction")
OUTPUTS = (
    "delta_mid_m",
    "peak_concentration",
    "peak_y_over_Hw_mid",
    "turnover_small_s",
    "turnover_large_s",
    "turnover_ratio",
    "segregation_index",
)


def base_inputs(model: DrumModel, lambda_knots=(0.1, 0.3, 0.5, 0.7, 0.9), law=None) -> dict:
    """The input dict of ``model`` (Λ sampled at ``lambda_knots``; u_m is u_s at mid-chord, or,
    with a :class:`~drumjax.transfer.SurfaceVelocityLaw` ``law``, the law's three parameters,
    so that u_m follows rpm and fill through it)."""
    flow, mat = model.flow, model.material
    lam = np.asarray(flow.Lambda(jnp.asarray(lambda_knots)))
    out = {f"Lambda[{k:g}]": float(v) for k, v in zip(lambda_knots, lam, strict=True)}
    if law is None:
        out["u_m_m_s"] = float(flow.surface_velocity_at(model.geometry.half_chord))
    else:
        vals = (law.u_ref, law.exponent, law.fill_exponent)
        out.update({n: float(v) for n, v in zip(LAW_NAMES, vals, strict=True)})
    out["diffusion_prefactor"] = float(model.diffusion.prefactor)
    out["percolation_prefactor"] = float(model.percolation.prefactor)
    pk = mat.packing
    out.update(
        m_over_n=float(pk.m_over_n), k_av=float(pk.k_av), k_lt=float(pk.k_lt), e_bar=float(pk.e_bar)
    )
    out.update(
        rpm=float(flow.omega) * 60.0 / (2.0 * np.pi),
        fill=float(model.geometry.fill),
        size_ratio=float(mat.size_ratio),
        fines_fraction=float(mat.fines_fraction),
        restitution=float(mat.restitution),
        friction=float(mat.friction),
    )
    return out


def model_at(base: DrumModel, x: dict, lambda_knots) -> DrumModel:
    """``base`` with every input of ``x`` applied (u_s = u_m × the paper's Fig. 9 shape)."""
    mat0 = base.material
    packing = PackingConstants(x["m_over_n"], x["k_av"], x["k_lt"], x["e_bar"])
    mat = Material(
        d_small=x["size_ratio"] * mat0.d_large,
        d_large=mat0.d_large,
        fines_fraction=x["fines_fraction"],
        particle_density=mat0.particle_density,
        restitution=x["restitution"],
        friction=x["friction"],
        drag_coefficient=mat0.drag_coefficient,
        fluid_density=mat0.fluid_density,
        packing=packing,
    )
    perc = eqx.tree_at(lambda p: p.material, base.percolation, mat)
    diff = eqx.tree_at(lambda d: d.material, base.diffusion, mat)
    m = DrumModel(base.flow, mat, perc, diff, base.repose_angle, base.friction_angle)
    # The flow and the prefactors through the fit's own parameter map, so that a sensitivity
    # at fitted values is the fitted model.
    surface = "law" if LAW_NAMES[0] in x else "paper"
    floor = base.flow.surface_floor
    par = Parametrisation((), ("c",), tuple(lambda_knots), 0.0, surface, (), True, floor)
    return par.apply(x, m, "c")[0]


def headline_outputs(model: DrumModel, options: SegregationOptions | None = None) -> dict:
    """The headline outputs (see the module docstring) of ``model``, plus ``solve_ok`` (1.0 when
    the steady solve converged), as JAX scalars."""
    from .segregation import solve_steady, steady_outputs

    sol = solve_steady(model, options, throw=False)
    o = steady_outputs(sol, model)
    out = {k: o[k] for k in OUTPUTS if k in o}
    out["delta_mid_m"] = model.flow.delta(model.geometry.half_chord)
    out["solve_ok"] = (sol.result == optx.RESULTS.successful).astype(float)
    return {k: out[k] for k in (*OUTPUTS, "solve_ok")}


def make_output_fn(base: DrumModel, names, lambda_knots, options):
    """Factory: f(vector of the inputs ``names``, rest dict) -> vector of OUTPUTS + solve_ok."""
    names = tuple(names)

    def f(v, rest):
        x = {**rest, **dict(zip(names, v, strict=True))}
        o = headline_outputs(model_at(base, x, lambda_knots), options)
        return jnp.stack([o[k] for k in (*OUTPUTS, "solve_ok")])

    return f


def _outputs_and_jacobian(base, v, rest, names, lambda_knots, options, *, gradients):
    f = make_output_fn(base, names, lambda_knots, options)
    if not gradients:
        y = f(v, rest)
        return y, jnp.zeros((y.shape[0], 0), y.dtype)

    def both(a):
        y = f(a, rest)
        return y, y

    # One primal solve, and whichever mode needs fewer tangent solves through it: forward for
    # fewer inputs than outputs, else reverse (one adjoint solve per output).
    jac = jax.jacfwd if v.shape[0] <= len(OUTPUTS) + 1 else jax.jacrev
    J, y = jac(both, has_aux=True)(v)
    return y, J


# Module-level compiled functions: the base model is a traced argument, not a closed-over
# constant, so repeated calls (notebooks, sweeps, the CLI) reuse one compilation per input set,
# options and batch shape instead of recompiling (~50 s with gradients) on every call.
_evaluate = eqx.filter_jit(_outputs_and_jacobian)


@eqx.filter_jit
def _evaluate_batch(base, V, names, lambda_knots, options, gradients):
    return jax.vmap(
        lambda v: _outputs_and_jacobian(
            base, v, {}, names, lambda_knots, options, gradients=gradients
        )
    )(V)


def sensitivities(
    base: DrumModel, names=None, lambda_knots=(0.1, 0.3, 0.5, 0.7, 0.9), options=None, inputs=None
):
    """Outputs, Jacobian ∂y/∂θ and elasticities d ln y / d ln θ at ``inputs`` (default: the
    base model's), for the inputs ``names`` (default: all). Forward mode for fewer inputs than
    outputs, else reverse mode (one adjoint solve per output); either way through the implicit
    steady solve. Raises RuntimeError if the steady solve fails."""
    x = base_inputs(base, lambda_knots) if inputs is None else dict(inputs)
    names = tuple(x) if names is None else tuple(names)
    unknown = [n for n in names if n not in x]
    if unknown:
        raise InputError(f"unknown inputs {unknown}; known: {', '.join(x)}")
    rest = {k: jnp.asarray(v, float) for k, v in x.items() if k not in names}
    v = jnp.asarray([x[n] for n in names], float)
    y, J = _evaluate(base, v, rest, names, tuple(lambda_knots), as_options(options), gradients=True)
    y, J = np.asarray(y), np.asarray(J)[:-1]
    if y[-1] != 1.0:
        raise ComputationError(f"steady segregation solve failed at inputs {x}")
    y = y[:-1]
    elast = J * np.asarray(v)[None, :] / np.where(y != 0, y, np.nan)[:, None]
    return {
        "inputs": names,
        "values": np.asarray(v),
        "outputs": OUTPUTS,
        "y": y,
        "jacobian": J,
        "elasticity": elast,
    }


def fd_jacobian(
    base: DrumModel,
    names,
    lambda_knots=(0.1, 0.3, 0.5, 0.7, 0.9),
    options=None,
    rel_step=1e-5,
    inputs=None,
):
    """Central finite differences of the outputs in the inputs ``names`` (for checks)."""
    x = base_inputs(base, lambda_knots) if inputs is None else dict(inputs)
    f = jax.jit(make_output_fn(base, names, lambda_knots, as_options(options)))
    rest = {k: jnp.asarray(v) for k, v in x.items() if k not in names}
    v = np.asarray([x[n] for n in names], float)
    cols = []
    for i in range(v.size):
        h = rel_step * max(abs(v[i]), 1e-3)
        up, dn = v.copy(), v.copy()
        up[i] += h
        dn[i] -= h
        cols.append(
            (np.asarray(f(jnp.asarray(up), rest)) - np.asarray(f(jnp.asarray(dn), rest))) / (2 * h)
        )
    return np.stack(cols, axis=1)[:-1]


def fit_influence(problem, result):
    """Influence of each observation on the fitted parameters: d(value)/d(datum) (physical
    units per unit of the datum) as an (n_params, n_data) array, and each datum's leverage
    h_ii = [J (JᵀJ)⁻¹ Jᵀ]_ii. From θ* solving Jᵀ r = 0 with r = (model − y)/σ."""
    th = jnp.asarray(result.theta)
    fixed = jnp.asarray([result.fixed[p.name] for p in problem.par.params if not p.free])
    from .fitting.observations import KINDS

    # The fit's own compiled Jacobian, not an eager re-trace of the solve.
    tau = [result.tau.get(k, 0.0) for k in KINDS] if result.tau else None
    J = np.asarray(problem.jacobian(th, fixed, tau))
    n = problem.n_data
    Jd = J[:n]
    sigma = problem.sigmas() if result.sigma_total is None else np.asarray(result.sigma_total)
    A = np.linalg.pinv(J.T @ J)
    dtheta_dy = A @ Jd.T / sigma[None, :]
    _, G = problem.physical_and_jacobian(th, fixed)
    lev = np.einsum("ij,jk,ik->i", Jd, A, Jd)
    return {
        "names": result.names,
        "influence": G @ dtheta_dy,
        "leverage": lev,
        "labels": problem.labels(),
    }


def _sweep_cases(x: dict, conditions: dict):
    """(the swept columns, the (n, n_in) input matrix) of a sweep from the inputs ``x``."""
    names = tuple(x)
    cols = {k: np.asarray(v, float).ravel() for k, v in conditions.items()}
    bad = [k for k in cols if k not in x]
    if bad:
        raise InputError(f"unknown sweep inputs {bad}; known: {', '.join(names)}")
    sizes = {v.size for v in cols.values()}
    if len(sizes) != 1:
        raise InputError(f"sweep arrays must have equal lengths, got {sorted(sizes)}")
    V = np.tile(np.asarray([x[k] for k in names], float), (sizes.pop(), 1))
    for k, v in cols.items():
        V[:, names.index(k)] = v
    return cols, V


def _place_batch(V, base: DrumModel, devices: list):
    """(the input matrix padded to a multiple of the device count and sharded along its
    batch axis, the model replicated) over ``devices``."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    nd = len(devices)
    if nd == 0:
        raise InputError("sweep needs at least one device; got devices=[]")
    pad = (-V.shape[0]) % nd
    host = np.concatenate([V, np.repeat(V[-1:], pad, axis=0)]) if pad else V
    if nd == 1:
        return jax.device_put(host, devices[0]), base
    # Computation follows data: the batch axis of the inputs is sharded across the mesh and
    # the model replicated, so XLA's SPMD partitioner splits the vmapped solve along the
    # batch and each device computes its own cases (shard_map is not used: optimistix's
    # closure conversion does not accept its varying-axis types).
    mesh = Mesh(np.asarray(devices), ("batch",))
    # Built from a callback, so that under jax.distributed each process places only the
    # rows of its own devices (every process holds the same full input).
    Vp = jax.make_array_from_callback(
        host.shape, NamedSharding(mesh, PartitionSpec("batch")), lambda idx: host[idx]
    )
    arrays, static = eqx.partition(base, eqx.is_array)
    arrays = jax.device_put(arrays, NamedSharding(mesh, PartitionSpec()))
    return Vp, eqx.combine(arrays, static)


def sweep(
    base: DrumModel,
    conditions: dict,
    *,
    lambda_knots=(0.1, 0.3, 0.5, 0.7, 0.9),
    options=None,
    gradients=True,
    devices=None,
    inputs=None,
):
    """Outputs (and, with ``gradients``, their Jacobians in all inputs) over a batch of input
    sets: ``conditions`` maps input names to equal-length arrays (one entry per case; others
    from ``inputs`` or the base model). The batch axis is sharded over a 1-D mesh of
    ``devices`` (default: all; with ``jax.distributed`` that spans hosts) and padded to a
    multiple of the device count. Returns {"y": (n, n_out), "jacobian":
    (n, n_out, n_in), "inputs", "outputs", "conditions"}; raises if any solve failed."""
    x = base_inputs(base, lambda_knots) if inputs is None else dict(inputs)
    names = tuple(x)
    cols, V = _sweep_cases(x, conditions)
    n = V.shape[0]
    Vp, base = _place_batch(V, base, jax.devices() if devices is None else list(devices))
    y, jac = _evaluate_batch(
        base, Vp, names, tuple(lambda_knots), as_options(options), bool(gradients)
    )
    if not y.is_fully_addressable:
        from jax.experimental import multihost_utils

        y, jac = multihost_utils.process_allgather((y, jac), tiled=True)
    y, jac = np.asarray(y)[:n], np.asarray(jac)[:n]
    failed = np.flatnonzero(y[:, -1] != 1.0)
    if failed.size:
        case = {k: float(V[failed[0], names.index(k)]) for k in cols}
        raise ComputationError(
            f"steady segregation solve failed in {failed.size} of {n} sweep cases, first at {case}"
        )
    return {
        "y": y[:, :-1],
        "jacobian": jac[:, :-1] if gradients else None,
        "inputs": names,
        "outputs": OUTPUTS,
        "conditions": cols,
    }


#: Every file ``sensitivity`` writes (figures in the default png format).
SENSITIVITY_FILES = (
    "elasticities.csv",
    "elasticities.md",
    "sweep.csv",
    "summary.json",
    "tornado.png",
    "turnover_ratio_sweep.png",
)


def _requested(sc, x: dict, rpm0: float, where: str):
    """The [sensitivity] section's inputs (names of ``x``), sweep speeds (rpm; default
    0.5, 1 and 1.5 times the config's ``rpm0``) and fines fractions, checked."""
    from .config import ConfigError

    names = sc.inputs or list(x)
    bad = [n for n in names if n not in x]
    if bad:
        raise ConfigError(f"{where} inputs entry {bad[0]!r}: must be one of {', '.join(x)}")
    rpms = sc.sweep_rpm or [0.5 * rpm0, rpm0, 1.5 * rpm0]
    r = np.asarray(rpms, float)
    if not np.all(np.isfinite(r) & (r > 0)):
        raise ConfigError(f"{where} sweep_rpm = {list(rpms)!r}: values must be positive")
    cf = np.asarray(sc.sweep_fines_fraction, float)
    if cf.size == 0 or np.any(~((cf > 0) & (cf < 1))):
        raise ConfigError(f"{where} sweep_fines_fraction = {cf.tolist()!r}: need values in (0, 1)")
    return names, rpms, cf


def _sweep_table(R, C, y):
    """The sweep's table (one row per rpm and C_f0, every output and the Eq. 22a turnover
    ratio), the turnover ratio and the Eq. 22a one on the (rpm, C_f0) grid."""
    import pandas as pd

    from .turnover import turnover_ratio_eq22a

    o = list(OUTPUTS)
    ratio = y[:, o.index("turnover_ratio")].reshape(R.shape)
    peak = y[:, o.index("peak_concentration")].reshape(R.shape)
    r22a = np.asarray(turnover_ratio_eq22a(C, peak))
    table = pd.DataFrame({"rpm": R.ravel(), "fines_fraction": C.ravel()})
    for k in o:
        table[k] = y[:, o.index(k)]
    table["turnover_ratio_eq22a"] = r22a.ravel()
    return table, ratio, r22a


def _sensitivity_summary(s: dict, names, ratio, rpms, how) -> dict:
    """summary.json of ``drumjax sensitivity``: the outputs and inputs at the point, the
    turnover ratio's spread over C_f0 at each rpm and what u_m does across the sweep (``how``
    = (config dict, its u_m law or None, config path, segregation options))."""
    from .provenance import provenance

    cfg, law, config, options = how
    spread = {
        f"{v:g}": float((ratio[i].max() - ratio[i].min()) / ratio[i].mean())
        for i, v in enumerate(rpms)
    }
    if law is not None:
        u_m = "from the [flow] u_m law at each rpm"
    elif cfg.flow.profile == "surface_velocity":
        u_m = "held at the config's value (give [flow] surface_velocity = 'law' to carry it)"
    else:
        u_m = "none: the low-speed profile (Eq. 10)"
    return {
        "outputs": dict(zip(s["outputs"], s["y"].tolist(), strict=True)),
        "inputs": dict(zip(names, s["values"].tolist(), strict=True)),
        "turnover_ratio_relative_spread_over_fines_fraction": spread,
        "segregation_options": options.to_dict(),
        "u_m_across_the_sweep": u_m,
        "config": cfg.to_dict(),
        "provenance": provenance(config, None, options),
    }


def run_sensitivity(config, progress=print) -> dict:
    """Elasticities at the configured point and the C_f0 × rpm sweep of ``config``: what
    ``drumjax sensitivity`` computes. Returns a dict of tables (DataFrames), arrays for the
    figures and the JSON summary."""
    import pandas as pd

    from .config import ModelConfig, load_model, segregation_options, surface_law

    model, given = load_model(config)
    cfg = ModelConfig.of(given)
    sc = cfg.sensitivity
    where = f"{config}: [sensitivity]"
    options = segregation_options(cfg, str(config))
    knots = tuple(sc.lambda_knots)
    law = surface_law(cfg, str(config))
    x = base_inputs(model, knots, law)
    names, rpms, cf = _requested(sc, x, cfg.drum.rpm, where)
    r = np.asarray(rpms, float)
    rpm0 = cfg.drum.rpm
    if progress:
        progress(
            f"elasticities of {len(OUTPUTS)} outputs to {len(names)} inputs on {options.label} "
            "(compiling the solve and its gradient, about a minute) ..."
        )
    s = sensitivities(model, names, knots, options)
    rows = pd.DataFrame(s["elasticity"].T, index=list(names), columns=list(s["outputs"]))
    rows.insert(0, "value_si", s["values"])
    rows.index.name = "input"
    R, C = np.meshgrid(r, cf, indexing="ij")
    if progress:
        progress(f"sweep of {R.size} cases ({len(rpms)} rpm x {cf.size} C_f0) ...")
    sw = sweep(
        model,
        {"rpm": R.ravel(), "fines_fraction": C.ravel()},
        lambda_knots=knots,
        options=options,
        gradients=False,
        inputs=x,
    )
    sweep_df, ratio, r22a = _sweep_table(R, C, sw["y"])
    summary = _sensitivity_summary(s, names, ratio, rpms, (cfg, law, config, options))
    return {
        "elasticities": rows,
        "sweep": sweep_df,
        "summary": summary,
        "names": list(names),
        "elasticity": s["elasticity"],
        "outputs": list(s["outputs"]),
        "rpms": list(rpms),
        "fines_fraction": cf,
        "ratio": ratio,
        "ratio_eq22a": r22a,
        "title": f"{Path(config).stem}: {rpm0:g} rpm",
    }


def write_sensitivity(res: dict, folder, figures=None) -> list[str]:
    """Write the tables, elasticities.md, summary.json and figures of :func:`run_sensitivity`
    into ``folder``; returns the file names."""
    from .plots import plot_tornado, plot_turnover_ratio_sweep, save_figure
    from .provenance import write_json

    folder = Path(folder)
    rows, o = res["elasticities"], list(OUTPUTS)
    rows.to_csv(folder / "elasticities.csv")
    md = ["| input | value (SI) | " + " | ".join(o) + " |", "|---|---|" + "---|" * len(o)]
    for n, r in rows.iterrows():
        md.append(f"| {n} | {r['value_si']:.4g} | " + " | ".join(f"{r[k]:+.3f}" for k in o) + " |")
    (folder / "elasticities.md").write_text(
        "Elasticities d ln(output) / d ln(input) at the configured point.\n\n"
        + "\n".join(md)
        + "\n"
    )
    res["sweep"].to_csv(folder / "sweep.csv", index=False)
    write_json(folder / "summary.json", res["summary"])
    written = ["elasticities.csv", "elasticities.md", "sweep.csv", "summary.json"]
    fig = plot_tornado(res["names"], res["elasticity"], res["outputs"])
    fig.suptitle(res["title"])
    written += save_figure(fig, folder, "tornado", figures)
    fig = plot_turnover_ratio_sweep(
        res["fines_fraction"], res["rpms"], res["ratio"], res["ratio_eq22a"]
    )
    fig.suptitle(res["title"])
    written += save_figure(fig, folder, "turnover_ratio_sweep", figures)
    return written
