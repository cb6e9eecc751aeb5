"""Records as labs make them: one tracer per record, runs made separately (the paper's
protocol), no diameter column, pept's files; and the bad inputs of such records."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from helpers import ROOT

from drumjax.cli import main
from drumjax.pept import frame as F
from drumjax.pept.files import read_trajectories, write_pept_points
from drumjax.pept.pipeline import analyse, load_analysis_config, read_data
from drumjax.pept.records import merge_runs
from drumjax.pept.trajectories import Trajectories, TrajectoryError
from drumjax.schema import ConfigError, validate_analysis

DEM = ROOT / "data" / "dem_14p87rpm" / "tracers_50hz.csv"
SMALL_IDS = list(range(831, 851))

DRUM = '[drum]\nradius_m = 0.05\naxis = "y"\nvertical = "z"\nrpm = 14.87\n'
ANALYSIS = "[analysis]\nvelocity_window = 5\nbootstrap_replicates = 100\n"


@pytest.fixture(scope="module")
def dem():
    return pd.read_csv(DEM)


def _write(path, text):
    path.write_text(text)
    return path


def _analysed_toml(path, text):
    """The analysis of the config ``text``, written to ``path``."""
    cfg = load_analysis_config(_write(path, text))
    return analyse(read_data(cfg), cfg)


def _all_tracer_config(tmp_path):
    return _write(
        tmp_path / "all.toml",
        f'[data]\nfiles = ["{DEM}"]\nid_column = "tracer_id"\ndiameter_column = "diameter"\n'
        f"t_start_s = 8.0\n{DRUM}[species]\nsplit_diameter_m = 2.25e-3\nfines_fraction = 0.2\n"
        f"{ANALYSIS}",
    )


@pytest.fixture(scope="module")
def all_tracers(tmp_path_factory):
    cfg = load_analysis_config(_all_tracer_config(tmp_path_factory.mktemp("all")))
    return analyse(read_data(cfg), cfg)


def _frame(s):
    return s["omega_rad_s"], s["fill"], s["repose_angle_deg"]


def _same_frame(a, b):
    """The issue's bar for one drum seen two ways: ω within 0.3 %, fill 0.005, ξ 0.3°."""
    (wa, fa, xa), (wb, fb, xb) = _frame(a), _frame(b)
    assert abs(wa - wb) / wb < 3e-3, (wa, wb)
    assert abs(fa - fb) < 5e-3, (fa, fb)
    assert abs(xa - xb) < 0.3, (xa, xb)


def test_one_tracer_record_is_analysed_fully(tmp_path, dem):
    one = dem[dem.tracer_id == 1]
    one[["t", "x", "y", "z"]].to_csv(tmp_path / "large.csv", index=False)
    cfg = _write(
        tmp_path / "one.toml",
        f'[data]\nfiles = ["large.csv"]\nspecies = "large"\nt_start_s = 8.0\n{DRUM}{ANALYSIS}',
    )
    out = tmp_path / "out"
    assert main(["analyse", str(cfg), "--out", str(out), "--quiet"]) == 0
    for name in ("velocity_profiles", "layer_depths", "surface_velocity", "dispersion"):
        assert len(pd.read_csv(out / f"{name}.csv")) > 0, name
    assert not (out / "concentration_profiles.csv").exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["species"] == ["large"]
    assert "large tracers only" in s["concentration"]
    assert s["Dz_m2_s"]["large"]["value"] > 0
    assert s["turnover_s"]["large"]["value"] > 0
    delta = np.asarray(s["delta_m"]["value"], float)
    assert np.isfinite(delta[1:4]).all() and (delta[1:4] > 0).all()
    # No diameter anywhere: it is inferred from the wall gap, the DEM's 3.0 mm.
    d = s["runs"][0]["tracer_diameter"]
    assert d["source"] == "inferred from the wall gap"
    assert d["inferred_m"]["large"] == pytest.approx(3.0e-3, abs=0.3e-3)
    rows = pd.read_csv(out / "velocity_profiles.csv")
    assert set(rows["species"]) == {"large", "all"}
    assert (rows["small_fraction"] == 0).all()


