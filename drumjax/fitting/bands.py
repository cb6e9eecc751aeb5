"""Uncertainty bands of fitted and predicted quantities: a function of the fitted parameters by
the delta method, and the predictive bands of `drumjax predict --params`'s flow and
segregation outputs at any drum condition: the fit's θ covariance and the measured inputs'
errors (sd² = g Σ gᵀ, g by forward-mode autodiff, through the implicit steady solve for the
segregation outputs), and for what an analysis measures the fit's discrepancy τ with its own
error (:func:`predictive_sd`, the rule validate's rows use too)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compile_cache import StoredProgram, callback_free_checks
from ..errors import ComputationError, InputError

__all__ = [
    "band",
    "prediction_bands",
    "predictive_sd",
    "flow_columns",
    "InputErrors",
    "PredictionBands",
    "INPUTS",
    "OBSERVED_COLUMNS",
    "BAND_SCALARS",
    "BAND_SEGREGATION",
]


def band(problem, result, fn):
    """(value, standard error) of a vector function of the physical parameters, ``fn(vals)``,
    by the delta method with the fit's covariance."""
    v, G = _value_and_jacobian(problem.par, fn, jnp.asarray(result.theta))
    v = np.asarray(v)
    G = np.asarray(G).reshape(v.size, -1)
    var = np.einsum("ij,jk,ik->i", G, result.covariance_theta, G)
    return v, np.sqrt(np.clip(var, 0.0, None)).reshape(v.shape)


def lower_band(problem, fn):
    """:func:`band`'s compiled program for ``fn`` lowered at the parametrisation's start θ₀
    (same shapes as the fit's θ): compile it, and a later ``band`` with an equal ``fn`` runs
    it without compiling."""
    return _value_and_jacobian.lower(problem.par, fn, jnp.asarray(problem.par.theta0(), float))


def _value_and_jacobian_traced(par, fn, theta):
    # Compiled: a flow output and its tangents, dispatched op by op, take seconds each.
    def g(t):
        return fn(par.values(t))

    return g(theta), jax.jacfwd(g)(theta)


# Stored once traced (compile_cache.StoredProgram): a later run loads it instead of tracing.
_value_and_jacobian = StoredProgram(_value_and_jacobian_traced, "value_and_jacobian")


#: The measured drum inputs whose errors a prediction carries: rpm (rev/min), fill, ξ (deg).
INPUTS = ("rpm", "fill", "repose_angle_deg")


@dataclass(frozen=True)
class InputErrors:
    """±1σ of a condition's measured drum inputs: speed (rev/min), fill (fraction of the
    cross-section) and dynamic repose angle ξ (degrees), and where they were read."""

    rpm: float = 0.0
    fill: float = 0.0
    repose_angle_deg: float = 0.0
    source: str = "none given"

    #: Config keys ([drum], [[fit.condition]]) and summary.json keys of the three sds.
    KEYS = ("rpm_sd", "fill_sd", "repose_angle_sd_deg")

    @classmethod
    def from_mapping(cls, d: dict, source: str) -> InputErrors:
        """The sds under :attr:`KEYS` in ``d`` (absent or None: 0)."""
        vals = [float(d.get(k) or 0.0) for k in cls.KEYS]
        return cls(*vals, source=source if any(vals) else "none given")

    def vector(self) -> np.ndarray:
        """The sds in the order of :data:`INPUTS`."""
        return np.asarray([self.rpm, self.fill, self.repose_angle_deg], float)

    def given(self) -> bool:
        """Whether any input has an error."""
        return bool(np.any(self.vector() > 0))

    def to_dict(self) -> dict:
        return {**dict(zip(self.KEYS, self.vector().tolist(), strict=True)), "from": self.source}


