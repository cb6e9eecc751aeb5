import json
import os
import stat

import pytest

from drumjax.errors import InputError
from drumjax.outdir import MANIFEST, OutputFolder


def _write(folder, **files):
    for name, text in files.items():
        (folder.staging / name).write_text(text)


def test_new_folder_gets_files_manifest_and_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "o"
        with OutputFolder(out, "predict") as f:
            _write(f, **{"a.csv": "1", "b.json": "{}"})
    finally:
        os.umask(old)
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "a.csv", "b.json"]
    assert json.loads((out / MANIFEST).read_text())["files"] == ["a.csv", "b.json"]
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert stat.S_IMODE((out / "a.csv").stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no lock, no staging left


def test_non_empty_folder_is_refused_before_any_work(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    ran = []
    with pytest.raises(InputError, match="not empty; use --force"):
        with OutputFolder(out, "predict"):
            ran.append(1)
    assert not ran
    assert (out / "notes.txt").read_text() == "mine"


def test_force_replaces_only_drumjax_files(tmp_path):
    out = tmp_path / "o"
    with OutputFolder(out, "predict") as f:
        _write(f, **{"a.csv": "old", "stale.png": "old"})
    (out / "notes.txt").write_text("mine")
    with OutputFolder(out, "predict", force=True) as f:
        _write(f, **{"a.csv": "new"})
    assert (out / "a.csv").read_text() == "new"
    assert not (out / "stale.png").exists()  # drumjax's own, no longer written
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / MANIFEST).read_text())["files"] == ["a.csv"]


def test_force_refuses_to_overwrite_a_user_file(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "summary.json").write_text("mine")
    # Known in advance: refused at the start.
    with pytest.raises(InputError, match="would overwrite summary.json"):
        with OutputFolder(out, "predict", force=True, names=["summary.json"]):
            pass
    # Found only when committing: refused then, and nothing is moved in.
    with pytest.raises(InputError, match="would overwrite summary.json"):
        with OutputFolder(out, "predict", force=True) as f:
            _write(f, **{"summary.json": "{}", "x.csv": "1"})
    assert (out / "summary.json").read_text() == "mine"
    assert not (out / "x.csv").exists()
    assert not list(tmp_path.glob(".o.*"))


def test_failure_leaves_previous_result_and_nothing_behind(tmp_path):
    out = tmp_path / "o"
    with OutputFolder(out, "predict") as f:
        _write(f, **{"a.csv": "old"})
    with pytest.raises(RuntimeError):
        with OutputFolder(out, "predict", force=True) as f:
            _write(f, **{"a.csv": "half"})
            raise RuntimeError("solver blew up")
    assert (out / "a.csv").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_out_is_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder"):
        OutputFolder(tmp_path / "f", "fit").check()


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_read_only_parent(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(InputError, match="not writable"):
            OutputFolder(ro / "o", "fit").check()
    finally:
        ro.chmod(0o755)


def test_second_run_into_the_same_folder_is_locked_out(tmp_path):
    out = tmp_path / "o"
    with OutputFolder(out, "fit") as f:
        _write(f, **{"a.csv": "1"})
        with pytest.raises(InputError, match=r"another drumjax run \(pid \d+\)"):
            with OutputFolder(out, "fit", force=True):
                pass
    assert (out / "a.csv").read_text() == "1"


def test_stale_staging_of_a_killed_run_is_removed_and_reported(tmp_path, capsys):
    stale = tmp_path / ".o.drumjax-tmp-999999"
    stale.mkdir()
    (stale / ".drumjax-staging").touch()
    foreign = tmp_path / ".o.drumjax-tmp-mine"  # no staging mark: not drumjax's
    foreign.mkdir()
    with OutputFolder(tmp_path / "o", "predict") as f:
        _write(f, **{"a.csv": "1"})
    assert not stale.exists()
    assert foreign.exists()
    assert "removed" in capsys.readouterr().err
