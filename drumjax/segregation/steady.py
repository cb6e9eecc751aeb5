"""The steady state of Eq. 1 as a root: Newton (optimistix) with the implicit adjoint, a
structured lineax solver, and continuation in k_p inside the compiled solve."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..errors import ComputationError, InputError
from ..linsolve import BorderedBlockBanded
from ..model import DrumModel
from .grid import BedGrid, build_grid
from .options import DEFAULT_OPTIONS, SegregationOptions
from .residual import closure_fields, residual

__all__ = [
    "SegregationError",
    "SegregationSolution",
    "solve_steady",
    "lower_steady",
    "check_solution",
    "residual_history",
    "linear_solvers",
]


class SegregationError(ComputationError):
    """The steady solve did not converge; the message carries the diagnostics."""


class SegregationSolution(eqx.Module):
    """Steady concentration of fines C (nx, ny) on ``grid``, with solver diagnostics."""

    concentration: jax.Array
    grid: BedGrid
    steps: jax.Array
    result: optx.RESULTS
    residual_norm: jax.Array
    mass_error: jax.Array
    options: SegregationOptions = eqx.field(static=True, default=DEFAULT_OPTIONS)


def linear_solvers(options: SegregationOptions):
    """(Newton's, the adjoint's) linear solvers for the Jacobian of ``options``' residual."""
    p = options.scheme.halfwidth
    # The banded factor is exact for the stencil; Eq. 9's uniform return of lost fines adds a
    # rank-one term outside the band, so there the factor preconditions GMRES instead.
    kw = dict(px=p, py=p, krylov=options.boundary.returns_lost_fines, cross=True)
    # The implicit tangent is also taken where the solve failed (a non-finite iterate, or a
    # singular Jacobian where a closure vanishes over a whole row): a zero tangent there, as
    # the solution's result already says it failed, instead of an error inside a fit.
    return (
        BorderedBlockBanded(options.shape, rtol=1e-10, **kw),
        BorderedBlockBanded(options.shape, rtol=1e-12, zero_on_breakdown=True, **kw),
    )


def _grid(model, options: SegregationOptions):
    return build_grid(model, options.nx, options.n_active, options.n_passive, options.stretching)


def _newton(model, c0, options: SegregationOptions, max_steps: int, grid=None, closures=None):
    newton_lin, adjoint_lin = linear_solvers(options)

    def fn(c, args):
        m, g, cl = args
        return residual(c, m, options, True, g, cl)

    grid = _grid(model, options) if grid is None else grid
    closures = closure_fields(model, grid) if closures is None else closures

    sol = optx.root_find(
        fn,
        optx.Newton(rtol=options.rtol, atol=options.atol, linear_solver=newton_lin),
        c0,
        # The grid (δ(x), ℓ) and the closures depend on the model but not on C: as arguments
        # they are evaluated once per solve, not in every residual and probe, and the implicit
        # adjoint still differentiates through them.
        args=(model, grid, closures),
        adjoint=optx.ImplicitAdjoint(linear_solver=adjoint_lin),
        max_steps=max_steps,
        throw=False,
    )
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


def _continued(model, options: SegregationOptions):
    """Solve at k_p × each fraction of ``options.continuation`` and then at k_p, each stage
    from the last, starting from the well-mixed bed; stops at the first failed stage."""
    frozen = jax.lax.stop_gradient(model)
    fracs = jnp.asarray(tuple(options.continuation) + (1.0,))
    c0 = _well_mixed(frozen, options)

    def cond(s):
        k, _, ok, _ = s
        return ok & (k < fracs.shape[0])

    def body(s):
        k, c, _, steps = s
        staged = eqx.tree_at(
            lambda m: m.percolation.prefactor, frozen, frozen.percolation.prefactor * fracs[k]
        )
        c, ok, n = _newton(staged, c, options, options.max_steps)
        return k + 1, c, ok, steps + n

    k, c, ok, steps = jax.lax.while_loop(cond, body, (0, c0, jnp.asarray(True), 0))
    return c, ok & (k == fracs.shape[0]), steps


@eqx.filter_jit
def _solve(model, y0, options: SegregationOptions):
    """Newton from ``y0``; if it fails, continuation in k_p, then a last Newton solve from the
    continued field that carries the implicit gradient. One algorithm, eager or traced."""
    grid = _grid(model, options)
    cl = closure_fields(model, grid)
    c, ok, steps = _newton(model, jax.lax.stop_gradient(y0), options, options.max_steps, grid, cl)

    def fallback(_):
        cc, ok_c, n = _continued(model, options)
        c2, ok2, n2 = _newton(
            model, jax.lax.stop_gradient(cc), options, options.max_steps, grid, cl
        )
        return c2, ok_c & ok2, steps + n + n2

    if options.continuation:
        c, ok, steps = jax.lax.cond(ok, lambda _: (c, ok, steps), fallback, None)
    r = residual(
        jax.lax.stop_gradient(c),
        jax.lax.stop_gradient(model),
        options,
        True,
        jax.lax.stop_gradient(grid),
        jax.lax.stop_gradient(cl),
    )
    total = model.material.fines_fraction * jnp.sum(grid.area)
    mass_err = (jnp.sum(grid.area * c) - total) / total
    result = optx.RESULTS.where(ok, optx.RESULTS.successful, optx.RESULTS.nonlinear_divergence)
    return SegregationSolution(c, grid, steps, result, jnp.max(jnp.abs(r)), mass_err, options)