def predictive_sd(parameters=0.0, inputs=0.0, tau=0.0, tau_se=0.0, sigma=0.0, shared=0.0):
    """The ±1σ predictive band of a model value: sd² = sd_θ² (fit's covariance) + sd_in²
    (measured inputs) + τ² + se(τ)² (the kind's discrepancy; E τ² = τ̂² + se² for an uncertain
    τ) + sd_shared² (the posterior sd of the misfit the fitted conditions share, at this
    position) + σ² (a row's measurement error, where it is compared with a datum). The one rule
    by which predict's bands and validate's rows combine their parts."""
    parts = (parameters, inputs, tau, tau_se, sigma, shared)
    return np.sqrt(sum(np.asarray(a, float) ** 2 for a in parts))


#: The columns of predict whose values an analysis measures, by observation kind: they carry
#: the kind's discrepancy. The model's own quantities (δ, α, point u_s) do not.
OBSERVED_COLUMNS = {
    "delta_observed_m": "delta",
    "surface_velocity_observed_m_s": "surface",
    "concentration": "concentration",
}
#: Kinds that observe a column through a link: (column, the kind, dy/dz at the value y).
#: A log-odds fit's τ is in logit C, so its band in C is τ C(1 − C) (the delta method).
LINKED_KINDS = {"concentration": ("concentration_logit", lambda c: c * (1.0 - c))}


def observed_kind(rec, col):
    """(kind, link slope or None) whose discrepancy column ``col`` of predict carries, for the
    fit of params.json ``rec``; (None, None) for the model's own quantities."""
    kind = OBSERVED_COLUMNS.get(col)
    linked = LINKED_KINDS.get(col)
    used = (rec.get("config") or {}).get("fit", {}).get("use") or []
    if linked is not None and linked[0] in used:
        return linked[0], linked[1]
    return kind, None


class PredictionBands(NamedTuple):
    """±1σ bands of a prediction: for each output (flow and segregation), its parts
    ``parameters``, ``inputs``, ``discrepancy`` and their ``total`` (arrays or scalars);
    ``contents`` says what each output's total holds; ``values`` the prediction itself, from
    the same compiled program: ``"columns"`` (:func:`flow_columns` at the band's x) and
    ``"summary"`` (:func:`~drumjax.model.forward_summary`); with a steady solve, also
    ``"steady"`` (every :func:`~drumjax.segregation.steady_outputs`) and ``"solution"`` (for
    :func:`band_solution`)."""

    flow: dict
    segregation: dict | None
    contents: dict
    values: dict | None = None


def _discrepancy(rec, kind):
    """(τ, se τ) of observation ``kind`` in a params.json ``rec`` (0 without one: a χ² fit
    records τ = 0)."""
    if kind is None:
        return 0.0, 0.0
    return float(rec.get("discrepancy", {}).get(kind, 0.0)), float(
        rec.get("discrepancy_stderr", {}).get(kind, 0.0)
    )


