"""Synthetic PEPT: tracers moved by the model's flow, percolation and diffusion, then "measured".

In the bed frame a tracer obeys the Itô SDE
    dx = u dt,    dy = (v + v_p + ∂D/∂y) dt + sqrt(2 D) dW,    dz = sqrt(2 D_z) dW_z,
whose Fokker-Planck equation is the dilute (C -> 0) form of Eq. 1: the ∂D/∂y drift makes the
density flux v_p P - D ∂P/∂y, as in Eq. 1, not the Itô artefact -∂(D P)/∂y. Advection is
midpoint (RK2); noise is Euler-Maruyama; tracers reflect at the surface and the wall, and
non-advective steps reflect at the interface y = δ, which Eq. 1's zero-flux face makes a
barrier to percolation and diffusion (D drops to zero there, a jump Itô's ∂D/∂y cannot see). Then
PEPT effects are added: Gaussian location noise, a sampling interval, and drop-out gaps.
"""

from __future__ import annotations

from collections import Counter

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import bed_to_lab
from ..model import DrumModel
from .frame import plane_indices
from .trajectories import Trajectories

__all__ = [
    "simulate_bed",
    "to_lab",
    "add_pept_effects",
    "uniform_bed_points",
    "synthetic_profiles",
]


def uniform_bed_points(model: DrumModel, n, seed=0):
    """``n`` bed-frame points (x, y) uniform over the bed cross-section (m)."""
    rng = np.random.default_rng(seed)
    g = model.geometry
    R, L, h = float(g.radius), float(g.half_chord), float(g.h)
    out = []
    while sum(len(o) for o in out) < n:
        X = rng.uniform(-L, L, 4 * n)
        Y = rng.uniform(0.0, R - h, 4 * n)
        keep = (X**2 + (Y + h) ** 2) < R**2
        out.append(np.stack([X[keep] + L, Y[keep]], 1))
    return np.concatenate(out)[:n]


def simulate_bed(
    model: DrumModel,
    x0,
    y0,
    duration,
    dt,
    *,
    seed=0,
    percolate=True,
    diffuse=True,
    axial_diffusivity=None,
    save_every=1,
):
    """Bed-frame paths (t (n_t,), x, y, z (n_t, n_tracers)) of tracers started at (x0, y0).

    ``percolate`` adds the Savage-Lun drift (small tracers); ``diffuse`` the shear diffusion.
    The axial walk uses ``axial_diffusivity``: None for the local D_y, or a number (m²/s).
    """
    n_steps = int(round(duration / dt))
    n_save = n_steps // save_every
    x0 = jnp.asarray(x0, float)
    y0 = jnp.asarray(y0, float)
    dz = jnp.asarray(0.0 if axial_diffusivity is None else axial_diffusivity, float)
    xs, ys, zs = _paths(
        model,
        x0,
        y0,
        jax.random.PRNGKey(seed),
        jnp.asarray(dt, float),
        dz,
        how=(n_save, save_every, bool(percolate), bool(diffuse), axial_diffusivity is None),
    )
    t = dt * save_every * np.arange(1, n_save + 1)
    return t, np.asarray(xs).T, np.asarray(ys).T, np.asarray(zs).T


#: Traces of the compiled simulation, by name (a test counts them).
TRACES: Counter = Counter()


