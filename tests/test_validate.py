"""`drumjax validate` (leave-one-out cross-validation) and the u_m law that carries a fit to a
drum condition it did not see; `predict --params` bands at fitted and new conditions."""

import json
import re
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from helpers import paper_model

from drumjax import DrumGeometry, make_flow
from drumjax.cli import main
from drumjax.fitting import build_parametrisation
from drumjax.fitting.extrapolation import calibrate, fitted_coordinates, model_coordinates
from drumjax.fitting.observations import read_profiles
from drumjax.fitting.validate import TARGETS, coverage, validation_metrics, wilson_interval
from drumjax.transfer import FILL_REF, Q_REF_M2_S, SurfaceVelocityLaw

ROOT = Path(__file__).resolve().parents[1]
MAIN_JOB = ROOT / "data" / "examples" / "dem_two_rpm_fit.toml"
RUNS = {
    "rpm14p87": ROOT / "data" / "dem_14p87rpm" / "profiles",
    "rpm7p4": ROOT / "data" / "dem_7p4rpm" / "profiles",
    "f18rpm9p25": ROOT / "data" / "dem_f18_10rpm" / "profiles",
}


def test_the_law_is_a_power_law_of_the_return_flux():
    geo = DrumGeometry(0.05, 0.3)
    law = SurfaceVelocityLaw(0.12, 0.7, 0.4)
    for w in (0.5, 1.0, 2.0):
        q = 0.5 * w * float(geo.half_chord) ** 2
        want = 0.12 * (q / Q_REF_M2_S) ** 0.7 * (0.3 / FILL_REF) ** 0.4
        assert float(law.u_m(geo, w)) == pytest.approx(want, rel=1e-13)
    # d ln u_m / d ln ω is the flux exponent, by autodiff.
    g = jax.grad(lambda lw: jnp.log(law.u_m(geo, jnp.exp(lw))))(0.0)
    assert float(g) == pytest.approx(0.7, rel=1e-12)


def test_a_law_parametrisation_carries_u_m_to_any_condition():
    geo = DrumGeometry(0.05, 0.26)
    base = {
        "a": make_flow(geo, 1.5, 0.8, 0.17, True),
        "b": make_flow(geo, 0.75, 0.8, 0.1, True),
    }

    model = paper_model()
    import equinox as eqx

    conds = [(k, eqx.tree_at(lambda m: m.flow, model, f)) for k, f in base.items()]
    par = build_parametrisation(conds, surface="law", free=("Lambda", "u_s"))
    assert "u_law_ref_m_s" in par.names() and "u_law_exponent" in par.names()
    assert "u_law_fill_exponent" not in par.names()  # free only when asked for
    vals = par.values(par.theta0())
    # The start law passes through the two conditions' u_m (their geometric mean).
    got = [
        float(par.apply(vals, m, c)[0].flow.surface_velocity_at(geo.half_chord)) for c, m in conds
    ]
    assert np.sqrt(got[0] * got[1]) == pytest.approx(np.sqrt(0.17 * 0.1), rel=1e-6)
    # With no condition (a new drum condition), the law applies at that model's ω and fill.
    new = eqx.tree_at(lambda m: m.flow, model, make_flow(DrumGeometry(0.05, 0.2), 3.0, 0.8, 0.1))
    m, applied = par.apply(vals, new, None)
    law = par.surface.law(vals)
    assert "u_law_exponent" in applied
    assert float(m.flow.surface_velocity_at(m.geometry.half_chord)) == pytest.approx(
        float(law.u_m(m.geometry, 3.0)), rel=1e-12
    )
    assert m.flow.surface_floor


def _equal_profiles(tmp_path):
    """The three DEM runs cut to the same rows per kind, so that the training sets of all three
    folds share one problem structure (one compile)."""
    out = {}
    for name, src in RUNS.items():
        d = tmp_path / name
        d.mkdir()
        sv = pd.read_csv(src / "surface_velocity.csv")
        sv.to_csv(d / "surface_velocity.csv", index=False)
        ld = pd.read_csv(src / "layer_depths.csv")
        ld[ld.x_over_2L.round(3).isin([0.3, 0.5, 0.7])].to_csv(d / "layer_depths.csv", index=False)
        cp = pd.read_csv(src / "concentration_profiles.csv")
        cp[cp.x_over_2L.round(3).isin([0.3, 0.5])].to_csv(
            d / "concentration_profiles.csv", index=False
        )
        out[name] = d
    return out


def _coarse_main_job(tmp_path, use):
    dirs = _equal_profiles(tmp_path)
    text = MAIN_JOB.read_text()
    for name, d in dirs.items():
        rel = {"rpm14p87": "dem_14p87rpm", "rpm7p4": "dem_7p4rpm", "f18rpm9p25": "dem_f18_10rpm"}
        text = text.replace(f'"../{rel[name]}/profiles"', f'"{d}"')
    text = re.sub(r"^use = .*$", f"use = {json.dumps(use)}", text, flags=re.M)
    text += "\n[segregation]\nnx = 16\nn_active = 6\nn_passive = 6\n"
    cfg = tmp_path / "cv.toml"
    cfg.write_text(text)
    return cfg


def _validate(tmp_path, use, workers="1", edit=None):
    cfg = _coarse_main_job(tmp_path, use)
    if edit is not None:
        cfg.write_text(edit(cfg.read_text()))
    out = tmp_path / "cv"
    assert main(["validate", str(cfg), "--out", str(out), "--workers", workers, "--quiet"]) == 0
    res = json.loads((out / "validation.json").read_text())
    assert [f["left_out"] for f in res["folds"]] == ["rpm14p87", "rpm7p4", "f18rpm9p25"]
    for f in res["folds"]:
        assert f["left_out"] not in f["trained_on"] and len(f["trained_on"]) == 2
        assert set(f["metrics"]) == set(use)
        assert np.isfinite(f["metrics"]["delta"]["delta_error_pct_max"])
        names = set(f["fit"]["values"]) | set(f["fit"]["fixed"])
        assert all("train" not in n for n in names)
        assert {f"fill@{c}" for c in f["trained_on"]} <= names
    return res, out


@pytest.mark.slow
def test_validate_with_concentration_on_a_coarse_grid_in_two_processes(tmp_path):
    res, out = _validate(tmp_path, ["surface", "delta", "concentration"], workers="2")
    assert res["workers"] == 2
    for f in res["folds"]:
        c = f["metrics"]["concentration"]
        for k in ("peak_observed", "peak_predicted", "centroid_observed_y_over_Hw"):
            assert np.isfinite(c[k])
        assert 0.0 < c["centroid_predicted_y_over_Hw"] < 1.0
        assert c["centroid_predicted_sd_param"] > 0.0
        assert set(f["targets_met"]) == set(TARGETS)
    assert (out / "validate_f18rpm9p25.png").exists()


