import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drumjax import DrumGeometry, make_flow, rpm_to_omega
from drumjax import turnover as tv
from drumjax.profiles import PaperSurfaceVelocity


@pytest.fixture(params=["low", "us", "low_creep", "us_creep"])
def flow(request, paper_geometry, paper_omega):
    us = None if request.param.startswith("low") else PaperSurfaceVelocity(0.2)
    creep = (0.15, 0.2) if request.param.endswith("creep") else None
    return make_flow(paper_geometry, paper_omega, 0.8, us, creep=creep)


def test_active_layer_influx_closed_form(flow):
    g = flow.geometry
    L, h, dm = g.half_chord, g.h, flow.delta(g.half_chord)
    if flow.creep is None:
        ref = flow.omega * (L**2 - 2 * h * dm - dm**2) / 2
    else:
        # The creep returns part of the flux, so less crosses the interface than a rigid bed's.
        rigid = flow.omega * (L**2 - 2 * h * dm - dm**2) / 2
        ref = flow.active_flux(L)
        assert float(ref) < float(rigid)
    assert float(tv.active_layer_influx(flow)) == pytest.approx(float(ref), rel=1e-10)
    # It is also the down-slope active-layer flux at mid-chord, ψ(L, δ_m).
    assert float(flow.active_flux(L)) == pytest.approx(float(ref), rel=1e-12)


def test_uniform_interface_gives_mono_turnover(flow):
    t0 = float(tv.turnover_mono(flow))
    assert float(tv.turnover_small(flow, 0.2, 0.2)) == pytest.approx(t0, rel=1e-10)
    assert float(tv.turnover_large(flow, 0.2, 0.2)) == pytest.approx(t0, rel=1e-10)


def test_harmonic_identity_for_any_interface_profile(flow):
    """Fines plus large fluxes make the whole influx: C_f0/t_S + (1-C_f0)/t_L = 1/t_mono."""
    L = flow.geometry.half_chord
    c = lambda x: 0.1 + 0.3 * jnp.sin(jnp.pi * x / (2 * L)) ** 2  # noqa: E731
    ts, tl = tv.turnover_small(flow, 0.2, c), tv.turnover_large(flow, 0.2, c)
    lhs = 0.2 / float(ts) + 0.8 / float(tl)
    assert lhs == pytest.approx(1.0 / float(tv.turnover_mono(flow)), rel=1e-10)


def test_midchord_fluxes_against_quadrature(flow):
    L = flow.geometry.half_chord
    cm = 0.7
    am = float(flow.alpha(L))
    x, w = np.polynomial.legendre.leggauss(30)
    y = 0.5 * am * (x + 1)
    u = np.asarray(flow.u(jnp.full_like(jnp.asarray(y), L), jnp.asarray(y)))
    c = cm * y / am
    ms_ref = np.sum(0.5 * am * w * c * u)
    ml_ref = np.sum(0.5 * am * w * (1 - c) * u)
    ms, ml = tv.midchord_fluxes(flow, cm)
    assert float(ms) == pytest.approx(ms_ref, rel=1e-12)
    assert float(ml) == pytest.approx(ml_ref, rel=1e-12)
    # Eq. 22 is the ratio those fluxes give through Eq. 17/17a.
    ratio = 0.2 * float(ml) / (0.8 * float(ms))
    assert float(tv.turnover_ratio_eq22(flow, 0.2, cm)) == pytest.approx(ratio, rel=1e-12)


def test_eq22a_inverse():
    for r in [0.7, 0.869, 1.0]:
        cm = float(tv.peak_concentration_for_ratio(0.2, r))
        assert float(tv.turnover_ratio_eq22a(0.2, cm)) == pytest.approx(r, rel=1e-14)
    assert float(tv.peak_concentration_for_ratio(0.2, 2.65 / 3.05)) == pytest.approx(
        0.670, abs=1e-3
    )


def test_turnover_scales_inversely_with_speed_and_grad(paper_geometry):
    def t(rpm):
        return tv.turnover_mono(make_flow(paper_geometry, rpm_to_omega(rpm), 0.8))

    # Eq. 10a does not depend on ω, so t_br ω is constant for the low-speed profile.
    assert float(t(2.04)) * 2.04 == pytest.approx(float(t(9.6)) * 9.6, rel=1e-12)
    g = float(jax.jit(jax.grad(t))(9.6))
    fd = (float(t(9.6 + 1e-5)) - float(t(9.6 - 1e-5))) / 2e-5
    assert g == pytest.approx(fd, rel=1e-7)
    # With respect to fill too, through the implicit central angle.
    f = lambda fill: tv.turnover_mono(make_flow(DrumGeometry(0.12, fill), 1.0, 0.8))  # noqa: E731
    g = float(jax.grad(f)(0.26))
    fd = (float(f(0.26 + 1e-6)) - float(f(0.26 - 1e-6))) / 2e-6
    assert g == pytest.approx(fd, rel=1e-6)


def test_turnover_times_are_eq17_and_17a_from_one_influx(flow):
    L = flow.geometry.half_chord
    c = lambda x: 0.1 + 0.3 * jnp.sin(jnp.pi * x / (2 * L)) ** 2  # noqa: E731
    ts, tl = tv.turnover_times(flow, 0.2, c)
    assert float(ts) == pytest.approx(float(tv.turnover_small(flow, 0.2, c)), rel=1e-13)
    assert float(tl) == pytest.approx(float(tv.turnover_large(flow, 0.2, c)), rel=1e-13)
    mid = flow.layer(L)
    assert float(tv.turnover_mono(flow, layer_mid=mid)) == float(tv.turnover_mono(flow))


def test_interface_influx_density_against_central_differences(flow):
    # ω[(L - x) - (h + δ)δ'] (rigid) or dQ/dx (creep), from one forward derivative of the layer.
    g = flow.geometry
    x = jnp.linspace(0.1, 1.9, 7) * g.half_chord
    eps = 1e-6 * g.half_chord
    if flow.creep is None:
        slope = (flow.delta(x + eps) - flow.delta(x - eps)) / (2 * eps)
        ref = flow.omega * ((g.half_chord - x) - (g.h + flow.delta(x)) * slope)
        d, s = flow.delta_and_slope(x)
        np.testing.assert_allclose(d, flow.delta(x), rtol=1e-14)
        np.testing.assert_allclose(s, slope, rtol=1e-6, atol=1e-7)
    else:
        ref = (flow.active_flux(x + eps) - flow.active_flux(x - eps)) / (2 * eps)
    np.testing.assert_allclose(tv.interface_influx_density(flow, x), ref, rtol=1e-6, atol=1e-8)
