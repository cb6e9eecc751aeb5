"""Outputs of a solved field: profiles, the mid-chord peak, the interface concentration fed
to the turnover times (Eq. 15-17) and the segregation index. All differentiable."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import turnover
from ..errors import InputError
from ..model import DrumModel
from .grid import BedGrid, layer_length
from .steady import SegregationSolution

__all__ = [
    "segregation_index",
    "column_profiles",
    "column_values",
    "interface_value",
    "logistic_extrapolation",
    "midchord_peak",
    "interface_concentration",
    "steady_outputs",
]


def segregation_index(c, area, fines_fraction):
    """Danckwerts intensity of segregation sqrt(<(C - C_f0)²>) / sqrt(C_f0 (1 - C_f0)),
    area-weighted over the bed: 0 well mixed, 1 fully segregated (dimensionless)."""
    var = jnp.sum(area * (c - fines_fraction) ** 2) / jnp.sum(area)
    return jnp.sqrt(var / (fines_fraction * (1.0 - fines_fraction)))


def _eta(grid: BedGrid, model: DrumModel):
    """y / H_w(x) at cell centres."""
    return grid.yc / model.geometry.bed_depth(grid.xc)


def logistic_extrapolation(c, distance, ell):
    """C a ``distance`` (m) deeper along a zero-flux logistic of length ``ell``:
    logit C' = logit C + distance/ℓ, written without logs so that it is smooth for any C."""
    g = jnp.exp(distance / ell)
    return c * g / (1.0 + c * (g - 1.0))


def interface_value(sol: SegregationSolution, model: DrumModel):
    """C at y = δ(x)⁻ per column (nx,): the last active cell's value carried to the interface
    by the interface condition v_p C(1 - C) = D ∂C/∂y (no percolation-diffusion flux into the
    rigid region), i.e. logit C rising at 1/ℓ, ℓ = D/v_p. Second order in the cell size.
    Under a creeping passive region fines percolate and diffuse across δ, C is continuous
    there, and the value is interpolated between the cells either side."""
    g = sol.grid
    na = g.n_active
    c = sol.concentration[:, na - 1]
    depth = _interface_depth(g)
    if model.flow.creep is not None:
        y0, y1 = g.yc[:, na - 1], g.yc[:, na]
        gap = y1 - y0
        w = jnp.where(gap > 0, (depth - y0) / jnp.where(gap > 0, gap, 1.0), 0.0)
        return (1.0 - w) * c + w * sol.concentration[:, na]
    return logistic_extrapolation(c, depth - g.yc[:, na - 1], layer_length(model))


def _interface_depth(g: BedGrid):
    """δ at the column centres (m): the interface grid line, midway between its vertices."""
    return 0.5 * (g.yv[1:, g.n_active] + g.yv[:-1, g.n_active])


def _column_nodes(sol: SegregationSolution, model: DrumModel):
    """(y/H_w, C) per column: the cell centres, and y = δ⁻ with :func:`interface_value`, where
    the fines-rich edge of the active layer (and so the peak) lies."""
    g = sol.grid
    na = g.n_active
    e = _eta(g, model)
    eta_if = _interface_depth(g) / model.geometry.bed_depth(g.xc[:, 0])
    c = sol.concentration
    e = jnp.concatenate([e[:, :na], eta_if[:, None], e[:, na:]], axis=1)
    vals = jnp.concatenate([c[:, :na], interface_value(sol, model)[:, None], c[:, na:]], axis=1)
    return e, vals


def column_profiles(sol: SegregationSolution, model: DrumModel, s, eta):
    """C(y/H_w) at chord positions ``s`` = x/2L (Fig. 13): each column is interpolated in
    y/H_w through its cell centres and its interface value (:func:`interface_value`), then the
    two columns bracketing x are blended linearly.
    Returns (len(s), len(eta))."""
    g = sol.grid
    s = jnp.atleast_1d(jnp.asarray(s, float))
    eta = jnp.asarray(eta, float)
    e, vals = _column_nodes(sol, model)
    cols = jax.vmap(lambda ec, cc: jnp.interp(eta, ec, cc))(e, vals)
    sc = g.xc[:, 0] / (2.0 * model.geometry.half_chord)
    return jax.vmap(lambda col: jnp.interp(s, sc, col), in_axes=1, out_axes=1)(cols)


