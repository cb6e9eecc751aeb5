import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drumjax.closures import (
    E_MIN,
    DingDiffusion,
    FanDiffusion,
    Material,
    PackingConstants,
    SavageLunPercolation,
    SchlickPercolation,
    ding_diffusion_coefficient,
    fluctuation_length,
    mean_free_path,
    number_ratio,
    savage_lun_vp0,
    solids_fraction,
)


@pytest.fixture
def mix():
    return Material(d_small=1.5e-3, d_large=3.0e-3, fines_fraction=0.2)


def test_emin_value():
    assert float(E_MIN) == pytest.approx(0.1547, abs=1e-4)


@pytest.mark.parametrize("eta", [0.0, 0.5, 2.0, 10.0])
def test_monodisperse_solids_fraction_default(eta):
    assert float(solids_fraction(1.0, eta)) == pytest.approx(0.6, abs=1e-12)


def test_number_ratio_paper_mixture(mix):
    # 20 % by volume of half-size spheres: η = (0.2/0.125)/0.8 = 2.
    assert float(mix.number_ratio) == pytest.approx(2.0)
    assert float(number_ratio(0.0, 0.5)) == 0.0
    assert float(mix.average_diameter) == pytest.approx(3e-3 * (1 + 2 * 0.5) / 3)


def test_percolation_vanishes_without_size_difference():
    assert abs(float(savage_lun_vp0(1.0, 2.0))) < 1e-15
    sig = jnp.linspace(0.2, 0.95, 16)
    vp = np.asarray(jax.vmap(lambda s: savage_lun_vp0(s, 2.0))(sig))
    assert np.all(vp > 0)
    # Stronger size contrast percolates faster.
    assert np.all(np.diff(vp) < 0)


def test_eb_clamp_is_continuous_and_saturates():
    # E_b = (1+η)σ/(1+ησ) falls below E_m for very small σ; v_p0 then stops depending on E_b.
    eta = 1.0
    sig_c = E_MIN / (1 + eta - eta * E_MIN)  # E_b(σ_c) = E_m
    a = float(savage_lun_vp0(sig_c * (1 - 1e-9), eta))
    b = float(savage_lun_vp0(sig_c * (1 + 1e-9), eta))
    assert a == pytest.approx(b, rel=1e-6)
    assert np.isfinite(float(savage_lun_vp0(0.01, eta)))


def test_mean_free_path_formula():
    assert float(mean_free_path(0.6, 2e-3)) == pytest.approx(((np.pi / 1.8) ** (1 / 3) - 1) * 2e-3)


def test_ding_diffusion_hand_value(mix):
    nu = float(mix.solids_fraction)
    dav = 2e-3
    s = ((np.pi / (3 * nu)) ** (1 / 3) - 1) * dav
    e, mu, cd, rf, rp = 0.9, 0.15, 0.44, 1.2, 2900.0
    num = (1 + e) * (0.05 + 0.08 * mu) * dav**2 * (1 + s / dav)
    den = (
        1.5 * cd * rf / ((dav / s) * rp)
        + (1 - e**2) / 8
        + mu * (1 + e) / (2 * np.pi)
        - mu**2 * (1 + e) ** 2 / 8
    )
    lp = np.sqrt(num / den)
    assert float(fluctuation_length(dav, s, e, mu, cd, rf, rho_p=rp)) == pytest.approx(
        lp, rel=1e-12
    )
    assert float(ding_diffusion_coefficient(mix)) == pytest.approx(0.5 * s * lp, rel=1e-12)
    D = DingDiffusion(mix, 2.0)
    assert float(D(10.0)) == pytest.approx(2.0 * 10.0 * 0.5 * s * lp, rel=1e-12)


def test_modern_closures(mix):
    fan = FanDiffusion(mix)
    dbar = 0.2 * 1.5e-3 + 0.8 * 3e-3
    assert float(fan(7.0)) == pytest.approx(0.042 * 7.0 * dbar**2, rel=1e-14)
    sch = SchlickPercolation(mix, 1.5)
    assert float(sch(4.0)) == pytest.approx(1.5 * 0.26 * 1.5e-3 * np.log(2.0) * 4.0, rel=1e-14)
    sl = SavageLunPercolation(mix)
    assert float(sl(0.0)) == 0.0
    assert float(sl(3.0)) == pytest.approx(
        3.0 * float(savage_lun_vp0(0.5, 2.0, PackingConstants())) * 3e-3, rel=1e-14
    )


def test_closure_gradients_match_fd(mix):
    def f(params):
        kp, kd, dl = params
        m = Material(d_small=1.5e-3, d_large=dl, fines_fraction=0.2)
        return SavageLunPercolation(m, kp)(5.0) * 1e3 + DingDiffusion(m, kd)(5.0) * 1e6

    p = jnp.array([1.2, 0.8, 3e-3])
    g = np.asarray(jax.grad(f)(p))
    for i, eps in enumerate([1e-6, 1e-6, 1e-9]):
        e = jnp.zeros(3).at[i].set(eps)
        fd = (float(f(p + e)) - float(f(p - e))) / (2 * eps)
        assert g[i] == pytest.approx(fd, rel=1e-6)