def _band_parts(out, rec, cov, sd_in, extrapolation=None, values=None, positions=None):
    """Each output's band and its parts (parameters, inputs, discrepancy, shared,
    extrapolation, total) and the half-widths of its central 68.27 % and 95.45 % intervals
    (the calibration's tails; 1 and 2 total without one), from its θ and input Jacobians
    ``out`` (name -> (∂y/∂θ, ∂y/∂inputs)), the θ covariance ``cov``, the inputs' sd ``sd_in``
    and the fit's discrepancy in ``rec`` (scaled by the predicted ``values`` for a kind whose
    τ grows with its value); for what an analysis measures, the fit's shared misfit at the
    outputs' ``positions`` (bed coordinates by name): its sd as the part ``shared`` and its
    mean as ``shared_mean``, which the expected measurement is the model less."""
    from .extrapolation import interval_half_widths
    from .shared_discrepancy import read_shared

    shared = read_shared(rec)
    res = {}
    for k, (a, h) in out.items():
        shape = np.shape(a)[:-1]
        G = np.asarray(a).reshape(-1, cov.shape[0])
        H = np.asarray(h).reshape(-1, len(INPUTS))
        p = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", G, cov, G), 0.0, None))
        q = np.sqrt(np.einsum("ij,j->i", H**2, sd_in**2))
        kind, slope = observed_kind(rec, k)
        tau, se = _discrepancy(rec, kind)
        mu, sh = np.zeros(p.shape), np.zeros(p.shape)
        if shared is not None and kind is not None and positions is not None:
            mu, sh = shared.at(kind, {c: np.ravel(v) for c, v in positions.items()})
        if slope is not None:
            y = np.clip(np.asarray(values[k], float).reshape(-1), 0.0, 1.0)
            tau, se, mu, sh = (v * slope(y) for v in (tau, se, mu, sh))
        disc = np.full(p.shape, 1.0) * np.hypot(tau, se)
        model_sd = predictive_sd(p, q, tau, se, shared=sh)
        ext, cal = np.zeros(p.shape), None
        if extrapolation is not None and kind is not None:
            cal = extrapolation[0]
            ext = cal.sd(kind, extrapolation[1], model_sd)
        total = predictive_sd(model_sd, ext)
        h68, h95 = interval_half_widths(cal, kind, total)
        res[k] = {
            "parameters": p.reshape(shape),
            "inputs": q.reshape(shape),
            "discrepancy": disc.reshape(shape),
            "shared": sh.reshape(shape),
            "shared_mean": mu.reshape(shape),
            "extrapolation": ext.reshape(shape),
            "total": total.reshape(shape),
            "half_width_68": h68.reshape(shape),
            "half_width_95": h95.reshape(shape),
        }
    return res


def prediction_bands(
    rec: dict,
    model,
    *,
    condition=None,
    options=None,
    progress=None,
    inputs: InputErrors = InputErrors(),
    s=None,
    layer_m: float = 0.004,
    extrapolation=None,
    check=None,
):
    """±1σ predictive bands of a prediction from a params.json ``rec`` applied to ``model``
    (the drum condition to predict, fitted or not): the fit's θ covariance and the measured
    ``inputs``' errors by the delta method (derivatives by forward-mode autodiff, through the
    implicit steady solve when ``options`` is given), and, for what an analysis measures
    (:data:`OBSERVED_COLUMNS`), the fit's discrepancy τ with its own error. Flow outputs are
    on x/2L = ``s`` (default linspace(0, 1, 41)); the observed u_s averages the top
    ``layer_m`` (m). ``extrapolation``, a pair (:class:`~drumjax.fitting.extrapolation.
    ExtrapolationDiscrepancy`, v at this condition), widens the model part of what an analysis
    measures by √(1 + a_k² v). ``check``, where given, sees the predicted flow values (a dict
    of floats) before the steady solve's bands, and raises to stop there. Returns
    :class:`PredictionBands`, or None when the file has no covariance."""
    from .parameters import Parametrisation

    if "covariance_theta" not in rec or not rec["parametrisation"].get("params"):
        return None
    par = Parametrisation.from_dict(rec["parametrisation"])
    names = par.names()
    if names != list(rec["names"]):
        raise InputError(f"{rec['_path']}: names do not match its parametrisation")
    # θ itself where recorded: a value at a bound does not survive the round trip through it.
    theta = jnp.asarray(rec["theta"], float) if "theta" in rec else par.theta_of(rec["values"])
    cov = np.asarray(rec["covariance_theta"], float)
    sd_in = inputs.vector()
    fixed = par.fixed_values()
    s = jnp.linspace(0.0, 1.0, 41) if s is None else jnp.asarray(s, float)

    def parts(out, values=None, positions=None):
        return _band_parts(out, rec, cov, sd_in, extrapolation, values, positions)

    # Rows stay where they are in the drum (m), as validate's do, when an input moves the
    # chord: x = s 2L at the inputs as measured.
    # The geometry does not depend on the layer rheology's anchor, whose root, dispatched op by
    # op, took a second here.
    two_l = 2.0 * float(
        par.apply(par.values(theta, fixed), model, condition, anchor=False)[0].geometry.half_chord
    )
    x, half, layer = s * two_l, jnp.asarray(two_l / 80.0), jnp.asarray(layer_m, float)
    # Traced without host callbacks, so that the compilation cache can store the programs (a
    # warm predict then compiles nothing); a failed root or tangent solve gives NaN, and
    # _finite names it.
    with callback_free_checks():
        jac, values = _flow_jacobian(
            par, condition, theta, fixed, model, x, half_m=half, layer_m=layer
        )
    jac, values = _finite("flow", jac, values, condition)
    if check is not None:
        check({k: float(v) for k, v in values["summary"].items()})
    flow = parts(jac, positions={"x_over_2L": np.asarray(s)})
    seg = None
    if options is not None:
        if progress:
            progress(
                "propagating the fit's covariance and the inputs' errors through the steady "
                f"solve (forward-mode derivatives in {len(names) + len(INPUTS)} directions; the "
                "first compiles, 1-3 min) ..."
            )
        with callback_free_checks():
            seg_jac, seg_values = _segregation_jacobian(
                par, condition, options, theta, fixed, model
            )
        # The whole solve's outputs and its solution come from the same program: predict
        # needs no second, primal solve (its own trace and compile).
        steady = jax.tree.map(np.asarray, seg_values.pop("steady"))
        solution = jax.tree.map(np.asarray, seg_values.pop("solution"))
        seg_jac, seg_values = _finite("segregation", seg_jac, seg_values, condition)
        seg = parts(seg_jac, seg_values, seg_values.pop("positions"))
        values = {**values, "steady": steady, "solution": solution}
    contents = _contents(rec, inputs, [*flow, *(seg or {})], extrapolation)
    return PredictionBands(flow, seg, contents, values)


