"""Calibration core (issue 5, first part): parameter recovery on synthetic profiles."""

from pathlib import Path

import numpy as np
import pytest

import drumjax as dj
from drumjax.fitting import FitSpec, Observations, fit, observations_from_tables

ROOT = Path(__file__).resolve().parents[1]


def synthetic(spec, lam, u_m, seed):
    m = spec.model(spec.from_params(lam, u_m))
    L = float(m.geometry.half_chord)
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for s in (0.1, 0.3, 0.5, 0.7, 0.9):
        d = float(m.flow.delta(2 * L * s))
        xs += [2 * L * s] * 15
        ys += list(np.linspace(0.05, 1.5, 15) * d)
    xs, ys = np.array(xs), np.array(ys)
    u = np.asarray(m.flow.u(xs, ys))
    sig = 0.05 * np.abs(u) + 0.003
    xu = 2 * L * np.linspace(0.05, 0.95, 19)
    us = np.asarray(m.flow.surface_velocity_at(xu))
    su = 0.05 * us + 0.003
    return Observations(
        velocity=(xs, ys, u + rng.normal(0, sig), sig), surface=(xu, us + rng.normal(0, su), su)
    )


def test_recovers_lambda_knots_and_um_within_errors():
    base, _ = dj.load_model(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    spec = FitSpec(base)
    lam = np.array([0.72, 0.78, 0.82, 0.80, 0.75])
    r = fit(spec, synthetic(spec, lam, 0.2, seed=0))
    assert r.converged and not r.warnings
    assert 0.6 < r.reduced_chi2 < 1.5
    truth = dict(zip(spec.names(), [*lam, 0.2], strict=True))
    for name, value in truth.items():
        assert abs(r.values[name] - value) < 3 * r.stderr[name], name
    assert np.allclose(np.diag(r.correlation), 1.0)


def test_too_few_observations_is_an_error():
    base, _ = dj.load_model(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    obs = Observations(surface=(np.array([0.1, 0.2]), np.array([0.1, 0.1]), np.array([0.01] * 2)))
    with pytest.raises(ValueError, match="cannot pin down 6 parameters"):
        fit(FitSpec(base), obs)


def test_default_errors_from_tables():
    vel = {
        "species": ["all", "all", "small"],
        "x_m": [0.1, 0.1, 0.1],
        "y_m": [0.0, 0.01, 0.0],
        "u_m_s": [0.2, -0.1, 0.3],
        "u_err_m_s": [np.nan, 0.004, 0.01],
    }
    obs = observations_from_tables(velocity=vel)
    np.testing.assert_allclose(obs.velocity[3], [0.01, 0.004])  # 5 % default, then given


@pytest.mark.slow
def test_recovery_within_2_sigma_in_90_percent_of_20_trials():
    base, _ = dj.load_model(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    spec = FitSpec(base)
    lam = np.array([0.72, 0.78, 0.82, 0.80, 0.75])
    truth = [*lam, 0.2]
    hits = total = 0
    for seed in range(20):
        r = fit(spec, synthetic(spec, lam, 0.2, seed=seed))
        assert r.converged
        for name, value in zip(spec.names(), truth, strict=True):
            hits += abs(r.values[name] - value) < 2 * r.stderr[name]
            total += 1
    # Counted per parameter: measured 113/120 = 94 %. (All six at once: 15/20 trials, as
    # expected, 0.95⁶ = 74 %, for a correct Gaussian estimator.)
    assert hits / total >= 0.9