def test_validate_runs_end_to_end_on_a_coarse_grid(tmp_path, capsys):
    """The folds (258, 259 and 271 rows) run in one process as one structure: one compiled
    Levenberg-Marquardt step for all three."""
    from drumjax.fitting.objective import TRACES

    before = TRACES["lm"]
    # The 7.4 rpm run's speed and fill are given with errors, which its predictions carry.
    res, out = _validate(tmp_path, ["surface", "delta"], edit=_with_input_errors)
    assert res["one_structure"] is True and res["workers"] == 1
    assert TRACES["lm"] - before <= 1
    for f in res["folds"]:
        assert set(f["targets_met"]) == {"delta_error_pct"}
    n_rows = len((out / "validation_rows.csv").read_text().splitlines()) - 1
    assert set(res["coverage"]) == {"surface", "delta"}
    assert sum(c["n"] for c in res["coverage"].values()) == n_rows
    assert "Coverage of the predictive band" in (out / "report.md").read_text()
    assert "Widened for extrapolation" in (out / "report.md").read_text()
    assert set(res["coverage_extrapolating"]) == {"surface", "delta"}
    assert set(res["coverage_intervals"]) == {"surface", "delta"}
    assert "Intervals with the held-out misfit's tails" in (out / "report.md").read_text()
    ext = json.loads((out / "extrapolation.json").read_text())
    assert ext["validation"] == res["config"] and set(ext["points"]) == set(res["conditions"])
    assert all(0.0 < e["v"] <= 1.0 for e in ext["evidence"])
    # Each fold fits only the others: its law differs from the other folds'.
    laws = [f["fit"]["u_law"]["u_law_exponent"] for f in res["folds"]]
    assert len({round(v, 6) for v in laws}) == 3
    rows = pd.read_csv(out / "validation_rows.csv")
    assert set(rows.left_out) == set(res["conditions"])
    assert (rows.sd_predictive >= rows.sigma).all() and (rows.sd_param > 0).any()
    # The prediction is the model less the training fit's shared misfit, whose sd is a part
    # of the band; the band without it is the one the coverage "without" is measured on.
    assert (rows.sd_shared > 0).any() and (rows.shared_discrepancy != 0).any()
    np.testing.assert_allclose(
        rows.predicted, rows.predicted_model - rows.shared_discrepancy, rtol=1e-12, atol=1e-15
    )
    parts = ("sd_param", "sd_inputs", "tau", "tau_se", "sd_shared")
    np.testing.assert_allclose(rows.sd_model**2, sum(rows[p] ** 2 for p in parts), rtol=1e-10)
    plain = np.sqrt(rows.sd_predictive**2 - rows.sd_shared**2)
    np.testing.assert_allclose(
        rows.z_without_shared, (rows.predicted_model - rows.observed) / plain, rtol=1e-8
    )
    assert set(res["coverage_without_shared"]) == {"surface", "delta"}
    for f in ("report.md", "validation_metrics.csv", "validate_rpm7p4.png"):
        assert (out / f).exists(), f
    text = capsys.readouterr().out
    assert "left out rpm7p4:" in text and "delta error max" in text
    _predict_matches_validate(tmp_path, out, res, rows)


#: The measured-input errors given to the 7.4 rpm run in the cross-validation test.
INPUT_SD = {"rpm_sd": 0.15, "fill_sd": 0.004}


def _with_input_errors(text):
    head = '[[fit.condition]]\nname = "rpm7p4"\n'
    assert head in text
    extra = "".join(f"{k} = {v}\n" for k, v in INPUT_SD.items())
    return text.replace(head, head + extra)


def _predict_matches_validate(tmp_path, out, res, rows):
    """predict's bands, from a fold's own params.json at the left-out condition, are validate's
    predictive sd of the same rows less the rows' measurement σ (one rule, predictive_sd)."""
    from drumjax import load_model
    from drumjax.fitting import read_params
    from drumjax.fitting.bands import InputErrors, prediction_bands

    for f in res["folds"]:
        left = f["left_out"]
        rec = read_params(out / f"params_without_{left}.json")
        assert rec["validation_fold"]["left_out"] == left
        assert f["input_errors"]["rpm_sd"] == INPUT_SD["rpm_sd"] * (left == "rpm7p4")
        cond = next(c for c in rec["config"]["fit"]["conditions"] if c["name"] == left)
        text = (tmp_path / "cv.toml").read_text()
        text = text[: text.index("[fit]")]
        for key, v in (("rpm", cond["rpm"]), ("fill", cond["fill"])):
            text = re.sub(rf"^{key} = .*$", f"{key} = {v}", text, count=1, flags=re.M)
        toml = tmp_path / f"at_{left}.toml"
        toml.write_text(text + "\n[segregation]\nsolve = false\n")
        model = load_model(toml)[0]
        mine = rows[(rows.left_out == left) & (rows.kind == "delta")]
        inputs = InputErrors.from_mapping(INPUT_SD if left == "rpm7p4" else {}, "test")
        bands = prediction_bands(
            rec, model, condition=None, options=None, inputs=inputs, s=mine.x_over_2L
        )
        band = bands.flow["delta_observed_m"]
        want = np.sqrt(mine.sd_predictive**2 - mine.sigma**2)
        np.testing.assert_allclose(band["total"], want, rtol=0.01)
        np.testing.assert_allclose(band["parameters"], mine.sd_param, rtol=0.01)
        np.testing.assert_allclose(band["inputs"], mine.sd_inputs, rtol=0.01, atol=1e-12)
        np.testing.assert_allclose(band["shared"], mine.sd_shared, rtol=0.01, atol=1e-12)
        np.testing.assert_allclose(
            band["shared_mean"], mine.shared_discrepancy, rtol=0.01, atol=1e-12
        )
        assert (mine.sd_inputs > 0).all() == (left == "rpm7p4")
        # Widened by the calibration on the other folds alone, predict's band is validate's
        # widened band less σ, and v at the left-out condition is the fold's own.
        others = [_evidence_of(res, rows, g) for g in res["folds"] if g["left_out"] != left]
        cal = calibrate(others)
        names, fitted = fitted_coordinates(rec)
        assert left not in names and len(names) == len(f["trained_on"])
        v = cal.variance(model_coordinates(model), fitted)
        assert v == pytest.approx(cal.variance(f["groups"]["point"], f["groups"]["training"]))
        bands = prediction_bands(
            rec,
            model,
            condition=None,
            options=None,
            inputs=inputs,
            s=mine.x_over_2L,
            extrapolation=(cal, v),
        )
        band = bands.flow["delta_observed_m"]
        np.testing.assert_allclose(band["extrapolation"], mine.sd_extrapolation, rtol=0.01)
        want = np.sqrt(mine.sd_predictive_extrapolating**2 - mine.sigma**2)
        np.testing.assert_allclose(band["total"], want, rtol=0.01)
        # The intervals: the same tails scale predict's band and validate's.
        for lev, col in (
            ("68", "half_width_68_extrapolating"),
            ("95", "half_width_95_extrapolating"),
        ):
            ratio = mine[col] / mine.sd_predictive_extrapolating
            np.testing.assert_allclose(band[f"half_width_{lev}"], ratio * want, rtol=0.01)


def _evidence_of(res, rows, f):
    """A fold's held-out rows as the extrapolation's calibration reads them."""
    mine = rows[rows.left_out == f["left_out"]]
    return {
        "name": f["left_out"],
        "point": np.asarray(f["groups"]["point"]),
        "training": np.asarray(f["groups"]["training"]),
        "kind": mine.kind.to_numpy(str),
        "residual": (mine.predicted - mine.observed).to_numpy(),
        "sigma": mine.sigma.to_numpy(),
        "sd_model": mine.sd_model.to_numpy(),
    }