def test_one_tracer_of_a_species_nobody_named(tmp_path, dem):
    one = dem[dem.tracer_id == 2]
    one[["t", "x", "y", "z", "diameter"]].to_csv(tmp_path / "t.csv", index=False)
    res = _analysed_toml(
        tmp_path / "a.toml",
        f'[data]\nfiles = ["t.csv"]\ndiameter_column = "diameter"\nt_start_s = 8.0\n'
        f"{DRUM}{ANALYSIS}",
    )
    assert res.summary["species"] is None
    assert set(res.summary["Dz_m2_s"]) == {"all"}
    rows = res.tables["velocity_profiles"]
    assert set(rows["species"]) == {"all"}
    # Which species the tracer is, nobody said: its share of fines is unknown, not 0.
    assert rows["small_fraction"].isna().all()
    assert res.summary["runs"][0]["tracer_diameter"]["source"] == "column"


def test_a_split_that_leaves_one_species_is_a_one_species_record(tmp_path, dem):
    one = dem[dem.tracer_id == 1]
    one[["t", "x", "y", "z", "diameter"]].to_csv(tmp_path / "t.csv", index=False)
    res = _analysed_toml(
        tmp_path / "a.toml",
        f'[data]\nfiles = ["t.csv"]\ndiameter_column = "diameter"\nt_start_s = 8.0\n'
        f"{DRUM}[species]\nsplit_diameter_m = 2.25e-3\nfines_fraction = 0.2\n{ANALYSIS}",
    )
    assert res.summary["species"] == ["large"]
    assert "concentration_profiles" not in res.tables
    assert any("leaves no small tracers" in w for w in res.summary["warnings"])


def test_two_runs_of_one_tracer_files_give_the_all_tracer_concentration(tmp_path, dem, all_tracers):
    runs = {"small": [], "large": []}
    for tid, part in dem.groupby("tracer_id"):
        name = f"tracer{tid}.csv"
        part[["t", "x", "y", "z"]].to_csv(tmp_path / name, index=False)
        runs["small" if tid in SMALL_IDS else "large"].append(name)
    tables = "".join(
        f'[[data.run]]\nname = "{sp}"\nfiles = {json.dumps(files)}\nspecies = "{sp}"\n'
        for sp, files in runs.items()
    )
    cfg = load_analysis_config(
        _write(
            tmp_path / "two.toml",
            f"[data]\nt_start_s = 8.0\n{tables}{DRUM}[species]\nfines_fraction = 0.2\n{ANALYSIS}",
        )
    )
    trs = read_data(cfg)
    assert len(trs) == 2 and all(t.tracer_ids.size == 20 for t in trs)
    res = analyse(trs, cfg)
    s = res.summary
    assert [r["name"] for r in s["runs"]] == ["small", "large"]
    assert s["runs"][1]["tracer_id_offset"] > 0  # both runs numbered their files 0..19
    assert "the runs large, small" in s["concentration"]
    _same_frame(s, all_tracers.summary)
    a = all_tracers.tables["concentration_profiles"]
    b = res.tables["concentration_profiles"]
    z = (a["concentration"] - b["concentration"]) / np.hypot(
        a["concentration_err"], b["concentration_err"]
    )
    ok = np.isfinite(z) & (a["visits_small"] + a["visits_large"] >= 20)
    assert ok.sum() >= 30
    assert np.abs(z[ok]).max() < 2.0
    # The fines' core is there: a peak of C well above the bed's 0.2 at mid-chord.
    mid = b[np.isclose(b["x_over_2L"], 0.5)]
    assert mid["concentration"].max() > 0.5


