import json
import subprocess
import sys
from pathlib import Path

import pytest

from drumjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data" / "examples"


SMALL_GRID = "\n[segregation]\nnx = 32\nn_active = 8\nn_passive = 8\n"


def small(tmp_path, name):
    """The example config on a coarse segregation grid (the default 128 x 64 is slower)."""
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text((EXAMPLES / f"{name}.toml").read_text() + SMALL_GRID)
    return cfg


@pytest.mark.parametrize("name", ["ding2002_9p6rpm", "ding2002_2p04rpm"])
def test_predict_examples(tmp_path, name):
    out = tmp_path / "out"
    assert main(["predict", str(small(tmp_path, name)), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ["half_chord_m", "h_m", "bed_area_m2", "froude", "delta_mid_m", "turnover_mono_s"]:
        assert isinstance(summary[key], float)
    for key in ["peak_concentration", "peak_y_over_Hw_mid", "turnover_small_s"]:
        assert isinstance(summary[key], float)
    assert isinstance(summary["solver_iterations"], int)
    assert abs(summary["mass_error"]) < 1e-10
    assert summary["peak_concentration"] > summary["config"]["material"]["fines_fraction"]
    assert 0 < summary["peak_y_over_Hw_mid"] < 1
    conc = (out / "concentration.csv").read_text().splitlines()
    assert conc[0].startswith("column,row,x_m,y_m,x_over_2L,y_over_Hw,area_m2,active,")
    assert len(conc) == 1 + 32 * 16
    assert (out / "concentration.png").stat().st_size > 10_000
    assert summary["half_chord_m"] == pytest.approx(0.11066, abs=1e-5)
    assert 0 < summary["delta_mid_m"] < summary["bed_depth_mid_m"]
    assert (out / "bed.png").stat().st_size > 10_000
    assert (out / "flow_profiles.csv").exists()
    assert not list(tmp_path.glob(".out.tmp-*"))


BASE = (EXAMPLES / "ding2002_9p6rpm.toml").read_text()


@pytest.mark.parametrize(
    "old, new, expect",
    [
        ("radius_m = 0.12\n", "", "missing required key 'radius_m'"),
        ("fill = 0.26", "fill = 0.5", "fill = 0.5"),
        ("Lambda = 0.8", "Lambda = 1.0", "Lambda = 1.0"),
        ("Lambda = 0.8", "Lambda = 0.5", "deeper than the bed"),
        ("d_small_m = 1.5e-3", "d_small_m = -1.5e-3", "d_small_m = -0.0015"),
        ("radius_m = 0.12", 'radius_m = "0.12 m"', "radius_m = '0.12 m': expected a number"),
        ("rpm = 9.6", "rpmm = 9.6", "unknown key 'rpmm'"),
        ("d_small_m = 1.5e-3", "d_small_m = 4e-3", "must be smaller than"),
        ('profile = "low_speed"', 'profile = "surface_velocity"', "needs u_m_m_s"),
        ("fill = 0.26", "fill = [0.26", "not valid TOML"),
        ("[closures]", "[segregation]\nnx = 2.5\n[closures]", "nx = 2.5: expected an integer"),
        ("[closures]", '[segregation]\nscheme = "quick"\n[closures]', "scheme = 'quick'"),
        ("[closures]", '[segregation]\nboundary = "wall"\n[closures]', "boundary = 'wall'"),
    ],
)
def test_bad_configs_exit_2(tmp_path, capsys, old, new, expect):
    assert old in BASE
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BASE.replace(old, new))
    out = tmp_path / "out"
    assert main(["predict", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert expect in err
    assert str(cfg) in err
    assert "Traceback" not in err
    assert not out.exists()


def test_missing_file_and_no_traceback(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "drumjax.cli",
            "predict",
            str(tmp_path / "nope.toml"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "no such file" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_failed_run_keeps_previous_output(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["predict", str(small(tmp_path, "ding2002_9p6rpm")), "--out", str(out)]) == 0
    before = (out / "summary.json").read_text()
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BASE.replace("Lambda = 0.8", "Lambda = 1.5"))
    assert main(["predict", str(cfg), "--out", str(out)]) == 2
    assert (out / "summary.json").read_text() == before