@eqx.filter_jit
def _paths(model, x0, y0, key, dt, axial_diffusivity, *, how):
    # The model, the starts and the step are arguments, so that every simulation of one
    # structure and size shares one compiled program (a process simulating many drums would
    # otherwise compile, and keep, one per call).
    TRACES["simulate_bed"] += 1
    n_save, save_every, percolate, diffuse, local_axial = how
    flow, geo = model.flow, model.geometry
    L = geo.half_chord

    def D(x, y):
        return model.diffusivity(x, y) if diffuse else jnp.zeros_like(y)

    def drift(x, y):
        u, v = flow.velocity(x, y)
        vp = model.percolation_velocity(x, y) if percolate else 0.0
        dDdy = jax.grad(lambda yy: D(x, yy))(y) if diffuse else 0.0
        return u, v, vp + dDdy

    def reflect(x, y):
        x = jnp.clip(x, 1e-9, 2.0 * L - 1e-9)
        y = jnp.abs(y)
        Hw = geo.bed_depth(x)
        y = jnp.where(y > Hw, 2.0 * Hw - y, y)
        return x, jnp.clip(y, 0.0, Hw)

    def one_step(state, key):
        x, y, z = state
        k1, k2 = jax.random.split(key)
        ux, uy, wy = drift(x, y)
        xm, ym = reflect(x + 0.5 * dt * ux, y + 0.5 * dt * (uy + wy))
        ux, uy, wy = drift(xm, ym)
        d = D(x, y)
        x_new, y_adv = reflect(x + dt * ux, y + dt * uy)
        y_new = y_adv + dt * wy + jnp.sqrt(2.0 * d * dt) * jax.random.normal(k1)
        # Percolation and diffusion act only inside the active layer, and Eq. 1 carries no
        # such flux across y = δ: a non-advective step that would cross it is reflected.
        dl = flow.delta(x_new)
        y_new = jnp.where((y_adv < dl) & (y_new > dl), 2.0 * dl - y_new, y_new)
        x_new, y_new = reflect(x_new, y_new)
        dz_coef = d if local_axial else axial_diffusivity
        z_new = z + jnp.sqrt(2.0 * dz_coef * dt) * jax.random.normal(k2)
        return (x_new, y_new, z_new), None

    def block(state, key):
        keys = jax.random.split(key, save_every)
        state, _ = jax.lax.scan(one_step, state, keys)
        return state, state

    def single(x, y, k):
        _, path = jax.lax.scan(block, (x, y, jnp.zeros_like(x)), jax.random.split(k, n_save))
        return path

    keys = jax.random.split(key, x0.shape[0])
    return jax.vmap(single)(x0, y0, keys)


def to_lab(
    model: DrumModel,
    t,
    x,
    y,
    z,
    *,
    sense=1,
    centre=(0.0, 0.0),
    axis="y",
    vertical="z",
    diameter=np.nan,
    first_id=1,
) -> Trajectories:
    """Lab-frame :class:`Trajectories` of bed-frame paths (n_t, n_tracers) from
    :func:`simulate_bed`, for a drum with the model's repose angle."""
    X, Z = bed_to_lab(x, y, model.geometry, model.repose_angle, centre, sense)
    X, Z = np.asarray(X), np.asarray(Z)
    axial, ix, iz = plane_indices(axis, vertical)
    n_t, n = x.shape
    pos = np.zeros((n_t * n, 3))
    order = lambda a: np.asarray(a).T.ravel()  # noqa: E731 (tracer-major)
    pos[:, ix], pos[:, iz], pos[:, axial] = order(X), order(Z), order(z)
    tt = np.tile(t, n)
    ids = np.repeat(np.arange(first_id, first_id + n), n_t)
    return Trajectories(tt, pos, ids, np.full(tt.size, diameter), np.full(tt.size, np.nan))


def add_pept_effects(
    tr: Trajectories, noise=0.0, every=1, dropout_rate=0.0, dropout_mean=0.05, seed=0
) -> Trajectories:
    """Subsample every ``every``-th location, drop gaps (Poisson-started at ``dropout_rate``
    per second, exponentially long with mean ``dropout_mean`` s), add isotropic Gaussian
    location noise of standard deviation ``noise`` (m) and record it as the error."""
    rng = np.random.default_rng(seed)
    keep = np.zeros(len(tr), bool)
    for tid in tr.tracer_ids:
        rows = np.flatnonzero(tr.tracer == tid)[::every]
        ok = np.ones(rows.size, bool)
        if dropout_rate > 0:
            t = tr.t[rows]
            n_gaps = rng.poisson(dropout_rate * (t[-1] - t[0]))
            for start in rng.uniform(t[0], t[-1], n_gaps):
                ok &= ~((t >= start) & (t < start + rng.exponential(dropout_mean)))
        keep[rows[ok]] = True
    out = tr.select(keep)
    pos = out.pos + rng.normal(0.0, noise, out.pos.shape) if noise > 0 else out.pos
    return Trajectories(out.t, pos, out.tracer, out.diameter, np.full(len(out), noise), out.sources)


