"""One table schema for `drumjax analyse` and `drumjax fit`: what the analysis writes is what
the schema names, and the fit reads it back row for row."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drumjax import tables
from drumjax.cli import main
from drumjax.fitting.kinds import KINDS
from drumjax.fitting.observations import read_profiles

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    out = tmp_path_factory.mktemp("an") / "out"
    code = main(
        [
            "analyse",
            str(ROOT / "data/examples/dem_14p87rpm_analyse.toml"),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    return out


def test_analyse_writes_the_schema_columns(analysed):
    for t in tables.ANALYSIS_TABLES.values():
        header = pd.read_csv(analysed / t.file, nrows=0).columns
        assert tuple(header) == t.names, t.file


def test_fit_reads_back_every_row_analyse_wrote(analysed):
    kinds = list(KINDS.with_tables())
    obs, read, hashes = read_profiles(analysed, kinds)
    assert set(hashes) == {KINDS[k].table.file for k in kinds}
    for k in kinds:
        df = pd.read_csv(analysed / KINDS[k].table.file)
        rows = obs.get(k)
        value_col = {"velocity": "u_m_s", "surface": "us_m_s", "delta": "delta_m"}.get(
            k, "concentration"
        )
        if k == "velocity":
            df = df[df.species == "all"]
        want = df[value_col].to_numpy(float)
        fin = np.isfinite(want)
        if k == "concentration_logit":
            from drumjax.fitting.kinds.concentration_logit import expit

            # The same cells, read as logit C' (half a visit added to each species): inside
            # (0, 1) even where C is 0 or 1, and back in C close to it where visits are many.
            np.testing.assert_array_equal(rows.s, df.x_over_2L.to_numpy(float)[fin])
            np.testing.assert_array_equal(rows.eta, df.y_over_Hw.to_numpy(float)[fin])
            n = (df.visits_small + df.visits_large).to_numpy(float)[fin]
            c = expit(np.asarray(rows.value))
            assert np.all((c > 0.0) & (c < 1.0)) and np.isin(want[fin], [0.0, 1.0]).any()
            many = n >= 100
            assert many.sum() > 10 and np.all(np.abs(c - want[fin])[many] < 0.02)
            continue
        np.testing.assert_array_equal(rows.value, want[fin])
    # Bins come through where the analysis wrote them.
    assert obs.get("velocity").bins is not None and obs.get("concentration").bins is not None


def test_a_column_the_schema_lacks_is_caught_on_both_sides():
    t = tables.VELOCITY_PROFILES
    with pytest.raises(KeyError, match="no column 'u_ms'"):
        t.col("u_ms")
    renamed = [("u_ms" if c == "u_m_s" else c) for c in t.names]
    with pytest.raises(RuntimeError, match="extra \\['u_ms'\\], missing \\['u_m_s'\\]"):
        t.check_written(renamed)


def test_every_schema_column_is_documented():
    doc = (ROOT / "docs" / "data_formats.md").read_text()
    for t in tables.ANALYSIS_TABLES.values():
        for c in t.names:
            assert c in doc, (t.file, c)
