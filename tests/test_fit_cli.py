"""`drumjax fit` on the shipped DEM profiles, `predict --params`, and input errors."""

import json
from pathlib import Path

import pytest

import drumjax as dj
from drumjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "data" / "examples" / "dem_14p87rpm_fit.toml"
PROFILES = ROOT / "data" / "dem_14p87rpm" / "profiles"


def _quick(text):
    """The example without its profile likelihood (11 refits), for speed."""
    return text.replace('profile_parameter = "u_m_m_s"', "").replace(
        "../dem_14p87rpm", str(CFG.parent.parent / "dem_14p87rpm")
    )


def test_fit_dem_example_and_predict_from_its_params(tmp_path):
    cfg = tmp_path / "dem.toml"
    cfg.write_text(_quick(CFG.read_text()))
    out = tmp_path / "fit"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 0
    p = json.loads((out / "params.json").read_text())
    assert p["converged"] and p["model_evaluations"] == p["steps"] + 1
    for k in range(5):
        name = p["names"][k]
        assert 0.6 < p["values"][name] < 0.95 and 0 < p["stderr"][name] < 0.1
    assert 0.1 < p["values"]["u_m_m_s"] < 0.25
    assert set(p["input_sha256"]) == {
        "dem/velocity_profiles.csv",
        "dem/surface_velocity.csv",
        "dem/layer_depths.csv",
    }
    for f in (
        "report.md",
        "predicted_profiles.csv",
        "velocity_profiles_fit.png",
        "lambda_us_fit.png",
        "residuals.png",
    ):
        assert (out / f).exists(), f
    # An existing folder is overwritten only with --force.
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 2
    # predict with the fitted values: Λ(x/2L = 0.5) and u_m come from the fit.
    pred = tmp_path / "pred"
    src = ROOT / "data" / "examples" / "ding2002_9p6rpm.toml"
    text = src.read_text().replace("[segregation]", "[segregation]\nsolve = false")
    if "[segregation]" not in text:
        text += "\n[segregation]\nsolve = false\n"
    pc = tmp_path / "p.toml"
    pc.write_text(text)
    assert main(["predict", str(pc), "--out", str(pred), "--params", str(out / "params.json")]) == 0
    s = json.loads((pred / "summary.json").read_text())
    assert s["Lambda_mid"] == pytest.approx(p["values"]["Lambda[0.5]"], rel=1e-9)
    assert s["surface_velocity_mid_m_s"] == pytest.approx(p["values"]["u_m_m_s"], rel=1e-9)
    assert "u_m_m_s" in s["params_from"]["applied"]
    assert (
        main(
            [
                "predict",
                str(pc),
                "--out",
                str(tmp_path / "q"),
                "--params",
                str(out / "params.json"),
                "--condition",
                "nope",
            ]
        )
        == 2
    )


@pytest.mark.parametrize(
    "old, new, expect",
    [
        (
            'surface_velocity = "paper"',
            'surface_velocityy = "paper"',
            "unknown key 'surface_velocityy'",
        ),
        ('use = ["velocity", "surface", "delta"]', 'use = ["speed"]', "use entry 'speed'"),
        ('surface_velocity = "paper"', 'free = ["diffusion_prefactor"]', "add 'concentration'"),
        ('surface_velocity = "paper"', 'free = ["lambda"]', "unknown parameter 'lambda'"),
        ('surface_velocity = "paper"', 'fixed = ["Lambda", "u_s"]', "all parameters are fixed"),
        ('surface_velocity = "paper"', "[fit.priors]\nu_m_m_s = [0.1, -1]", "sd > 0"),
        ('optimizer = "lm"', 'optimizer = "bfgs"', "must be one of lm, lbfgs, adam"),
        ('profile_parameter = "u_m_m_s"', 'profile_parameter = "k"', "not a free parameter"),
        ('profiles_dir = "../dem_14p87rpm/profiles"', 'profiles_dir = "nowhere"', "no velocity"),
        ("d_small_m = 1.5e-3", "d_small_m = 4e-3", "must be smaller than d_large_m"),
        ("[fit]", "[segregation]\nnx = 4096\nn_active = 512\nn_passive = 512\n[fit]", "GiB"),
    ],
)
def test_fit_bad_configs(tmp_path, capsys, old, new, expect):
    text = CFG.read_text()
    assert old in text
    cfg = tmp_path / "bad.toml"
    cfg.write_text(
        text.replace(old, new).replace("../dem_14p87rpm", str(CFG.parent.parent / "dem_14p87rpm"))
    )
    out = tmp_path / "o"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    assert not out.exists()


