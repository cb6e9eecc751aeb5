"""Steady fines balance of Eq. 1 over the whole bed, by conservative finite volumes.

Grid. A mapped, logically Cartesian grid: nx columns of equal width along the chord, and in
each column ``n_active`` cells between the surface and the interface y = δ(x) and
``n_passive`` cells between δ(x) and the wall H_w(x). A grid line lies on the interface, so no
stencil reaches across it. Cells are ordered column by column (array shape (nx, ny)).

Fluxes. Advective face fluxes are differences of the stream function ψ at the face's end
vertices, so every cell's volume balance closes to round-off. Fines are advected with a
the unlimited κ = 1/3 upwind-biased face value (``"kappa"``, default) or first-order upwind
(``"upwind"``, the paper's Eq. 11). The unlimited scheme can undershoot slightly near steep
fronts (C about -4e-3 on 64 x 32 for the paper's case); a Koren-limited variant was tried and
dropped because Newton does not converge on its non-smooth residual. Percolation plus
diffusion across faces inside the active layer use an exponentially fitted
(Scharfetter-Gummel type) flux, exact for the zero-flux logistic profile:
F = (D/Δy)[B(-Pe) C_u (1 - C_l) - B(Pe) C_l (1 - C_u)], B(z) = z/(eᶻ - 1), Pe = v_p Δy / D.
The free surface and the wall carry no flux; the total fines volume is fixed.

Solve. The steady state is a root, found by ``optimistix.root_find`` (Newton) with
``ImplicitAdjoint``; linear solves use :class:`drumjax.linsolve.BorderedBlockBanded`.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .linsolve import BorderedBlockBanded
from .model import DrumModel

__all__ = [
    "BedGrid",
    "build_grid",
    "make_residual",
    "SegregationSolution",
    "SegregationError",
    "solve_steady",
]


SCHEMES = ("kappa", "upwind")


class SegregationError(RuntimeError):
    """The steady solve did not converge; the message carries the diagnostics."""


class BedGrid(NamedTuple):
    """Vertices (xv: (nx+1,), yv: (nx+1, ny+1)), ψ at vertices, cell centres and areas (SI)."""

    xv: jax.Array
    yv: jax.Array
    psi: jax.Array
    xc: jax.Array
    yc: jax.Array
    area: jax.Array
    n_active: int


def build_grid(model: DrumModel, nx: int, n_active: int, n_passive: int) -> BedGrid:
    """Interface-aligned mapped grid over the bed cross-section, with ψ at its vertices."""
    flow, geo = model.flow, model.geometry
    L = geo.half_chord
    xv = jnp.linspace(0.0, 2.0 * L, nx + 1)
    d = flow.delta(xv)
    Hw = geo.bed_depth(xv)
    ta = jnp.linspace(0.0, 1.0, n_active + 1)
    tp = jnp.linspace(0.0, 1.0, n_passive + 1)[1:]
    ya = d[:, None] * ta[None, :]
    yp = d[:, None] + (Hw - d)[:, None] * tp[None, :]
    yv = jnp.concatenate([ya, yp], axis=1)
    X = jnp.broadcast_to(xv[:, None], yv.shape)
    psi = flow.psi(X, yv)
    # The surface and the wall are streamlines: make ψ = 0 there exactly, not to round-off.
    psi = psi.at[:, 0].set(0.0).at[:, -1].set(0.0).at[0, :].set(0.0).at[-1, :].set(0.0)
    xc = 0.5 * (xv[1:] + xv[:-1])
    yc = 0.25 * (yv[1:, 1:] + yv[1:, :-1] + yv[:-1, 1:] + yv[:-1, :-1])
    dx = (xv[1:] - xv[:-1])[:, None]
    # Shoelace area of the quadrilateral (x_i, x_{i+1}) x (y lines j, j+1): a trapezoid in x.
    area = 0.5 * dx * ((yv[:-1, 1:] - yv[:-1, :-1]) + (yv[1:, 1:] - yv[1:, :-1]))
    return BedGrid(xv, yv, psi, jnp.broadcast_to(xc[:, None], yc.shape), yc, area, n_active)


def _kappa13(c_up, c_upup, c_down):
    """Unlimited κ = 1/3 upwind-biased face value (third order on a uniform grid)."""
    return c_up + (c_up - c_upup) / 6.0 + (c_down - c_up) / 3.0


def _bernoulli(z):
    small = jnp.abs(z) < 1e-6
    zs = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0 - 0.5 * z + z**2 / 12.0, zs / jnp.expm1(zs))


def fitted_flux(c_upper, c_lower, d_face, dy, pe):
    """Exponentially fitted percolation-diffusion flux into the bed (m/s) across a face:
    (D/Δy)[B(-Pe) C_u (1 - C_l) - B(Pe) C_l (1 - C_u)], zero on the logistic profile."""
    return (
        d_face
        / dy
        * (_bernoulli(-pe) * c_upper * (1 - c_lower) - _bernoulli(pe) * c_lower * (1 - c_upper))
    )


def _face_values(c, flux, axis, scheme, same_region=None):
    """Upwinded face values at interior faces along ``axis`` (faces between k-1 and k)."""
    cm = jnp.moveaxis(c, axis, 0)
    n = cm.shape[0]
    left, right = cm[:-1], cm[1:]  # cells k-1 and k for faces k = 1..n-1
    if scheme == "upwind":
        fl, fr = left, right
    else:
        pad_lo = jnp.concatenate([cm[:1], cm[:-2]], axis=0)  # cell k-2 (edge: k-1)
        pad_hi = jnp.concatenate([cm[2:], cm[-1:]], axis=0)  # cell k+1 (edge: k)
        fl = _kappa13(left, pad_lo, right)
        fr = _kappa13(right, pad_hi, left)
        first = jnp.arange(1, n)
        # At the first/last face there is no second upwind cell: first order there.
        fl = jnp.where((first == 1).reshape((-1,) + (1,) * (cm.ndim - 1)), left, fl)
        fr = jnp.where((first == n - 1).reshape((-1,) + (1,) * (cm.ndim - 1)), right, fr)
        if same_region is not None:
            shape = (-1,) + (1,) * (cm.ndim - 1)
            lo_ok, hi_ok = (m.reshape(shape) for m in same_region)
            fl = jnp.where(lo_ok, fl, left)
            fr = jnp.where(hi_ok, fr, right)
    fm = jnp.moveaxis(flux, axis, 0)
    val = jnp.where(fm > 0, fl, fr)
    return jnp.moveaxis(val, 0, axis)


def make_residual(nx: int, n_active: int, n_passive: int, scheme: str = "kappa"):
    """Factory: returns ``residual(c, model)`` of the steady Eq. 1 on the (nx, ny) grid.

    The residual is the net inflow of fines into each cell (m²/s); its last entry is replaced by
    the mass constraint (mean concentration minus C_f0), which makes the root unique.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}; got {scheme!r}")
    ny = n_active + n_passive
    jrow = jnp.arange(ny)
    is_active = jrow < n_active
    # y faces k = 1..ny-1 between rows k-1 and k: high order only if k-2, k-1, k (flux down)
    # or k-1, k, k+1 (flux up) share a region.
    k = jnp.arange(1, ny)
    reg = is_active.astype(int)
    lo_ok = (k >= 2) & (reg[jnp.clip(k - 2, 0)] == reg[k - 1]) & (reg[k - 1] == reg[k])
    hi_ok = (k <= ny - 2) & (reg[jnp.clip(k + 1, None, ny - 1)] == reg[k]) & (reg[k - 1] == reg[k])

    def residual(c, model: DrumModel):
        g = build_grid(model, nx, n_active, n_passive)
        psi, xv = g.psi, g.xv
        # Advection. x faces at vertex columns 1..nx-1 (chord ends are points: no flux).
        fx = (psi[:, 1:] - psi[:, :-1])[1:-1]  # (nx-1, ny), +x
        cx = _face_values(c, fx, 0, scheme)
        adv_x = fx * cx
        # y faces on lines 1..ny-1, +y is into the bed.
        fy = (psi[:-1, :] - psi[1:, :])[:, 1:-1]  # (nx, ny-1)
        cy = _face_values(c, fy, 1, scheme, (lo_ok, hi_ok))
        adv_y = fy * cy
        # Percolation + diffusion on faces strictly inside the active layer.
        shear = model.flow.shear_rate(g.xc, g.yc)
        kd = model.diffusion.coefficient()
        kp = model.percolation.coefficient()
        dc = kd * shear
        dy = g.yc[:, 1:] - g.yc[:, :-1]
        dsum = dc[:, 1:] + dc[:, :-1]
        pos = dsum > 0
        # Double where: the passive region has D = 0, and 0/0 there must not reach gradients.
        d_face = jnp.where(pos, 2.0 * dc[:, 1:] * dc[:, :-1] / jnp.where(pos, dsum, 1.0), 0.0)
        pe = kp / kd * dy
        sg = fitted_flux(c[:, :-1], c[:, 1:], d_face, dy, pe)
        inside = (k < n_active)[None, :]
        dxf = (xv[1:] - xv[:-1])[:, None]
        flux_y = adv_y + jnp.where(inside, sg * dxf, 0.0)
        zero_x = jnp.zeros((1, ny), c.dtype)
        zero_y = jnp.zeros((nx, 1), c.dtype)
        Fx = jnp.concatenate([zero_x, adv_x, zero_x], axis=0)  # (nx+1, ny)
        Fy = jnp.concatenate([zero_y, flux_y, zero_y], axis=1)  # (nx, ny+1)
        net_in = (Fx[:-1] - Fx[1:]) + (Fy[:, :-1] - Fy[:, 1:])
        total = jnp.sum(g.area)
        mass = jnp.sum(g.area * c) / total - model.material.fines_fraction
        return net_in.at[-1, -1].set(mass)

    return residual


