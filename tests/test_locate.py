"""Birmingham-method locator: synthetic LoRs with known truth, and the real camera data."""

from pathlib import Path

import numpy as np
import pytest

from drumjax.cli import main
from drumjax.pept import locate as lc

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "pept_lors_2p_42rpm"
SEP = 0.712


def synthetic_lors(points, t, sigma=1e-3, random_fraction=0.2, seed=0):
    """One LoR per time in ``t`` through ``points`` (n, 3) displaced by N(0, sigma) normal to
    the line, or a random line between the screens with probability ``random_fraction``."""
    rng = np.random.default_rng(seed)
    n = len(t)
    a = np.stack([rng.uniform(0, 0.6, n), rng.uniform(0, 0.45, n), np.zeros(n)], 1)
    p = points + rng.normal(0, sigma, (n, 3))
    d = p - a
    b = a + d * (SEP / d[:, 2:3])
    rand = rng.random(n) < random_fraction
    b[rand] = np.stack(
        [
            rng.uniform(0, 0.6, rand.sum()),
            rng.uniform(0, 0.45, rand.sum()),
            np.full(rand.sum(), SEP),
        ],
        1,
    )
    return np.concatenate([t[:, None], a, b], 1)


def test_static_tracer_error_and_sqrt_n_scaling():
    n = 200_000
    t = np.arange(n) * 1e-5
    truth = np.array([0.3, 0.2, 0.35])
    lors = synthetic_lors(np.tile(truth, (n, 1)), t, sigma=2e-3)
    rms = {}
    for N in (100, 400):
        loc = lc.birmingham(lors, sample_size=N, fopt=0.5)
        err = np.linalg.norm(loc[:, 1:4] - truth, axis=1)
        rms[N] = np.sqrt(np.mean(err**2))
        # The reported error is the rms line distance, about sigma·√2 for kept lines.
        assert 0.5e-3 < np.median(loc[:, 4]) < 3e-3
    assert rms[100] < 2e-3
    assert 1.5 < rms[100] / rms[400] < 2.7  # ~ √(400/100) = 2


def test_moving_tracer_and_overlap():
    n = 100_000
    t = np.arange(n) * 1e-5
    omega = 2 * np.pi * 0.5
    path = np.stack(
        [0.3 + 0.08 * np.cos(omega * t), 0.22 + 0.08 * np.sin(omega * t), np.full(n, 0.356)], 1
    )
    lors = synthetic_lors(path, t, sigma=1e-3, seed=1)
    loc = lc.birmingham(lors, sample_size=250, overlap=125)
    assert loc.shape[0] == (n - 250) // 125 + 1
    truth = np.stack(
        [
            0.3 + 0.08 * np.cos(omega * loc[:, 0]),
            0.22 + 0.08 * np.sin(omega * loc[:, 0]),
            np.full(len(loc), 0.356),
        ],
        1,
    )
    err = np.linalg.norm(loc[:, 1:4] - truth, axis=1)
    assert np.median(err) < 1.5e-3
    c = lc.fit_circle(loc[:, 0], loc[:, 1:4])
    assert c.radius == pytest.approx(0.08, abs=5e-4)
    assert abs(c.omega) == pytest.approx(omega, rel=0.01)


def test_two_tracers_separate_and_link():
    n = 100_000
    t = np.arange(n) * 1e-5
    which = np.random.default_rng(3).random(n) < 0.5
    pts = np.where(which[:, None], [0.25, 0.2, 0.3], [0.35, 0.25, 0.4])
    lors = synthetic_lors(pts, t, sigma=1e-3, random_fraction=0.1, seed=2)
    loc = lc.locate_tracers(lors, n_tracers=2, sample_size=300)
    ids = lc.link_trajectories(loc, max_speed=1.0, max_gap=0.05, max_error=3e-3)
    big = [k for k in np.unique(ids[ids >= 0]) if np.sum(ids == k) > 50]
    assert len(big) == 2
    centres = sorted(tuple(np.round(loc[ids == k, 1:4].mean(0), 2)) for k in big)
    assert centres == [(0.25, 0.2, 0.3), (0.35, 0.25, 0.4)]