def _finite(what, jac, values, condition):
    """``jac`` and ``values`` as numpy, or a ComputationError naming the outputs whose value or
    derivative is not finite (a root or tangent solve that failed at this condition)."""
    jac = jax.tree_util.tree_map(np.asarray, jac)
    values = jax.tree_util.tree_map(np.asarray, values)
    bad = sorted(
        {
            jax.tree_util.keystr(path)
            for tree in (jac, values)
            for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
            if not np.all(np.isfinite(leaf))
        }
    )
    if bad:
        which = "" if condition is None else f" (with condition {condition!r}'s parameters)"
        raise ComputationError(
            f"the {what} prediction{which} is not finite in {len(bad)} output(s) or their "
            f"derivatives ({', '.join(bad[:6])}): a root or tangent solve of the model failed "
            "there"
        )
    return jac, values


def _contents(rec, inputs: InputErrors, outputs, extrapolation=None):
    """What the total band of each output holds, in words (summary.json ``bands``)."""
    from .shared_discrepancy import read_shared

    shared = read_shared(rec)
    given = ", ".join(
        f"{n} ± {v:.3g}" for n, v in zip(INPUTS, inputs.vector(), strict=True) if v > 0
    )
    base = ["parameters: the fit's covariance of θ (delta method)"]
    base.append(
        f"inputs: {given} (from {inputs.source})"
        if given
        else "inputs: none (no rpm_sd, fill_sd or repose_angle_sd_deg given)"
    )
    out = {}
    for k in outputs:
        kind, slope = observed_kind(rec, k)
        tau, se = _discrepancy(rec, kind)
        if kind is None:
            extra = "discrepancy: none (a model quantity, which no analysis measures)"
        elif tau == 0.0:
            extra = (
                f"discrepancy: none (the fit's {kind} τ is 0: its error model is "
                f"{rec.get('error_model')}, or its data need none)"
            )
        else:
            extra = f"discrepancy: the fit's {kind} τ = {tau:.3g} ± {se:.2g} (τ² + se² added)"
            if slope is not None:
                extra += ", in logit C: times C(1 − C) in C"
        out[k] = [*base, extra]
        misfit = None if shared is None or kind is None else shared.kinds.get(kind)
        if misfit is not None and misfit.amplitude > 0:
            out[k].append(
                f"shared misfit: the fitted conditions' common {kind} misfit, a Gaussian "
                f"process over {', '.join(misfit.coordinates)} (length {misfit.length:.3g}, "
                f"amplitude {misfit.amplitude:.3g}): its posterior sd added, its mean taken "
                "off the model in the *_expected column, which the band is centred on"
            )
        if kind is not None and extrapolation is not None:
            cal, v = extrapolation
            a = float(cal.amplitude.get(kind, 0.0))
            out[k].append(
                f"extrapolation: the parts above widened by √(1 + a² v) = "
                f"{np.sqrt(1.0 + a * a * v):.3g} (a = {a:.3g} for {kind}, v = {v:.3g} at this "
                "condition, from the cross-validation's calibration)"
            )
            t = cal.tails.get(kind)
            if t is not None and (t["dof"] is not None or t["scale"] != 1.0):
                h68, h95 = cal.half_widths(kind, 1.0)
                nu = "∞" if t["dof"] is None else f"{t['dof']:.3g}"
                out[k].append(
                    f"intervals: the held-out {kind} misfit is c·t_ν (c = {t['scale']:.3g}, "
                    f"ν = {nu}, fitted on the cross-validation's rows): the central 68.27 % and "
                    f"95.45 % intervals are ±{h68:.3g} and ±{h95:.3g} times the total sd "
                    "(the *_half_width_68 and *_half_width_95 columns)"
                )
    return out


