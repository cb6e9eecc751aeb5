"""Steady segregation solve (partial implementation of issue 3): conservation, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import drumjax as dj
from drumjax.segregation import SegregationError, fitted_flux, make_residual, solve_steady

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
GRID = dict(nx=32, n_active=8, n_passive=8)


@pytest.fixture(scope="module")
def model():
    m, _ = dj.load_model(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    return m


def test_advective_fluxes_are_divergence_free(model):
    """With no percolation/diffusion a uniform field is an exact steady state."""
    res = make_residual(16, 4, 4)
    m = eqx.tree_at(lambda m: m.percolation.prefactor, model, jnp.asarray(0.0))
    r = res(jnp.full((16, 8), 0.2), m)
    assert float(jnp.max(jnp.abs(r))) < 1e-16


@pytest.mark.parametrize("scheme", ["kappa", "upwind"])
def test_steady_mass_and_segregation(model, scheme):
    sol = solve_steady(model, scheme=scheme, **GRID)
    c = np.asarray(sol.concentration)
    assert abs(float(sol.mass_error)) < 1e-10
    assert float(sol.residual_norm) < 1e-12
    # Fines collect in the core: the mid-chord column peaks well above C_f0.
    assert c.max() > 0.25
    assert c.min() > -0.01 and c.max() < 1.0


def test_higher_order_scheme_is_less_diffusive(model):
    up = np.asarray(solve_steady(model, scheme="upwind", **GRID).concentration)
    ka = np.asarray(solve_steady(model, scheme="kappa", **GRID).concentration)
    assert ka.max() - ka.min() > 1.3 * (up.max() - up.min())


def test_nonconvergence_raises(model):
    with pytest.raises(SegregationError, match="Newton steps"):
        solve_steady(model, max_steps=1, continuation=(), **GRID)


def test_steady_state_independent_of_speed(model):
    """Every term of Eq. 1 scales with ω for these closures, so C does not depend on rpm."""
    a = solve_steady(model, **GRID).concentration
    m = eqx.tree_at(lambda m: m.flow.omega, model, model.flow.omega * 3.0)
    b = solve_steady(m, **GRID).concentration
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-10)


def test_implicit_gradient_matches_fd(model):
    def loss(p):
        kp, kd, lam, fill = p
        flow = dj.make_flow(dj.DrumGeometry(0.12, fill), model.flow.omega, lam)
        m = eqx.tree_at(
            lambda m: (m.percolation.prefactor, m.diffusion.prefactor, m.flow),
            model,
            (kp, kd, flow),
        )
        c = solve_steady(m, **GRID).concentration
        return jnp.sum(c**2 * m.geometry.bed_area)

    p = jnp.array([1.0, 1.0, 0.8, 0.26])
    g = np.asarray(jax.grad(loss)(p))
    for i, eps in enumerate([1e-4, 1e-4, 1e-5, 1e-5]):
        e = jnp.zeros(4).at[i].set(eps)
        fd = (float(loss(p + e)) - float(loss(p - e))) / (2 * eps)
        assert g[i] == pytest.approx(fd, rel=1e-5)


def test_fitted_flux_exact_on_logistic_and_consistent():
    """Zero flux on the 1-D logistic v C(1-C) = D dC/dy; the continuum flux for small Pe."""
    v, D = 2e-3, 1e-6
    y = jnp.linspace(0.0, 0.01, 41)
    c = 1.0 / (1.0 + jnp.exp(-(v / D) * (y - 0.005)))
    dy = y[1] - y[0]
    f = fitted_flux(c[:-1], c[1:], D, dy, v * dy / D)
    assert float(jnp.max(jnp.abs(f))) < 1e-15
    # Small cells: F -> v C(1 - C) - D dC/dy on an arbitrary smooth profile.
    h = 1e-7
    cu, cl = 0.3, 0.3 + 0.05 * h / 1e-3
    f = float(fitted_flux(cu, cl, D, h, v * h / D))
    cm = 0.5 * (cu + cl)
    assert f == pytest.approx(v * cm * (1 - cm) - D * (cl - cu) / h, rel=1e-5)
