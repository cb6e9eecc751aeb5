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
    good = tmp_path / "good.toml"
    # No segregation solve: the contract is the same, without a 75 s compilation.
    good.write_text(BASE + "\n[segregation]\nsolve = false\n")
    assert main(["predict", str(good), "--out", str(out)]) == 0
    before = (out / "summary.json").read_text()
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BASE.replace("Lambda = 0.8", "Lambda = 1.5"))
    assert main(["predict", str(cfg), "--out", str(out)]) == 2
    assert (out / "summary.json").read_text() == before


# --- the CLI contract: output folders, signals, provenance, bad input -----------------------

NO_SOLVE = "\n[segregation]\nsolve = false\n"
VERB_INPUTS = {
    "predict": EXAMPLES / "ding2002_9p6rpm.toml",
    "analyse": EXAMPLES / "dem_14p87rpm_analyse.toml",
    "fit": EXAMPLES / "dem_14p87rpm_fit.toml",
    "sensitivity": EXAMPLES / "ding2002_9p6rpm.toml",
    "locate": EXAMPLES / "ding2002_9p6rpm.toml",  # never read: refused first
}


@pytest.mark.parametrize("verb", sorted(VERB_INPUTS))
def test_every_verb_refuses_a_non_empty_out_before_working(tmp_path, capsys, verb):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main([verb, str(VERB_INPUTS[verb]), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "not empty; use --force" in err and "Traceback" not in err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("verb", sorted(VERB_INPUTS))
def test_every_verb_refuses_out_that_is_a_file(tmp_path, capsys, verb):
    f = tmp_path / "file"
    f.write_text("x")
    assert main([verb, str(VERB_INPUTS[verb]), "--out", str(f)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert f.read_text() == "x"


def test_version(capsys):
    import drumjax

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"drumjax {drumjax.__version__}"


def test_predict_force_keeps_user_files_and_records_provenance(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + NO_SOLVE)
    out = tmp_path / "o"
    assert main(["predict", str(cfg), "--out", str(out), "--quiet"]) == 0
    (out / "notes.txt").write_text("mine")
    args = ["predict", str(cfg), "--out", str(out), "--force", "--figure-format", "svg,pdf"]
    assert main([*args, "--dpi", "300"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [".drumjax-manifest.json", "notes.txt", "summary.json", "flow_profiles.csv"]
        + ["bed.svg", "bed.pdf"]
    )  # bed.png of the first run was drumjax's: removed
    s = json.loads((out / "summary.json").read_text())
    prov = s["provenance"]
    import drumjax

    assert prov["drumjax_version"] == drumjax.__version__
    assert prov["input_sha256"]["config"]["path"] == str(cfg.resolve())
    import hashlib

    assert prov["input_sha256"]["config"]["sha256"] == hashlib.sha256(cfg.read_bytes()).hexdigest()
    err = capsys.readouterr().err
    assert "evaluating the flow" in err and "writing the results" in err  # not --quiet


def _child(args, tmp_path):
    # A background job of a shell has SIGINT ignored; a user's terminal does not. Reset it in
    # the child itself (a preexec_fn would fork a multithreaded process).
    code = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
        f"sys.argv = ['drumjax', *{list(args)!r}]; runpy.run_module('drumjax', run_name='__main__')"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_during_a_solve_stops_fast_and_keeps_the_previous_result(tmp_path, signame, code):
    import signal
    import time

    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + SMALL_GRID)
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text('{"previous": true}\n')
    (out / ".drumjax-manifest.json").write_text('{"files": ["summary.json"]}\n')
    p = _child(["predict", str(cfg), "--out", str(out), "--force"], tmp_path)
    line = ""
    while "solving the steady segregation" not in line:
        line = p.stderr.readline()
        assert line, "the child ended before solving"
    time.sleep(1.0)  # inside the compile or the solve
    t0 = time.perf_counter()
    p.send_signal(getattr(signal, signame))
    _, err = p.communicate(timeout=30)
    assert p.returncode == code
    assert time.perf_counter() - t0 < 2.0
    assert "Traceback" not in err and "partial results removed" in err
    assert json.loads((out / "summary.json").read_text()) == {"previous": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "o"]


def test_a_killed_run_leaves_staging_that_the_next_run_removes(tmp_path):
    import signal

    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + SMALL_GRID)
    p = _child(["predict", str(cfg), "--out", "o"], tmp_path)
    while "solving" not in p.stderr.readline():
        pass
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert list(tmp_path.glob(".o.drumjax-tmp-*"))
    cfg.write_text(BASE + NO_SOLVE)
    q = subprocess.run(
        [sys.executable, "-m", "drumjax", "predict", "c.toml", "--out", "o"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert q.returncode == 0, q.stderr
    assert "partial output of an earlier run that was killed" in q.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "o"]


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--tracers", "0"], "must be 1 or more"),
        (["--tracers", "-1"], "must be 1 or more"),
        (["--fopt", "-0.5"], "must be a positive finite number"),
        (["--fopt", "1.5"], "must lie in (0, 1]"),
        (["--overlap", "-50"], "must be 0 or more"),
        (["--sample-size", "abc"], "is not a whole number"),
    ],
)
def test_locate_bad_options_exit_2(tmp_path, capsys, args, expect):
    f = tmp_path / "l.txt"
    f.write_text("Separation= 700\n0 1 2 3 4\n")
    with pytest.raises(SystemExit) as e:
        main(["locate", str(f), "--out", str(tmp_path / "o"), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "content, extra, expect",
    [
        (b"", [], "the file is empty"),
        (b"Separation= 700\n", [], "no rows of 5 numbers"),
        (b"h\n1 2 3 4 5 6\n1 2 3 4 5 6\n", ["--format", "3d"], "expected 7 columns"),
        (b"Separation= 700\n0 1 2 3 4\n1 0.0x5 2 3 4\n", [], "value '0.0x5' is not a number"),
        (b"Separation= 700\n0 1 2 3 \xff\n", [], "line 2: not UTF-8"),
        (b"Separation= 700\n" + b"0 1 2 3 4\n" * 10, [], "only 10 LoRs, fewer than one sample"),
        (b"Separation= 700\n" + b"0 1 2 3 4\n" * 300, ["--overlap", "250"], "smaller than"),
    ],
)
def test_locate_bad_files_exit_2(tmp_path, capsys, content, extra, expect):
    f = tmp_path / "l.txt"
    f.write_bytes(content)
    assert main(["locate", str(f), "--out", str(tmp_path / "o"), *extra]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    if "Separation" in content.decode(errors="replace") or extra:
        assert str(f) in err or "--" in err
    assert not (tmp_path / "o").exists()


def test_parallel_lors_give_no_invented_location(tmp_path, capsys):
    import numpy as np

    from drumjax.pept import locate as lc

    rng = np.random.default_rng(0)
    n = 1000
    a = rng.uniform(-0.1, 0.1, (n, 3))
    d = np.tile([0.0, 0.0, 1.0], (n, 1))  # every line along z
    lors = np.c_[np.arange(n) * 1e-3, a, a + 0.5 * d]
    pts = lc.locate_tracers(lors, n_tracers=1, sample_size=250)
    assert np.isnan(pts[:, 3]).all()  # no depth along the lines


@pytest.mark.parametrize("what", ["config", "params"])
def test_a_folder_given_as_a_file_exits_2(tmp_path, capsys, what):
    d = tmp_path / "d"
    d.mkdir()
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + NO_SOLVE)
    args = ["predict", str(d if what == "config" else cfg), "--out", str(tmp_path / "o")]
    if what == "params":
        args += ["--params", str(d)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{d}: is a folder" in err and "Traceback" not in err


def test_importing_drumjax_starts_no_xla_backend():
    code = (
        "import os, drumjax, drumjax.cli, drumjax.fitting, drumjax.pept\n"
        "import jax._src.xla_bridge as xb\n"
        "print(len(xb._backends), len(os.listdir('/proc/self/task')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    backends, threads = map(int, out.stdout.split())
    assert backends == 0  # so the console entry can route signals before XLA makes threads
    assert threads <= 4


def test_read_only_parent_is_refused_before_work(tmp_path, capsys, monkeypatch):
    import os

    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + NO_SOLVE)
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if "ro" in str(p) else real(p, m))
    (tmp_path / "ro").mkdir()
    assert main(["predict", str(cfg), "--out", str(tmp_path / "ro" / "o")]) == 2
    err = capsys.readouterr().err
    assert "is not writable (permission denied)" in err and "Traceback" not in err
    assert "evaluating" not in err


def test_non_finite_result_names_its_key():
    from drumjax.errors import ComputationError, show
    from drumjax.provenance import to_jsonable

    with pytest.raises(ComputationError, match=r"result a\.b\[1\] = nan is not finite"):
        to_jsonable({"a": {"b": [1.0, float("nan")]}})
    import numpy as np

    assert show(np.float64("nan")) == "nan" and show(np.int64(3)) == "3"


def test_bad_sweep_value_is_refused_before_the_solves(tmp_path, capsys):
    import time

    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + "\n[sensitivity]\nsweep_rpm = [5.0, -1.0]\n" + SMALL_GRID)
    t0 = time.perf_counter()
    assert main(["sensitivity", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert time.perf_counter() - t0 < 20.0  # no compile happened
    assert "sweep_rpm = [5.0, -1.0]: values must be positive" in capsys.readouterr().err


def test_locate_end_to_end_force_and_provenance(tmp_path, capsys):
    import numpy as np

    rng = np.random.default_rng(1)
    n = 2000
    p = np.array([0.1, 0.05, 0.2])
    a = p + rng.normal(0, 0.2, (n, 3))
    a[:, 2] = 0.0
    b = p + (p - a) * rng.uniform(0.5, 2.0, (n, 1))
    body = "\n".join(
        " ".join(f"{v:.5f}" for v in (k * 0.5, *(1e3 * a[k]), *(1e3 * b[k]))) for k in range(n)
    )
    f = tmp_path / "lors.txt"
    f.write_text("t x1 y1 z1 x2 y2 z2\n" + body + "\n")
    out = tmp_path / "o"
    args = ["locate", str(f), "--out", str(out), "--format", "3d", "--min-points", "2"]
    assert main(args) == 0
    (out / "mine.txt").write_text("keep")
    assert main([*args, "--sample-size", "100"]) == 2  # not empty, no --force
    assert main([*args, "--sample-size", "100", "--force", "--pept-output"]) == 0
    assert (out / "mine.txt").read_text() == "keep"
    pept = (out / "trajectories_pept.csv").read_text().splitlines()
    assert pept[0] == "# t x y z error label" and len(pept) > 10
    s = json.loads((out / "summary.json").read_text())
    assert s["sample_size"] == 100 and s["provenance"]["input_sha256"]["lors"]["path"] == str(f)
    import pandas as pd

    traj = pd.read_csv(out / "trajectories.csv")
    assert np.allclose(traj[["x_m", "y_m", "z_m"]].median(), p, atol=2e-3)
