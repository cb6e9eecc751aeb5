"""Finite-volume residual of the steady fines balance, Eq. 1, on the mapped bed grid.

Advective face fluxes are differences of the stream function ψ at each face's end vertices,
so every cell's volume balance closes to round-off and a uniform field is an exact steady
state. Percolation plus diffusion cross the faces where the bed shears, with the exponentially
fitted flux: inside the active layer, and with a creeping passive region inside the creep as
well (the closures follow the local shear rate there too); none crosses the wall, nor the
interface of a rigid passive region.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..model import DrumModel
from .grid import build_grid, layer_length
from .options import DEFAULT_OPTIONS, SegregationOptions
from .schemes import fitted_flux

__all__ = ["make_residual", "residual", "Closures", "closure_fields"]


class Closures(eqx.Module):
    """The closures of Eq. 1 on the grid, which do not depend on C: the harmonic-mean
    diffusivity on the y faces (m²/s), D in the top row (m²/s) and 1/ℓ = v_p/D (1/m)."""

    d_face: jax.Array
    d_top: jax.Array
    ell_inv: jax.Array


def closure_fields(model: DrumModel, grid) -> Closures:
    """:class:`Closures` of ``model`` on ``grid`` (Eq. 7-8e at the cell centres)."""
    # Percolation + diffusion where the bed shears: strictly inside the active layer, or with a
    # creep on every interior face (D and v_p then fade with the creep's shear below δ).
    yc = grid.yc
    # The cells of a column share their x: the layer (and any rheology root) is read once
    # per column, with the grid's vertices where the grid kept it.
    layer = grid.centre_layer
    if layer is None:
        layer = model.flow.layer(grid.xc[:, 0])
    if model.flow.creep is not None:
        # Near the chord ends a passive cell's centre can lie above δ at its own x (the
        # interface is straight between vertices): it takes the creep's shear at δ there.
        active = jnp.arange(yc.shape[1]) < grid.n_active
        yc = jnp.where(active[None, :], yc, jnp.maximum(yc, layer[0][:, None]))
    dc = model.diffusion(model.flow.column_shear_rate(grid.xc[:, 0], yc, layer))
    dsum = dc[:, 1:] + dc[:, :-1]
    pos = dsum > 0
    # Double where: the passive region has D = 0, and 0/0 there must not reach gradients.
    d_face = jnp.where(pos, 2.0 * dc[:, 1:] * dc[:, :-1] / jnp.where(pos, dsum, 1.0), 0.0)
    return Closures(d_face, dc[:, 0], 1.0 / layer_length(model))


def residual(
    c,
    model: DrumModel,
    options: SegregationOptions,
    constrained: bool = True,
    grid=None,
    closures: Closures | None = None,
):
    """Net inflow of fines into each cell (m²/s), shape (nx, ny).

    With ``constrained`` the last entry is the mass constraint (mean C minus C_f0), which makes
    the steady root unique; without, it is the right-hand side of the transient balance.
    ``grid`` is ``build_grid(model, ...)`` for these options, built here when not given (the
    solvers build it once per solve rather than at every Jacobian probe); ``closures`` is
    likewise ``closure_fields(model, grid)``.
    """
    nx, na, npas = options.nx, options.n_active, options.n_passive
    ny = na + npas
    scheme, boundary = options.scheme, options.boundary
    g = build_grid(model, nx, na, npas, options.stretching) if grid is None else grid
    psi, xv = g.psi, g.xv
    jrow = jnp.arange(ny)
    is_active = jrow < na
    # y faces k = 1..ny-1 between rows k-1 and k: high order only if k-2, k-1, k (flux down)
    # or k-1, k, k+1 (flux up) share a region.
    k = jnp.arange(1, ny)
    reg = is_active.astype(int)
    lo_ok = (k >= 2) & (reg[jnp.clip(k - 2, 0)] == reg[k - 1]) & (reg[k - 1] == reg[k])
    hi_ok = (k <= ny - 2) & (reg[jnp.clip(k + 1, None, ny - 1)] == reg[k]) & (reg[k - 1] == reg[k])
    # Advection. x faces at vertex columns 1..nx-1 (chord ends are points: no flux).
    fx = (psi[:, 1:] - psi[:, :-1])[1:-1]  # (nx-1, ny), +x
    cx = scheme.face_values(c, fx, 0, limit_mask=~is_active[None, :])
    adv_x = fx * cx
    # y faces on lines 1..ny-1, +y is into the bed.
    fy = (psi[:-1, :] - psi[1:, :])[:, 1:-1]  # (nx, ny-1)
    cy = scheme.face_values(c, fy, 1, (lo_ok, hi_ok), (k - 1 >= na)[:, None])
    adv_y = fy * cy
    cl = closure_fields(model, g) if closures is None else closures
    ell_inv = cl.ell_inv
    dy = g.yc[:, 1:] - g.yc[:, :-1]
    sg = fitted_flux(c[:, :-1], c[:, 1:], cl.d_face, dy, ell_inv * dy)
    inside = (k < (ny if model.flow.creep is not None else na))[None, :]
    dxf = xv[1:] - xv[:-1]
    flux_y = adv_y + jnp.where(inside, sg * dxf[:, None], 0.0)
    top = boundary.surface_flux(c[:, 0], cl.d_top, g.yc[:, 0], ell_inv, dxf)[:, None]
    zero_x = jnp.zeros((1, ny), c.dtype)
    zero_y = jnp.zeros((nx, 1), c.dtype)
    Fx = jnp.concatenate([zero_x, adv_x, zero_x], axis=0)  # (nx+1, ny)
    Fy = jnp.concatenate([top, flux_y, zero_y], axis=1)  # (nx, ny+1)
    net_in = (Fx[:-1] - Fx[1:]) + (Fy[:, :-1] - Fy[:, 1:])
    total = jnp.sum(g.area)
    if boundary.returns_lost_fines:
        # Fines lost through the surface come back uniformly per unit area: the inventory holds
        # and the balances sum to zero, so the mass row still closes the system.
        net_in = net_in - g.area * (jnp.sum(top) / total)
    if not constrained:
        return net_in
    mass = jnp.sum(g.area * c) / total - model.material.fines_fraction
    return net_in.at[-1, -1].set(mass)


def make_residual(options: SegregationOptions | None = None, constrained: bool = True, **changes):
    """``residual(c, model)`` of Eq. 1 for fixed options (see :func:`residual`), compiled on
    its first call; keyword ``changes`` (``nx=16``, ``boundary="dirichlet"``) are applied to
    ``options``."""
    opts = (options or DEFAULT_OPTIONS).replace(**changes)

    def fn(c, model):
        return _compiled_residual(c, model, opts, constrained)

    return fn


@eqx.filter_jit
def _compiled_residual(c, model, options, constrained):
    # Compiled, once per options: dispatched op by op, one residual takes longer than
    # compiling it, and a second make_residual of the same options reuses the compilation.
    return residual(c, model, options, constrained)
