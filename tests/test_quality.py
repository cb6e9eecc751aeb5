"""Tracers that misbehave, planted in the shipped DEM record: location outliers, a tracer
stuck to the wall, one that stops, and two labels a tracker swapped."""

import numpy as np
import pandas as pd
import pytest
from helpers import ROOT

from drumjax.pept import quality
from drumjax.pept.pipeline import analyse, config_from_dict
from drumjax.pept.trajectories import Trajectories

DEM = ROOT / "data" / "dem_14p87rpm" / "tracers_50hz.csv"
R, OMEGA = 0.05, 1.52  # the run's drum, and its passive bed's ω (rad/s)


def _cfg():
    return config_from_dict(
        {"radius_m": R, "axis": "y", "vertical": "z", "rpm": 14.87},
        {"split_diameter_m": 2.25e-3, "fines_fraction": 0.2},
        {"id_column": "tracer_id", "diameter_column": "diameter", "t_start_s": 8.0},
        {"velocity_window": 5, "bootstrap_replicates": 20, "stationarity": False},
    )


@pytest.fixture(scope="module")
def planted():
    df = pd.read_csv(DEM)
    # Five spikes of 20 mm in tracer 1.
    rows = df.index[df.tracer_id == 1][[500, 700, 900, 1100, 1300]]
    df.loc[rows, "x"] += 0.02
    # Tracers 2 and 3 have their labels swapped from t = 20 s on.
    late = df.t >= 20.0
    two, three = late & (df.tracer_id == 2), late & (df.tracer_id == 3)
    df.loc[two, "tracer_id"], df.loc[three, "tracer_id"] = 3, 2
    # Tracer 901 turns with the wall for 10 s; tracer 902 lies still for 10 s.
    t = np.arange(10.0, 20.0, 0.02)
    ang = -np.pi / 2 - OMEGA * (t - 10.0)  # cw, as the run turns
    r = R - 1.5e-3
    wall = pd.DataFrame(
        {
            "t": t,
            "x": r * np.cos(ang),
            "y": 0.006,
            "z": r * np.sin(ang),
            "tracer_id": 901,
            "diameter": 3e-3,
        }
    )
    still = pd.DataFrame(
        {"t": t, "x": 0.01, "y": 0.006, "z": -0.035, "tracer_id": 902, "diameter": 3e-3}
    )
    df = pd.concat([df, wall, still]).sort_values(["tracer_id", "t"], kind="stable")
    return analyse(df[["t", "x", "y", "z", "tracer_id", "diameter"]], _cfg()).summary


def test_outliers_are_dropped_and_counted(planted):
    assert planted["quality"]["outliers"]["dropped"] == 5
    assert any("5 location(s) dropped as outliers" in w for w in planted["warnings"])


def test_a_tracer_on_the_wall_and_a_still_one_are_flagged(planted):
    stuck = {(s["tracer"], s["what"]) for s in planted["quality"]["stuck"]}
    assert (901, "turns with the wall") in stuck
    assert (902, "stopped") in stuck
    # None of the 40 free tracers is flagged.
    assert {s["tracer"] for s in planted["quality"]["stuck"]} == {901, 902}


def test_swapped_labels_are_found(planted):
    swaps = planted["quality"]["swapped_labels"]
    assert any(
        sorted(s["tracers"]) == [2, 3] and s["t_s"] == pytest.approx(20.0, abs=0.05) for s in swaps
    )


def test_a_jump_that_does_not_come_back_is_counted_not_dropped():
    t = np.arange(0.0, 20.0, 0.01)
    ang = np.unwrap(np.where((t % 4) < 3, -np.pi / 2 + 1.5 * (t % 4), 0.0))
    pos = np.c_[0.04 * np.cos(ang), np.zeros_like(t), 0.04 * np.sin(ang)]
    tr = Trajectories(t, pos, np.zeros(t.size, int), np.full(t.size, np.nan), t * 0)
    keep, info = quality.drop_outliers(tr, 0.05)
    # The track jumps to angle 0 and back to -π/2 every 4 s: steps, not spikes.
    assert keep.all() and info["dropped"] == 0 and info["jumps"] >= 8