def test_runs_moved_between_records_are_flagged_and_mapped_each_on_its_own_centre(
    tmp_path, dem, all_tracers
):
    names = []
    for sp, ids in (("small", SMALL_IDS), ("large", range(1, 21))):
        part = dem[dem.tracer_id.isin(list(ids))].copy()
        if sp == "large":
            part["x"] += 0.003  # the drum was moved 3 mm between the two runs
        part.to_csv(tmp_path / f"{sp}.csv", index=False)
        names.append(sp)
    tables = "".join(f'[[data.run]]\nfiles = ["{n}.csv"]\nspecies = "{n}"\n' for n in names)
    res = _analysed_toml(
        tmp_path / "two.toml",
        f'[data]\nid_column = "tracer_id"\ndiameter_column = "diameter"\nt_start_s = 8.0\n'
        f"{tables}{DRUM}[species]\nfines_fraction = 0.2\n{ANALYSIS}",
    )
    assert any("centre lies 3.0" in w for w in res.summary["warnings"])
    _same_frame(res.summary, all_tracers.summary)
    a = all_tracers.tables["concentration_profiles"]["concentration"]
    b = res.tables["concentration_profiles"]["concentration"]
    assert np.nanmax(np.abs(a - b)) < 0.05


def test_a_pept_file_without_diameters_gives_the_frame_of_si_with_diameters(
    tmp_path, dem, all_tracers
):
    rng = np.random.default_rng(4)
    keep = dem[rng.random(len(dem)) > 0.05]  # 5 % of the locations dropped
    # Camera axes: the drum axis along the camera's z, up along its x.
    cam = pd.DataFrame(
        {
            "t_s": keep["t"],
            "x_m": keep["z"],
            "y_m": keep["x"],
            "z_m": keep["y"],
            "error_m": 5e-4,
            "tracer_id": keep["tracer_id"],
        }
    )
    write_pept_points(cam, tmp_path / "points.csv")
    res = _analysed_toml(
        tmp_path / "p.toml",
        '[data]\nfiles = ["points.csv"]\nformat = "pept"\nt_start_s = 8.0\n'
        '[drum]\nradius_m = 0.05\naxis = "z"\nvertical = "x"\nrpm = 14.87\n'
        f"[species]\nsmall_ids = {SMALL_IDS}\nfines_fraction = 0.2\n{ANALYSIS}",
    )
    _same_frame(res.summary, all_tracers.summary)
    inferred = res.summary["runs"][0]["tracer_diameter"]["inferred_m"]
    assert inferred["large"] == pytest.approx(3.0e-3, abs=0.3e-3)
    assert inferred["small"] == pytest.approx(1.5e-3, abs=0.3e-3)


def test_a_noisy_pept_file_without_diameters_keeps_the_fill_and_repose_angle(
    tmp_path, dem, all_tracers
):
    rng = np.random.default_rng(5)
    noisy = pd.DataFrame(
        {
            "t_s": dem["t"],
            "x_m": dem["x"] + 5e-4 * rng.standard_normal(len(dem)),
            "y_m": dem["y"],
            "z_m": dem["z"] + 5e-4 * rng.standard_normal(len(dem)),
            "error_m": 5e-4,
            "tracer_id": dem["tracer_id"],
        }
    )
    write_pept_points(noisy, tmp_path / "points.csv")

    def summary(method):
        return _analysed_toml(
            tmp_path / f"{method}.toml",
            '[data]\nfiles = ["points.csv"]\nformat = "pept"\nt_start_s = 8.0\n'
            f'{DRUM}centre_method = "{method}"\n[species]\nsmall_ids = {SMALL_IDS}\n'
            "fines_fraction = 0.2\n[analysis]\nvelocity_window = 5\nbootstrap_replicates = 0\n",
        ).summary

    s, wall, ref = summary("auto"), summary("wall"), all_tracers.summary
    assert s["location_noise_m"] == pytest.approx(5e-4, rel=0.1)
    assert s["centre_method"] == "rotation" and wall["centre_method"] == "wall"
    assert any("turns about" in n for n in s["notes"])
    assert not any("turns about" in n for n in wall["notes"] + ref["notes"])
    # Noise carries the outermost locations outwards: the circle through them, its radius
    # fitted with no diameter known, moves 2.2 mm and the fill 0.026 (measured). The bed
    # turns about the drum's centre (0.12 mm off; fill 0.001 high).
    assert np.hypot(*wall["centre_m"]) > 1.5e-3
    assert wall["fill"] < ref["fill"] - 0.015
    assert np.hypot(*s["centre_m"]) < 0.4e-3
    assert s["fill"] == pytest.approx(ref["fill"], abs=0.004)
    assert s["repose_angle_deg"] == pytest.approx(ref["repose_angle_deg"], abs=0.3)
    assert any('omega_band = "middle"' in w for w in s["warnings"])