BAND_SCALARS = ("delta_mid_m", "alpha_mid_m", "surface_velocity_mid_m_s", "turnover_mono_s")
BAND_SEGREGATION = (
    "peak_concentration",
    "peak_y_over_Hw_mid",
    "turnover_small_s",
    "turnover_large_s",
    "turnover_ratio",
    "segregation_index",
)


def _model_at(par, condition, theta, fixed, model, d):
    vals, base = par.with_inputs(par.values(theta, fixed), model, condition, d)
    return par.apply(vals, base, condition)[0]


def _flow_jacobian_traced(par, condition, theta, fixed, model, x, *, half_m, layer_m):
    """(∂/∂θ, ∂/∂inputs) of the flow outputs at chord positions ``x`` (m) and the headline
    scalars, and the values of every flow column and headline scalar at θ: one program,
    compiled once per parametrisation and model structure (a new drum condition reuses it),
    so that predict compiles no second program for the values."""
    from ..model import forward_summary

    def outputs(th, d):
        m = _model_at(par, condition, th, fixed, model, d)
        head = forward_summary(m)
        cols = flow_columns(m, x, half_m, layer_m)
        banded = {k: v for k, v in cols.items() if k not in UNBANDED_COLUMNS}
        return {**banded, **{k: head[k] for k in BAND_SCALARS}}, {"columns": cols, "summary": head}

    return jax.jacfwd(outputs, argnums=(0, 1), has_aux=True)(theta, jnp.zeros(len(INPUTS)))


#: The columns of :func:`flow_columns` that predict writes without a band.
UNBANDED_COLUMNS = ("Lambda", "bed_depth_m")


