"""ξ where it is not measured: the law I ∝ (ω√(d/g))^a with μ(I) = tan ξ, and its prediction
from a μ(I) fit's conditions."""

import copy
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drumjax.cli import main
from drumjax.config import ConfigError, load_model
from drumjax.errors import InputError
from drumjax.fitting import read_params
from drumjax.fitting.repose import predict_repose_angle, t_quantile
from drumjax.geometry import rpm_to_omega
from drumjax.rheology import FrictionLaw, ReposeAngleLaw, rotation_number

ROOT = Path(__file__).resolve().parents[1]
MAIN = ROOT / "fits" / "dem_main" / "params.json"
FOLDS = sorted((ROOT / "fits" / "dem_main_cv").glob("params_without_*.json"))
KINEMATIC = ROOT / "fits" / "dem_main_kinematic_cv" / "params_without_rpm7p4.json"
FRICTION = FrictionLaw(0.38, 0.80)
D_MIX = 0.2 * 1.5e-3 + 0.8 * 3.0e-3
needs_main = pytest.mark.skipif(not MAIN.exists(), reason="fits/dem_main not shipped")


def law_data(exponent=0.65, log_i1=0.2, n=4):
    x = np.geomspace(0.01, 0.03, n)
    slopes = np.arctan(FRICTION.mu(np.exp(log_i1) * x**exponent))
    return x, slopes


def test_the_law_recovers_a_power_law_in_the_rotation_number():
    x, slopes = law_data()
    law = ReposeAngleLaw.fit(FRICTION, x, slopes)
    assert float(law.exponent) == pytest.approx(0.65, rel=1e-12)
    assert float(law.log_coefficient) == pytest.approx(0.2, rel=1e-12)
    np.testing.assert_allclose(law.slope(jnp.asarray(x)), slopes, rtol=1e-13)
    # A faster drum (in grain time) has a steeper bed.
    assert float(law.slope(0.04)) > float(law.slope(0.03))


def test_froude_similar_drums_have_one_rotation_number():
    lam = 3.0
    a = rotation_number(1.2, 2.7e-3)
    b = rotation_number(1.2 / math.sqrt(lam), lam * 2.7e-3)
    assert float(b) == pytest.approx(float(a), rel=1e-14)


def test_the_law_is_jit_vmap_and_grad_compatible():
    x, slopes = law_data()

    def xi_at(mu, x_new):
        return ReposeAngleLaw.fit(FrictionLaw(mu[0], mu[1]), x, slopes).slope(x_new)

    mu = jnp.asarray([0.38, 0.80])
    xs = jnp.asarray([0.012, 0.02, 0.028])
    np.testing.assert_allclose(
        jax.jit(jax.vmap(xi_at, in_axes=(None, 0)))(mu, xs),
        [xi_at(mu, v) for v in xs],
        rtol=1e-13,
    )
    # Derivatives in the friction constants against central differences (float64).
    g = jax.grad(xi_at)(mu, 0.035)
    h = 1e-6
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (xi_at(mu + e, 0.035) - xi_at(mu - e, 0.035)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-6, abs=1e-10)


def test_t_quantiles():
    # dof 1 is Cauchy: t = tan(π(p - 1/2)); tabulated t_{0.975}(10) = 2.228139.
    assert t_quantile(0.8413447, 1) == pytest.approx(math.tan(math.pi * 0.3413447), rel=1e-9)
    assert t_quantile(0.975, 10) == pytest.approx(2.228139, rel=1e-6)
    assert t_quantile(0.8413447, 10**6) == pytest.approx(1.0, rel=1e-5)


def _synthetic_rec(x, slopes, noise):
    """A params.json record of a μ(I) fit at conditions of rotation numbers ``x``."""
    rec = json.loads(MAIN.read_text())
    rec["_path"] = "synthetic params.json"
    rec["values"] = {**rec["values"], "friction_static": 0.38, "friction_dynamic": 0.80}
    rec["stderr"] = {}
    rec["correlation"] = None
    conds = []
    for k, (xk, sk) in enumerate(zip(x, slopes + noise, strict=True)):
        c = copy.deepcopy(rec["config"]["fit"]["conditions"][0])
        c.update(
            name=f"c{k}",
            rpm=float(xk / math.sqrt(D_MIX / 9.81) * 30 / math.pi),
            repose_angle_deg=math.degrees(sk),
            d_small_m=None,
            d_large_m=None,
            fines_fraction=None,
        )
        conds.append(c)
    rec["config"]["fit"]["conditions"] = conds
    rec["parametrisation"] = {**rec["parametrisation"], "conditions": [c["name"] for c in conds]}
    rec["fixed"] = {}
    return rec


@needs_main
def test_the_predictive_band_covers_at_its_nominal_rate():
    """Conditions scattered about the law by 0.5° in ξ: over 400 draws, the held-out ξ falls
    within the predicted ±1σ at 68 % and within the 95 % half-width at 95 % (the Student-t
    intervals of the law's least squares, 5 conditions, 3 degrees of freedom)."""
    rng = np.random.default_rng(0)
    x = np.geomspace(0.01, 0.03, 6)
    slopes = np.arctan(FRICTION.mu(np.exp(0.2) * x**0.65))
    z = []
    for _ in range(400):
        noise = np.radians(0.5) * rng.standard_normal(6)
        k = int(rng.integers(6))
        keep = np.arange(6) != k
        rec = _synthetic_rec(x[keep], slopes[keep], noise[keep])
        pred = predict_repose_angle(rec, float(x[k] / math.sqrt(D_MIX / 9.81)), D_MIX)
        err = abs(pred.value_deg - math.degrees(slopes[k] + noise[k]))
        z.append((err / pred.sd_deg, err / pred.record["half_width_95_deg"]))
    z = np.asarray(z)
    assert 0.62 < np.mean(z[:, 0] < 1) < 0.76
    assert 0.92 < np.mean(z[:, 1] < 1) < 0.98


