"""The misfit the fitted conditions share (drumjax.fitting.shared_discrepancy): recovered where
it exists, absent where the residuals are white, carried through params.json."""

import json

import numpy as np
import pytest

from drumjax.errors import InputError
from drumjax.fitting.shared_discrepancy import SharedDiscrepancy

SIGMA = 0.005


def _field(s, eta):
    return 0.02 * np.sin(2.0 * np.pi * s) * eta


def _rows(residual_of, conditions=3, seed=0):
    """Velocity-like rows of ``conditions`` drums on one (s, η) grid, and surface-like rows
    (s alone, η NaN), residual = ``residual_of(s, η)`` + N(0, SIGMA²)."""
    rng = np.random.default_rng(seed)
    s, eta = (a.ravel() for a in np.meshgrid(np.linspace(0.1, 0.9, 5), np.linspace(0.05, 0.95, 9)))
    s, eta = np.tile(s, conditions), np.tile(eta, conditions)
    su = np.tile(np.linspace(0.1, 0.9, 9), conditions)
    n, m = s.size, su.size
    e = residual_of(s, eta) + SIGMA * rng.standard_normal(n)
    eu = residual_of(su, np.ones(m)) + SIGMA * rng.standard_normal(m)
    return {
        "kind": np.asarray(["velocity"] * n + ["surface"] * m),
        "x_over_2L": np.concatenate([s, su]),
        "y_over_Hw": np.concatenate([eta, np.full(m, np.nan)]),
        "residual": np.concatenate([e, eu]),
        "sigma_total": np.full(n + m, SIGMA),
    }


def _between():
    """Positions between the fitted rows' (s, η)."""
    s, eta = np.meshgrid(np.linspace(0.2, 0.8, 4), np.linspace(0.1, 0.9, 6))
    return {"x_over_2L": s.ravel(), "y_over_Hw": eta.ravel()}


def test_a_shared_misfit_is_recovered_between_the_fitted_rows():
    sd = SharedDiscrepancy.fit(_rows(_field))
    assert sd.kinds["velocity"].coordinates == ("x_over_2L", "y_over_Hw")
    assert sd.kinds["surface"].coordinates == ("x_over_2L",)
    at = _between()
    mu, s1 = sd.at("velocity", at)
    truth = _field(at["x_over_2L"], at["y_over_Hw"])
    # Three drums' rows at σ = 5 mm/s pin the field (RMS 1.6 σ here) to a fraction of σ.
    assert np.sqrt(np.mean(truth**2)) > 1.5 * SIGMA
    assert np.sqrt(np.mean((mu - truth) ** 2)) < 0.4 * SIGMA
    assert np.all(s1 < 0.5 * SIGMA) and np.mean(np.abs(mu - truth) <= 2.0 * s1) > 0.85
    mu_s, _ = sd.at("surface", {"x_over_2L": at["x_over_2L"]})
    np.testing.assert_allclose(mu_s, _field(at["x_over_2L"], 1.0), atol=0.6 * SIGMA)


def test_white_residuals_give_no_shared_misfit_to_speak_of():
    sd = SharedDiscrepancy.fit(_rows(lambda s, eta: 0.0 * s, seed=1))
    k = sd.kinds["velocity"]
    assert k.amplitude < 0.5 * SIGMA
    mu, s1 = sd.at("velocity", _between())
    assert np.max(np.abs(mu)) < 0.3 * SIGMA and np.max(s1) <= k.amplitude + 1e-15


def test_far_from_every_row_the_shared_misfit_is_its_prior():
    sd = SharedDiscrepancy.fit(_rows(_field))
    k = sd.kinds["velocity"]
    mu, s1 = sd.at("velocity", {"x_over_2L": np.array([40.0]), "y_over_Hw": np.array([40.0])})
    assert abs(mu[0]) < 1e-12 * SIGMA and s1[0] == pytest.approx(k.amplitude, rel=1e-9)
    # Asked where a coordinate it depends on is missing, it says so rather than give NaN.
    with pytest.raises(InputError, match="velocity misfit depends on x_over_2L, y_over_Hw"):
        sd.at("velocity", {"x_over_2L": np.array([0.5])})
    with pytest.raises(InputError, match="lack y_over_Hw"):
        sd.at("velocity", {"x_over_2L": np.array([0.5]), "y_over_Hw": np.array([np.nan])})
    # A kind the fit has no rows of has no shared misfit.
    mu, s1 = sd.at("delta", {"x_over_2L": np.array([0.5, 0.6])})
    assert np.all(mu == 0.0) and np.all(s1 == 0.0)


def test_the_shared_misfit_survives_params_json():
    sd = SharedDiscrepancy.fit(_rows(_field))
    back = SharedDiscrepancy.from_dict(json.loads(json.dumps(sd.to_dict())))
    at = _between()
    for kind in ("velocity", "surface"):
        pos = at if kind == "velocity" else {"x_over_2L": at["x_over_2L"]}
        for a, b in zip(sd.at(kind, pos), back.at(kind, pos), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-18)
    bad = sd.to_dict()
    bad["kinds"]["velocity"]["length"] = -1.0
    with pytest.raises(InputError, match="velocity: length -1.0"):
        SharedDiscrepancy.from_dict(bad, "fit/params.json")
    del bad["kinds"]["surface"]["rows"]["residual"]
    with pytest.raises(InputError, match="fit/params.json: shared_discrepancy.*residual"):
        SharedDiscrepancy.from_dict(bad, "fit/params.json")


def test_the_config_can_turn_it_off():
    from drumjax.fitting.report import _shared

    assert _shared(None, None, {"fit": {"shared_discrepancy": False}}) is None


def test_many_rows_choose_the_kernel_on_a_subset_and_condition_on_all():
    from drumjax.fitting import shared_discrepancy as sdm

    rows = _rows(_field, conditions=20, seed=4)
    n = int(np.sum(rows["kind"] == "velocity"))
    assert n > 2 * sdm.GRID_ROWS
    sd = SharedDiscrepancy.fit(rows)
    k = sd.kinds["velocity"]
    assert k.points.shape[0] == n
    at = _between()
    mu, s1 = sd.at("velocity", at)
    truth = _field(at["x_over_2L"], at["y_over_Hw"])
    # Twenty drums' rows pin the field better than three do.
    assert np.sqrt(np.mean((mu - truth) ** 2)) < 0.2 * SIGMA and np.all(s1 < 0.3 * SIGMA)


def test_a_kind_placed_nowhere_shares_one_offset():
    rng = np.random.default_rng(5)
    e = 0.01 + SIGMA * rng.standard_normal(60)
    rows = {
        "kind": np.asarray(["delta"] * 60),
        "x_over_2L": np.full(60, np.nan),
        "residual": e,
        "sigma_total": np.full(60, SIGMA),
    }
    sd = SharedDiscrepancy.fit(rows)
    assert sd.kinds["delta"].coordinates == ()
    mu, s1 = sd.at("delta", {"x_over_2L": np.full(3, np.nan)})
    np.testing.assert_allclose(mu, np.mean(e), atol=2.0 * SIGMA / np.sqrt(60))
    assert np.all(s1 < SIGMA)
    back = SharedDiscrepancy.from_dict(json.loads(json.dumps(sd.to_dict())))
    np.testing.assert_allclose(back.at("delta", {"x_over_2L": np.zeros(3)})[0], mu)