def _with_profiles(tmp_path, velocity_text):
    prof = tmp_path / "profiles"
    prof.mkdir()
    for name in ("surface_velocity.csv", "layer_depths.csv"):
        (prof / name).write_text((PROFILES / name).read_text())
    (prof / "velocity_profiles.csv").write_text(velocity_text)
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        _quick(CFG.read_text()).replace(
            f'"{CFG.parent.parent / "dem_14p87rpm"}/profiles"', f'"{prof}"'
        )
    )
    return cfg


@pytest.mark.parametrize(
    "text, expect",
    [
        ("x_over_2L,x_m,y_m,species,u_m_s,u_err_m_s\n", "empty profile file"),
        ("", "empty profile file"),
        ("x_over_2L,x_mm,y_mm,species,u_m_s\n0.5,45.0,3.0,all,0.1\n", "'x_mm' is not in SI"),
        ("x_over_2L,x_m,y_m,species,u_mm_s\n0.5,0.045,0.003,all,100\n", "'u_mm_s' is not in SI"),
        ("x_over_2L,x_m,y_m,species,speed\n0.5,0.045,0.003,all,0.1\n", "missing column 'u_m_s'"),
        (
            "x_over_2L,x_m,y_m,species,u_m_s\n0.5,0.045,0.003,all,0.1\n0.5,0.045,0.004,all,0.0x5\n",
            "line 3, column 'u_m_s': value '0.0x5' is not a number (1 row like this)",
        ),
    ],
)
def test_fit_bad_profile_files(tmp_path, capsys, text, expect):
    cfg = _with_profiles(tmp_path, text)
    out = tmp_path / "o"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert expect in err and "velocity_profiles.csv" in err and "Traceback" not in err
    assert not out.exists()