def test_validate_refuses_a_fit_that_cannot_transfer(tmp_path, capsys):
    cfg = _coarse_main_job(tmp_path, ["surface", "delta"])
    cfg.write_text(
        cfg.read_text().replace('surface_velocity = "law"', 'surface_velocity = "paper"')
    )
    out = tmp_path / "o"
    assert main(["validate", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "surface_velocity = 'paper' fits u_s per condition" in err and "Traceback" not in err
    assert not out.exists()


def test_validation_metrics_of_known_rows():
    """δ error in %, the mid-chord peak and centroid, and χ²/n against each error, by hand."""
    eta = np.array([0.1, 0.3, 0.5])
    rows = {
        "kind": np.array(["delta", "delta", "concentration", "concentration", "concentration"]),
        "x_over_2L": np.array([0.3, 0.95, 0.5, 0.5, 0.5]),
        "y_over_Hw": np.array([np.nan, np.nan, *eta]),
        "observed": np.array([0.010, 0.004, 0.2, 0.8, 0.1]),
        "predicted": np.array([0.011, 0.001, 0.3, 0.6, 0.1]),
        "sigma": np.array([0.001, 0.001, 0.1, 0.1, 0.1]),
        "tau": np.array([0.001, 0.001, 0.0, 0.0, 0.0]),
        "sd_param": np.zeros(5),
    }
    rows["sd_predictive"] = np.sqrt(rows["sigma"] ** 2 + rows["tau"] ** 2)
    Jp = np.zeros((5, 1))
    m = validation_metrics(rows, Jp, np.eye(1))
    # Only x/2L = 0.3 is inside 0.1-0.9: +10 %.
    assert m["delta"]["delta_error_pct_max"] == pytest.approx(10.0)
    assert m["delta"]["chi2_per_n_sigma"] == pytest.approx((1 + 9) / 2)
    assert m["delta"]["chi2_per_n_sigma_tau"] == pytest.approx((1 + 9) / 4)
    c = m["concentration"]
    assert c["peak_observed"] == 0.8 and c["peak_predicted"] == 0.6
    assert c["peak_error"] == pytest.approx(-0.2)
    assert c["centroid_observed_y_over_Hw"] == pytest.approx((0.02 + 0.24 + 0.05) / 1.1)
    assert c["centroid_predicted_y_over_Hw"] == pytest.approx((0.03 + 0.18 + 0.05) / 1.0)


def test_one_structure_needs_shared_parameters_and_every_kind_everywhere(tmp_path):
    from drumjax.fitting import load_fit_problem
    from drumjax.fitting.validate import shares_one_structure

    problem, _, _ = load_fit_problem(_coarse_main_job(tmp_path, ["surface", "delta"]))
    assert shares_one_structure(problem)
    c0 = problem.conditions[0]
    fewer = eqx.tree_at(lambda c: c.obs, c0, type(c0.obs)(c0.obs.rows[0]))
    assert not shares_one_structure(
        eqx.tree_at(lambda p: p.conditions, problem, (fewer, *problem.conditions[1:]))
    )


def test_wilson_interval_against_known_values():
    """Wilson's 95 % interval: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634] (Agresti &
    Coull 1998, Table 1 gives 0.2366 for 5/10), and it narrows as 1/sqrt(n)."""
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    lo, hi = wilson_interval(683, 1000)
    assert lo < 0.683 < hi and hi - lo == pytest.approx(
        2 * 1.96 * np.sqrt(0.683 * 0.317 / 1000), rel=0.01
    )
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_coverage_pools_the_folds_per_kind():
    """Standard normal z covers at the nominal rates; z of twice the spread, biased, does not,
    and the report says so."""
    rng = np.random.default_rng(3)
    good, wide = rng.standard_normal(4000), 2.0 * rng.standard_normal(300) - 0.5
    folds = [
        {"rows": {"z": good[:2500].tolist(), "kind": ["velocity"] * 2500}},
        {
            "rows": {
                "z": [*good[2500:], *wide],
                "kind": ["velocity"] * 1500 + ["delta"] * 300,
            }
        },
    ]
    cov = coverage(folds)
    assert set(cov) == {"velocity", "delta"} and cov["velocity"]["n"] == 4000
    v, d = cov["velocity"], cov["delta"]
    assert v["within_1sd_covers"] and v["within_2sd_covers"] and abs(v["mean_z"]) < 0.05
    assert v["ci95_1sd"][0] < 0.6827 < v["ci95_1sd"][1]
    assert v["within_1sd"] == pytest.approx(np.mean(np.abs(good) <= 1))
    assert not d["within_1sd_covers"] and d["within_1sd"] < 0.5
    assert d["mean_z"] == pytest.approx(np.mean(wide))
    from drumjax.fitting.validate import _coverage_md

    text = "\n".join(_coverage_md(cov))
    assert "- delta: " in text and "too narrow" in text and "biased (under)" in text
    assert "- velocity" not in text


def test_coverage_of_intervals_counts_errors_within_their_half_widths():
    """With half-width columns, "within 1 sd" and "within 2 sd" are within the 68.27 % and
    95.45 % intervals: t₃ misfit holds 68 % and 95 % of its draws inside its own quantiles,
    while read as ±1 and ±2 of its sd it holds about 80 % and 94 %."""
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(8)
    err = rng.standard_t(3.0, 5000)
    sd = np.full(err.size, np.sqrt(3.0))
    rows = {
        "kind": ["velocity"] * err.size,
        "predicted": err.tolist(),
        "observed": [0.0] * err.size,
        "z": (err / sd).tolist(),
        "h68": [stats.t.ppf(0.8413447460685429, 3.0)] * err.size,
        "h95": [stats.t.ppf(0.9772498680518208, 3.0)] * err.size,
    }
    plain = coverage([{"rows": rows}])["velocity"]
    assert not plain["within_1sd_covers"] and plain["within_1sd"] > 0.77
    got = coverage([{"rows": rows}], "z", ("h68", "h95"))["velocity"]
    assert got["within_1sd_covers"] and got["within_2sd_covers"]
    assert got["within_1sd"] == pytest.approx(np.mean(np.abs(err) <= rows["h68"][0]))
    assert got["mean_z"] == plain["mean_z"]


def test_the_mean_z_interval_is_over_folds():
    """Rows of one fold share its fit's errors: the mean z's interval is Student t's over the
    folds' own means (t_0.975 with 3 dof is 3.182), not the rows' binomial one."""
    means = [0.5, -0.1, 0.3, 0.9]
    folds = [
        {"left_out": f"c{i}", "rows": {"z": [m - 1.0, m + 1.0] * 50, "kind": ["surface"] * 100}}
        for i, m in enumerate(means)
    ]
    c = coverage(folds)["surface"]
    want = {f"c{i}": m for i, m in enumerate(means)}
    assert c["mean_z_by_fold"] == pytest.approx(want)
    half = 3.1824463 * np.std(means, ddof=1) / 2.0
    assert c["mean_z_fold_ci95"] == pytest.approx([0.4 - half, 0.4 + half], rel=1e-5)
    # One fold gives no interval over folds.
    assert "mean_z_fold_ci95" not in coverage(folds[:1])["surface"]


@pytest.fixture(scope="module")
def law_fit(tmp_path_factory):
    """A two-speed law fit (26 % fill, 14.5 and 7.2 rpm) to surface velocity and δ."""
    tmp = tmp_path_factory.mktemp("lawfit")
    cfg = _coarse_main_job(tmp, ["surface", "delta"])
    text = cfg.read_text()
    text = text[: text.index('[[fit.condition]]\nname = "f18rpm9p25"')]
    cfg.write_text(text)
    out = tmp / "fit"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 0
    return tmp, cfg, out


def _new_condition(tmp, cfg, name, rpm, fill, repose=26.0):
    """The fit's own config, its [fit] tables removed and [drum] set to a new condition."""
    text = cfg.read_text()
    text = text[: text.index("[fit]")]
    text = re.sub(r"^rpm = .*$", f"rpm = {rpm}", text, count=1, flags=re.M)
    text = re.sub(r"^fill = .*$", f"fill = {fill}", text, count=1, flags=re.M)
    text = re.sub(
        r"^repose_angle_deg = .*$", f"repose_angle_deg = {repose}", text, count=1, flags=re.M
    )
    text += "\n[segregation]\nsolve = false\n"
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


def _predict(tmp, toml, params, *extra):
    out = tmp / f"pred_{toml.stem}_{len(extra)}"
    assert (
        main(["predict", str(toml), "--params", str(params), "--out", str(out), "--quiet", *extra])
        == 0
    )
    return json.loads((out / "summary.json").read_text()), pd.read_csv(out / "flow_profiles.csv")


@eqx.filter_jit
def _model_reads(model, xp, xd, xs, bins):
    """δ and the departure-rule δ at predict's x, the rule at the fit's δ rows and the
    bin-averaged u_s at its surface rows, compiled (the rule's bisection is slow op by op)."""
    from drumjax.fitting import BinAverages

    f = model.flow
    return (
        f.delta(xp),
        f.departure_depth(xp),
        f.departure_depth(xd),
        BinAverages().surface(model, xs, bins),
    )


def test_predict_at_a_fitted_condition_reproduces_the_fit(law_fit):
    from drumjax import load_model
    from drumjax.fitting import apply_params

    tmp, cfg, fit = law_fit
    rec = json.loads((fit / "params.json").read_text())
    table = pd.read_csv(fit / "predicted_profiles.csv")
    for c in rec["config"]["fit"]["conditions"]:
        toml = _new_condition(
            tmp, cfg, f"at_{c['name']}", c["rpm"], c["fill"], c["repose_angle_deg"]
        )
        for extra in ((), ("--condition", c["name"])):
            summary, prof = _predict(tmp, toml, fit / "params.json", *extra)
            model, _ = apply_params(load_model(toml)[0], str(fit / "params.json"), *extra[1:])
            assert summary["delta_mid_m"] == pytest.approx(
                float(model.flow.delta(model.geometry.half_chord)), rel=1e-12
            )
            t = table[table.condition == c["name"]]
            # The fit read the model's δ by the analysis' departure rule, as predict's
            # delta_observed_m does, and its surface velocity as the average over each row's
            # bin (the analysis' top layer), not u_s(x).
            where = Path(cfg).parent / c["profiles_dir"]
            bins = read_profiles(where, ["surface"])[0].get("surface").depth_bins()
            td, ts = t[t.observation == "delta"], t[t.observation == "surface"]
            xp = prof.x_m.to_numpy()
            d, rule, rule_fit, us_fit = _model_reads(
                model, xp, td.x_m.to_numpy(), ts.x_m.to_numpy(), bins
            )
            # At the chord ends δ is zero to round-off (1e-17 m), which no relative test holds.
            np.testing.assert_allclose(prof.delta_m, np.asarray(d), atol=1e-12)
            np.testing.assert_allclose(prof.delta_observed_m, np.asarray(rule), atol=1e-12)
            # The rule's Newton step once left the bed at the chord ends (-h there).
            assert (prof.delta_observed_m >= 0).all()
            np.testing.assert_allclose(np.asarray(rule_fit), td.predicted, rtol=1e-10)
            np.testing.assert_allclose(np.asarray(us_fit), ts.predicted, rtol=1e-10)
            assert summary["stderr"]["delta_mid_m"] > 0
            # predict's observed u_s (the top layer's mean, as the analysis reads it) is what
            # the fit compared with the data; its point u_s(x) is not.
            s = ts.x_over_2L.to_numpy()
            obs = np.interp(s, prof.x_over_2L, prof.surface_velocity_observed_m_s)
            point = np.interp(s, prof.x_over_2L, prof.surface_velocity_m_s)
            err_obs = np.abs(obs - ts.predicted).mean()
            assert err_obs < 0.3 * np.abs(point - ts.predicted).mean()


def _bands(rec, model, s, **inputs):
    from drumjax.fitting.bands import InputErrors, prediction_bands

    return prediction_bands(
        rec, model, condition=None, options=None, inputs=InputErrors(**inputs), s=s
    ).flow


def test_the_fit_records_its_residuals_for_the_shared_misfit(law_fit):
    """params.json's shared misfit holds the fitted rows' model − data and σ_tot, as
    predicted_profiles.csv gives them, per kind, at their places in the bed."""
    tmp, cfg, fit = law_fit
    rec = json.loads((fit / "params.json").read_text())
    table = pd.read_csv(fit / "predicted_profiles.csv")
    kinds = rec["shared_discrepancy"]["kinds"]
    assert set(kinds) == {"surface", "delta"}
    for kind, k in kinds.items():
        t = table[table.observation == kind]
        assert k["coordinates"] == ["x_over_2L"]
        np.testing.assert_allclose(k["rows"]["residual"], t.predicted - t.measured, atol=1e-12)
        np.testing.assert_allclose(k["rows"]["sigma_total"], t.sigma_total, rtol=1e-12)
        np.testing.assert_allclose(k["rows"]["x_over_2L"], t.x_over_2L, atol=1e-9)
    # The effective rows of an AR(1) with the residuals' lag-1 autocorrelation, before and
    # after the shared misfit's mean is taken off.
    eff = rec["effective_rows"]
    assert set(eff) == set(rec["residual_autocorrelation"])
    for kind, e in eff.items():
        rho = rec["residual_autocorrelation"][kind]
        assert e["lag1"] == pytest.approx(rho) and e["rows"] == int(
            (table.observation == kind).sum()
        )
        assert e["n_effective"] == pytest.approx(e["rows"] * (1 - rho) / (1 + rho))
        r2 = e["lag1_less_shared"]
        assert -1 < r2 < 1 and e["n_effective_less_shared"] == pytest.approx(
            e["rows"] * (1 - r2) / (1 + r2)
        )


def test_each_error_source_widens_the_predictive_band(law_fit):
    """predict's band holds the parameters' covariance, the fit's discrepancy τ with its own
    error and its shared misfit (observed quantities only) and the measured inputs' errors:
    each switched on alone gives a band, and all of them add in quadrature."""
    import copy

    from drumjax import load_model
    from drumjax.fitting import read_params

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    assert rec["error_model"] == "discrepancy"
    model = load_model(_new_condition(tmp, cfg, "sources", 10.0, 0.22))[0]
    s = np.linspace(0.1, 0.9, 9)
    no_tau = {"discrepancy": {}, "discrepancy_stderr": {}, "shared_discrepancy": None}
    off = {**copy.deepcopy(rec), **no_tau}
    off["covariance_theta"] = np.zeros_like(np.asarray(rec["covariance_theta"])).tolist()
    params_only = {**copy.deepcopy(rec), **no_tau}
    tau_only = {**copy.deepcopy(off), "discrepancy": rec["discrepancy"]}
    tau_only["discrepancy_stderr"] = rec["discrepancy_stderr"]
    shared_only = {**copy.deepcopy(off), "shared_discrepancy": rec["shared_discrepancy"]}
    cols = ("delta_observed_m", "surface_velocity_observed_m_s", "delta_m")
    nothing = _bands(off, model, s)
    for k in cols:
        assert np.all(nothing[k]["total"] == 0.0)
    by = {
        "parameters": _bands(params_only, model, s),
        "discrepancy": _bands(tau_only, model, s),
        "shared": _bands(shared_only, model, s),
        "rpm": _bands(off, model, s, rpm=0.3),
        "fill": _bands(off, model, s, fill=0.01),
    }
    tau, se = rec["discrepancy"], rec["discrepancy_stderr"]
    for k in cols:
        for source, b in by.items():
            part = "inputs" if source in ("rpm", "fill") else source
            # A model quantity (δ itself) carries no discrepancy: no analysis measures it.
            if source in ("discrepancy", "shared") and k == "delta_m":
                assert np.all(b[k]["total"] == 0.0)
                continue
            # Where u_s sits on its zero-shear floor (the chord ends), δ = δ(Λ, geometry) does
            # not move with ω: there the model's δ has no rpm share.
            assert np.all(b[k]["total"] >= 0.0) and np.mean(b[k]["total"] > 0.0) > 0.6
            if k != "delta_m":
                assert np.all(b[k]["total"] > 0.0), (source, k)
            np.testing.assert_allclose(b[k]["total"], b[k][part], rtol=1e-12)
    kind = {"delta_observed_m": "delta", "surface_velocity_observed_m_s": "surface"}
    for k, kd in kind.items():
        np.testing.assert_allclose(by["discrepancy"][k]["total"], np.hypot(tau[kd], se[kd]))
    # ξ enters no prediction of this model (Eq. 6 is diagnosed only): its error adds nothing.
    xi = _bands(off, model, s, repose_angle_deg=2.0)
    assert all(np.all(xi[k]["total"] == 0.0) for k in cols)
    every = _bands(rec, model, s, rpm=0.3, fill=0.01)
    for k in cols:
        parts = [by[n][k]["total"] for n in by]
        np.testing.assert_allclose(every[k]["total"], np.sqrt(sum(p**2 for p in parts)))
        assert np.all(every[k]["total"] >= np.max(parts, axis=0))


def test_input_errors_propagate_as_central_differences(law_fit):
    """The inputs' part of the band is |∂y/∂rpm| rpm_sd and |∂y/∂fill| fill_sd, against
    central differences of predictions at rpm ± h and fill ± h, at fixed chord positions (m)."""
    from drumjax import load_model
    from drumjax.fitting import apply_params, read_params
    from drumjax.fitting.bands import flow_columns

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    rec["discrepancy"] = {}
    rec["covariance_theta"] = np.zeros_like(np.asarray(rec["covariance_theta"])).tolist()
    # Off the knots of Λ(s) and of the u_s shape: moving the fill moves s = x/2L across a
    # knot, where the model has a corner and a central difference averages its two slopes.
    s = np.asarray([0.15, 0.35, 0.55, 0.75, 0.85])
    rpm, fill = 10.0, 0.22
    base = load_model(_new_condition(tmp, cfg, "fd0", rpm, fill))[0]
    nominal = apply_params(base, rec)[0]
    two_l = 2.0 * float(nominal.geometry.half_chord)
    x, half = jnp.asarray(s * two_l), two_l / 80.0

    columns = eqx.filter_jit(flow_columns)

    def at(r, f):
        m = load_model(_new_condition(tmp, cfg, f"fd_{r:g}_{f:g}", r, f))[0]
        cols = columns(apply_params(m, rec)[0], x, jnp.asarray(half), jnp.asarray(0.004))
        return {k: np.asarray(v) for k, v in cols.items()}

    for which, h, sd in (("rpm", 0.01, {"rpm": 1.0}), ("fill", 1e-4, {"fill": 1.0})):
        up = at(rpm + h, fill) if which == "rpm" else at(rpm, fill + h)
        dn = at(rpm - h, fill) if which == "rpm" else at(rpm, fill - h)
        got = _bands(rec, base, s, **sd)
        for k in ("delta_observed_m", "surface_velocity_observed_m_s", "delta_m"):
            fd = np.abs(up[k] - dn[k]) / (2 * h)
            np.testing.assert_allclose(
                got[k]["inputs"], fd, rtol=2e-4, atol=1e-12, err_msg=f"{which} {k}"
            )


def test_predict_writes_each_part_of_its_bands(law_fit):
    tmp, cfg, fit = law_fit
    rec = json.loads((fit / "params.json").read_text())
    toml = _new_condition(tmp, cfg, "parts", 9.0, 0.24)
    text = toml.read_text().replace("[drum]\n", "[drum]\nrpm_sd = 0.2\nfill_sd = 0.005\n", 1)
    toml.write_text(text)
    summary, prof = _predict(tmp, toml, fit / "params.json")
    for stem, unit, kind in (
        ("delta_observed", "_m", "delta"),
        ("surface_velocity_observed", "_m_s", "surface"),
        ("delta", "_m", None),
        ("surface_velocity", "_m_s", None),
    ):
        tot, par, inp, sh = (
            prof[f"{stem}_sd{p}{unit}"].to_numpy()
            for p in ("", "_parameters", "_inputs", "_shared")
        )
        # (Within a bin of the chord ends the departure rule reads no layer: δ = 0 there.)
        assert np.mean(par > 1e-12) > 0.8 and np.mean(inp > 1e-12) > 0.5
        tau = np.hypot(rec["discrepancy"][kind], rec["discrepancy_stderr"][kind]) if kind else 0
        want = par**2 + inp**2 + tau**2 + sh**2
        np.testing.assert_allclose(tot**2, want, rtol=1e-10, atol=1e-30)
        # What an analysis measures is centred on the model less the shared misfit's mean;
        # the model's own quantities have no shared part and no expected column.
        assert (np.all(sh > 0) and f"{stem}_expected{unit}" in prof) == (kind is not None)
    bands = summary["bands"]
    assert bands["input_errors"] == {
        "rpm_sd": 0.2,
        "fill_sd": 0.005,
        "repose_angle_sd_deg": 0.0,
        "from": f"{toml} [drum]",
    }
    assert "rpm ± 0.2" in bands["contains"]["delta_observed_sd_m"][1]
    assert "delta τ" in bands["contains"]["delta_observed_sd_m"][2]
    assert "none" in bands["contains"]["delta_sd_m"][2]
    st, sp = summary["stderr"], summary["stderr_parameters"]
    assert st["delta_mid_m"] > sp["delta_mid_m"] > 0


@pytest.mark.slow
def test_concentration_bands_carry_the_inputs_through_the_steady_solve(law_fit):
    """The C field's band through the implicit steady solve: its inputs' part is the central
    difference of the solves at fill ± h (coarse grid; the cells move with the chord)."""
    from drumjax import load_model
    from drumjax.fitting import apply_params, read_params
    from drumjax.segregation import SegregationOptions, solve_steady

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    opts = SegregationOptions(nx=12, n_active=5, n_passive=5)
    fill, h = 0.24, 1e-5
    models = {
        f: load_model(_new_condition(tmp, cfg, f"c{f:g}", 9.0, f))[0]
        for f in (fill - h, fill, fill + h)
    }
    from drumjax.fitting.bands import InputErrors, prediction_bands

    got = prediction_bands(
        rec, models[fill], condition=None, options=opts, inputs=InputErrors(fill=1.0)
    )
    c = got.segregation["concentration"]
    # No concentration data in this fit, so no discrepancy of that kind.
    np.testing.assert_allclose(c["total"] ** 2, c["parameters"] ** 2 + c["inputs"] ** 2)
    assert c["parameters"].max() > 0
    up, dn = (
        np.asarray(solve_steady(apply_params(models[f], rec)[0], opts).concentration)
        for f in (fill + h, fill - h)
    )
    fd = np.abs(up - dn) / (2 * h)
    np.testing.assert_allclose(c["inputs"], fd, rtol=1e-4, atol=1e-6 * fd.max())
    # A log-odds fit's τ is in logit C: in C, its band is τ C(1 − C) (the delta method).
    logit_rec = {
        **rec,
        "config": {
            **rec["config"],
            "fit": {**rec["config"]["fit"], "use": ["surface", "delta", "concentration_logit"]},
        },
        "discrepancy": {**rec["discrepancy"], "concentration_logit": 0.4},
        "discrepancy_stderr": {**rec["discrepancy_stderr"], "concentration_logit": 0.1},
    }
    got = prediction_bands(
        logit_rec, models[fill], condition=None, options=opts, inputs=InputErrors(fill=1.0)
    )
    c2 = got.segregation["concentration"]
    conc = np.clip(
        np.asarray(solve_steady(apply_params(models[fill], rec)[0], opts).concentration), 0, 1
    )
    np.testing.assert_allclose(
        c2["discrepancy"], np.hypot(0.4, 0.1) * conc * (1 - conc), rtol=1e-8, atol=1e-14
    )
    np.testing.assert_allclose(
        c2["total"] ** 2, c["parameters"] ** 2 + c["inputs"] ** 2 + c2["discrepancy"] ** 2
    )
    assert "logit" in got.contents["concentration"][-1]
    # A shared concentration misfit is read at each cell's x/2L and y/H_w: its mean is taken
    # off in the expected C, its sd is a part of the band; the flow's values are kept.
    from drumjax.fitting.shared_discrepancy import SharedDiscrepancy

    s_, eta_ = (a.ravel() for a in np.meshgrid(np.linspace(0.1, 0.9, 5), np.linspace(0.1, 0.9, 5)))
    rows = {
        "kind": np.asarray(["concentration"] * s_.size),
        "x_over_2L": s_,
        "y_over_Hw": eta_,
        "residual": 0.05 * np.sin(np.pi * s_) * eta_,
        "sigma_total": np.full(s_.size, 0.01),
    }
    shared = SharedDiscrepancy.fit(rows)
    sh_rec = {**rec, "shared_discrepancy": shared.to_dict()}
    got = prediction_bands(
        sh_rec, models[fill], condition=None, options=opts, inputs=InputErrors(fill=1.0)
    )
    assert "summary" in got.values and "columns" in got.values
    c3 = got.segregation["concentration"]
    sol = solve_steady(apply_params(models[fill], rec)[0], opts)
    geo = models[fill].geometry
    at = {
        "x_over_2L": np.asarray(sol.grid.xc).ravel() / (2.0 * float(geo.half_chord)),
        "y_over_Hw": np.asarray(sol.grid.yc / geo.bed_depth(sol.grid.xc)).ravel(),
    }
    mu, sd = shared.at("concentration", at)
    np.testing.assert_allclose(c3["shared_mean"].ravel(), mu, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(c3["shared"].ravel(), sd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        c3["total"] ** 2, c["parameters"] ** 2 + c["inputs"] ** 2 + c3["shared"] ** 2
    )
    assert np.max(np.abs(mu)) > 0.01


def test_prediction_bands_widen_away_from_the_fitted_speeds(law_fit):
    tmp, cfg, fit = law_fit
    rel = {}
    for rpm in (3.0, 7.24, 10.0, 14.51, 30.0):
        s, prof = _predict(
            tmp, _new_condition(tmp, cfg, f"r{rpm:g}", rpm, 0.26), fit / "params.json"
        )
        rel[rpm] = s["stderr"]["surface_velocity_mid_m_s"] / s["surface_velocity_mid_m_s"]
        assert (prof.delta_sd_m[1:-1] > 0).all()
    # ln u_m is linear in ln ω with the two fitted speeds at 7.24 and 14.51 rpm: its variance
    # is smallest between them and grows outside.
    assert rel[3.0] > rel[7.24] and rel[30.0] > rel[14.51]
    assert rel[10.0] < max(rel[7.24], rel[14.51])


def test_an_extrapolation_calibration_widens_the_bands_with_distance(law_fit):
    """With an extrapolation.json, the observed columns' bands widen by √(1 + a² v): not at
    a fitted condition, a little between the fitted speeds, more the further beyond them;
    the model's own columns are not widened."""
    tmp, cfg, fit = law_fit
    cal = {
        "groups": ["ln_froude", "fill_over_0p1", "ln_radius_over_d", "ln_size_ratio"],
        "fill_scale": 0.1,
        "length": 0.5,
        "amplitude": {"surface": 2.0, "delta": 1.0},
        "tails": {"surface": {"scale": 0.6, "dof": 3.0}},
    }
    path = tmp / "extrapolation.json"
    path.write_text(json.dumps(cal))
    factor, vs = {}, {}
    for rpm in (7.24, 10.0, 20.0, 40.0):
        toml = _new_condition(tmp, cfg, f"x{rpm:g}", rpm, 0.26, repose=25.2)
        s, prof = _predict(tmp, toml, fit / "params.json", "--extrapolation", str(path))
        v = s["bands"]["extrapolation"]["v"]
        tot = prof.surface_velocity_observed_sd_m_s.to_numpy()
        ext = prof.surface_velocity_observed_sd_extrapolation_m_s.to_numpy()
        model = np.sqrt(tot**2 - ext**2)
        np.testing.assert_allclose(ext, 2.0 * np.sqrt(v) * model, rtol=1e-10, atol=1e-30)
        d_ext = prof.delta_observed_sd_extrapolation_m.to_numpy()
        d_tot = prof.delta_observed_sd_m.to_numpy()
        np.testing.assert_allclose(
            d_ext, np.sqrt(v) * np.sqrt(d_tot**2 - d_ext**2), rtol=1e-10, atol=1e-30
        )
        assert (prof.delta_sd_extrapolation_m == 0).all()
        assert "extrapolation" in s["bands"]["contains"]["surface_velocity_observed_sd_m_s"][-2]
        # u_s's intervals are 0.6 t₃'s quantiles times its sd (t₃⁻¹(Φ(1)) = 1.1969 and
        # t₃⁻¹(Φ(2)) = 3.3068, scipy); δ, without tails, keeps 1 and 2 sd.
        for lev, q in (("68", 1.19688), ("95", 3.30682)):
            got = prof[f"surface_velocity_observed_half_width_{lev}_m_s"].to_numpy()
            np.testing.assert_allclose(got, 0.6 * q * tot, rtol=2e-5)
        np.testing.assert_array_equal(prof.delta_observed_half_width_68_m, d_tot)
        np.testing.assert_array_equal(prof.delta_observed_half_width_95_m, 2.0 * d_tot)
        assert "t_ν" in s["bands"]["contains"]["surface_velocity_observed_sd_m_s"][-1]
        factor[rpm], vs[rpm] = float(np.median(tot / model)), v
    # 7.24 rpm at 26 % fill is (nearly) a fitted condition; 10 rpm lies between the two fitted
    # speeds (7.24 and 14.51); 20 and 40 rpm lie beyond them.
    assert vs[7.24] < 0.02 and vs[10.0] < vs[20.0] < vs[40.0]
    assert factor[7.24] < factor[10.0] < factor[20.0] < factor[40.0] < np.sqrt(5.0) + 1e-9


def test_froude_laws_scale_the_prefactors_at_every_condition():
    """With the group "prefactor_froude" freed, k = k_ref (Fr/Fr_ref)^a for k_D and k_p, in
    each condition's own Fr = ω²R/g and at a new condition; without it, no such parameters."""
    import equinox as eqx

    from drumjax.fitting import FROUDE_NAMES, Parametrisation
    from drumjax.transfer import FROUDE_REF

    model = paper_model()
    geo = DrumGeometry(0.05, 0.26)
    conds = [
        (k, eqx.tree_at(lambda m: m.flow, model, make_flow(geo, w, 0.8, 0.15, True)))
        for k, w in (("a", 1.5), ("b", 0.75))
    ]
    free = ("Lambda", "u_s", "diffusion_prefactor", "percolation_prefactor")
    plain = build_parametrisation(conds, surface="law", free=free)
    assert not set(FROUDE_NAMES) & {p.name for p in plain.params}
    par = build_parametrisation(conds, surface="law", free=(*free, "prefactor_froude"))
    assert set(FROUDE_NAMES) <= set(par.names())
    vals = par.values(par.theta0())
    # The start is a = 0: the prefactors are the base's, at every condition.
    for c, m in conds:
        got = par.apply(vals, m, c)[0]
        assert float(got.diffusion.prefactor) == pytest.approx(float(vals["diffusion_prefactor"]))
    vals = {**vals, FROUDE_NAMES[0]: jnp.asarray(0.5), FROUDE_NAMES[1]: jnp.asarray(-0.3)}
    new = eqx.tree_at(lambda m: m.flow, model, make_flow(geo, 3.0, 0.8, 0.15, True))
    for c, m in (*conds, (None, new)):
        got, applied = par.apply(vals, m, c)
        fr = float(m.flow.omega) ** 2 * 0.05 / 9.81 / FROUDE_REF
        assert set(FROUDE_NAMES) <= set(applied)
        assert float(got.diffusion.prefactor) == pytest.approx(
            float(vals["diffusion_prefactor"]) * fr**0.5, rel=1e-12
        )
        assert float(got.percolation.prefactor) == pytest.approx(
            float(vals["percolation_prefactor"]) * fr**-0.3, rel=1e-12
        )
    # params.json's parametrisation applies them the same way.
    back = Parametrisation.from_dict(par.to_dict())
    a = par.apply(vals, new, None)[0].percolation.prefactor
    assert float(back.apply(vals, new, None)[0].percolation.prefactor) == float(a)


def test_froude_laws_need_concentration_data(tmp_path, capsys):
    text = MAIN_JOB.read_text().replace("../", str(MAIN_JOB.parents[1]) + "/")
    text = re.sub(r"^use = .*$", 'use = ["velocity", "surface", "delta"]', text, flags=re.M)
    text = text.replace("[fit]\n", '[fit]\nfree = ["Lambda", "u_s", "prefactor_froude"]\n', 1)
    cfg = tmp_path / "fr.toml"
    cfg.write_text(text)
    assert main(["fit", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "prefactor_froude only acts on concentration" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_per_condition_prefactors_apply_per_condition_and_do_not_transfer(tmp_path, capsys):
    import equinox as eqx

    from drumjax.fitting import Parametrisation

    model = paper_model()
    conds = [("a", model), ("b", model)]
    free = ("Lambda", "diffusion_prefactor", "percolation_prefactor")
    par = build_parametrisation(conds, free=free, share_prefactors=False)
    assert {"diffusion_prefactor@a", "percolation_prefactor@b"} <= set(par.names())
    assert "diffusion_prefactor" not in par.names()
    vals = {**par.values(par.theta0()), "diffusion_prefactor@b": jnp.asarray(2.5)}
    got, applied = par.apply(vals, model, "b")
    assert float(got.diffusion.prefactor) == 2.5 and "diffusion_prefactor@b" in applied
    assert float(par.apply(vals, model, "a")[0].diffusion.prefactor) == pytest.approx(1.0)
    # Without a condition the base's prefactors stay; the round trip keeps the flag.
    base = eqx.tree_at(lambda m: m.diffusion.prefactor, model, jnp.asarray(0.7))
    assert float(par.apply(vals, base, None)[0].diffusion.prefactor) == pytest.approx(0.7)
    assert not Parametrisation.from_dict(par.to_dict()).share_prefactors
    cfg = _coarse_main_job(tmp_path, ["surface", "delta", "concentration"])
    cfg.write_text(cfg.read_text().replace("[fit]\n", "[fit]\nshare_prefactors = false\n", 1))
    assert main(["validate", str(cfg), "--out", str(tmp_path / "cv")]) == 2
    err = capsys.readouterr().err
    assert "share_prefactors = false" in err and "Traceback" not in err


def test_fold_workers_use_the_parents_compilation_cache(tmp_path):
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from drumjax.compile_cache import cache_in_use
    from drumjax.fitting import validate

    cache_dir, min_s = str(tmp_path / "jax-cache"), 2.5
    with ProcessPoolExecutor(
        1,
        mp_context=get_context("spawn"),
        initializer=validate._worker_start,
        initargs=(cache_dir, min_s),
    ) as pool:
        assert pool.submit(cache_in_use).result() == cache_dir
    with ProcessPoolExecutor(
        1,
        mp_context=get_context("spawn"),
        initializer=validate._worker_start,
        initargs=(None, min_s),
    ) as pool:
        assert pool.submit(cache_in_use).result() is None


# --- end to end from simulated tracers, no inverse crime ---------------------------------------


@pytest.fixture(scope="module")
def synthetic_coverage():
    """scripts/synthetic_coverage.py over 20 seeds (about 24 min on 2 cores): tracers of a
    truth richer than the fitted model (creeping bed, skewed u_s, heavy-tailed noise), each
    seed's three conditions analysed and cross-validated."""
    import importlib.util

    from helpers import ROOT

    spec = importlib.util.spec_from_file_location(
        "synthetic_coverage", ROOT / "scripts" / "synthetic_coverage.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.run(20, say=None)


@pytest.mark.slow
def test_simulated_tracers_run_through_analyse_fit_and_validate(synthetic_coverage):
    res = synthetic_coverage
    assert res["not_converged"] == 0
    # A seed may fail only as a fit that says where its model is singular, never as a crash.
    for f in res["failed_seeds"]:
        assert "singular" in f["error"], f
    ran = 20 - len(res["failed_seeds"])
    for kind in ("velocity", "surface", "delta"):
        c = res["coverage_extrapolating"][kind]
        assert c["seeds"] == ran and c["n"] >= ran * 3 * 3, kind
        # Loose: the widened band (predict --extrapolation's) and its intervals are of the
        # right size to within a factor; the nominal test is below.
        assert 0.5 < c["within_1sd"] < 0.95 and c["within_2sd"] > 0.85, (kind, c)
        c = res["coverage_intervals"][kind]
        assert 0.5 < c["within_1sd"] < 0.95 and c["within_2sd"] > 0.85, (kind, c)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="not met (docs/fitting.md, 'End to end from simulated tracers'): predict's "
    "68.27 % / 95.45 % intervals hold velocity's held-out rows 65.3 % / 93.3 % (seed "
    "interval +-0.8 and +-1.0 points) and delta's 93 % / 100 % (too few rows for tails; the "
    "kept tau counts the shared variance twice); u_s covers",
)
def test_bands_cover_at_their_nominal_rates_on_simulated_tracers(synthetic_coverage):
    """Over 20 seeds, per kind: the nominal 68.3 % and 95.4 % inside the seeds' 95 %
    interval of the fraction within the 68.27 % and 95.45 % intervals predict gives with
    validate's extrapolation.json, and |mean z| <= 0.3."""
    assert not synthetic_coverage["failed_seeds"]
    for kind, c in synthetic_coverage["coverage_intervals"].items():
        assert c["within_1sd_covers"] and c["within_2sd_covers"], (kind, c)
        assert abs(c["mean_z"]) <= 0.3, (kind, c)


def test_predict_traces_its_band_programs_without_host_callbacks(law_fit, monkeypatch):
    """A program with a host callback is never stored by the compilation cache: predict's
    forward-mode band program is traced with equinox's checks as NaN (so a warm predict loads
    it), and a non-finite output or derivative is an error that names it."""
    from equinox import _errors

    from drumjax import load_model
    from drumjax.errors import ComputationError
    from drumjax.fitting import bands, read_params

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    model = load_model(_new_condition(tmp, cfg, "callback_free", 10.0, 0.22))[0]
    seen = []
    original = bands._flow_jacobian

    def spy(*a, **k):
        seen.append(_errors.EQX_ON_ERROR)
        return original(*a, **k)

    monkeypatch.setattr(bands, "_flow_jacobian", spy)
    _bands(rec, model, np.linspace(0.1, 0.9, 5))
    assert seen == ["nan"] and _errors.EQX_ON_ERROR != "nan"
    with pytest.raises(ComputationError, match=r"not finite in 1 output.*\['delta_m'\]"):
        bands._finite("flow", {"delta_m": np.array([1.0, np.nan])}, {"u": 1.0}, "c")
    with pytest.raises(ComputationError, match=r"^the segregation prediction is not finite"):
        bands._finite("segregation", {"C": np.ones(2)}, {"u": np.inf}, None)


def test_predicts_band_program_is_stored_once_and_loaded_after(law_fit, monkeypatch, tmp_path):
    """With the program store on, predict's flow band program is traced and stored once; a
    fresh process (here: the store's memory cleared) loads it and gives the same bits, and
    both give the bands of the program traced without the store, to round-off (XLA fuses the
    exported program apart from the rest)."""
    from drumjax import compile_cache, load_model
    from drumjax.fitting import bands, read_params

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    model = load_model(_new_condition(tmp, cfg, "stored", 10.0, 0.22))[0]
    s = np.linspace(0.1, 0.9, 5)
    plain = _bands(rec, model, s, rpm=0.1)
    program = bands._flow_jacobian
    monkeypatch.setattr(compile_cache, "stored_programs_dir", lambda: tmp_path)
    monkeypatch.setattr(program, "_memo", {})
    monkeypatch.setattr(program, "counts", {"traced": 0, "loaded": 0, "plain": 0})
    first = _bands(rec, model, s, rpm=0.1)
    assert program.counts == {"traced": 1, "loaded": 0, "plain": 0}
    program._memo.clear()
    again = _bands(rec, model, s, rpm=0.1)
    assert program.counts == {"traced": 1, "loaded": 1, "plain": 0}
    assert first.keys() == again.keys() == plain.keys()
    for k in plain:
        for part in plain[k]:
            np.testing.assert_array_equal(again[k][part], first[k][part])
            scale = np.abs(plain[k][part]).max()
            np.testing.assert_allclose(first[k][part], plain[k][part], atol=1e-12 * scale)


def test_predicts_flow_outputs_read_the_layer_once_per_function(monkeypatch):
    # Each read of FlowModel.layer copies the rheology's roots (and their tangents) into
    # predict's band program: its columns read it once, at x and at the bin averages' columns
    # together; the headline scalars once at mid-chord; the turnover times once, at the
    # interface influx's nodes.
    from helpers import count_layer_reads, paper_model

    from drumjax import forward_summary
    from drumjax import turnover as tv
    from drumjax.fitting.bands import flow_columns

    model = paper_model()
    calls = count_layer_reads(monkeypatch)
    x = jnp.linspace(0.1, 0.9, 5) * 2.0 * model.geometry.half_chord
    cols = jax.eval_shape(lambda m: flow_columns(m, x, 0.002), model)
    assert len(calls) == 1 and calls[0][0] > x.shape[0]
    assert set(cols) >= {"delta_m", "delta_observed_m", "surface_velocity_observed_m_s"}
    calls.clear()
    # A static profile length no other test uses, so that the compiled summary is traced here.
    jax.eval_shape(lambda m: forward_summary(m, 37), model)
    assert calls == [()]
    calls.clear()
    jax.eval_shape(lambda m: tv.turnover_times(m.flow, 0.2, 0.3), model)
    assert len(calls) == 1


def test_the_bands_steady_solution_is_the_primal_solve(law_fit, monkeypatch):
    """predict takes the steady solution and every steady output from the segregation bands'
    program, which solved it on the way: the same field, grid and outputs as a solve of the
    fitted model, and no second solve."""
    from drumjax import load_model
    from drumjax import predict as pr
    from drumjax.fitting import apply_params, read_params
    from drumjax.fitting.bands import InputErrors, band_solution, prediction_bands
    from drumjax.segregation import SegregationOptions, solve_steady, steady_outputs

    tmp, cfg, fit = law_fit
    rec = read_params(fit / "params.json")
    opts = SegregationOptions(nx=12, n_active=5, n_passive=5)
    model = load_model(_new_condition(tmp, cfg, "primal", 9.0, 0.24))[0]
    got = prediction_bands(rec, model, condition=None, options=opts, inputs=InputErrors())
    sol = band_solution(got.values, opts)
    ref = solve_steady(apply_params(model, rec)[0], opts)
    np.testing.assert_allclose(sol.concentration, ref.concentration, rtol=1e-12, atol=1e-14)
    for a, b in zip(sol.grid[:6], ref.grid[:6], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-16)
    assert sol.grid.n_active == ref.grid.n_active
    assert int(sol.steps) == int(ref.steps) and sol.result == ref.result
    want = steady_outputs(ref, apply_params(model, rec)[0])
    assert set(got.values["steady"]) == set(want)
    for k, v in want.items():
        assert float(got.values["steady"][k]) == pytest.approx(float(v), rel=1e-10, abs=1e-15), k
    assert band_solution({"columns": {}}, opts) is None
    # predict's segregation step then solves nothing.
    monkeypatch.setattr("drumjax.segregation.solve_steady", None)
    summary, tables = {"half_chord_m": float(model.geometry.half_chord)}, {}
    out = pr._segregation(model, opts, summary, tables, got, None)
    np.testing.assert_array_equal(out.concentration, sol.concentration)
    assert summary["peak_concentration"] == float(got.values["steady"]["peak_concentration"])
