"""The repose angle ξ of a drum where it was not measured, from a μ(I) fit's conditions
(`drumjax predict --params` with no ``[drum] repose_angle_deg``).

Each fitted condition's measured ξ gives its mid-chord inertial number I(ξ) through the fitted
μ(I) law (Eq. 6 at mid-chord). :class:`~drumjax.rheology.ReposeAngleLaw` is the power law
I ∝ (ω√(d/g))^a through them, and the new drum's ξ is atan μ(I) at its ω√(d/g). Its ±1σ is
the half-width of the 68.3 % Student-t prediction interval of the law's least squares (its 95 %
half-width, not 2σ, is in the record: with few conditions the t's tails are heavy), with the
μ(I) constants' covariance propagated through the whole construction.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..geometry import G_DEFAULT, rpm_to_omega
from ..rheology import I_ZERO, FrictionLaw, ReposeAngleLaw, mixture_diameter, rotation_number

__all__ = ["ReposePrediction", "predict_repose_angle", "t_quantile"]

#: Fewer conditions leave the law's scatter about its line unmeasured.
MIN_CONDITIONS = 3
FRICTION = ("friction_static", "friction_dynamic")


@functools.cache
def t_quantile(p: float, dof: int) -> float:
    """The p-quantile (p > 1/2) of Student's t with ``dof`` degrees of freedom, by bisection of
    its CDF 1 - I_{ν/(ν+t²)}(ν/2, 1/2)/2."""
    lo, hi = 0.0, 1e3
    for _ in range(200):
        t = 0.5 * (lo + hi)
        cdf = 1.0 - 0.5 * float(jax.scipy.special.betainc(dof / 2, 0.5, dof / (dof + t * t)))
        lo, hi = (t, hi) if cdf < p else (lo, t)
    return 0.5 * (lo + hi)


class ReposePrediction:
    """A predicted ξ (degrees) with its ±1σ, and the record that says how it was made."""

    def __init__(self, value_deg: float, sd_deg: float, record: dict):
        self.value_deg, self.sd_deg, self.record = value_deg, sd_deg, record


def _conditions(rec: dict, where: str):
    """(names, ω (rad/s), d (m), ξ (rad)) of a params.json's fitted conditions."""
    from .config import _condition_cfg

    cfg = rec["config"]
    vals = {**rec["fixed"], **rec["values"]}
    # A validate fold's parametrisation and config still list the condition it left out.
    fold = rec.get("validation_fold") or {}
    fitted = set(fold.get("trained_on", rec["parametrisation"]["conditions"]))
    names, omega, diam, slope = [], [], [], []
    for c in (c for c in cfg["fit"]["conditions"] if c["name"] in fitted):
        mat = _condition_cfg(cfg, c)["material"]
        xi = c["repose_angle_deg"] + float(vals.get(f"repose_offset_deg@{c['name']}", 0.0))
        names.append(c["name"])
        omega.append(rpm_to_omega(c["rpm"]))
        diam.append(mixture_diameter(mat["d_small_m"], mat["d_large_m"], mat["fines_fraction"]))
        slope.append(math.radians(xi))
        if not c["rpm"] > 0:
            raise InputError(f"{where}: condition {c['name']!r} has rpm = {c['rpm']}")
    return names, np.asarray(omega), np.asarray(diam), np.asarray(slope)


def _friction_covariance(rec: dict) -> np.ndarray:
    """The 2×2 covariance of (μ_s, μ_2) from the params.json's standard errors and correlation
    (zero where the fit held them)."""
    names = rec.get("names", [])
    se = rec.get("stderr", {})
    corr = rec.get("correlation")
    cov = np.zeros((2, 2))
    for i, a in enumerate(FRICTION):
        for j, b in enumerate(FRICTION):
            if a in names and b in names and corr is not None and se.get(a) and se.get(b):
                cov[i, j] = corr[names.index(a)][names.index(b)] * se[a] * se[b]
    return cov


def _law_spread(law: ReposeAngleLaw, x, slope, x_new: float):
    """(s, s √(1 + h), degrees of freedom): the scatter s of the conditions' ln I about the law
    and its spread at ``x_new`` for a new condition, h that point's leverage."""
    lx = np.log(x)
    ly = np.log(np.asarray(law.friction.inertial_number(jnp.asarray(slope))))
    design = np.stack([np.ones_like(lx), lx], axis=1)
    fitted = design @ np.asarray([law.log_coefficient, law.exponent])
    dof = len(lx) - 2
    scatter = float(np.sqrt(np.sum((ly - fitted) ** 2) / dof))
    row = np.asarray([1.0, math.log(x_new)])
    leverage = float(row @ np.linalg.solve(design.T @ design, row))
    return scatter, scatter * math.sqrt(1.0 + leverage), dof


