"""The AR(1)-correlated model discrepancy (`error_model = "correlated"`): its block likelihood
against a dense Gaussian one, the independent discrepancy at ρ = 0, the recovery of a known
correlation, and its derivatives against central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_fitting import _base, _problem, _truth_model

from drumjax.fitting import fit, observations_from_tables
from drumjax.fitting.correlated import (
    CorrelatedArgs,
    effective_sample_size,
    lag1_autocorrelation,
    profile_blocks,
    residuals_with_block_discrepancy,
    residuals_with_correlated_discrepancy,
)
from drumjax.fitting.error_models import CorrelatedDiscrepancy
from drumjax.fitting.objective import FitArgs, residuals_with_discrepancy
from drumjax.pept.synthetic import synthetic_profiles

RHO, TAU = 0.7, 0.01


def _ar1_problem(rho=RHO, tau=TAU, seed=6):
    """Synthetic velocity profiles with an added AR(1) discrepancy down each station's depth
    profile (correlation ``rho`` between neighbouring depth bins, sd ``tau``) that their
    errors do not report; surface velocity and δ as simulated."""
    t = synthetic_profiles(_truth_model(_base()), seed=5)
    rng = np.random.default_rng(seed)
    vel = dict(t["velocity"])
    x, y = np.round(np.asarray(vel["x_m"]), 9), np.asarray(vel["y_m"])
    add = np.zeros(y.size)
    for s in np.unique(x):
        i = np.flatnonzero(x == s)
        i = i[np.argsort(y[i])]
        z = np.zeros(i.size)
        z[0] = rng.normal()
        for k in range(1, i.size):
            z[k] = rho * z[k - 1] + np.sqrt(1.0 - rho**2) * rng.normal()
        add[i] = tau * z
    vel["u_m_s"] = np.asarray(vel["u_m_s"]) + add
    obs = observations_from_tables(velocity=vel, surface=t["surface"], delta=t["delta"])
    return _problem(obs)


@pytest.fixture(scope="module")
def ar1():
    return _ar1_problem()


@pytest.fixture(scope="module")
def independent(ar1):
    """The independent discrepancy's fit of the AR(1) data."""
    return fit(ar1, error_model="discrepancy")


def _theta_aug(problem, t, a):
    k = len(problem.kinds())
    th = np.asarray(problem.par.theta0(), float)
    return jnp.asarray(np.concatenate([th, np.full(k, t), np.full(k, a)]))


def test_blocks_cover_every_row_once_in_profile_order(ar1):
    b = profile_blocks(ar1)
    idx = np.asarray(b.index)
    rows = idx[idx < ar1.n_data]
    assert np.array_equal(np.sort(rows), np.arange(ar1.n_data))
    kinds = ar1.row_kinds()
    cols = ar1.conditions[0].obs.row_columns(ar1.conditions[0].base.geometry)
    for k, block in zip(np.asarray(b.kind), idx, strict=True):
        mine = block[block < ar1.n_data]
        assert set(kinds[mine]) == {("velocity", "surface", "delta", "concentration")[k]}
        along = cols["y_m"] if kinds[mine[0]] == "velocity" else cols["x_m"]
        assert np.all(np.diff(along[mine]) > 0)
        if kinds[mine[0]] == "velocity":
            assert np.unique(np.round(cols["x_m"][mine], 9)).size == 1