def test_profile_table_that_is_a_folder(tmp_path, capsys):
    cfg = _with_profiles(tmp_path, "x")
    (tmp_path / "profiles" / "velocity_profiles.csv").unlink()
    (tmp_path / "profiles" / "velocity_profiles.csv").mkdir()
    assert main(["fit", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "velocity_profiles.csv: is a folder" in err and "Traceback" not in err


def test_main_job_config_loads():
    from drumjax.fitting import load_fit_problem

    prob, cfg, hashes = load_fit_problem(ROOT / "data" / "examples" / "dem_two_rpm_fit.toml")
    assert [c.name for c in prob.conditions] == ["rpm14p87", "rpm7p4", "f18rpm9p25"]
    names = prob.par.names()
    # One shared u_m law, no per-run u_m: the fit carries to new conditions.
    assert "u_law_ref_m_s" in names and "u_law_exponent" in names and "Lambda[0.5]" in names
    assert not any(n.startswith("u_m_m_s") for n in names)
    assert "diffusion_prefactor" in names and "percolation_prefactor" in names
    assert cfg["fit"]["error_model"] == "discrepancy"
    assert prob.kinds() == ["velocity", "surface", "delta", "concentration"]
    assert len(hashes) == 12
    omegas = [float(c.base.flow.omega) for c in prob.conditions]
    assert omegas[0] == pytest.approx(14.509 * 2 * 3.141592653589793 / 60)


def test_condition_can_name_an_analyse_output_folder(tmp_path):
    import hashlib
    import json
    import math
    import shutil

    from drumjax.fitting import load_fit_problem

    out = tmp_path / "dem14"
    out.mkdir()
    for f in PROFILES.iterdir():
        shutil.copy(f, out / f.name)
    summary = {"rpm_measured": 14.509, "sense": "ccw", "fill": 0.251, "repose_angle_deg": 28.19}
    (out / "summary.json").write_text(json.dumps(summary))
    text = (ROOT / "data" / "examples" / "dem_two_rpm_fit.toml").read_text()
    head = text[: text.index("[[fit.condition]]")]
    cfg = tmp_path / "c.toml"
    cfg.write_text(head + '[[fit.condition]]\nname = "a"\nanalysis = "dem14"\nfill = 0.26\n')
    prob, cfg_out, hashes = load_fit_problem(cfg)
    base = prob.conditions[0].base
    assert float(base.flow.omega) == pytest.approx(14.509 * 2 * math.pi / 60)
    assert float(base.geometry.fill) == pytest.approx(0.26)  # given here: wins
    assert math.degrees(float(base.repose_angle)) == pytest.approx(28.19)
    assert cfg_out["fit"]["conditions"][0]["sense"] == "ccw"
    digest = hashlib.sha256((out / "summary.json").read_bytes()).hexdigest()
    assert hashes["a/summary.json"] == digest
    cfg.write_text(head + '[[fit.condition]]\nname = "a"\nanalysis = "nowhere"\n')
    with pytest.raises(dj.ConfigError, match="analysis = .*nowhere.*: no such folder"):
        load_fit_problem(cfg)
    cfg.write_text(head + '[[fit.condition]]\nname = "a"\nanalysis = "dem14"\nprofiles_dir = "x"\n')
    with pytest.raises(dj.ConfigError, match="exactly one of profiles_dir and analysis"):
        load_fit_problem(cfg)


def _with_depths(tmp_path, threshold=None, extra=""):
    import pandas as pd

    tmp_path.mkdir(exist_ok=True)
    cfg = _with_profiles(tmp_path, (PROFILES / "velocity_profiles.csv").read_text())
    if threshold is not None:
        t = pd.read_csv(PROFILES / "layer_depths.csv")
        t["delta_threshold"] = threshold
        t.to_csv(tmp_path / "profiles" / "layer_depths.csv", index=False)
    cfg.write_text(cfg.read_text().replace("[fit]", "[fit]\n" + extra, 1))
    return cfg


def test_the_model_delta_is_read_by_the_tables_threshold_rule(tmp_path):
    """δ data are compared with the model's δ read by the analysis' departure rule, at the θ
    the table records; the threshold systematic is then no error of the comparison. With
    delta_definition = "interface" the model's y = δ(x) is compared and it is added."""
    import numpy as np
    import pandas as pd

    from drumjax.fitting import DepartureDepth, InterfaceDepth, load_fit_problem

    t = pd.read_csv(PROFILES / "layer_depths.csv").dropna(subset=["delta_m"])
    prob, _, _ = load_fit_problem(_with_depths(tmp_path / "a", 0.2))
    c = prob.conditions[0]
    assert c.delta_rule == DepartureDepth(0.2)
    np.testing.assert_allclose(c.obs.get("delta").sigma, t["delta_err_m"])
    x = np.asarray(c.obs.get("delta").x)
    assert np.all(np.asarray(c.delta_rule(c.base.flow, x)) < np.asarray(c.base.flow.delta(x)))
    prob, _, _ = load_fit_problem(
        _with_depths(tmp_path / "b", None, 'delta_definition = "interface"\n')
    )
    c = prob.conditions[0]
    assert c.delta_rule == InterfaceDepth()
    np.testing.assert_allclose(
        c.obs.get("delta").sigma, np.hypot(t["delta_err_m"], np.nan_to_num(t["delta_sys_m"]))
    )
    prob, _, _ = load_fit_problem(_with_depths(tmp_path / "c"))
    assert prob.conditions[0].delta_rule == DepartureDepth(0.1)


def test_a_threshold_that_contradicts_the_table_is_refused(tmp_path, capsys):
    cfg = _with_depths(tmp_path, 0.2, "delta_threshold = 0.1\n")
    out = tmp_path / "o"
    assert main(["fit", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "delta_threshold = 0.1" in err and "layer_depths.csv" in err and "0.2" in err
    assert "Traceback" not in err and not out.exists()