def _refuse_unless_predictable(rec: dict, where: str, names, x) -> None:
    """Refuse, by name, a fit that has no μ(I) law or too few conditions to fit the law."""
    surface = rec["parametrisation"]["surface_velocity"]
    if surface != "mu_i":
        raise InputError(
            f"{where}: [drum] repose_angle_deg is missing, and this fit cannot predict it: its "
            f"surface_velocity = {surface!r} has no μ(I) law (only 'mu_i' has); give "
            "repose_angle_deg"
        )
    if len(names) < MIN_CONDITIONS or np.ptp(np.log(x)) < 1e-6:
        raise InputError(
            f"{where}: [drum] repose_angle_deg is missing, and predicting it needs a μ(I) fit of "
            f"at least {MIN_CONDITIONS} conditions at different ω√(d/g) (this fit has "
            f"{len(names)}: {', '.join(names)}); give repose_angle_deg"
        )


@eqx.filter_jit
def _xi_and_gradient(mu, x, slope, x_new):
    """((ξ at ``x_new`` (rad), the law), ∂ξ/∂(μ_s, μ_2)) of the law through (``x``, ``slope``);
    compiled, as op by op it costs more than compiling once per number of conditions."""

    def xi_new(mu):
        law = ReposeAngleLaw.fit(FrictionLaw(mu[0], mu[1], I_ZERO), x, slope)
        return law.slope(x_new), law

    return jax.value_and_grad(xi_new, has_aux=True)(mu)


def predict_repose_angle(rec: dict, omega: float, diameter: float, gravity: float = G_DEFAULT):
    """ξ (degrees, ±1σ) of a drum turning at ``omega`` (rad/s) with beads of mean diameter
    ``diameter`` (m), from the μ(I) fit of the params.json record ``rec``."""
    where = rec.get("_path", "params.json")
    names, om, diam, slope = _conditions(rec, where)
    x = rotation_number(om, diam, gravity)
    _refuse_unless_predictable(rec, where, names, x)
    vals = {**rec["fixed"], **rec["values"]}
    mu = jnp.asarray([vals[k] for k in FRICTION], float)
    x_new = float(rotation_number(omega, diameter, gravity))

    (xi, law), grad = _xi_and_gradient(mu, jnp.asarray(x), jnp.asarray(slope), jnp.asarray(x_new))
    scatter, spread, dof = _law_spread(law, x, slope, x_new)
    t = t_quantile(0.5 + 0.5 * math.erf(1 / math.sqrt(2)), dof)
    t95 = t_quantile(0.975, dof)
    log_i = jnp.log(law.inertial_number(x_new))
    dxi_dlog_i = float(jax.grad(lambda li: jnp.arctan(law.friction.mu(jnp.exp(li))))(log_i))
    g = np.asarray(grad)
    var_mu = float(g @ _friction_covariance(rec) @ g)
    value = math.degrees(float(xi))
    sd = math.degrees(math.sqrt((dxi_dlog_i * t * spread) ** 2 + var_mu))
    half_95 = math.degrees(math.sqrt((dxi_dlog_i * t95 * spread) ** 2 + 1.959964**2 * var_mu))
    if not (math.isfinite(value) and math.isfinite(sd)):
        raise InputError(
            f"{where}: the predicted repose angle is not finite (ξ = {value}, sd {sd}) at "
            f"ω√(d/g) = {x_new:.4g}; give repose_angle_deg"
        )
    record = {
        "value_deg": value,
        "sd_deg": sd,
        "half_width_95_deg": half_95,
        "source": f"predicted from the μ(I) fit {where}",
        "law": "I = I_1 (ω√(d/g))^a, ξ = atan μ(I)",
        "log_I_1": float(law.log_coefficient),
        "exponent_a": float(law.exponent),
        "rotation_number": x_new,
        "inertial_number": float(law.inertial_number(x_new)),
        "scatter_log_I": scatter,
        "t_quantiles": {"68.3 %": t, "95 %": t95},
        "dof": dof,
        "within_fitted_range": bool(x.min() <= x_new <= x.max()),
        "fitted": {
            n: {"rotation_number": float(xi_), "repose_angle_deg": math.degrees(float(s))}
            for n, xi_, s in zip(names, x, slope, strict=True)
        },
    }
    return ReposePrediction(value, sd, record)
