"""The whole-fit bootstrap: records resampled by tracer or block, a replicate's tables laid on
the full data's rows, and `drumjax bootstrap` end to end on two shipped runs."""

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from helpers import EXAMPLES, ROOT

from drumjax.cli import main
from drumjax.errors import InputError
from drumjax.fitting.bootstrap import ABSENT_ERROR_FACTOR, align_table
from drumjax.pept.bootstrap import resample_records
from drumjax.pept.trajectories import Trajectories
from drumjax.tables import CONCENTRATION_PROFILES, VELOCITY_PROFILES


def _record(n_tracers=5, n=40):
    t = np.tile(np.arange(n) * 0.1, n_tracers)
    tracer = np.repeat(np.arange(n_tracers) * 10 + 3, n)
    pos = np.c_[tracer + t, t, np.zeros_like(t)]
    d = np.where(tracer % 20 == 3, 1.5e-3, 3e-3)
    return Trajectories(t, pos, tracer, d, np.full(t.size, np.nan))


def test_whole_records_are_drawn_with_replacement_each_copy_a_tracer():
    tr = _record()
    a = resample_records(tr, math.inf, seed=(1, 2))
    b = resample_records(tr, math.inf, seed=(1, 2))
    np.testing.assert_array_equal(a.pos, b.pos)
    assert len(a) == len(tr) and a.tracer_ids.size == 5
    # Each new tracer is one whole original record, in time order, with its diameter.
    for k in a.tracer_ids:
        m = a.tracer == k
        orig = np.unique(np.round(a.pos[m, 0] - a.t[m]))
        assert orig.size == 1 and np.all(np.diff(a.t[m]) > 0)
        assert np.all(a.diameter[m] == tr.diameter[tr.tracer == int(orig[0])][0])
    draws = [
        np.unique(np.round(r.pos[:, 0] - r.t)).size
        for r in (resample_records(tr, math.inf, seed=s) for s in range(20))
    ]
    assert min(draws) < 5  # some draws repeat a record


def test_a_record_of_one_tracer_is_resampled_in_blocks():
    tr = _record(n_tracers=1, n=100)
    a = resample_records(tr, 1.0, seed=0)  # blocks of 1 s: 10 locations each
    assert len(a) == 100 and a.tracer_ids.size == 10
    starts = sorted({round(float(a.t[a.tracer == k][0]), 6) for k in a.tracer_ids})
    assert set(starts) <= {round(0.1 * 10 * j, 6) for j in range(10)}


def test_a_replicates_table_is_laid_on_the_full_rows():
    full = pd.DataFrame(
        {
            "x_over_2L": [0.1, 0.1, 0.5, 0.5],
            "y_over_Hw": [0.05, 0.15, 0.05, 0.15],
            "concentration": [0.1, 0.2, np.nan, 0.4],
            "concentration_err": [0.01, 0.02, np.nan, 0.04],
        }
    )
    rep = pd.DataFrame(
        {
            "x_over_2L": [0.5, 0.1, 0.9, 0.5],
            "y_over_Hw": [0.15, 0.05, 0.05, 0.05],
            "concentration": [0.45, np.nan, 0.3, 0.33],
            "concentration_err": [0.05, np.nan, 0.03, 0.03],
        }
    )
    out, absent = align_table(full, rep, CONCENTRATION_PROFILES)
    assert absent == 2  # (0.1, 0.05) is NaN in the replicate, (0.1, 0.15) is not there
    np.testing.assert_array_equal(out.x_over_2L, full.x_over_2L)
    np.testing.assert_array_equal(out.y_over_Hw, full.y_over_Hw)
    assert out.concentration[3] == 0.45 and out.concentration_err[3] == 0.05
    assert out.concentration[0] == 0.1 and out.concentration_err[0] == ABSENT_ERROR_FACTOR * 0.04
    assert out.concentration[1] == 0.2 and out.concentration_err[1] == ABSENT_ERROR_FACTOR * 0.04
    # A row the full data have no value for stays empty, whatever the replicate has there.
    assert np.isnan(out.concentration[2])
    with pytest.raises(InputError, match="velocity_profiles.csv: no column 'y_m'"):
        align_table(full, rep, VELOCITY_PROFILES)


