"""Uncertainty bands of fitted and predicted quantities by the delta method: a function of the
fitted parameters, and `drumjax predict --params`'s flow and segregation outputs at any drum
condition (sd² = g Σ_θ gᵀ, g by forward-mode autodiff, through the implicit steady solve for
the segregation outputs)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError

__all__ = ["band", "prediction_bands", "BAND_SCALARS", "BAND_SEGREGATION"]


def band(problem, result, fn):
    """(value, standard error) of a vector function of the physical parameters, ``fn(vals)``,
    by the delta method with the fit's covariance."""
    v, G = _value_and_jacobian(problem.par, fn, jnp.asarray(result.theta))
    v = np.asarray(v)
    G = np.asarray(G).reshape(v.size, -1)
    var = np.einsum("ij,jk,ik->i", G, result.covariance_theta, G)
    return v, np.sqrt(np.clip(var, 0.0, None)).reshape(v.shape)


@eqx.filter_jit
def _value_and_jacobian(par, fn, theta):
    # Compiled: a flow output and its tangents, dispatched op by op, take seconds each.
    def g(t):
        return fn(par.values(t))

    return g(theta), jax.jacfwd(g)(theta)


def prediction_bands(rec: dict, model, condition=None, options=None, progress=None):
    """±1σ of a prediction from a params.json ``rec`` applied to ``model`` (the drum condition
    to predict, fitted or not), by the delta method with the fit's θ covariance: sd² = g Σ_θ gᵀ
    with g = ∂output/∂θ by forward-mode autodiff (through the implicit steady solve when
    ``options`` is given). Returns (flow sds: dict of arrays on x/2L = linspace(0, 1, 41) and
    scalars, segregation sds: dict or None); None when the file has no covariance."""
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
    fixed = par.fixed_values()

    def sd(J):
        G = np.asarray(J).reshape(-1, len(names))
        return np.sqrt(np.clip(np.einsum("ij,jk,ik->i", G, cov, G), 0.0, None))

    Jf = _flow_jacobian(par, condition, theta, fixed, model)
    flow = {k: sd(v).reshape(np.shape(v)[:-1]) for k, v in Jf.items()}
    seg = None
    if options is not None:
        if progress:
            progress(
                "propagating the fit's covariance through the steady solve (forward-mode "
                f"derivatives in {len(names)} directions; the first compiles, 1-3 min) ..."
            )
        Js = _segregation_jacobian(par, condition, options, theta, fixed, model)
        seg = {k: sd(v).reshape(np.shape(v)[:-1]) for k, v in Js.items()}
    return flow, seg


BAND_SCALARS = ("delta_mid_m", "alpha_mid_m", "surface_velocity_mid_m_s", "turnover_mono_s")
BAND_SEGREGATION = (
    "peak_concentration",
    "peak_y_over_Hw_mid",
    "turnover_small_s",
    "turnover_large_s",
    "turnover_ratio",
    "segregation_index",
)


@eqx.filter_jit
def _flow_jacobian(par, condition, theta, fixed, model):
    """∂(flow outputs on x/2L = linspace(0, 1, 41), headline scalars)/∂θ, compiled once per
    parametrisation and model structure (a new drum condition reuses it)."""
    from ..model import forward_summary

    s = jnp.linspace(0.0, 1.0, 41)

    def outputs(th):
        m = par.apply(par.values(th, fixed), model, condition)[0]
        x = s * 2.0 * m.geometry.half_chord
        head = forward_summary(m)
        return {
            "delta_m": m.flow.delta(x),
            "alpha_m": m.flow.alpha(x),
            "delta_observed_m": m.flow.departure_depth(x),
            "surface_velocity_m_s": m.flow.surface_velocity_at(x),
            **{k: head[k] for k in BAND_SCALARS},
        }

    return jax.jacfwd(outputs)(theta)


@eqx.filter_jit
def _segregation_jacobian(par, condition, options, theta, fixed, model):
    """∂(C field, headline segregation outputs)/∂θ through the implicit steady solve."""
    from ..segregation import solve_steady, steady_outputs

    def outputs(th):
        m = par.apply(par.values(th, fixed), model, condition)[0]
        sol = solve_steady(m, options)
        out = steady_outputs(sol, m)
        return {"concentration": sol.concentration, **{k: out[k] for k in BAND_SEGREGATION}}

    return jax.jacfwd(outputs)(theta)