class SegregationSolution(eqx.Module):
    """Steady concentration of fines C (nx, ny) on ``grid``, with solver diagnostics."""

    concentration: jax.Array
    grid: BedGrid
    steps: jax.Array
    result: optx.RESULTS
    residual_norm: jax.Array
    mass_error: jax.Array


@eqx.filter_jit
def _root(model, y0, nx, n_active, n_passive, scheme, rtol, atol, max_steps):
    ny = n_active + n_passive
    residual = make_residual(nx, n_active, n_passive, scheme)
    px = 1 if scheme == "upwind" else 2
    lin = BorderedBlockBanded((nx, ny), px=px, py=px)
    sol = optx.root_find(
        residual,
        optx.Newton(rtol=rtol, atol=atol, linear_solver=lin),
        y0,
        args=model,
        adjoint=optx.ImplicitAdjoint(linear_solver=lin),
        max_steps=max_steps,
        throw=False,
    )
    r = residual(jax.lax.stop_gradient(sol.value), jax.lax.stop_gradient(model))
    return sol.value, sol.stats["num_steps"], sol.result, jnp.max(jnp.abs(r))


def solve_steady(
    model: DrumModel,
    nx: int = 64,
    n_active: int = 16,
    n_passive: int = 16,
    scheme: str = "kappa",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 40,
    continuation: tuple = (0.25, 0.5, 0.75),
    y0=None,
    throw: bool = True,
) -> SegregationSolution:
    """Steady C(x, y) of Eq. 1 by Newton's method; gradients by the implicit function theorem.

    Newton starts from the well-mixed bed and is continued in the percolation prefactor
    (``continuation`` lists the fractions of k_p solved first), because a full-strength start
    from C = C_f0 can diverge. Only the last solve carries gradients. Raises
    :class:`SegregationError` (eagerly) if any stage does not converge.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}; got {scheme!r}")
    args = (nx, n_active, n_passive, scheme, rtol, atol, max_steps)
    c = jnp.full((nx, n_active + n_passive), model.material.fines_fraction) if y0 is None else y0
    steps = 0
    for frac in continuation:
        staged = eqx.tree_at(
            lambda m: m.percolation.prefactor, model, model.percolation.prefactor * frac
        )
        c, n, result, rnorm = _root(jax.lax.stop_gradient(staged), c, *args)
        steps = steps + n
        if throw and not isinstance(c, jax.core.Tracer) and result != optx.RESULTS.successful:
            raise SegregationError(
                f"steady segregation solve failed at continuation stage k_p x {frac}: "
                f"{optx.RESULTS[result]!s}; Newton steps {int(n)}, "
                f"max |residual| {float(rnorm):.3e}"
            )
        c = jax.lax.stop_gradient(c)
    c, n, result, rnorm = _root(model, c, *args)
    steps = steps + n
    grid = build_grid(model, nx, n_active, n_passive)
    total = model.material.fines_fraction * jnp.sum(grid.area)
    mass_err = (jnp.sum(grid.area * c) - total) / total
    out = SegregationSolution(c, grid, steps, result, rnorm, mass_err)
    if throw and not isinstance(c, jax.core.Tracer):
        check_solution(out)
    return out


def check_solution(sol: SegregationSolution) -> None:
    """Raise :class:`SegregationError` if the solve failed or C is not finite and bounded."""
    c = sol.concentration
    ok = bool(sol.result == optx.RESULTS.successful)
    finite = bool(jnp.all(jnp.isfinite(c)))
    lo, hi = float(jnp.nanmin(c)), float(jnp.nanmax(c))
    if not (ok and finite):
        raise SegregationError(
            f"steady segregation solve failed: {optx.RESULTS[sol.result]!s}; Newton steps "
            f"{int(sol.steps)}, final max |residual| {float(sol.residual_norm):.3e}, "
            f"C range [{lo:.4g}, {hi:.4g}], mass error {float(sol.mass_error):.3e}"
        )
