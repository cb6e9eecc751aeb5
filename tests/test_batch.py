"""Batch analysis from a manifest: one folder per run, a table across runs, safe re-runs."""

import json
from pathlib import Path

import pandas as pd
import pytest

from drumjax.cli import main
from drumjax.pept.batch import SUMMARY_COLUMNS, load_manifest
from drumjax.schema import ConfigError

EXAMPLES = Path(__file__).resolve().parents[1] / "data" / "examples"
BASE = EXAMPLES / "dem_14p87rpm_analyse.toml"


def _manifest(tmp_path, body):
    p = tmp_path / "runs.toml"
    p.write_text(f'[batch]\nbase = "{BASE}"\n\n{body}')
    return p


def test_manifest_runs_inherit_the_base_and_override_sections(tmp_path):
    p = _manifest(
        tmp_path,
        '[[run]]\nname = "early"\n[run.data]\nt_end_s = 14.0\n\n'
        '[[run]]\nname = "late"\n[run.data]\nt_start_s = 12.0\n[run.analysis]\nmin_visits = 3\n',
    )
    runs = load_manifest(p)
    assert [r.name for r in runs] == ["early", "late"]
    assert runs[0].cfg["data"]["t_end_s"] == 14.0
    assert runs[0].cfg["data"]["t_start_s"] == 8.0  # from the base
    assert runs[1].cfg["analysis"]["min_visits"] == 3
    # The base config's files, resolved against the base's folder.
    assert all(Path(f).is_file() for f in runs[0].cfg["data"]["files"])


@pytest.mark.parametrize(
    "body, words",
    [
        ('[[run]]\nname = "a/b"\n', "folder name"),
        ('[[run]]\nname = "a"\n\n[[run]]\nname = "a"\n', "used twice"),
        ('[[run]]\nname = "a"\nfiles = ["nope.csv"]\n', "no such trajectory file"),
        ('[[run]]\nname = "a"\nrpm = 3\n', "unknown keys"),
        ('[[run]]\nname = "a"\n[run.drum]\nradius_m = -1.0\n', "radius_m"),
        ("", r"no \[\[run\]\] entries"),
    ],
)
def test_bad_manifests_are_refused_before_any_run(tmp_path, body, words):
    with pytest.raises(ConfigError, match=words):
        load_manifest(_manifest(tmp_path, body))


def test_batch_cli_writes_folders_and_table_and_reruns_safely(tmp_path, capsys):
    p = _manifest(
        tmp_path,
        '[[run]]\nname = "early"\n[run.data]\nt_end_s = 14.0\n\n'
        '[[run]]\nname = "short"\n[run.data]\nt_start_s = 0.0\nt_end_s = 0.01\n',
    )
    out = tmp_path / "out"
    # The second run has fewer than 100 locations: it fails, the batch goes on, exit code 2.
    assert main(["batch", str(p), "--out", str(out), "--quiet"]) == 2
    table = pd.read_csv(out / "runs.csv")
    assert list(table.columns) == list(SUMMARY_COLUMNS)
    assert list(table.status) == ["ok", "failed (input)"]
    assert "100" in table.message[1]
    early = table.iloc[0]
    assert 13.5 < early.rpm_measured < 15.5 and early.delta_mid_err_m > 0
    assert (out / "early" / "summary.json").is_file() and not (out / "short").exists()
    runs = json.loads((out / "summary.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["ok", "failed (input)"]
    # A re-run needs --force, replaces drumjax's own run folder, and never a user's file.
    assert main(["batch", str(p), "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    (out / "early" / "my_notes.txt").write_text("mine")
    assert main(["batch", str(p), "--out", str(out), "--quiet", "--force"]) == 2
    assert "early/my_notes.txt" in capsys.readouterr().err
    assert (out / "early" / "my_notes.txt").read_text() == "mine"
    (out / "early" / "my_notes.txt").unlink()
    old = (out / "early" / "summary.json").stat().st_mtime_ns
    assert main(["batch", str(p), "--out", str(out), "--quiet", "--force"]) == 2
    assert (out / "early" / "summary.json").stat().st_mtime_ns != old