def test_reader_errors(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("header\nSeparation= 712\n0.0\t1\t2\t3\t4\n0.1\t1\tx\t3\t4\n")
    with pytest.raises(lc.LoRError, match=r"bad.csv: line 4, column 'y1': value 'x'"):
        lc.read_adac(f)
    f.write_text("no separation here\n0.0\t1\t2\t3\t4\n")
    with pytest.raises(lc.LoRError, match="Separation="):
        lc.read_adac(f)
    assert lc.read_adac(f, separation=500.0)[0, 6] == pytest.approx(0.5)


def test_locate_cli(tmp_path, capsys):
    n = 20_000
    t = np.arange(n) * 1e-4
    lors = synthetic_lors(np.tile([0.3, 0.2, 0.35], (n, 1)), t)
    f = tmp_path / "lors.txt"
    body = "\n".join(
        "\t".join(f"{v:.4f}" for v in (1e3 * r[0], *(1e3 * r[[1, 2, 4, 5]]))) for r in lors
    )
    f.write_text("synthetic\nSeparation= 712\n" + body + "\n")
    out = tmp_path / "loc"
    assert main(["locate", str(f), "--out", str(out)]) == 0
    import pandas as pd

    traj = pd.read_csv(out / "trajectories.csv")
    assert list(traj.columns) == ["t_s", "x_m", "y_m", "z_m", "error_m", "tracer_id"]
    assert np.allclose(traj[["x_m", "y_m", "z_m"]].median(), [0.3, 0.2, 0.35], atol=1e-3)
    assert main(["locate", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(not SHARED.exists(), reason="../shared PEPT LoR data not present")
def test_real_42rpm_file_gives_two_circles():
    lors = lc.read_adac(SHARED / "sample_2p_42rpm.csv")
    loc = lc.locate_tracers(lors, n_tracers=2, sample_size=250)
    ids = lc.link_trajectories(loc, max_speed=1.0, max_gap=0.1, max_error=2 * np.median(loc[:, 4]))
    uniq, counts = np.unique(ids[ids >= 0], return_counts=True)
    top = uniq[np.argsort(-counts)][:2]
    for k in top:
        m = ids == k
        c = lc.fit_circle(loc[m, 0], loc[m, 1:4])
        assert 0.083 < c.radius < 0.089
        assert abs(c.omega) * 60 / (2 * np.pi) == pytest.approx(42.0, rel=0.02)
        assert loc[m, 0].max() - loc[m, 0].min() > 1.5  # the whole record


@pytest.mark.skipif(not SHARED.exists(), reason="../shared PEPT LoR data not present")
def test_real_static_file_gives_two_points():
    with pytest.warns(UserWarning, match="incomplete last row"):
        lors = lc.read_adac(SHARED / "sample_2p_static.csv")
    loc = lc.locate_tracers(lors, n_tracers=2, sample_size=250)
    ids = lc.link_trajectories(loc, max_speed=0.05, max_gap=0.5, max_error=2 * np.median(loc[:, 4]))
    uniq, counts = np.unique(ids[ids >= 0], return_counts=True)
    top = uniq[np.argsort(-counts)][:2]
    assert counts.max() > 40
    for k in top:
        spread = loc[ids == k, 1:4].std(0)
        assert np.all(spread < 2e-3)


def test_pept_line_data_text_reads_as_3d_lors(tmp_path):
    """pept's LineData.to_csv: a '# t x1 y1 z1 x2 y2 z2' header, spaces, ms and mm."""
    f = tmp_path / "lines.csv"
    f.write_text("# t x1 y1 z1 x2 y2 z2\n0.5 1 2 3 4 5 6\n1.5 1 2 3 4 5 7\n")
    lors = lc.read_lors(f, "ms", "mm")
    np.testing.assert_allclose(lors[:, 0], [5e-4, 1.5e-3])
    np.testing.assert_allclose(lors[1, 1:], [1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 7e-3])