def _well_mixed(model, options: SegregationOptions):
    """The default start of the steady solve: C = C_f0 in every cell."""
    return jnp.full(options.shape, model.material.fines_fraction)


def solve_steady(
    model: DrumModel,
    options: SegregationOptions | None = None,
    *,
    y0=None,
    throw: bool = True,
    **changes,
) -> SegregationSolution:
    """Steady C(x, y) of Eq. 1 by Newton's method; gradients by the implicit function theorem.

    ``options`` (default :data:`DEFAULT_OPTIONS`) sets the grid, scheme, boundary and
    tolerances; keyword ``changes`` (``nx=32``, ``scheme="kappa"``) are applied to it. Newton
    starts from ``y0`` (default: the well-mixed bed); if it fails, the compiled solve continues
    in the percolation prefactor. With ``throw``, a failed solve raises
    :class:`SegregationError` with its residual history (or, under ``jit``, an equinox runtime
    error); without, check ``result``.
    """
    opts = (options or DEFAULT_OPTIONS).replace(**changes)
    c0 = _well_mixed(model, opts) if y0 is None else jnp.asarray(y0)
    if c0.shape != opts.shape:
        raise InputError(f"y0 has shape {c0.shape}; the grid needs {opts.shape}")
    out = _solve(model, c0, opts)
    if not throw:
        return out
    try:
        ok = bool(out.result == optx.RESULTS.successful) and bool(
            jnp.all(jnp.isfinite(out.concentration))
        )
    except jax.errors.ConcretizationTypeError:
        # Traced: the check goes into the compiled program instead.
        bad = (out.result != optx.RESULTS.successful) | ~jnp.all(jnp.isfinite(out.concentration))
        c = eqx.error_if(out.concentration, bad, "steady segregation solve did not converge")
        return eqx.tree_at(lambda s: s.concentration, out, c)
    if not ok:
        hist = residual_history(jax.lax.stop_gradient(model), c0, opts)
        raise SegregationError(
            f"steady segregation solve on {opts.label} failed (also after continuation in k_p "
            f"over {list(opts.continuation)}): Newton steps {int(out.steps)}, final max "
            f"|residual| {float(out.residual_norm):.3e}; residual history (max |R| per Newton "
            f"step from the start) {_fmt_hist(hist)}"
        )
    return out


def lower_steady(model: DrumModel, options: SegregationOptions | None = None):
    """The compiled program of :func:`solve_steady` (default start) for this model structure and
    these options, traced and lowered but not compiled: its ``.compile()`` ahead of the first
    call (for example on another thread) saves that call the compilation."""
    opts = options or DEFAULT_OPTIONS
    return _solve.lower(model, _well_mixed(model, opts), opts)


@eqx.filter_jit
def _one_step(model, c, options):
    c, _, _ = _newton(model, c, options, 1)
    return c, _residual_norm(model, c, options)


@eqx.filter_jit
def _residual_norm(model, c, options):
    return jnp.max(jnp.abs(residual(c, model, options)))


def residual_history(model, c0, options: SegregationOptions | None = None, n_steps: int = 12):
    """max |residual| after each of ``n_steps`` single Newton steps from ``c0`` (diagnostics)."""
    opts = options or DEFAULT_OPTIONS
    c = jnp.asarray(c0)
    hist = [float(_residual_norm(model, c, opts))]
    for _ in range(n_steps):
        c, rnorm = _one_step(model, c, opts)
        hist.append(float(rnorm))
        if not np.isfinite(hist[-1]):
            break
    return hist


def _fmt_hist(hist):
    return "[" + ", ".join(f"{h:.2e}" for h in hist) + "]"


def check_solution(sol: SegregationSolution) -> None:
    """Raise :class:`SegregationError` if the solve failed or C is not finite (eager)."""
    c = sol.concentration
    ok = bool(sol.result == optx.RESULTS.successful)
    finite = bool(jnp.all(jnp.isfinite(c)))
    if not (ok and finite):
        lo, hi = float(jnp.nanmin(c)), float(jnp.nanmax(c))
        raise SegregationError(
            f"steady segregation solve failed: {optx.RESULTS[sol.result]!s}; Newton steps "
            f"{int(sol.steps)}, final max |residual| {float(sol.residual_norm):.3e}, "
            f"C range [{lo:.4g}, {hi:.4g}], mass error {float(sol.mass_error):.3e}"
        )
