"""The discrepancy that widens a band as a prediction leaves the fitted conditions: its
Gaussian-process variance, its fit to held-out rows, and its file."""

import json

import numpy as np
import pytest

from drumjax.errors import InputError
from drumjax.fitting.extrapolation import (
    GROUPS,
    MIN_TAIL_ROWS,
    PROBABILITIES,
    ExtrapolationDiscrepancy,
    calibrate,
    fit_tails,
    group_coordinates,
    nested_sd,
    posterior_variance,
    read_extrapolation,
)

BEADS = dict(d_small_m=0.0015, d_large_m=0.003, fines_fraction=0.2)


def test_the_groups_of_froude_similar_drums_are_one_point():
    a = group_coordinates(10.0, 0.05, 0.25, **BEADS)
    lam = 1.7
    b = group_coordinates(10.0 / np.sqrt(lam), 0.05 * lam, 0.25, lam * 0.0015, lam * 0.003, 0.2)
    np.testing.assert_allclose(a, b, atol=1e-12)
    # Doubling ω moves ln Fr by ln 4 and nothing else.
    c = group_coordinates(20.0, 0.05, 0.25, **BEADS)
    np.testing.assert_allclose(c - a, [np.log(4.0), 0, 0, 0], atol=1e-12)
    assert len(a) == len(GROUPS)


def test_the_variance_is_zero_at_a_fitted_condition_and_grows_with_distance():
    fitted = np.zeros((1, 4))
    r = np.linspace(0.0, 3.0, 31)
    pts = np.c_[r, np.zeros((r.size, 3))]
    v = posterior_variance(pts, fitted, 0.7)
    assert v[0] < 1e-5
    assert np.all(np.diff(v) > 0) and v[-1] > 0.99
    # One fitted point: v = 1 − exp(−r²/ℓ²) (the nugget aside).
    np.testing.assert_allclose(v, 1 - np.exp(-(r**2) / 0.7**2), atol=2e-6)