@needs_main
def test_the_main_job_gives_each_fitted_conditions_xi_back():
    rec = read_params(MAIN)
    for c in rec["config"]["fit"]["conditions"]:
        pred = predict_repose_angle(rec, rpm_to_omega(c["rpm"]), D_MIX)
        err = pred.value_deg - c["repose_angle_deg"]
        assert abs(err) < 1.0 and abs(err) < 1.5 * pred.sd_deg, (c["name"], err, pred.sd_deg)
        assert pred.record["within_fitted_range"]


@pytest.mark.skipif(len(FOLDS) != 4, reason="fits/dem_main_cv not shipped")
def test_each_validate_fold_predicts_the_xi_it_left_out():
    """Each fold's fit, on three runs, predicts the left-out run's measured ξ within 1° and
    2σ; the law is fitted on the fold's runs alone."""
    conds = {c["name"]: c for c in read_params(MAIN)["config"]["fit"]["conditions"]}
    for path in FOLDS:
        rec = read_params(path)
        out = rec["validation_fold"]["left_out"]
        pred = predict_repose_angle(rec, rpm_to_omega(conds[out]["rpm"]), D_MIX)
        assert out not in pred.record["fitted"] and pred.record["dof"] == 1
        err = pred.value_deg - conds[out]["repose_angle_deg"]
        assert abs(err) < 1.0 and abs(err) < 2.0 * pred.sd_deg, (out, err, pred.sd_deg)


@needs_main
def test_fits_that_cannot_predict_xi_say_why():
    rec = read_params(MAIN)
    two = copy.deepcopy(rec)
    two["parametrisation"]["conditions"] = ["rpm14p87", "rpm7p4"]
    with pytest.raises(InputError, match="at least 3 conditions.*this fit has 2"):
        predict_repose_angle(two, 1.0, D_MIX)
    if KINEMATIC.exists():
        with pytest.raises(InputError, match="surface_velocity = 'law' has no μ\\(I\\) law"):
            predict_repose_angle(read_params(KINEMATIC), 1.0, D_MIX)


DRUM = """
[drum]
radius_m = 0.1
fill = 0.3
rpm = 8.0
{extra}
[material]
d_small_m = 0.0015
d_large_m = 0.003
fines_fraction = 0.2

[flow]
profile = "surface_velocity"
u_m_m_s = 0.1
Lambda = 0.8

[segregation]
solve = false
"""


@pytest.mark.parametrize(
    ("extra", "params", "message"),
    [
        ("", False, "repose_angle_deg is missing: give the measured"),
        ("repose_angle_sd_deg = 0.5", True, "repose_angle_sd_deg = 0.5 without repose_angle_deg"),
    ],
)
def test_a_missing_repose_angle_is_refused_by_name(tmp_path, capsys, extra, params, message):
    if params and not MAIN.exists():
        pytest.skip("fits/dem_main not shipped")
    toml = tmp_path / "new.toml"
    toml.write_text(DRUM.format(extra=extra))
    out = tmp_path / "pred"
    argv = ["predict", str(toml), "--out", str(out)] + (["--params", str(MAIN)] if params else [])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and str(toml) in err and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="repose_angle_deg is missing"):
        load_model(toml)


@pytest.mark.skipif(len(FOLDS) != 4, reason="fits/dem_main_cv not shipped")
def test_validate_reports_the_left_out_xi_with_the_rows_sign(tmp_path):
    """A fold's ξ record: predicted from the fold's own fit, z negative where it is low (as the
    rows' z), and report.md's table; a fit without μ(I) says why it has none."""
    from drumjax.fitting.validate import _repose_fold, _repose_md

    toml = tmp_path / "r75.toml"
    toml.write_text(
        DRUM.format(extra="repose_angle_deg = 25.33")
        .replace("radius_m = 0.1", "radius_m = 0.075")
        .replace("rpm = 8.0", "rpm = 9.909")
        .replace("fill = 0.3", "fill = 0.2621")
    )
    base = load_model(toml)[0]
    rec = read_params(FOLDS[[p.name for p in FOLDS].index("params_without_r75rpm9p91.json")])
    r = _repose_fold(rec, "r75rpm9p91", base)
    pred = predict_repose_angle(rec, rpm_to_omega(9.909), D_MIX)
    assert r["predicted_deg"] == pytest.approx(pred.value_deg, rel=1e-12)
    assert r["measured_deg"] == pytest.approx(25.33, rel=1e-12)
    assert r["z"] == pytest.approx((pred.value_deg - 25.33) / pred.sd_deg, rel=1e-12) and r["z"] > 0
    md = "\n".join(_repose_md({"folds": [{"left_out": "r75rpm9p91", "repose_angle": r}]}))
    assert "| r75rpm9p91 | 25.33 |" in md
    if KINEMATIC.exists():
        none = _repose_fold(read_params(KINEMATIC), "rpm7p4", base)
        assert "no μ(I) law" in none["not_predicted"] and "predicted_deg" not in none
        assert _repose_md({"folds": [{"left_out": "rpm7p4", "repose_angle": none}]}) == []
