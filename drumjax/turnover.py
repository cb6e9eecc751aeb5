"""Bed turnover times of small and large particles (Eq. 13-22a). SI units (m, s, kg).

Turnover times do not depend on the bulk density: it cancels between the loading M_L (Eq. 16)
and the mass fluxes (Eq. 15). Functions here therefore work with volumes per unit length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .flow import FlowModel

__all__ = [
    "influx_density",
    "interface_influx_density",
    "active_layer_influx",
    "influx_small",
    "influx_large",
    "turnover_small",
    "turnover_large",
    "turnover_mono",
    "turnover_times",
    "midchord_fluxes",
    "turnover_ratio_eq22",
    "turnover_ratio_eq22a",
    "peak_concentration_for_ratio",
]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(64)


def influx_density(omega, half_chord, h, x, delta, delta_slope):
    """ω[(L - x) - (h + δ) dδ/dx] for any interface δ(x), given with its slope at x (m/s;
    Eq. 14 divided by ρ C_fδ): the model's, or one measured by PEPT."""
    return omega * ((half_chord - x) - (h + delta) * delta_slope)


def interface_influx_density(flow: FlowModel, x):
    """Volume entering the active layer per unit chord length, ω[(L - x) - (h + δ) dδ/dx]
    (m/s; Eq. 14 divided by ρ C_fδ); with a creep, dQ/dx of the layer's flux Q = ψ(x, δ)."""
    x = jnp.asarray(x, dtype=float)
    g = flow.geometry
    if flow.creep is not None:
        # The creep carries part of the return flux, so the interface no longer moves rigidly.
        # Q is pointwise in x: one forward derivative with unit tangents is dQ/dx everywhere.
        return jax.jvp(flow.active_flux, (x,), (jnp.ones_like(x),))[1]
    d, slope = flow.delta_and_slope(x)
    return influx_density(flow.omega, g.half_chord, g.h, x, d, slope)


def _gauss_half_chord(flow: FlowModel):
    L = flow.geometry.half_chord
    return 0.5 * L * (jnp.asarray(_GL_NODES) + 1.0), 0.5 * L * jnp.asarray(_GL_WEIGHTS)


def _first_half_integral(flow: FlowModel, weight):
    x, w = _gauss_half_chord(flow)
    return jnp.sum(w * interface_influx_density(flow, x) * weight(x))


def _as_function(c):
    return c if callable(c) else (lambda x: jnp.broadcast_to(jnp.asarray(c, float), jnp.shape(x)))


def active_layer_influx(flow: FlowModel):
    """Total volume entering the active layer over the first half-chord per unit drum length
    and time, ∫₀^L ω[(L-x) - (h+δ)δ'] dx = ω(L² - 2hδ_m - δ_m²)/2 (m²/s)."""
    return _first_half_integral(flow, lambda x: jnp.ones_like(x))


def influx_small(flow: FlowModel, interface_concentration):
    """m_eS/ρ: volume of fines entering the active layer (m²/s, Eq. 15).

    ``interface_concentration`` is C_fδ(x): a number or a function of x (m).
    """
    c = _as_function(interface_concentration)
    return _first_half_integral(flow, c)


def influx_large(flow: FlowModel, interface_concentration):
    """m_eL/ρ: volume of large particles entering the active layer (m²/s, Eq. 15a)."""
    c = _as_function(interface_concentration)
    return _first_half_integral(flow, lambda x: 1.0 - c(x))


def turnover_small(flow: FlowModel, fines_fraction, interface_concentration):
    """(t_br)_S = M_L C_f0 / m_eS (s, Eq. 17)."""
    area = flow.geometry.bed_area
    return area * fines_fraction / influx_small(flow, interface_concentration)


def turnover_large(flow: FlowModel, fines_fraction, interface_concentration):
    """(t_br)_L = M_L (1 - C_f0) / m_eL (s, Eq. 17a)."""
    area = flow.geometry.bed_area
    return area * (1.0 - fines_fraction) / influx_large(flow, interface_concentration)


def turnover_times(flow: FlowModel, fines_fraction, interface_concentration):
    """((t_br)_S, (t_br)_L) (s, Eq. 17 and 17a), from one evaluation of the interface influx
    over the first half-chord (each evaluation reads the layer)."""
    x, w = _gauss_half_chord(flow)
    q = w * interface_influx_density(flow, x)
    c = _as_function(interface_concentration)(x)
    area = flow.geometry.bed_area
    return (
        area * fines_fraction / jnp.sum(q * c),
        area * (1.0 - fines_fraction) / jnp.sum(q * (1.0 - c)),
    )


def turnover_mono(flow: FlowModel, layer_mid=None):
    """Mono-sized turnover time 2[R² arcsin(L/R) - Lh] / [ω(L² - 2hδ_m - δ_m²)] (s, Eq. 18);
    with a creep, the bed area over the layer's mid-chord flux. ``layer_mid``: the flow's
    layer at x = L, where already read."""
    g = flow.geometry
    L, h = g.half_chord, g.h
    layer_mid = flow.layer(L) if layer_mid is None else layer_mid
    dm = layer_mid[0]
    if flow.creep is not None:
        return g.bed_area / flow.active_flux(L, layer=layer_mid)
    return 2.0 * g.bed_area / (flow.omega * (L**2 - 2.0 * h * dm - dm**2))


def _midchord_state(flow: FlowModel):
    """(δ_m, Λ_m, u_s at x = L, W) at mid-chord, W = ω(h + δ_m) less any creep's lag."""
    L = flow.geometry.half_chord
    dm = flow.delta(L)
    return dm, flow.Lambda_at(L), flow.surface_velocity_at(L), flow.interface_speed(L, dm)


def midchord_fluxes(flow: FlowModel, peak_concentration):
    """(m_eS/ρ, m_eL/ρ) through the mid-chord section above α_m, with C_f = C_fm y/y_m and
    y_m = α_m (m²/s; Eq. 19a and the corrected Eq. 20a, see docs/paper_notes.md)."""
    dm, lam, us, W = _midchord_state(flow)
    B = (1.0 / 6.0 - lam / 12.0) * us + lam**2 * W / (12.0 * (1.0 - lam))
    A = (0.5 - lam / 6.0) * us + lam**2 * W / (6.0 * (1.0 - lam))
    m_s = peak_concentration * lam * dm * B
    m_l = lam * dm * (A - peak_concentration * B)
    return m_s, m_l


def turnover_ratio_eq22(flow: FlowModel, fines_fraction, peak_concentration):
    """(t_br)_S/(t_br)_L from Eq. 22 (dimensionless)."""
    _, lam, us, W = _midchord_state(flow)
    X = 2.0 * us / ((2.0 - lam) * us + lam**2 * W / (1.0 - lam))
    c0, cm = fines_fraction, peak_concentration
    return c0 * (2.0 + X - cm) / (cm * (1.0 - c0))


def turnover_ratio_eq22a(fines_fraction, peak_concentration):
    """(t_br)_S/(t_br)_L = C_f0 (3 - C_fm) / (C_fm (1 - C_f0)) (Eq. 22a)."""
    c0, cm = fines_fraction, peak_concentration
    return c0 * (3.0 - cm) / (cm * (1.0 - c0))


def peak_concentration_for_ratio(fines_fraction, ratio):
    """The C_fm for which Eq. 22a gives ``ratio``: C_fm = 3 C_f0 / (r (1 - C_f0) + C_f0)."""
    return 3.0 * fines_fraction / (ratio * (1.0 - fines_fraction) + fines_fraction)
