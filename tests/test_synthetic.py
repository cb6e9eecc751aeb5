"""Synthetic PEPT: kinematics of the model flow, PEPT effects, and the dilute Eulerian limit."""

from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_model

from drumjax.pept import synthetic as synth

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model():
    return paper_model()


def test_passive_tracers_turn_rigidly(model):
    """Deep in the passive region a tracer keeps its radius and turns at ω."""
    L, h = float(model.geometry.half_chord), float(model.geometry.h)
    x0 = np.full(4, L)
    y0 = np.array([0.060, 0.065, 0.068, 0.070])
    t, x, y, _ = synth.simulate_bed(model, x0, y0, 0.4, 1e-3, percolate=False)
    r = np.hypot(x - L, y + h)
    np.testing.assert_allclose(r, np.broadcast_to(r[0], r.shape), rtol=1e-6)
    ang = np.unwrap(np.arctan2(y + h, x - L), axis=0)
    rate = np.polyfit(t, ang[:, 0], 1)[0]
    assert abs(rate) == pytest.approx(float(model.flow.omega), rel=1e-4)


def test_active_layer_tracers_move_downhill(model):
    L = float(model.geometry.half_chord)
    t, x, y, _ = synth.simulate_bed(
        model, np.array([0.5 * L]), np.array([1e-3]), 0.2, 1e-3, percolate=False, diffuse=False
    )
    u_s = float(model.flow.surface_velocity_at(0.5 * L))
    assert (x[-1, 0] - x[0, 0]) / (t[-1] - t[0]) == pytest.approx(u_s, rel=0.05)


def test_simulations_of_other_drums_share_one_compiled_program(model):
    import equinox as eqx

    p = synth.uniform_bed_points(model, 4)
    synth.simulate_bed(model, p[:, 0], p[:, 1], 0.05, 1e-3, percolate=False)
    before = synth.TRACES["simulate_bed"]
    faster = eqx.tree_at(lambda m: m.flow.omega, model, 2.0 * model.flow.omega)
    t, x, _, _ = synth.simulate_bed(faster, p[:, 0], p[:, 1], 0.05, 1e-3, percolate=False, seed=3)
    assert synth.TRACES["simulate_bed"] == before
    assert x.shape == (50, 4) and np.all(np.isfinite(x))
    # Another structure (percolation on) is its own program.
    synth.simulate_bed(model, p[:, 0], p[:, 1], 0.05, 1e-3)
    assert synth.TRACES["simulate_bed"] == before + 1


def test_pept_effects(model):
    p = synth.uniform_bed_points(model, 5)
    t, x, y, z = synth.simulate_bed(model, p[:, 0], p[:, 1], 2.0, 1e-3, save_every=1)
    tr = synth.to_lab(model, t, x, y, z)
    noisy = synth.add_pept_effects(tr, noise=1e-3, every=2, dropout_rate=2.0, seed=1)
    assert len(noisy) < len(tr) // 2
    assert np.all(noisy.error == 1e-3)
    clean = synth.add_pept_effects(tr, every=2)
    assert len(clean) == len(tr) // 2


@pytest.mark.slow
def test_dilute_tracers_keep_the_eulerian_steady_state(model):
    """Tracers started from the steady Eulerian C (C_f0 = 0.01) keep that distribution."""
    from drumjax.segregation import solve_steady

    m = eqx.tree_at(lambda m: m.material.fines_fraction, model, jnp.asarray(0.01))
    sol = solve_steady(m, nx=128, n_active=32, n_passive=32)
    c, area = np.asarray(sol.concentration), np.asarray(sol.grid.area)
    rng = np.random.default_rng(0)
    n = 2000
    prob = np.clip(c * area, 0, None).ravel()
    i, j = np.unravel_index(rng.choice(prob.size, n, p=prob / prob.sum()), c.shape)
    xv, yv = np.asarray(sol.grid.xv), np.asarray(sol.grid.yv)
    a, b = rng.random(n), rng.random(n)
    x0 = xv[i] + a * (xv[i + 1] - xv[i])
    lo = yv[i, j] + a * (yv[i + 1, j] - yv[i, j])
    hi = yv[i, j + 1] + a * (yv[i + 1, j + 1] - yv[i, j + 1])
    t, x, y, _ = synth.simulate_bed(m, x0, lo + b * (hi - lo), 12.0, 1e-3, save_every=10)
    L = float(m.geometry.half_chord)

    def mid_profile(xx, yy, w=None):
        eta = yy / np.asarray(m.geometry.bed_depth(np.clip(xx, 1e-9, 2 * L - 1e-9)))
        band = np.abs(xx / (2 * L) - 0.5) < 0.1
        hh, _ = np.histogram(
            eta[band], np.linspace(0, 1, 11), weights=None if w is None else w[band]
        )
        return hh / hh.sum()

    late = t > 4.0
    tracers = mid_profile(x[late].ravel(), y[late].ravel())
    euler = mid_profile(
        np.asarray(sol.grid.xc).ravel(), np.asarray(sol.grid.yc).ravel(), (c * area).ravel()
    )
    # Measured 0.13 (the Eulerian 128 x 64 field is itself not grid-converged).
    assert np.abs(tracers - euler).sum() < 0.2