def midchord_peak(sol: SegregationSolution, model: DrumModel, s=0.5):
    """(peak C, its y/H_w) of the profile C(y/H_w) at x/2L = ``s``: the peak is the largest value
    of the piecewise-linear profile (at the nodes of the two bracketing columns); its
    position is refined by a parabola through that node and its neighbours."""
    g = sol.grid
    e, _ = _column_nodes(sol, model)
    sc = g.xc[:, 0] / (2.0 * model.geometry.half_chord)
    i = jnp.clip(jnp.searchsorted(sc, s) - 1, 0, sc.shape[0] - 2)
    nodes = jnp.sort(jnp.concatenate([e[i], e[i + 1]]))
    prof = column_profiles(sol, model, jnp.asarray([s]), nodes)[0]
    k = jnp.argmax(prof)
    kk = jnp.clip(k, 1, nodes.shape[0] - 2)
    (x0, x1, x2) = jax.lax.dynamic_slice(nodes, (kk - 1,), (3,))
    (y0, y1, y2) = jax.lax.dynamic_slice(prof, (kk - 1,), (3,))
    # Vertex of the parabola through three unequally spaced points.
    num = (x1 - x0) ** 2 * (y1 - y2) - (x1 - x2) ** 2 * (y1 - y0)
    den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0)
    ok = jnp.abs(den) > 1e-14
    vertex = x1 - 0.5 * num / jnp.where(ok, den, 1.0)
    pos = jnp.where(ok, jnp.clip(vertex, x0, x2), nodes[k])
    return prof[k], pos


def interface_concentration(sol: SegregationSolution, side: str = "passive"):
    """(x_c, C at the interface) per column: the first passive cell below y = δ(x)
    (``"passive"``, the fines actually carried across the interface) or the last active cell."""
    g = sol.grid
    j = g.n_active if side == "passive" else g.n_active - 1
    if side not in ("passive", "active"):
        raise InputError(f"side must be 'passive' or 'active'; got {side!r}")
    return g.xc[:, 0], sol.concentration[:, j]


@eqx.filter_jit
def steady_outputs(sol: SegregationSolution, model: DrumModel, s=(0.1, 0.3, 0.5, 0.7, 0.9)):
    """Headline outputs of a steady solve (SI): the mid-chord peak and its y/H_w, peak y/H_w at
    ``s``, the interface concentration fed to Eq. 15-17, turnover times and the index.
    Compiled: its peak searches, dispatched op by op, take longer than compiling them."""

    flow = model.flow
    c0 = model.material.fines_fraction
    peak, eta_peak = midchord_peak(sol, model)
    xc, ci = interface_concentration(sol, "passive")

    def c_interface(x):
        return jnp.interp(x, xc, ci)

    t_s, t_l = turnover.turnover_times(flow, c0, c_interface)
    out = {
        "peak_concentration": peak,
        "peak_y_over_Hw_mid": eta_peak,
        "turnover_small_s": t_s,
        "turnover_large_s": t_l,
        "turnover_ratio": t_s / t_l,
        "segregation_index": segregation_index(sol.concentration, sol.grid.area, c0),
        "mass_error": sol.mass_error,
        "solver_iterations": sol.steps,
        "concentration_min": jnp.min(sol.concentration),
        "concentration_max": jnp.max(sol.concentration),
    }
    for si in s:
        p, e = midchord_peak(sol, model, si)
        out[f"peak_y_over_Hw_s{si:.1f}"] = e
        out[f"peak_concentration_s{si:.1f}"] = p
    return out


def column_values(sol: SegregationSolution, model: DrumModel, s, eta):
    """C at points (s = x/2L, η = y/H_w) of one shape, interpolated as :func:`column_profiles`
    does: in η through each column's nodes, then linearly between the two bracketing columns."""
    g = sol.grid
    s, eta = jnp.broadcast_arrays(jnp.asarray(s, float), jnp.asarray(eta, float))
    e, vals = _column_nodes(sol, model)
    sc = g.xc[:, 0] / (2.0 * model.geometry.half_chord)
    i = jnp.clip(jnp.searchsorted(sc, s.ravel()) - 1, 0, sc.shape[0] - 2)
    t = jnp.clip((s.ravel() - sc[i]) / (sc[i + 1] - sc[i]), 0.0, 1.0)

    def one(k, et):
        return jnp.interp(et, e[k], vals[k])

    lo = jax.vmap(one)(i, eta.ravel())
    hi = jax.vmap(one)(i + 1, eta.ravel())
    return ((1.0 - t) * lo + t * hi).reshape(s.shape)