def flow_columns(model, x, half_m, layer_m: float = 0.004) -> dict:
    """The flow outputs of predict at chord positions ``x`` (m): δ, α, the departure-rule δ
    (as the analysis reads it), u_s(x) and the observed u_s, the mean u over the top
    ``layer_m`` (m) by :class:`BinAverages` in chord bins x ± ``half_m`` (as the analysis'
    surface_velocity table averages it), and Λ and H_w (:data:`UNBANDED_COLUMNS`)."""
    from .sampling import DEFAULT_SAMPLING

    flow, geo = model.flow, model.geometry
    two_l = 2.0 * geo.half_chord
    lo, hi = jnp.clip(x - half_m, 0.0, two_l), jnp.clip(x + half_m, 0.0, two_l)
    bins = (lo, hi, jnp.zeros_like(x), jnp.full_like(x, layer_m), jnp.ones_like(x))
    # Every column from one reading of the layer, at x and at the bin averages' columns: each
    # reading is a copy of the rheology's root in the compiled program, and of its tangents in
    # the bands'.
    at_x, at_bins = flow.layers(x, DEFAULT_SAMPLING.layer_positions(bins))
    d, (us, _, _) = at_x
    lam = flow.Lambda_at(x)
    observed = DEFAULT_SAMPLING.depth_average(model, bins, 0.0, layer=at_bins)
    return {
        "delta_m": d,
        "alpha_m": lam * d,
        "delta_observed_m": flow.departure_depth(x, layer=at_x),
        "surface_velocity_m_s": us,
        "surface_velocity_observed_m_s": observed,
        "Lambda": lam,
        "bed_depth_m": geo.bed_depth(x),
    }


def _segregation_jacobian_traced(par, condition, options, theta, fixed, model):
    """(∂/∂θ, ∂/∂inputs) of the C field and the headline segregation outputs through the
    implicit steady solve, and their values, with every steady output and the solution."""
    import optimistix as optx

    from ..segregation import solve_steady, steady_outputs

    def outputs(th, d):
        m = _model_at(par, condition, th, fixed, model, d)
        sol = solve_steady(m, options)
        steady = steady_outputs(sol, m)
        out = {"concentration": sol.concentration, **{k: steady[k] for k in BAND_SEGREGATION}}
        g, geo = sol.grid, m.geometry
        # Where each cell lies in the bed, as the concentration rows of a fit are placed.
        pos = {"x_over_2L": g.xc / (2.0 * geo.half_chord), "y_over_Hw": g.yc / geo.bed_depth(g.xc)}
        solution = {
            "concentration": sol.concentration,
            "grid": {k: getattr(g, k) for k in _GRID_ARRAYS},
            "steps": sol.steps,
            "solved": sol.result == optx.RESULTS.successful,
            "residual_norm": sol.residual_norm,
            "mass_error": sol.mass_error,
        }
        return out, {**out, "positions": pos, "steady": steady, "solution": solution}

    return jax.jacfwd(outputs, argnums=(0, 1), has_aux=True)(theta, jnp.zeros(len(INPUTS)))


#: The arrays of a :class:`~drumjax.segregation.grid.BedGrid` that the bands return.
_GRID_ARRAYS = ("xv", "yv", "psi", "xc", "yc", "area")


def band_solution(values: dict, options):
    """The steady solution (:class:`~drumjax.segregation.SegregationSolution`) that the
    segregation bands' program solved on the way, from :attr:`PredictionBands.values`; None
    where the bands had no steady solve."""
    import optimistix as optx

    from ..segregation import SegregationSolution
    from ..segregation.grid import BedGrid

    got = (values or {}).get("solution")
    if got is None:
        return None
    grid = BedGrid(
        **{k: jnp.asarray(got["grid"][k]) for k in _GRID_ARRAYS}, n_active=options.n_active
    )
    result = optx.RESULTS.where(
        jnp.asarray(got["solved"]), optx.RESULTS.successful, optx.RESULTS.nonlinear_divergence
    )
    return SegregationSolution(
        jnp.asarray(got["concentration"]),
        grid,
        jnp.asarray(got["steps"]),
        result,
        jnp.asarray(got["residual_norm"]),
        jnp.asarray(got["mass_error"]),
        options,
    )


# Traced callback-free (predict checks their outputs with _finite) and stored once traced, so
# that a later predict of the same structure loads them instead of tracing them again.
_flow_jacobian = StoredProgram(_flow_jacobian_traced, "flow_jacobian", callback_free=True)
_segregation_jacobian = StoredProgram(
    _segregation_jacobian_traced, "segregation_jacobian", callback_free=True
)