def test_the_block_residuals_are_the_gaussian_likelihood(ar1):
    """Σ r² of the correlated objective is Σ_blocks eᵀC⁻¹e + ln det C − ln det diag(σ²), C
    built densely here with R_ij = ρ^|i−j|; at ρ = 0 the residual vector is the independent
    discrepancy's, entry by entry."""
    args = CorrelatedArgs.of_fit(FitArgs.of(ar1))
    th = _theta_aug(ar1, 0.8, 0.9)
    r = np.asarray(residuals_with_correlated_discrepancy(th, args))
    p, k = len(ar1.par.free), len(ar1.kinds())
    sig = ar1.sigmas()
    e = np.asarray(ar1.residuals(th[:p])[: ar1.n_data]) * sig
    scale = np.asarray(args.tau_scale)
    from drumjax.fitting.kinds import KINDS

    tau = {kd: float(np.sinh(0.8) * scale[KINDS.index(kd)]) for kd in ar1.kinds()}
    rho = float(np.tanh(0.9) ** 2)
    want = 0.0
    for block in np.asarray(profile_blocks(ar1).index):
        i = block[block < ar1.n_data]
        kd = ar1.row_kinds()[i[0]]
        lag = np.abs(np.subtract.outer(np.arange(i.size), np.arange(i.size)))
        C = np.diag(sig[i] ** 2) + tau[kd] ** 2 * rho**lag
        want += e[i] @ np.linalg.solve(C, e[i]) + np.linalg.slogdet(C)[1]
        want -= np.sum(np.log(sig[i] ** 2))
    n_r = r.size - ar1.n_data
    assert np.sum(r[: ar1.n_data] ** 2) + np.sum(r[n_r:] ** 2) == pytest.approx(want, rel=1e-10)
    zero = np.asarray(residuals_with_block_discrepancy(th[: p + k], args))
    plain = np.asarray(residuals_with_discrepancy(th[: p + k], FitArgs.of(ar1)))
    np.testing.assert_allclose(zero, plain, rtol=1e-10, atol=1e-12)


def test_zero_correlation_gives_the_independent_fit_back(ar1, independent):
    plain = independent
    held = fit(ar1, error_model=CorrelatedDiscrepancy(correlated=False))
    assert held.converged and held.error_model == "correlated"
    for n in plain.names:
        assert abs(held.values[n] - plain.values[n]) < 1e-6 * plain.stderr[n]
        assert held.stderr[n] == pytest.approx(plain.stderr[n], rel=1e-6)
    for k, t in plain.tau.items():
        assert held.tau[k] == pytest.approx(t, rel=1e-6, abs=1e-12)
    assert held.neg2_log_likelihood == pytest.approx(plain.neg2_log_likelihood, rel=1e-9)
    np.testing.assert_allclose(held.residuals, plain.residuals, rtol=1e-6, atol=1e-9)


def test_a_correlated_fit_recovers_the_correlation_and_widens_the_errors(ar1, independent):
    plain = independent
    r = fit(ar1, error_model="correlated")
    assert r.converged
    c = r.discrepancy_correlation["velocity"]
    assert abs(c["rho"] - RHO) < 2.0 * c["rho_stderr"] and c["rho_stderr"] < 0.2
    assert r.tau["velocity"] == pytest.approx(TAU, rel=0.35)
    # Neighbouring depth bins share most of their misfit: a third of the rows' information.
    assert c["n_effective"] < 0.5 * c["n"]
    assert r.neg2_log_likelihood < plain.neg2_log_likelihood - 10.0
    wider = sum(r.stderr[n] > plain.stderr[n] for n in r.names)
    assert wider >= len(r.names) - 1
    # The independent fit's standardised residuals carry the correlation it ignores.
    assert lag1_autocorrelation(ar1, plain.residuals)["velocity"] > 0.3
    n_eff = effective_sample_size(ar1, r.tau, {"velocity": c["rho"]})
    assert n_eff["velocity"][1] == pytest.approx(c["n_effective"], rel=1e-9)
    assert n_eff["surface"][1] == pytest.approx(n_eff["surface"][0], rel=1e-9)


def test_correlated_residuals_have_exact_derivatives(ar1):
    """∂r/∂(t, a) by forward mode against central differences (float64), at ρ > 0 and at the
    bound ρ = 0 (a = 0, where ρ = tanh² a is stationary)."""
    args = CorrelatedArgs.of_fit(FitArgs.of(ar1))
    p, k = len(ar1.par.free), len(ar1.kinds())
    f = jax.jit(residuals_with_correlated_discrepancy)
    for a in (0.7, 0.0):
        th = _theta_aug(ar1, 0.5, a)
        J = np.asarray(jax.jacfwd(f)(th, args))
        for j in (p, p + 1, p + k, p + k + 1, 0):
            h = 1e-6
            e = np.zeros(th.size)
            e[j] = h
            fd = (np.asarray(f(th + e, args)) - np.asarray(f(th - e, args))) / (2 * h)
            np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-7, err_msg=f"{a} {j}")
