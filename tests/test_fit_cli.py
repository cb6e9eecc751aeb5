"""`drumjax fit` on the shipped DEM profiles, and its input errors."""

import json
from pathlib import Path

import pytest

from drumjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "data" / "examples" / "dem_14p87rpm_fit.toml"


def test_fit_dem_example(tmp_path):
    out = tmp_path / "fit"
    assert main(["fit", str(CFG), "--out", str(out)]) == 0
    p = json.loads((out / "params.json").read_text())
    assert p["converged"]
    for k in range(5):
        name = p["names"][k]
        assert 0.6 < p["values"][name] < 0.95 and 0 < p["stderr"][name] < 0.1
    assert 0.1 < p["values"]["u_m_m_s"] < 0.25
    assert (out / "report.md").exists() and (out / "velocity_profiles_fit.png").exists()
    # An existing folder is overwritten only with --force.
    assert main(["fit", str(CFG), "--out", str(out)]) == 2


@pytest.mark.parametrize(
    "old, new, expect",
    [
        ("surface_velocity = true", "surface_velocityy = true", "unknown key 'surface_velocityy'"),
        ('use = ["velocity", "surface", "delta"]', 'use = ["speed"]', "use entry 'speed'"),
        ("surface_velocity = true", "fit_prefactors = true", "needs 'concentration'"),
        ('profiles_dir = "../dem_14p87rpm/profiles"', 'profiles_dir = "nowhere"', "no velocity"),
        ('"surface", "delta"]', '"surface", "delta", "concentration"]', "does not work yet"),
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
    assert main(["fit", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    assert not out.exists()


def test_fit_empty_profile_file(tmp_path, capsys):
    prof = tmp_path / "profiles"
    prof.mkdir()
    src = CFG.parent.parent / "dem_14p87rpm" / "profiles"
    for name in ("surface_velocity.csv", "layer_depths.csv"):
        (prof / name).write_text((src / name).read_text())
    (prof / "velocity_profiles.csv").write_text("x_over_2L,x_m,y_m,species,u_m_s,u_err_m_s\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text(CFG.read_text().replace('"../dem_14p87rpm/profiles"', f'"{prof}"'))
    assert main(["fit", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "empty profile file" in capsys.readouterr().err