def test_wall_circle_recovers_the_centre_and_each_groups_diameter():
    rng = np.random.default_rng(0)
    R, c = 0.05, np.array([1.2e-3, -0.7e-3])
    parts, groups, diam = [], [], []
    # Group 0 (3 mm) lines the wall from -170° to -40°; group 1 (1.5 mm) reaches it only near
    # the ends of that arc, and keeps 3 mm off it in between (the fines' core).
    for g, d, lo, hi in ((0, 3e-3, -170, -40), (1, 1.5e-3, -170, -40)):
        ang = np.radians(rng.uniform(lo, hi, 20000))
        off = np.where((g == 1) & (np.abs(np.degrees(ang) + 105) < 40), 3e-3, 0.0)
        r = (R - d / 2 - off) * np.sqrt(rng.uniform(0.3, 1.0, ang.size) ** 0.02)
        parts.append(np.c_[c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)])
        groups.append(np.full(ang.size, g))
        diam.append(np.full(ang.size, d))
    P, g, d = np.concatenate(parts), np.concatenate(groups), np.concatenate(diam)
    centre, found = F.wall_circle(
        P[:, 0], P[:, 1], R, np.full(len(P), np.nan), (0.0, 0.0), groups=g
    )
    assert np.hypot(*(np.asarray(centre) - c)) < 0.05e-3
    assert found[0] == pytest.approx(3e-3, abs=0.1e-3)
    assert found[1] == pytest.approx(1.5e-3, abs=0.1e-3)
    # Known diameters: only the centre is fitted, and it is the same.
    known, none = F.wall_circle(P[:, 0], P[:, 1], R, d, (0.0, 0.0), groups=g)
    assert none == {} and np.hypot(*(np.asarray(known) - c)) < 0.05e-3
    # Tracers that never reach the wall give no diameter, not a wrong one.
    core = c + 0.8 * (P - c)
    _, lost = F.wall_circle(core[:, 0], core[:, 1], R, np.nan, tuple(c), fit_centre=False)
    assert math.isnan(lost[0])