def synthetic_profiles(
    model: DrumModel,
    *,
    seed=0,
    positions=(0.1, 0.3, 0.5, 0.7, 0.9),
    n_depth=15,
    rel_noise=0.05,
    abs_noise=0.003,
    concentration_options=None,
    concentration_noise=0.02,
    delta_threshold=0.1,
):
    """Profile tables in the `drumjax analyse` schema (dicts of arrays, SI), computed from
    ``model`` and perturbed with Gaussian noise of the stated σ (which the tables carry):
    velocity profiles u(x, y) at ``positions`` (x/2L) over 0.05-1.5 δ, surface velocities at 19
    points, δ(x) at ``positions`` as the analysis reads it (the deepest departure of u from
    rigid rotation by more than ``delta_threshold``), and, with ``concentration_options``
    (segregation solver options, or a dict of changes to the default), the fines concentration
    C(x/2L, y/H_w) of the steady solve of Eq. 1."""
    rng = np.random.default_rng(seed)
    flow = model.flow
    pos = np.asarray(positions, float)
    noise = (rel_noise, abs_noise)
    # One generator, drawn in this order, so that a seed gives the same tables.
    out = {
        "velocity": _velocity_table(flow, pos, n_depth, noise, rng),
        "surface": _surface_table(flow, noise, rng),
        "delta": _delta_table(flow, pos, delta_threshold, rel_noise, rng),
    }
    if concentration_options is not None:
        out["concentration"] = _concentration_table(
            model, pos, concentration_options, concentration_noise, rng
        )
    return out


def _velocity_table(flow, pos, n_depth, noise, rng) -> dict:
    """u(x, y) at x/2L = ``pos`` over 0.05-1.5 δ with σ = rel |u| + abs (``noise``)."""
    L = float(flow.geometry.half_chord)
    xs = np.repeat(2 * L * pos, n_depth)
    d = np.asarray(flow.delta(jnp.asarray(xs)))
    ys = np.tile(np.linspace(0.05, 1.5, n_depth), pos.size) * d
    u = np.asarray(flow.u(jnp.asarray(xs), jnp.asarray(ys)))
    su = noise[0] * np.abs(u) + noise[1]
    return {
        "x_over_2L": xs / (2 * L),
        "x_m": xs,
        "y_m": ys,
        "species": np.array(["all"] * xs.size),
        "u_m_s": u + rng.normal(0.0, su),
        "u_err_m_s": su,
    }


def _surface_table(flow, noise, rng) -> dict:
    """u_s at 19 points along the chord with σ = rel u_s + abs (``noise``)."""
    L = float(flow.geometry.half_chord)
    xu = 2 * L * np.linspace(0.05, 0.95, 19)
    us = np.asarray(flow.surface_velocity_at(jnp.asarray(xu)))
    sus = noise[0] * us + noise[1]
    return {
        "x_over_2L": xu / (2 * L),
        "x_m": xu,
        "us_m_s": us + rng.normal(0.0, sus),
        "us_err_m_s": sus,
    }


def _delta_table(flow, pos, threshold, rel_noise, rng) -> dict:
    """δ at x/2L = ``pos`` as the analysis reads it (departure by ``threshold``), σ = rel δ."""
    xd = 2 * float(flow.geometry.half_chord) * pos
    dd = np.asarray(flow.departure_depth(jnp.asarray(xd), threshold))
    sd = rel_noise * dd
    return {
        "x_over_2L": pos,
        "x_m": xd,
        "delta_m": dd + rng.normal(0.0, sd),
        "delta_err_m": sd,
        "delta_threshold": np.full(pos.size, float(threshold)),
    }


def _concentration_table(model, pos, options, noise, rng) -> dict:
    """The steady solve's C(x/2L, y/H_w) at ``pos`` and 10 depths, with σ = ``noise``."""
    from ..segregation import as_options, column_profiles, solve_steady

    sol = solve_steady(model, as_options(options))
    eta = np.linspace(0.05, 0.95, 10)
    c = np.asarray(column_profiles(sol, model, jnp.asarray(pos), jnp.asarray(eta)))
    S, E = np.meshgrid(pos, eta, indexing="ij")
    sc = np.full(S.size, noise)
    return {
        "x_over_2L": S.ravel(),
        "y_over_Hw": E.ravel(),
        "concentration": c.ravel() + rng.normal(0.0, sc),
        "concentration_err": sc,
    }
