"""Transient Eq. 1 from the well-mixed bed: backward Euler, each step a Newton root find."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..errors import InputError
from ..model import DrumModel
from .grid import BedGrid, build_grid
from .options import DEFAULT_OPTIONS, SegregationOptions
from .outputs import segregation_index
from .residual import residual
from .steady import SegregationError, linear_solvers

__all__ = ["TransientSolution", "solve_transient"]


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
def _transient(model, c0, dt, n_steps, options: SegregationOptions):
    o = options
    grid = build_grid(model, o.nx, o.n_active, o.n_passive, o.stretching)
    area = grid.area
    lin = linear_solvers(options)[1]

    def implicit_euler(c, args):
        c_old, m, g = args
        return g.area * (c - c_old) / dt - residual(c, m, o, False, g)

    def step(c, _):
        sol = optx.root_find(
            implicit_euler,
            optx.Newton(rtol=o.rtol, atol=o.atol * 1e-2, linear_solver=lin),
            c,
            args=(c, model, grid),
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
    options: SegregationOptions | None = None,
    *,
    c0=None,
    **changes,
) -> TransientSolution:
    """Integrate ∂C/∂t of Eq. 1 from the well-mixed bed (or ``c0``) to ``t_end`` (s) with
    ``n_steps`` backward-Euler steps. Fines are conserved to round-off because every cell's net
    inflow telescopes. Raises :class:`SegregationError` if a step fails."""
    opts = (options or DEFAULT_OPTIONS).replace(**changes)
    if not (t_end > 0 and n_steps >= 1):
        raise InputError(f"need t_end > 0 and n_steps >= 1; got t_end={t_end}, n_steps={n_steps}")
    cf0 = model.material.fines_fraction
    c_init = jnp.full(opts.shape, cf0) if c0 is None else jnp.asarray(c0)
    dt = t_end / n_steps
    c, vol, idx, steps, ok = _transient(model, c_init, dt, n_steps, opts)
    grid = build_grid(model, opts.nx, opts.n_active, opts.n_passive, opts.stretching)
    vol0 = jnp.sum(grid.area * c_init)
    times = dt * jnp.arange(0, n_steps + 1)
    vol = jnp.concatenate([vol0[None], vol])
    idx = jnp.concatenate([segregation_index(c_init, grid.area, cf0)[None], idx])
    err = jnp.max(jnp.abs(vol - vol0)) / vol0
    try:
        bad = np.flatnonzero(~np.asarray(ok))
        finite = bool(jnp.all(jnp.isfinite(c)))
    except jax.errors.TracerArrayConversionError:
        bad, finite = np.zeros(0, int), True
    if bad.size or not finite:
        first = int(bad[0]) if bad.size else -1
        raise SegregationError(
            f"transient segregation solve failed: Newton did not converge at step "
            f"{first + 1} of {n_steps} (t = {(first + 1) * dt:.4g} s, dt = {dt:.4g} s); "
            f"Newton steps per step so far {np.asarray(steps)[: first + 1].tolist()}; "
            f"try more steps"
        )
    revs = times * model.flow.omega / (2.0 * jnp.pi)
    return TransientSolution(times, revs, idx, vol, c, grid, steps, err)