def test_merge_runs_keeps_tracers_of_different_runs_apart():
    def tr(ids):
        ids = np.repeat(np.asarray(ids), 3)
        t = np.tile(np.arange(3.0), ids.size // 3)
        return Trajectories(t, np.zeros((ids.size, 3)), ids, np.full(ids.size, np.nan), t * 0)

    rec = merge_runs([tr([0, 1]), tr([1, 2]), tr([7])], ["a", "b", "c"])
    assert rec.renamed == {"b": 1}
    assert sorted(np.unique(rec.tr.tracer)) == [0, 1, 2, 3, 7]
    for k, ids in enumerate(([0, 1], [2, 3], [7])):
        assert sorted(np.unique(rec.tr.tracer[rec.run == k])) == ids
    assert np.all(np.diff(rec.tr.tracer) >= 0)


BASE = {"drum": {"radius_m": 0.05}}


@pytest.mark.parametrize(
    "data, species, message",
    [
        ({"files": ["a"], "run": [{"files": ["b"]}]}, None, "both given"),
        ({}, None, "give files, or"),
        (
            {"run": [{"files": ["a"], "species": "small"}, {"files": ["b"]}]},
            {"fines_fraction": 0.2},
            "'run2' has no species",
        ),
        ({"run": [{"files": ["a"], "colour": "red"}]}, None, "unknown key 'colour'"),
        (
            {"run": [{"files": ["a"], "species": "small"}, {"files": ["b"], "species": "large"}]},
            None,
            "fines_fraction",
        ),
        ({"files": ["a"], "species": "small"}, {"small_ids": [1]}, "both tell the species"),
        (
            {"files": ["a"], "tracer_diameter_m": 3e-3},
            {"tracer_diameter_m": 3e-3},
            "given in both",
        ),
        (
            {"run": [{"files": ["a"], "name": "x"}, {"files": ["b"], "name": "x"}]},
            None,
            "'x' is used twice",
        ),
    ],
)
def test_config_rules_of_runs_and_species(data, species, message):
    raw = {**BASE, "data": data}
    if species is not None:
        raw["species"] = species
    with pytest.raises(ConfigError, match=message):
        validate_analysis(raw, "c.toml")


def test_species_is_optional_for_one_species():
    cfg = validate_analysis({**BASE, "data": {"files": ["a"]}}, "c.toml")
    assert cfg["runs"] == [
        {"name": "run1", "files": ["a"], "species": None, "tracer_diameter_m": None}
    ]


def test_an_empty_file_is_called_empty(tmp_path):
    (tmp_path / "e.csv").write_bytes(b"")
    with pytest.raises(TrajectoryError, match=r"e.csv: the file is empty \(0 bytes\)"):
        read_trajectories([tmp_path / "e.csv"])


def test_negative_diameters_are_named(tmp_path):
    f = _write(tmp_path / "d.csv", "t,x,y,z,d\n0,0,0,0,0.003\n0.1,0,0,0,-0.003\n")
    with pytest.raises(
        TrajectoryError, match=r"row 3, column 'd': diameter -0.003 is not positive"
    ):
        read_trajectories([f], {"diameter": "d"})


def test_lors_with_both_ends_at_one_point_are_refused_by_name(tmp_path, capsys):
    f = tmp_path / "lors.csv"
    rows = "\n".join(f"{k} 1 2 3 1 2 3" for k in range(200))
    f.write_text("t x1 y1 z1 x2 y2 z2\n" + rows + "\n")
    rc = main(["locate", str(f), "--format", "3d", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "lors.csv: every one of the 200 LoRs has both ends at the same point" in err


def test_too_few_lors_names_the_file(tmp_path, capsys):
    f = tmp_path / "few.csv"
    f.write_text("t x1 y1 z1 x2 y2 z2\n" + "\n".join(f"{k} 0 0 0 1 1 1" for k in range(100)))
    rc = main(["locate", str(f), "--format", "3d", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "few.csv: only 100 LoRs, fewer than one sample" in err


SHARED_14 = ROOT.parent / "shared" / "data" / "dem_drum_14p87rpm" / "tracers.csv"


def _analysed(tmp_path, df, t_start="8.0", extra=""):
    df.to_csv(tmp_path / "r.csv", index=False)
    return _analysed_toml(
        tmp_path / "r.toml",
        f'[data]\nfiles = ["r.csv"]\nid_column = "tracer_id"\ndiameter_column = "diameter"\n'
        f"t_start_s = {t_start}\n{extra}{DRUM}[species]\nsplit_diameter_m = 2.25e-3\n"
        f"fines_fraction = 0.2\n{ANALYSIS}",
    ).summary


def test_a_slow_start_is_flagged_and_auto_trims_it(tmp_path, dem):
    # The drum turns 1.3 times slower until t = 14 s (t' = 16.4 s), then as recorded.
    df = dem[dem.t >= 6.0].copy()
    slow = df.t < 14.0
    df.loc[slow, "t"] = 6.0 + 1.3 * (df.loc[slow, "t"] - 6.0)
    df.loc[~slow, "t"] += 0.3 * 8.0
    df = df.sort_values(["tracer_id", "t"])
    s = _analysed(tmp_path, df, t_start="6.0", extra="max_gap_s = 0.1\n")
    st = s["stationarity"]
    assert st["surface_velocity_m_s"]["max_abs_z"] > 3
    assert any("not steady in surface_velocity_m_s" in w for w in s["warnings"])
    auto = _analysed(tmp_path, df, t_start='"auto"', extra="max_gap_s = 0.1\n")
    found = auto["transient"]["t_start_s"]
    assert 16.4 <= found <= 16.4 + 2 * auto["transient"]["period_s"]
    assert auto["stationarity"]["surface_velocity_m_s"]["max_abs_z"] < 3
    assert any("t_start_s = 'auto'" in n for n in auto["notes"])


@pytest.mark.skipif(not SHARED_14.exists(), reason="../shared DEM data not present")
def test_the_segregation_transient_of_the_dem_run_is_found(tmp_path):
    df = pd.read_csv(SHARED_14)
    s = _analysed(tmp_path, df, t_start="0.0")
    assert s["stationarity"]["concentration"]["max_abs_z"] > 3
    auto = _analysed(tmp_path, df, t_start='"auto"')
    # Segregation builds over the first revolutions (the run's README: 2, 8 s, is safe).
    assert 4.0 <= auto["transient"]["t_start_s"] <= 12.0
    assert auto["stationarity"]["concentration"]["max_abs_z"] < 3


def test_the_precision_estimate_predicts_a_shorter_records_error(tmp_path, dem):
    full = _analysed(tmp_path, dem)
    quarter = _analysed(tmp_path, dem[dem.t < 8.0 + 34.0 / 4])
    # δ's error is floored by the depth bins, not by counting: it is left out here.
    for key in ("surface_velocity_m_s", "concentration"):
        f, q = full["precision"][key], quarter["precision"][key]
        predicted = f["rel_err"] * math.sqrt(f["record_now_s"] / q["record_now_s"])
        assert 0.6 < q["rel_err"] / predicted < 1.6, (key, q["rel_err"], predicted)
        # The record it asks for gives the target at err ∝ T^-1/2.
        assert f["rel_err"] * math.sqrt(
            f["record_now_s"] / f["record_s_for_target"]
        ) == pytest.approx(f["target_rel_error"])


def test_a_run_that_cannot_pin_the_centre_takes_the_best_runs(tmp_path, dem, monkeypatch):
    from drumjax.pept.stages import bed as bed_stage

    # Every run but the best counts as seldom reaching the wall.
    monkeypatch.setattr(bed_stage, "_poor_wall", lambda best, radius: -1.0)
    for sp, ids in (("small", SMALL_IDS), ("large", range(1, 21))):
        dem[dem.tracer_id.isin(list(ids))].to_csv(tmp_path / f"{sp}.csv", index=False)
    tables = "".join(
        f'[[data.run]]\nname = "{n}"\nfiles = ["{n}.csv"]\nspecies = "{n}"\n'
        for n in ("small", "large")
    )
    s = _analysed_toml(
        tmp_path / "two.toml",
        f'[data]\nid_column = "tracer_id"\ndiameter_column = "diameter"\nt_start_s = 8.0\n'
        f"{tables}{DRUM}[species]\nfines_fraction = 0.2\n{ANALYSIS}"
        "stationarity = false\n",
    ).summary
    runs = {r["name"]: r for r in s["runs"]}
    lender = "large" if runs["small"]["centre_from"] == "large" else "small"
    borrower = "small" if lender == "large" else "large"
    assert runs[borrower]["centre_from"] == lender
    assert runs[borrower]["centre_m"] == runs[lender]["centre_m"]
    assert any(f"run {borrower!r}" in n and f"takes run {lender!r}" in n for n in s["notes"])