def test_the_summary_of_a_discrepancy_at_its_bound_has_no_ratio():
    from types import SimpleNamespace

    from drumjax.fitting.bootstrap import _report_md, summarise

    full = SimpleNamespace(
        names=["a"],
        values={"a": 1.0},
        stderr={"a": 0.1},
        tau={"velocity": 0.02, "concentration": 0.0},
        tau_stderr={"velocity": 0.004, "concentration": 0.0},
    )
    reps = [
        {"ok": True, "values": {"a": a}, "tau": {"velocity": t, "concentration": c}}
        for a, t, c in ((0.9, 0.018, 0.0), (1.1, 0.022, 0.01), (1.0, 0.02, 0.0))
    ]
    reps.append({"ok": False, "error": "no"})
    s = summarise(full, reps)
    a = s["parameters"]["a"]
    assert a["bootstrap_sd"] == pytest.approx(0.1) and a["sd_over_stderr"] == pytest.approx(1.0)
    assert a["percentiles"]["p50"] == pytest.approx(1.0)
    assert s["discrepancy"]["velocity"]["sd_over_stderr"] == pytest.approx(0.5)
    # τ held at its bound has se 0: no ratio, which JSON holds as null, never NaN.
    assert s["discrepancy"]["concentration"]["sd_over_stderr"] is None
    res = {
        "config": "job.toml",
        "replicates": 4,
        "seed": 0,
        "refitted": 3,
        "resampled": [{"tracers": 40, "analysis": "a.toml", "unit": "record"}],
        "summary": s,
        "failed": [{"replicate": 3, "error": "no"}],
        "not_converged": [],
    }
    text = _report_md(res)
    assert "τ concentration" in text and "se 0: at its bound" in text and "- 3: no" in text


def _two_run_job(tmp_path, replicates_in_analysis=20):
    """The rigid main job's 14.87 and 7.4 rpm runs, fitted to u_s and δ, their analyses with
    fewer bootstrap replicates of their own (the errors, not the tables' values, change)."""
    text = (EXAMPLES / "dem_main_rigid_fit.toml").read_text()
    text = re.sub(r"^use = .*$", 'use = ["surface", "delta"]', text, flags=re.M)
    text = text[: text.index('[[fit.condition]]\nname = "f18rpm9p25"')]
    for name in ("dem_14p87rpm", "dem_7p4rpm"):
        a = (EXAMPLES / f"{name}_analyse.toml").read_text()
        a = a.replace(f'"../{name}/', f'"{ROOT / "data" / name}/')
        a = a.replace(
            "[analysis]\n", f"[analysis]\nbootstrap_replicates = {replicates_in_analysis}\n"
        )
        (tmp_path / f"{name}_analyse.toml").write_text(a)
        text = text.replace(f'"../{name}/profiles"', f'"{ROOT / "data" / name / "profiles"}"')
    cfg = tmp_path / "job.toml"
    cfg.write_text(text)
    return cfg


@pytest.mark.slow
def test_bootstrap_end_to_end_on_two_shipped_runs(tmp_path, capsys):
    from drumjax.fitting.objective import TRACES

    cfg = _two_run_job(tmp_path)
    out = tmp_path / "boot"
    before = TRACES["lm"]
    assert main(["bootstrap", str(cfg), "--replicates", "3", "--out", str(out), "--quiet"]) == 0
    # The full fit and all three replicates share one compiled step.
    assert TRACES["lm"] - before <= 1
    res = json.loads((out / "bootstrap.json").read_text())
    assert res["refitted"] == 3 and not res["failed"]
    assert {u["unit"] for u in res["resampled"]} == {"record"}
    for name, st in res["summary"]["parameters"].items():
        assert st["bootstrap_sd"] > 0 and np.isfinite(st["sd_over_stderr"]), name
        assert st["percentiles"]["p2.5"] <= st["percentiles"]["p97.5"]
    rows = pd.read_csv(out / "bootstrap_replicates.csv")
    assert len(rows) == 3 and rows.ok.all()
    # Replicates differ from each other: each re-analysed other tracers.
    assert rows["Lambda[0.5]"].nunique() == 3
    text = (out / "report.md").read_text()
    assert "delta-method se" in text and "bootstrap sd" in text
    assert "bootstrap sd" in capsys.readouterr().out


def test_bootstrap_needs_each_runs_analyse_config(tmp_path, capsys):
    cfg = _two_run_job(tmp_path)
    text = cfg.read_text()
    text = text.replace('analyse_config = "dem_7p4rpm_analyse.toml"', "", 1)
    cfg.write_text(text)
    out = tmp_path / "boot"
    assert main(["bootstrap", str(cfg), "--replicates", "2", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "'rpm7p4' has no analyse_config" in err and "Traceback" not in err
    assert not out.exists()
