"""Steady fines balance of Eq. 1 over the whole bed, by conservative finite volumes.

Grid. A mapped, logically Cartesian grid: nx columns of equal width along the chord, and in
each column ``n_active`` cells between the surface and the interface y = δ(x) and
``n_passive`` cells between δ(x) and the wall H_w(x). A grid line lies on the interface, so no
stencil reaches across it. Cells are ordered column by column (array shape (nx, ny)).

Fluxes. Advective face fluxes are differences of the stream function ψ at the face's end
vertices, so every cell's volume balance closes to round-off. Fines are advected with
κ = 1/3 upwind-biased face values. ``"hybrid"`` (default) applies a smooth van Albada limiter
in the passive region only, where no diffusion smooths the jumps that the interface sends
round the closed streamlines, and keeps the unlimited value in the active layer: it is bounded
(min C > 0 on every grid tried). ``"kappa"`` is unlimited everywhere (about 3x faster, but it
undershoots: C = -3.6e-3 on 64 x 32, -7e-5 on 128 x 64); ``"limited"`` limits everywhere
(bounded, more diffusive); ``"upwind"`` is first order, the paper's Eq. 11. A Koren limiter
was tried and dropped: Newton does not converge on its non-smooth residual. Percolation plus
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
import numpy as np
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
    "check_solution",
    "residual_history",
    "segregation_index",
    "column_profiles",
    "midchord_peak",
    "interface_concentration",
    "steady_outputs",
    "TransientSolution",
    "solve_transient",
    "fit_kinetics",
]


SCHEMES = ("hybrid", "limited", "kappa", "upwind")
BOUNDARIES = ("zero_flux", "dirichlet")
LIMITER_EPS = 1e-8
LINEAR_RTOL = 1e-8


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


def _kappa13_limited(c_up, c_upup, c_down):
    """κ = 1/3 face value with a smooth van Albada switch s = (2ab + ε)/(a² + b² + ε), a and b
    the upwind and downwind differences: s = 1 (the unlimited κ value) where the data are
    smooth, s -> 0 (first order) at extrema, so no new over- or undershoots."""
    a = c_up - c_upup
    b = c_down - c_up
    sw = (2.0 * a * b + LIMITER_EPS) / (a * a + b * b + LIMITER_EPS)
    sw = 0.5 * (sw + jnp.sqrt(sw * sw + LIMITER_EPS))
    k = 1.0 / 3.0
    return c_up + 0.25 * sw * ((1.0 - k * sw) * a + (1.0 + k * sw) * b)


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


def _face_values(c, flux, axis, scheme, same_region=None, limit_mask=None):
    """Upwinded face values at interior faces along ``axis`` (faces between k-1 and k).
    For ``"hybrid"``, ``limit_mask`` (broadcastable to the faces) marks the limited ones."""
    cm = jnp.moveaxis(c, axis, 0)
    n = cm.shape[0]
    left, right = cm[:-1], cm[1:]  # cells k-1 and k for faces k = 1..n-1
    if scheme == "upwind":
        fl, fr = left, right
    else:
        pad_lo = jnp.concatenate([cm[:1], cm[:-2]], axis=0)  # cell k-2 (edge: k-1)
        pad_hi = jnp.concatenate([cm[2:], cm[-1:]], axis=0)  # cell k+1 (edge: k)
        if scheme == "hybrid":
            fl = jnp.where(
                limit_mask, _kappa13_limited(left, pad_lo, right), _kappa13(left, pad_lo, right)
            )
            fr = jnp.where(
                limit_mask, _kappa13_limited(right, pad_hi, left), _kappa13(right, pad_hi, left)
            )
        else:
            face = _kappa13_limited if scheme == "limited" else _kappa13
            fl = face(left, pad_lo, right)
            fr = face(right, pad_hi, left)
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


def _check_choices(scheme, boundary):
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {', '.join(SCHEMES)}; got {scheme!r}")
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {', '.join(BOUNDARIES)}; got {boundary!r}")


def make_residual(
    nx: int,
    n_active: int,
    n_passive: int,
    scheme: str = "hybrid",
    constrained: bool = True,
    boundary: str = "zero_flux",
):
    """Factory: returns ``residual(c, model)`` of the steady Eq. 1 on the (nx, ny) grid.

    The residual is the net inflow of fines into each cell (m²/s). With ``constrained`` its
    last entry is replaced by the mass constraint (mean concentration minus C_f0), which makes
    the steady root unique; without, it is the right-hand side of the transient balance.
    ``boundary="zero_flux"`` (default): no fines cross the surface or the wall.
    ``"dirichlet"``: the paper's Eq. 9, C = 0 at y = 0 and y = H_w; the fines that leave through
    those faces are returned uniformly over the bed, so the inventory C_f0 × area is kept
    (see docs/segregation.md).
    """
    _check_choices(scheme, boundary)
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
        cx = _face_values(c, fx, 0, scheme, limit_mask=~is_active[None, :])
        adv_x = fx * cx
        # y faces on lines 1..ny-1, +y is into the bed.
        fy = (psi[:-1, :] - psi[1:, :])[:, 1:-1]  # (nx, ny-1)
        cy = _face_values(c, fy, 1, scheme, (lo_ok, hi_ok), (k - 1 >= n_active)[:, None])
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
        top = zero_y
        if boundary == "dirichlet":
            # Eq. 9 at the surface: fitted flux between the boundary value C = 0 and the first
            # cell, over the distance from the surface to its centre, with that cell's D. (The
            # face value D(y = 0) vanishes for Eq. 10, where du/dy = 0 at the surface, but the
            # continuum flux D ∂C/∂y does not: with D ∝ y and C(0) = 0, C ~ ln y.) At the
            # wall D = v_p = 0 (passive region), so Eq. 9 there sets no flux.
            h = g.yc[:, 0]
            top = (fitted_flux(0.0, c[:, 0], dc[:, 0], h, kp / kd * h) * dxf[:, 0])[:, None]
        Fx = jnp.concatenate([zero_x, adv_x, zero_x], axis=0)  # (nx+1, ny)
        Fy = jnp.concatenate([top, flux_y, zero_y], axis=1)  # (nx, ny+1)
        net_in = (Fx[:-1] - Fx[1:]) + (Fy[:, :-1] - Fy[:, 1:])
        total = jnp.sum(g.area)
        if boundary == "dirichlet":
            net_in = net_in - g.area * (jnp.sum(top) / total)
        if not constrained:
            return net_in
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


def _linear_solvers(nx, ny, scheme, boundary):
    px = 1 if scheme == "upwind" else 2
    # Eq. 9's uniform return of the lost fines adds a dense rank-one term to the Jacobian:
    # the banded factor then only preconditions GMRES on the exact operator.
    krylov = boundary == "dirichlet"
    # Inexact Newton: inner GMRES to 1e-8 keeps Newton's fast convergence; the adjoint solve,
    # which sets the gradient's accuracy, goes to 1e-12.
    newton = BorderedBlockBanded((nx, ny), px=px, py=px, rtol=LINEAR_RTOL, krylov=krylov)
    adjoint = BorderedBlockBanded((nx, ny), px=px, py=px, rtol=1e-12, krylov=krylov)
    return newton, adjoint


@eqx.filter_jit
def _root(model, y0, nx, n_active, n_passive, scheme, rtol, atol, max_steps, boundary="zero_flux"):
    ny = n_active + n_passive
    residual = make_residual(nx, n_active, n_passive, scheme, boundary=boundary)
    newton_lin, adjoint_lin = _linear_solvers(nx, ny, scheme, boundary)
    sol = optx.root_find(
        residual,
        optx.Newton(rtol=rtol, atol=atol, linear_solver=newton_lin),
        y0,
        args=model,
        adjoint=optx.ImplicitAdjoint(linear_solver=adjoint_lin),
        max_steps=max_steps,
        throw=False,
    )
    r = residual(jax.lax.stop_gradient(sol.value), jax.lax.stop_gradient(model))
    return sol.value, sol.stats["num_steps"], sol.result, jnp.max(jnp.abs(r))


def _is_traced(tree) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def solve_steady(
    model: DrumModel,
    nx: int = 64,
    n_active: int = 16,
    n_passive: int = 16,
    scheme: str = "hybrid",
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 40,
    continuation: tuple = (0.25, 0.5, 0.75),
    y0=None,
    throw: bool = True,
    boundary: str = "zero_flux",
) -> SegregationSolution:
    """Steady C(x, y) of Eq. 1 by Newton's method; gradients by the implicit function theorem.

    Newton starts from ``y0`` (default: the well-mixed bed). If that fails, the solve is
    continued in the percolation prefactor (``continuation`` lists the fractions of k_p solved
    first). When the model carries tracers (``jax.grad``, ``jax.jvp``), a last Newton solve
    from the converged field carries the implicit gradient. Raises :class:`SegregationError`
    (eagerly) if the solve does not converge. ``boundary`` is ``"zero_flux"`` (default) or
    ``"dirichlet"`` (Eq. 9; see :func:`make_residual`).
    """
    _check_choices(scheme, boundary)
    args = (nx, n_active, n_passive, scheme, rtol, atol, max_steps, boundary)
    ny = n_active + n_passive
    c = jnp.full((nx, ny), model.material.fines_fraction) if y0 is None else jnp.asarray(y0)
    if c.shape != (nx, ny):
        raise ValueError(f"y0 has shape {c.shape}; the grid needs {(nx, ny)}")
    frozen = jax.lax.stop_gradient(model)
    if _is_traced(frozen):
        # Under jit or vmap there is no eager fallback to enable, so one solve (which also
        # carries the implicit gradient) is enough: half the code to compile.
        c, steps, result, rnorm = _root(model, jax.lax.stop_gradient(c), *args)
        grid = build_grid(model, nx, n_active, n_passive)
        total = model.material.fines_fraction * jnp.sum(grid.area)
        mass_err = (jnp.sum(grid.area * c) - total) / total
        return SegregationSolution(c, grid, steps, result, rnorm, mass_err)
    c, steps, result, rnorm = _root(frozen, jax.lax.stop_gradient(c), *args)
    eager = not isinstance(c, jax.core.Tracer)
    if eager and result != optx.RESULTS.successful and continuation:
        c = jnp.full((nx, ny), model.material.fines_fraction)
        for frac in tuple(continuation) + (1.0,):
            staged = eqx.tree_at(
                lambda m: m.percolation.prefactor, frozen, frozen.percolation.prefactor * frac
            )
            c0_stage = c
            c, n, result, rnorm = _root(staged, c, *args)
            steps = steps + n
            if throw and result != optx.RESULTS.successful:
                hist = residual_history(
                    staged, c0_stage, nx, n_active, n_passive, scheme, 12, rtol, atol, boundary
                )
                raise SegregationError(
                    f"steady segregation solve failed from the well-mixed start and at "
                    f"continuation stage k_p x {frac}: {optx.RESULTS[result]!s}; Newton steps "
                    f"{int(n)}, max |residual| {float(rnorm):.3e}; residual history "
                    f"(max |R| per Newton step) {_fmt_hist(hist)}"
                )
    if _is_traced(model):
        c, n, result, rnorm = _root(model, jax.lax.stop_gradient(c), *args)
        steps = steps + n
    grid = build_grid(model, nx, n_active, n_passive)
    total = model.material.fines_fraction * jnp.sum(grid.area)
    mass_err = (jnp.sum(grid.area * c) - total) / total
    out = SegregationSolution(c, grid, steps, result, rnorm, mass_err)
    if throw and not isinstance(c, jax.core.Tracer):
        if result != optx.RESULTS.successful:
            start = jnp.full((nx, ny), model.material.fines_fraction) if y0 is None else y0
            hist = residual_history(
                frozen, start, nx, n_active, n_passive, scheme, 12, rtol, atol, boundary
            )
            raise SegregationError(
                f"steady segregation solve failed: {optx.RESULTS[result]!s}; Newton steps "
                f"{int(steps)}, final max |residual| {float(rnorm):.3e}; residual history "
                f"(max |R| per Newton step from the start) {_fmt_hist(hist)}"
            )
        check_solution(out)
    return out


def residual_history(
    model,
    c0,
    nx,
    n_active,
    n_passive,
    scheme="hybrid",
    n_steps=12,
    rtol=1e-10,
    atol=1e-12,
    boundary="zero_flux",
):
    """max |residual| after each of ``n_steps`` single Newton steps from ``c0`` (diagnostics)."""
    res = make_residual(nx, n_active, n_passive, scheme, boundary=boundary)
    c = jnp.asarray(c0)
    hist = [float(jnp.max(jnp.abs(res(c, model))))]
    for _ in range(n_steps):
        c, _, _, rnorm = _root(model, c, nx, n_active, n_passive, scheme, rtol, atol, 1, boundary)
        hist.append(float(rnorm))
        if not np.isfinite(hist[-1]):
            break
    return hist


def _fmt_hist(hist):
    return "[" + ", ".join(f"{h:.2e}" for h in hist) + "]"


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


# ---------------------------------------------------------------------------------------------
# Outputs of a solved field (issue 3, item 5). All differentiable in the concentration and model.


def segregation_index(c, area, fines_fraction):
    """Danckwerts intensity of segregation sqrt(<(C - C_f0)²>) / sqrt(C_f0 (1 - C_f0)),
    area-weighted over the bed: 0 well mixed, 1 fully segregated (dimensionless)."""
    var = jnp.sum(area * (c - fines_fraction) ** 2) / jnp.sum(area)
    return jnp.sqrt(var / (fines_fraction * (1.0 - fines_fraction)))


def _eta(grid: BedGrid, model: DrumModel):
    """y / H_w(x) at cell centres."""
    return grid.yc / model.geometry.bed_depth(grid.xc)


def column_profiles(sol: SegregationSolution, model: DrumModel, s, eta):
    """C(y/H_w) at chord positions ``s`` = x/2L (Fig. 13): each column is interpolated in
    y/H_w, then the two columns bracketing x are blended linearly. Returns (len(s), len(eta))."""
    g = sol.grid
    s = jnp.atleast_1d(jnp.asarray(s, float))
    eta = jnp.asarray(eta, float)
    e = _eta(g, model)
    cols = jax.vmap(lambda ec, cc: jnp.interp(eta, ec, cc))(e, sol.concentration)
    sc = g.xc[:, 0] / (2.0 * model.geometry.half_chord)
    return jax.vmap(lambda col: jnp.interp(s, sc, col), in_axes=1, out_axes=1)(cols)


def midchord_peak(sol: SegregationSolution, model: DrumModel, s=0.5):
    """(peak C, its y/H_w) of the profile C(y/H_w) at x/2L = ``s``: the peak is the largest value
    of the piecewise-linear profile (at the cell centres of the two bracketing columns); its
    position is refined by a parabola through that node and its neighbours."""
    g = sol.grid
    e = _eta(g, model)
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
        raise ValueError(f"side must be 'passive' or 'active'; got {side!r}")
    return g.xc[:, 0], sol.concentration[:, j]


def steady_outputs(sol: SegregationSolution, model: DrumModel, s=(0.1, 0.3, 0.5, 0.7, 0.9)):
    """Headline outputs of a steady solve (SI): the mid-chord peak and its y/H_w, peak y/H_w at
    ``s``, the interface concentration fed to Eq. 15-17, turnover times and the index."""
    from . import turnover

    flow = model.flow
    c0 = model.material.fines_fraction
    peak, eta_peak = midchord_peak(sol, model)
    xc, ci = interface_concentration(sol, "passive")

    def c_interface(x):
        return jnp.interp(x, xc, ci)

    t_s = turnover.turnover_small(flow, c0, c_interface)
    t_l = turnover.turnover_large(flow, c0, c_interface)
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


# ---------------------------------------------------------------------------------------------
# Transient solve (issue 3, item 4): backward Euler from the well-mixed bed.


class TransientSolution(eqx.Module):
    """Segregation index and fines volume at ``times`` (s), the final field, and diagnostics."""

    times: jax.Array
    revolutions: jax.Array
    index: jax.Array
    fines_volume: jax.Array
    concentration: jax.Array
    grid: BedGrid
    newton_steps: jax.Array
    max_mass_error: jax.Array


@eqx.filter_jit
def _transient(model, c0, dt, n_steps, nx, n_active, n_passive, scheme, rtol, atol, boundary):
    ny = n_active + n_passive
    rhs = make_residual(nx, n_active, n_passive, scheme, constrained=False, boundary=boundary)
    area = build_grid(model, nx, n_active, n_passive).area
    lin = _linear_solvers(nx, ny, scheme, boundary)[1]

    def implicit_euler(c, args):
        c_old, m = args
        return area * (c - c_old) / dt - rhs(c, m)

    def step(c, _):
        sol = optx.root_find(
            implicit_euler,
            optx.Newton(rtol=rtol, atol=atol, linear_solver=lin),
            c,
            args=(c, model),
            adjoint=optx.ImplicitAdjoint(linear_solver=lin),
            max_steps=30,
            throw=False,
        )
        c_new = sol.value
        ok = sol.result == optx.RESULTS.successful
        return c_new, (
            jnp.sum(area * c_new),
            segregation_index(c_new, area, model.material.fines_fraction),
            sol.stats["num_steps"],
            ok,
        )

    c, (vol, idx, steps, ok) = jax.lax.scan(step, c0, None, length=n_steps)
    return c, vol, idx, steps, ok


def solve_transient(
    model: DrumModel,
    t_end: float,
    n_steps: int = 200,
    nx: int = 64,
    n_active: int = 16,
    n_passive: int = 16,
    scheme: str = "hybrid",
    c0=None,
    rtol: float = 1e-10,
    atol: float = 1e-14,
    boundary: str = "zero_flux",
) -> TransientSolution:
    """Integrate ∂C/∂t of Eq. 1 from the well-mixed bed (or ``c0``) to ``t_end`` (s) with
    ``n_steps`` backward-Euler steps, each a Newton root find. Fines are conserved to round-off
    because every cell's net inflow telescopes. Raises :class:`SegregationError` if a step fails.
    """
    _check_choices(scheme, boundary)
    if not (t_end > 0 and n_steps >= 1):
        raise ValueError(f"need t_end > 0 and n_steps >= 1; got t_end={t_end}, n_steps={n_steps}")
    ny = n_active + n_passive
    cf0 = model.material.fines_fraction
    c_init = jnp.full((nx, ny), cf0) if c0 is None else jnp.asarray(c0)
    dt = t_end / n_steps
    c, vol, idx, steps, ok = _transient(
        model, c_init, dt, n_steps, nx, n_active, n_passive, scheme, rtol, atol, boundary
    )
    grid = build_grid(model, nx, n_active, n_passive)
    vol0 = jnp.sum(grid.area * c_init)
    times = dt * jnp.arange(0, n_steps + 1)
    vol = jnp.concatenate([vol0[None], vol])
    idx = jnp.concatenate([segregation_index(c_init, grid.area, cf0)[None], idx])
    err = jnp.max(jnp.abs(vol - vol0)) / vol0
    if not isinstance(c, jax.core.Tracer):
        bad = np.flatnonzero(~np.asarray(ok))
        if bad.size or not bool(jnp.all(jnp.isfinite(c))):
            first = int(bad[0]) if bad.size else -1
            raise SegregationError(
                f"transient segregation solve failed: Newton did not converge at step "
                f"{first + 1} of {n_steps} (t = {(first + 1) * dt:.4g} s, dt = {dt:.4g} s); "
                f"Newton steps per step so far {np.asarray(steps)[: first + 1].tolist()}; "
                f"try more steps"
            )
    revs = times * model.flow.omega / (2.0 * jnp.pi)
    return TransientSolution(times, revs, idx, vol, c, grid, steps, err)


def fit_kinetics(t, index) -> dict:
    """Fit first-order I = I∞(1 - e^(-t/τ)) and zeroth-order I = I∞ min(t/t_s, 1) kinetics to a
    segregation index I(t) by least squares (I∞ linear, τ or t_s by a log-spaced scan refined by
    golden section). Returns both fits with their rms residuals and the better form."""
    t = np.asarray(t, float)
    y = np.asarray(index, float)
    if t.shape != y.shape or t.size < 4:
        raise ValueError("need matching t and index arrays with at least 4 points")
    y = y - y[0]

    def shape_first(tau):
        return 1.0 - np.exp(-t / tau)

    def shape_zeroth(ts):
        return np.minimum(t / ts, 1.0)

    def best(shape):
        def cost(logp):
            f = shape(np.exp(logp))
            amp = float(f @ y / max(f @ f, 1e-300))
            return float(np.sqrt(np.mean((y - amp * f) ** 2))), amp

        span = t[-1] - t[0] if t[-1] > t[0] else 1.0
        grid = np.linspace(np.log(span * 1e-3), np.log(span * 10.0), 200)
        k = int(np.argmin([cost(g)[0] for g in grid]))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        phi = (np.sqrt(5.0) - 1.0) / 2.0
        for _ in range(60):
            c1, c2 = b - phi * (b - a), a + phi * (b - a)
            if cost(c1)[0] < cost(c2)[0]:
                b = c2
            else:
                a = c1
        p = 0.5 * (a + b)
        rms, amp = cost(p)
        return float(np.exp(p)), amp, rms

    tau, a1, r1 = best(shape_first)
    ts, a0, r0 = best(shape_zeroth)
    return {
        "first_order": {"tau_s": tau, "index_inf": a1 + float(index[0]), "rms": r1},
        "zeroth_order": {"t_saturation_s": ts, "index_inf": a0 + float(index[0]), "rms": r0},
        "better": "first_order" if r1 <= r0 else "zeroth_order",
    }