def test_a_condition_between_fitted_ones_gets_less_than_one_beyond_them():
    fitted = np.array([[-1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    between = posterior_variance([[0.0, 0, 0, 0]], fitted, 1.0)[0]
    beyond = posterior_variance([[2.0, 0, 0, 0]], fitted, 1.0)[0]
    # Both lie 1 from their nearest fitted condition.
    assert between < 0.7 * beyond


def _folds(rng, amplitude, vs, n=400, sigma=0.01, model=0.02, draw=None):
    """Held-out rows of folds at distances giving variances ``vs`` (one fitted point at 0),
    misfit drawn from N(0, σ² + m²(1 + a² v)), or from that sd times ``draw(n)``."""
    out = []
    for i, v in enumerate(vs):
        r = np.sqrt(-np.log(1 - v))
        sd = np.sqrt(sigma**2 + model**2 * (1 + amplitude**2 * v))
        noise = rng.normal(0.0, sd, n) if draw is None else sd * draw(n)
        out.append(
            {
                "name": f"f{i}",
                "point": np.array([r, 0, 0, 0]),
                "training": np.zeros((1, 4)),
                "kind": np.array(["surface"] * n),
                "residual": noise,
                "sigma": np.full(n, sigma),
                "sd_model": np.full(n, model),
            }
        )
    return out


def test_calibration_recovers_a_known_amplitude_and_length():
    rng = np.random.default_rng(3)
    folds = _folds(rng, 2.0, [0.2, 0.5, 0.8, 0.95], n=3000)
    cal = calibrate(folds)
    assert abs(cal.amplitude["surface"] - 2.0) < 0.1
    # The folds' points were laid out for ℓ = 1.
    assert 0.7 < cal.length < 1.4
    assert [e["left_out"] for e in cal.evidence] == ["f0", "f1", "f2", "f3"]


def test_no_excess_misfit_gives_no_widening():
    rng = np.random.default_rng(4)
    cal = calibrate(_folds(rng, 0.0, [0.3, 0.9], n=3000))
    # The band at v = 0.9 widens by under 10 % (a² is estimated, so a is not exactly 0).
    assert np.sqrt(1 + cal.amplitude["surface"] ** 2 * 0.9) < 1.1
    zero = ExtrapolationDiscrepancy(1.0, {"surface": 0.0})
    np.testing.assert_array_equal(zero.sd("surface", 0.9, np.ones(3)), np.zeros(3))
    # A kind the calibration has no amplitude for is not widened.
    assert float(cal.sd("velocity", 0.9, 1.0)) == 0.0


def test_a_folds_nested_band_does_not_see_its_own_rows():
    rng = np.random.default_rng(5)
    folds = _folds(rng, 1.5, [0.4, 0.7, 0.9], n=200)
    before = nested_sd(folds)
    folds[0]["residual"] = folds[0]["residual"] * 10.0
    after = nested_sd(folds)
    np.testing.assert_array_equal(before[0], after[0])
    assert not np.allclose(before[1], after[1])
    assert np.all(after[0] > 0)


def test_the_calibration_round_trips_and_bad_files_are_named(tmp_path):
    rng = np.random.default_rng(6)
    cal = calibrate(_folds(rng, 1.0, [0.5, 0.9], n=100))
    p = tmp_path / "extrapolation.json"
    p.write_text(json.dumps(cal.to_dict()))
    back = read_extrapolation(p)
    assert back.length == cal.length and back.amplitude == cal.amplitude
    d = cal.to_dict()
    bad = tmp_path / "bad.json"
    for edit, words in (
        ({"amplitude": {"surface": -1.0}}, "amplitude"),
        ({"length": 0.0}, "length = 0.0"),
        ({"groups": ["ln_froude"]}, "groups"),
    ):
        bad.write_text(json.dumps({**d, **edit}))
        with pytest.raises(InputError, match=words) as e:
            read_extrapolation(bad)
        assert str(bad) in str(e.value)
    bad.write_text("[1, 2]")
    with pytest.raises(InputError, match="not an extrapolation"):
        read_extrapolation(bad)


def test_the_t_quantiles_are_scipys():
    stats = pytest.importorskip("scipy.stats")
    from drumjax.fitting.extrapolation import _quantile

    for dof in (1.0, 2.7, 7.7, 80.0):
        for p in PROBABILITIES.values():
            assert _quantile(p, dof) == pytest.approx(stats.t.ppf(p, dof), rel=1e-9)
    assert _quantile(PROBABILITIES["68"], None) == 1.0
    assert _quantile(PROBABILITIES["95"], None) == 2.0


def test_the_tails_of_a_known_law_are_recovered_and_its_intervals_cover():
    rng = np.random.default_rng(11)
    z = 0.6 * rng.standard_t(3.0, 6000)
    t = fit_tails(z)
    assert 2.3 < t["dof"] < 4.0 and t["scale"] == pytest.approx(0.6, rel=0.08)
    assert t["n"] == 6000 and t["log_likelihood_gain"] > 100
    cal = ExtrapolationDiscrepancy(1.0, {"velocity": 0.0}, tails={"velocity": t})
    # Fresh draws of the same law fall inside the intervals at their nominal rates.
    fresh = 0.6 * rng.standard_t(3.0, 20000)
    h68, h95 = cal.half_widths("velocity", np.ones(fresh.size))
    assert np.mean(np.abs(fresh) <= h68) == pytest.approx(0.6827, abs=0.012)
    assert np.mean(np.abs(fresh) <= h95) == pytest.approx(0.9545, abs=0.006)
    # Read as a Gaussian of the same variance, the 1 sd band would hold far more than 68 %.
    assert np.mean(np.abs(fresh) <= np.std(fresh)) > 0.75


def test_gaussian_misfit_gives_gaussian_intervals():
    rng = np.random.default_rng(12)
    t = fit_tails(rng.normal(0.0, 1.0, 4000))
    assert t["dof"] is None or t["dof"] > 30
    assert t["scale"] == pytest.approx(1.0, rel=0.05)
    cal = ExtrapolationDiscrepancy(1.0, {}, tails={"surface": t})
    h68, h95 = cal.half_widths("surface", 2.0)
    assert h68 == pytest.approx(2.0, rel=0.06) and h95 == pytest.approx(4.0, rel=0.08)
    # A kind with no tails, and one with too few rows, keep sd and 2 sd exactly.
    few = fit_tails(rng.standard_t(2.0, MIN_TAIL_ROWS - 1))
    assert few == {"scale": 1.0, "dof": None, "n": MIN_TAIL_ROWS - 1, "log_likelihood_gain": 0.0}
    cal = ExtrapolationDiscrepancy(1.0, {}, tails={"delta": few})
    for kind in ("delta", "velocity"):
        h68, h95 = cal.half_widths(kind, np.array([1.0, 3.0]))
        np.testing.assert_array_equal(h68, [1.0, 3.0])
        np.testing.assert_array_equal(h95, [2.0, 6.0])


def test_calibration_fits_the_tails_of_the_standardised_misfit(tmp_path):
    rng = np.random.default_rng(13)
    folds = _folds(rng, 1.0, [0.3, 0.6, 0.9], n=1500, draw=lambda n: rng.standard_t(3.0, n))
    cal = calibrate(folds)
    t = cal.tails["surface"]
    assert 2.2 < t["dof"] < 4.5
    # The amplitude is fitted by a Gaussian likelihood; t₃'s variance is 3 times its scale²,
    # so the standardised misfit has scale about 1/√3 of its sd.
    assert 0.45 < t["scale"] < 0.75
    p = tmp_path / "extrapolation.json"
    p.write_text(json.dumps(cal.to_dict()))
    back = read_extrapolation(p)
    assert back.tails == cal.tails
    # A file written before the tails existed reads as Gaussian.
    d = cal.to_dict()
    del d["tails"]
    p.write_text(json.dumps(d))
    assert read_extrapolation(p).half_widths("surface", 1.0) == (1.0, 2.0)
    for edit, words in (
        ({"scale": 0.0}, "tails.surface.scale"),
        ({"dof": 0.5}, "tails.surface.dof"),
    ):
        d["tails"] = {"surface": {**t, **edit}}
        p.write_text(json.dumps(d))
        with pytest.raises(InputError, match=words) as e:
            read_extrapolation(p)
        assert str(p) in str(e.value)
