"""PEPT analysis on synthetic trajectories with known truth, bad files, and the DEM example."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import paper_model, synthetic_analysis_config

import drumjax as dj
from drumjax.cli import main
from drumjax.pept import (
    Trajectories,
    TrajectoryError,
    checks,
    dispersion_per_tracer,
    fit_rigid_rotation,
    layer_depths,
    local_polynomial_velocity,
    occupancy,
    path_occupancy,
    pipeline,
    read_trajectories,
    segments,
    time_weights,
    velocity_profiles,
)
from drumjax.pept import synthetic as synth

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data" / "examples"
SHARED = ROOT.parent / "shared" / "data" / "dem_drum_14p87rpm"
BED_TRUTH = json.loads((ROOT / "benchmarks" / "results" / "bed_truth.json").read_text())


def make_traj(t, pos, ids=None):
    n = len(t)
    ids = np.zeros(n, int) if ids is None else ids
    return Trajectories(np.asarray(t), np.asarray(pos), ids, np.full(n, np.nan), np.full(n, np.nan))


def test_local_polynomial_velocity_exact_on_quadratic_and_nan_at_ends():
    t = np.linspace(0.0, 1.0, 101)
    pos = np.stack([3 * t**2, -2 * t, 0.5 + 0 * t], 1)
    v = local_polynomial_velocity(make_traj(t, pos), window=7, max_gap=0.02)
    np.testing.assert_allclose(v[3:-3, 0], 6 * t[3:-3], atol=1e-10)
    np.testing.assert_allclose(v[3:-3, 1], -2.0, atol=1e-10)
    assert np.isnan(v[:3]).all() and np.isnan(v[-3:]).all()


def test_gaps_split_segments_and_carry_no_time():
    t = np.r_[np.arange(0, 1, 0.01), np.arange(2, 3, 0.01)]
    tr = make_traj(t, np.zeros((t.size, 3)))
    seg = segments(tr, 0.05)
    assert seg[0] == 0 and seg[-1] == 1
    w = time_weights(tr, 0.05)
    assert w.sum() == pytest.approx(0.99 + 0.99, rel=1e-9)


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks and chunks of a few locations, so that short arrays span many threads."""
    from drumjax.pept import blocks

    monkeypatch.setattr(blocks, "BLOCK", 64)
    monkeypatch.setattr(blocks, "CHUNK", 16)
    from drumjax.pept import fields, structure

    monkeypatch.setattr(fields, "CHUNK", 16)
    monkeypatch.setattr(structure, "CHUNK", 16)
    return blocks


def _tracks(n=3000, seed=3):
    rng = np.random.default_rng(seed)
    tracer = np.sort(rng.integers(0, 7, n))
    t = np.cumsum(rng.choice([0.01, 0.01, 0.01, 0.2], n))
    pos = np.cumsum(rng.normal(0, 0.004, (n, 3)), 0) % 0.1 - 0.05
    pos[rng.random(n) < 0.02, 0] = np.nan
    return make_traj(t, pos, tracer)


def test_blocked_segments_weights_and_sums_match_a_direct_loop(small_blocks, monkeypatch):
    from drumjax.pept import fields

    tr = _tracks()
    n = len(tr)
    seg, w = segments(tr, 0.05), time_weights(tr, 0.05)
    # Direct loop: a new segment at a new tracer or a step outside (0, 0.05] s.
    ref_seg = np.zeros(n, int)
    ref_w = np.zeros(n)
    for i in range(1, n):
        dt = tr.t[i] - tr.t[i - 1]
        same = tr.tracer[i] == tr.tracer[i - 1] and 0 < dt <= 0.05
        ref_seg[i] = ref_seg[i - 1] + (not same)
        if same:
            ref_w[i] += dt / 2
            ref_w[i - 1] += dt / 2
    assert np.array_equal(seg, ref_seg)
    np.testing.assert_allclose(w, ref_w, rtol=1e-12, atol=1e-15)

    edges = np.linspace(-0.05, 0.05, 11)
    X, Z, V = tr.pos[:, 0], tr.pos[:, 2], tr.pos[:, 1]
    flat = fields.flat_bins(X, edges, Z, edges)
    assert np.array_equal(
        flat, fields.flat_index(fields.bin_index(X, edges), fields.bin_index(Z, edges), 10)
    )
    new = fields.visits(flat, tr.tracer, seg)
    got = fields.binned_sums(flat, 100, (X, V), w, new)
    ref = {k: np.zeros(100) for k in ("time", "count", "visits", "sx", "sv", "qx")}
    prev = None
    for i in range(n):
        f = flat[i]
        starts, prev = (f, seg[i]) != prev, (f, seg[i])
        if f < 0 or not (w[i] > 0 and np.isfinite(X[i]) and np.isfinite(V[i])):
            continue
        # A visit is counted where it starts at a location that carries a value.
        ref["visits"][f] += starts
        ref["time"][f] += w[i]
        ref["count"][f] += 1
        ref["sx"][f] += w[i] * X[i]
        ref["sv"][f] += w[i] * V[i]
        ref["qx"][f] += w[i] * X[i] ** 2
    np.testing.assert_allclose(got["time"], ref["time"], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(got["count"], ref["count"])
    np.testing.assert_array_equal(got["visits"], ref["visits"])
    np.testing.assert_allclose(got["sum"][:, 0], ref["sx"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got["sum"][:, 1], ref["sv"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got["sq"][:, 0], ref["qx"], rtol=1e-12, atol=1e-15)
    # The fixed blocks make the result the same, to the bit, on any number of threads.
    monkeypatch.setenv("DRUMJAX_THREADS", "1")
    serial = fields.binned_sums(flat, 100, (X, V), w, new)
    for k in got:
        assert np.array_equal(got[k], serial[k]), k
    assert np.array_equal(segments(tr, 0.05), seg)


def test_bins_are_closed_at_the_top_edge_on_uniform_and_uneven_edges():
    from drumjax.pept import fields

    v = np.array([-0.1, 0.0, 0.25, 0.5, 0.9999, 1.0, 1.0001, np.nan, np.inf, -np.inf])
    for edges in (np.linspace(0, 1, 5), np.array([0.0, 0.1, 0.5, 0.7, 1.0])):
        k = fields.bin_index(v, edges)
        assert k[[0, 6, 7, 8, 9]].tolist() == [-1] * 5
        assert k[1] == 0 and k[4] == 3 and k[5] == 3
    assert fields.bin_index(np.array([0.25, 0.5]), np.linspace(0, 1, 5)).tolist() == [1, 2]


def rigid_tracers(omega=1.3, centre=(0.004, -0.003), n=30, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 10.0, 0.01)
    rows = []
    for _k in range(n):
        r = rng.uniform(0.005, 0.048)
        ph = rng.uniform(0, 2 * np.pi)
        X = centre[0] + r * np.cos(ph + omega * t)
        Z = centre[1] + r * np.sin(ph + omega * t)
        rows.append(np.stack([X, rng.uniform(0, 0.01) + 0 * t, Z], 1))
    pos = np.concatenate(rows) + rng.normal(0, noise, (n * t.size, 3))
    return make_traj(np.tile(t, n), pos, np.repeat(np.arange(n), t.size))


def test_rigid_rotation_gives_omega_centre_and_no_active_layer():
    tr = rigid_tracers(noise=5e-4)
    v = local_polynomial_velocity(tr, 15, 0.05)
    ok = np.isfinite(v[:, 0])
    Om, c, _ = fit_rigid_rotation(tr.pos[ok, 0], tr.pos[ok, 2], v[ok, 0], v[ok, 2])
    assert Om == pytest.approx(1.3, rel=5e-3)
    assert c == pytest.approx((0.004, -0.003), abs=3e-4)
    tr_cw = rigid_tracers(omega=-1.3)
    v = local_polynomial_velocity(tr_cw, 15, 0.05)
    ok = np.isfinite(v[:, 0])
    assert fit_rigid_rotation(tr_cw.pos[ok, 0], tr_cw.pos[ok, 2], v[ok, 0], v[ok, 2])[0] < 0
    # Seen in a bed frame, rigid rotation departs nowhere from -ω(h + y): no active layer.
    frame = dj.pept.DrumFrame(0.05, (0.004, -0.003), 1.3, 1, math.radians(30), 0.3, 1, 0, 2)
    x, y, _ = frame.to_bed(tr.pos)
    u, vv, _ = frame.velocity_to_bed(local_polynomial_velocity(tr, 15, 0.05))
    L = float(frame.geometry.half_chord)
    w = time_weights(tr, 0.05)
    edges = np.arange(0.0, 0.04, 0.003)
    pr = velocity_profiles(
        x / (2 * L),
        y,
        u,
        vv,
        w,
        tr.tracer,
        segment=segments(tr, 0.05),
        s_positions=[0.5],
        half_width=0.1,
        y_edges=edges,
    )
    d, _, a, _ = layer_depths(
        pr["y"],
        pr["u"][0],
        pr["u_se"][0],
        frame.rigid_u,
        threshold=0.1,
        min_visits=5,
        visits_=pr["visits"][0],
    )
    assert np.isnan(d) and np.isnan(a)


@pytest.fixture(scope="module")
def model():
    return paper_model()


SYNTH_CFG = synthetic_analysis_config(150)


def test_known_active_layer_gives_delta_alpha_and_frame_back(model):
    p = synth.uniform_bed_points(model, 300, seed=1)
    t, x, y, z = synth.simulate_bed(
        model, p[:, 0], p[:, 1], 6.0, 0.002, percolate=False, save_every=5
    )
    tr = synth.to_lab(model, t, x, y, z, sense=1, centre=(0.01, -0.005))
    tr = synth.add_pept_effects(tr, noise=5e-4, dropout_rate=0.5, seed=2)
    s = pipeline.analyse(tr, SYNTH_CFG).summary
    assert s["omega_rad_s"] == pytest.approx(float(model.flow.omega), rel=0.02)
    assert s["sense"] == "ccw"
    assert s["centre_m"] == pytest.approx([0.01, -0.005], abs=2e-3)
    assert s["repose_angle_deg"] == pytest.approx(27.0, abs=2.5)
    assert s["fill"] == pytest.approx(0.26, abs=0.02)
    L = 2 * float(model.geometry.half_chord)
    for k, sk in enumerate((0.3, 0.5, 0.7)):
        assert s["delta_m"]["value"][k] == pytest.approx(float(model.flow.delta(L * sk)), rel=0.08)
        assert s["alpha_m"]["value"][k] == pytest.approx(float(model.flow.alpha(L * sk)), rel=0.08)


def _creeping_bed(model, seed):
    """(the model with a creeping bed, its lab-frame tracers (150, 10 s, seed ``seed``), the
    same with 1 mm of Gaussian location noise (seed ``seed`` + 1)); no diameter is given."""
    import equinox as eqx

    creeping = eqx.tree_at(
        lambda m: m.flow.creep,
        model,
        dj.PassiveCreep(np.float64(0.15), np.float64(0.25)),
        is_leaf=lambda x: x is None,
    )
    p = synth.uniform_bed_points(creeping, 150, seed=seed)
    t, x, y, z = synth.simulate_bed(
        creeping, p[:, 0], p[:, 1], 10.0, 2e-3, seed=seed, percolate=False, save_every=5
    )
    clean = synth.to_lab(creeping, t, x, y, z, sense=1)
    return creeping, clean, synth.add_pept_effects(clean, noise=1e-3, seed=seed + 1)


def test_the_middle_of_the_wall_band_measures_omega_through_location_noise(model):
    """A creeping bed with 1 mm of location noise and no diameter column, its centre given: ω
    read from each track's angle (the record is noisy) stays within 0.1 % of the noise-free
    value in the band's middle; the whole band still reads low (its chord ends mix in the
    slower layer and creep), by 0.5 %, where velocities through noisy locations made it 2.3 %."""
    from drumjax.pept.pipeline import config_from_dict
    from drumjax.pept.stages.bed import prepare

    _, clean, noisy = _creeping_bed(model, 4)

    def rpm(tr, band):
        drum = {"radius_m": 0.12, "rpm": 9.6, "centre_m": [0.0, 0.0], "omega_band": band}
        cfg = config_from_dict(drum, None, {"species": "large"}, {"bootstrap_replicates": 0})
        return prepare(tr, cfg).frame.omega * 60.0 / (2.0 * np.pi)

    whole, middle = rpm(noisy, "whole"), rpm(noisy, "middle")
    ref = rpm(clean, "middle")
    assert ref == pytest.approx(9.6, rel=0.005)
    # Measured: whole -0.49 %, middle -0.02 % of the noise-free middle.
    assert ref * 0.99 < whole < ref * 0.998
    assert middle == pytest.approx(ref, rel=0.001)
    with pytest.raises(dj.ConfigError, match="omega_band"):
        config_from_dict({"radius_m": 0.12, "omega_band": "edge"}, None, {"species": "large"})


@pytest.fixture(scope="module")
def creeping_records(model):
    """A creeping bed of the paper's drum (150 tracers, 10 s), noise-free and with 1 mm of
    Gaussian location noise; no diameter is given."""
    return _creeping_bed(model, 6)


def _noisy_frame(tr, method=None, band="middle"):
    from drumjax.pept.pipeline import config_from_dict
    from drumjax.pept.stages.bed import prepare

    drum = {"radius_m": 0.12, "rpm": 9.6, "omega_band": band}
    if method:
        drum["centre_method"] = method
    cfg = config_from_dict(drum, None, {"species": "large"}, {"bootstrap_replicates": 0})
    bed = prepare(tr, cfg)
    return bed.frame, bed.warnings


def test_location_noise_is_measured_from_third_differences(creeping_records):
    from drumjax.pept.trajectories import location_noise

    _, clean, noisy = creeping_records
    assert location_noise(noisy, 0.05) == pytest.approx(1e-3, rel=0.05)
    # The motion's own third differences (jerk times dt³) are far below any lab's noise.
    assert location_noise(clean, 0.05) < 5e-5
    short = noisy.select(np.arange(len(noisy)) < 20)
    assert math.isnan(location_noise(short, 0.05))


def test_a_noisy_records_centre_comes_from_the_bed_turning_not_the_wall(creeping_records):
    model, clean, noisy = creeping_records
    fill = float(model.geometry.fill)
    wall, said = _noisy_frame(noisy, "wall")
    assert any('centre_method = "rotation"' in w for w in said)
    auto, warnings = _noisy_frame(noisy)
    assert auto.centre_method == "rotation" and wall.centre_method == "wall"
    assert auto.location_noise == pytest.approx(1e-3, rel=0.05)
    # Noise carries the outermost locations outwards and moves the wall circle (measured
    # 3.0 mm off, fill 0.018 low); the bed turns about the true centre (measured 0.37 mm off,
    # the scatter of this short record; fill 0.001 low).
    assert np.hypot(*wall.centre) > 1.5e-3
    assert np.hypot(*auto.centre) < 0.6e-3
    assert abs(wall.fill - fill) > 0.008
    assert auto.fill == pytest.approx(fill, abs=0.004)
    assert auto.omega * 30.0 / np.pi == pytest.approx(9.6, rel=0.01)
    assert not any("noise" in w for w in warnings)
    # The noise-free record keeps the wall, which is right there.
    calm, _ = _noisy_frame(clean)
    assert calm.centre_method == "wall" and np.hypot(*calm.centre) < 1e-3
    # The whole band read through noise is low (measured 0.46 % below the middle), and the
    # analysis says so.
    whole, warnings = _noisy_frame(noisy, band="whole")
    assert 0.99 * auto.omega < whole.omega < 0.998 * auto.omega
    assert any('omega_band = "middle"' in w for w in warnings)
    from drumjax.pept.pipeline import config_from_dict

    with pytest.raises(dj.ConfigError, match="centre_method"):
        config_from_dict({"radius_m": 0.12, "centre_method": "fit"}, None, {"species": "large"})


def test_rotation_centre_follows_a_creeping_bed_and_needs_enough_wall_locations():
    from drumjax.pept.frame import rotation_centre

    rng = np.random.default_rng(3)
    R, c = 0.1, np.array([0.004, -0.002])
    # The bottom of the drum, turning faster at the wall than inside it.
    ang = rng.uniform(-0.75 * np.pi, -0.25 * np.pi, 20000)
    rho = R * rng.uniform(0.6, 1.0, ang.size)
    om = 1.2 + 0.8 * (rho / R - 1.0)
    X, Z = c[0] + rho * np.cos(ang), c[1] + rho * np.sin(ang)
    # Velocity noise of 2.5 % of the wall speed: the centre scatters by about 0.07 mm.
    vX = -om * (Z - c[1]) + 0.003 * rng.standard_normal(ang.size)
    vZ = om * (X - c[0]) + 0.003 * rng.standard_normal(ang.size)
    w = np.ones(ang.size)
    got, om_wall = rotation_centre(X, Z, vX, vZ, w, (0.0, 0.0), radius=R)
    assert got == pytest.approx(tuple(c), abs=3e-4)
    assert om_wall == pytest.approx(1.2, rel=0.01)
    assert rotation_centre(X[:50], Z[:50], vX[:50], vZ[:50], w[:50], (0.0, 0.0), radius=R) is None


def test_a_tracks_angle_gives_omega_through_noise_where_a_long_velocity_window_cannot():
    """Tracers riding the wall of a drum that turns rigidly, with 1 mm of location noise: the
    angle's rate over 0.05 revolution gives ω to 0.2 %; a quadratic through positions over a
    half-window T under-reads the speed by about (ωT)²/10, which is why the angle is used."""
    from drumjax.pept.frame import WholeBand, wall_angular_rate
    from drumjax.pept.trajectories import local_polynomial_velocity

    rng = np.random.default_rng(5)
    R, om, dt, n = 0.05, 1.5, 0.01, 3000
    rows, ids = [], []
    for k in range(8):
        phase = rng.uniform(0, 2 * np.pi)
        rho = R - 0.001 - 0.002 * rng.uniform()
        th = phase + om * dt * np.arange(n)
        rows.append(np.stack([rho * np.cos(th), np.zeros(n), rho * np.sin(th)], 1))
        ids.append(np.full(n, k))
    pos = np.concatenate(rows)
    noisy = pos + rng.normal(0, 1e-3, pos.shape)
    t = np.tile(dt * np.arange(n), 8)
    seg = np.concatenate(ids)
    X, Z = noisy[:, 0], noisy[:, 2]
    w = np.full(t.size, dt)
    got = wall_angular_rate(
        X,
        Z,
        t,
        seg,
        w,
        (0.0, 0.0),
        d_loc=np.zeros(t.size),
        radius=R,
        n_down=np.array([0.0, -1.0]),
        omega_band=WholeBand(),
        omega0=om,
    )
    assert got == pytest.approx(om, rel=0.002)
    # Noise-free, a quadratic through 2k + 1 positions is slow by the circle's cubic term,
    # (ω dt)² (3k² + 3k - 1)/30, which is (ωT)²/10 for a long half-window T = k dt.
    clean = make_traj(t, pos, seg)
    for window in (21, 61):
        v = local_polynomial_velocity(clean, window, 0.05, 2)
        speed = np.nanmedian(np.hypot(v[:, 0], v[:, 2]) / np.hypot(pos[:, 0], pos[:, 2]))
        k = window // 2
        bias = -((om * dt) ** 2) * (3 * k * k + 3 * k - 1) / 30
        assert speed / om - 1 == pytest.approx(bias, rel=0.02)


def test_random_walk_gives_dz_back():
    rng = np.random.default_rng(4)
    D, dt, n = 3e-6, 0.01, 4000
    rows, ids = [], []
    for k in range(20):
        z = np.cumsum(np.sqrt(2 * D * dt) * rng.normal(size=n))
        rows.append(z)
        ids.append(np.full(n, k))
    t = np.tile(dt * np.arange(n), 20)
    z = np.concatenate(rows)
    ids = np.concatenate(ids)
    tr = make_traj(t, np.stack([0 * z, z, 0 * z], 1), ids)
    res = dispersion_per_tracer(tr.t, z, ids, 0.5, 5.0)
    vals = np.array([r["Dz_m2_s"] for r in res.values()])
    mean, se = vals.mean(), vals.std(ddof=1) / np.sqrt(vals.size)
    assert abs(mean - D) < 3 * se
    assert se < 0.2 * D


def test_msd_pairs_by_time_on_irregular_sampling_with_dropouts():
    """Jittered time steps, 5 % random drop-outs, bursts of missing data and location noise:
    every lag keeps its pairs and D_z comes back."""
    from drumjax.pept.dispersion import msd

    rng = np.random.default_rng(7)
    D, n_tr = 3e-6, 20
    t_all, z_all, id_all = [], [], []
    for k in range(n_tr):
        dt = 0.004 * rng.uniform(0.5, 1.5, 12000)  # irregular: 2-6 ms
        t = np.cumsum(dt)
        z = np.cumsum(np.sqrt(2 * D * dt) * rng.normal(size=dt.size))
        keep = rng.uniform(size=t.size) > 0.05
        for start in rng.integers(0, t.size - 200, 5):  # 5 bursts of 200 missing points
            keep[start : start + 200] = False
        z = z + rng.normal(0.0, 2e-4, z.size)  # 0.2 mm location noise
        t_all.append(t[keep])
        z_all.append(z[keep])
        id_all.append(np.full(keep.sum(), k))
    t, z, ids = map(np.concatenate, (t_all, z_all, id_all))
    lags = np.linspace(0.5, 5.0, 20)
    curve, pairs, actual = msd(t[ids == 0], z[ids == 0], lags)
    n0 = int((ids == 0).sum())
    assert (pairs > 0.6 * n0).all()  # every lag keeps most of its pairs
    assert np.allclose(actual, lags, atol=0.003)
    res = dispersion_per_tracer(t, z, ids, 0.5, 5.0)
    vals = np.array([r["Dz_m2_s"] for r in res.values()])
    assert np.isfinite(vals).all()
    mean, se = vals.mean(), vals.std(ddof=1) / np.sqrt(vals.size)
    assert abs(mean - D) < 3 * se and abs(mean - D) < 0.15 * D
    # Pairing by index offset, within 1 % of the median step, kept under 1 % of those pairs.
    t0 = t[ids == 0]
    med = np.median(np.diff(t0))
    for lag, p in zip(lags, pairs, strict=True):
        m = int(round(lag / med))
        assert np.sum(np.abs(t0[m:] - t0[:-m] - lag) < 0.01 * med) < 0.01 * p


def test_uniform_motion_gives_uniform_occupancy():
    # A tracer crossing a 10-cell row at constant speed, back and forth.
    t = np.arange(0.0, 20.0, 0.001)
    X = 0.05 * (1 - np.abs((t % 2.0) - 1.0))  # triangle wave over [0, 0.05]
    w = np.full(t.size, 0.001)
    edges = np.linspace(0.0, 0.05, 11)
    occ = occupancy(X, np.full(t.size, 0.5), edges, np.array([0.0, 1.0]), w)[:, 0]
    np.testing.assert_allclose(occ, 0.1, rtol=1e-2)
    # The path mode, from locations 20 ms apart, shares each step between the cells it crosses.
    ts = t[::20]
    Xs = X[::20]
    occ_p = path_occupancy(
        Xs,
        np.full(ts.size, 0.5),
        np.ones(ts.size - 1, bool),
        np.diff(ts),
        edges,
        np.array([0.0, 1.0]),
        radius=0.0,
    )[:, 0]
    np.testing.assert_allclose(occ_p, 0.1, rtol=1e-2)
    # ... and beats counting the coarse locations as points.
    ws = np.full(ts.size, 0.02)
    occ_c = occupancy(Xs, np.full(ts.size, 0.5), edges, np.array([0.0, 1.0]), ws)[:, 0]
    assert np.max(np.abs(occ_p - 0.1)) < np.max(np.abs(occ_c - 0.1))


def write_csv(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "body, expect",
    [
        ("t,x,y,z\n0,0,0,0\n0.01,0,0,nan\n", "row 3 (line 3 counting the header), column 'z'"),
        ("t,x,y,z\n0,0,0,0\n0.02,0,0,0\n0.01,0,0,0\n", "row 4, column 't': time 0.01 is earlier"),
        ("t,x,y,z\n0,0,0,0\n0,1,0,0\n", "duplicate time"),
        ("t,x,y\n0,0,0\n", "missing column 'z'"),
        ("t,x,y,z\n0,a,0,0\n", "column 'x': value 'a' is not a finite number"),
    ],
)
def test_bad_files_name_file_row_column(tmp_path, body, expect):
    p = write_csv(tmp_path / "bad.csv", body)
    with pytest.raises(TrajectoryError) as err:
        read_trajectories(p)
    assert expect in str(err.value) and str(p) in str(err.value)


def test_units_and_ids_across_files(tmp_path):
    a = write_csv(tmp_path / "a.csv", "t_ms,x_mm,y_mm,z_mm\n0,1,2,3\n10,2,2,3\n")
    b = write_csv(tmp_path / "b.csv", "t_ms,x_mm,y_mm,z_mm\n5,1,2,3\n15,1,2,4\n")
    cols = {"t": "t_ms", "x": "x_mm", "y": "y_mm", "z": "z_mm"}
    tr = read_trajectories([a, b], cols, time_unit="ms", length_unit="mm")
    assert list(tr.tracer) == [0, 0, 1, 1]
    np.testing.assert_allclose(tr.t, [0, 0.01, 0.005, 0.015])
    np.testing.assert_allclose(tr.pos[0], [1e-3, 2e-3, 3e-3])


def test_analyse_cli_bad_config_exits_2(tmp_path, capsys):
    cfg = tmp_path / "a.toml"
    cfg.write_text(
        '[data]\nfiles = ["missing.csv"]\n[drum]\nradius_m = 0.05\n'
        "[species]\nsplit_diameter_m = 2e-3\nfines_fraction = 0.2\n"
    )
    assert main(["analyse", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "diameter_column" in err and "Traceback" not in err
    cfg.write_text(
        '[data]\nfiles = ["missing.csv"]\n[drum]\nradius_m = 0.05\n'
        "[species]\nsmall_ids = [1]\nfines_fraction = 0.2\n"
    )
    assert main(["analyse", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "missing.csv: no such file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_dem_example_runs_and_is_physical(tmp_path):
    """The shipped 50 Hz copy of the DEM run (no ../shared needed)."""
    out = tmp_path / "dem"
    assert main(["analyse", str(EXAMPLES / "dem_14p87rpm_analyse.toml"), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["provenance"]["input_sha256"]["config"]["sha256"]
    assert len(s["provenance"]["input_sha256"]) == 1 + len(s["config"]["data"]["files"])
    assert s["omega_rad_s"] == pytest.approx(1.5572, rel=0.05)
    assert s["sense"] == "cw"  # right-handed about +y: from +z towards +x
    # Against the all-particle truth of scripts/bed_truth_from_snapshots.py (every particle
    # every 0.5 s): the 40 tracers give the repose angle within 1° and the fill within 0.01.
    truth = BED_TRUTH["dem_drum_14p87rpm"]
    assert abs(s["repose_angle_deg"] - truth["repose_angle_deg"]) < 1.0
    assert abs(s["fill"] - truth["fill"]) < 0.01
    lam = [v for v in s["Lambda"]["value"] if v is not None]
    assert len(lam) >= 3 and all(0.3 < v < 0.95 for v in lam)
    for sp in ("small", "large"):
        assert 1e-7 < s["Dz_m2_s"][sp]["value"] < 1e-4
        assert s["turnover_s"][sp]["value"] > 0
    import pandas as pd

    conc = pd.read_csv(out / "concentration_profiles.csv")
    mid = conc[np.isclose(conc.x_over_2L, 0.5)]
    assert mid.concentration.max() > 0.5  # fines collect in the core
    for name in ("velocity_profiles.csv", "layer_depths.csv", "surface_velocity.csv", "msd.png"):
        assert (out / name).exists()
    # Errors: 40 tracers, so whole records are resampled; the threshold systematic is there.
    assert s["errors"]["method"] == "bootstrap" and s["errors"]["unit"] == "record"
    assert s["errors"]["units"] == 40 and s["errors"]["u_err_growth_when_blocks_double"] is None
    depths = pd.read_csv(out / "layer_depths.csv")
    ok = depths.delta_sys_m.notna()
    assert ok.sum() >= 3 and np.all(depths.delta_sys_m[ok] > depths.delta_err_m[ok])
    vel = pd.read_csv(out / "velocity_profiles.csv")
    assert np.all(vel.u_err_m_s >= vel.u_err_visits_m_s) and vel.units.max() == 40


def test_short_blocks_are_checked_against_longer_ones():
    """With blocks of half a revolution, the bootstrap is redone with blocks twice as long;
    on this short DEM record (little persistence) the errors do not grow."""
    cfg = pipeline.load_analysis_config(EXAMPLES / "dem_14p87rpm_analyse.toml")
    cfg["analysis"]["bootstrap_block_revolutions"] = 0.5
    cfg["analysis"]["bootstrap_replicates"] = 100
    s = pipeline.analyse(pipeline.read_data(cfg), cfg).summary
    assert s["errors"]["unit"] == "block" and s["errors"]["units"] > 200
    assert 0.8 < s["errors"]["u_err_growth_when_blocks_double"] < 1.2
    assert not any("blocks double" in w for w in s["warnings"])


@pytest.mark.skipif(not SHARED.exists(), reason="../shared DEM data not present")
def test_full_dem_data_agree_with_subsample():
    cfg = pipeline.load_analysis_config(EXAMPLES / "dem_14p87rpm_analyse.toml")
    cfg["data"]["files"] = [str(SHARED / "tracers.csv")]
    cfg["analysis"]["velocity_window"] = 9
    tr = read_trajectories(cfg["data"]["files"], {"id": "tracer_id", "diameter": "diameter"})
    s = pipeline.analyse(tr, cfg).summary
    assert s["omega_rad_s"] == pytest.approx(1.5572, rel=0.05)
    assert s["centre_m"] == pytest.approx([0.0, 0.0], abs=1e-3)
    assert 0.24 < s["fill"] < 0.28


# --- sanity checks of data against the config ------------------------------------------------


@pytest.fixture(scope="module")
def bed_tracers(model):
    p = synth.uniform_bed_points(model, 200, seed=3)
    t, x, y, z = synth.simulate_bed(
        model, p[:, 0], p[:, 1], 3.0, 0.002, percolate=False, save_every=5
    )
    return synth.to_lab(model, t, x, y, z, sense=1, centre=(0.0, 0.0))


def _cfg(**changes):
    import copy

    cfg = copy.deepcopy(SYNTH_CFG)
    for key, value in changes.items():
        section, name = key.split("__")
        cfg[section][name] = value
    return cfg


def _scaled(tr, t=1.0, pos=1.0):
    return Trajectories(tr.t * t, tr.pos * pos, tr.tracer, tr.diameter, tr.error)


def test_check_mm_data_declared_as_metres(bed_tracers):
    with pytest.raises(TrajectoryError, match=r"length_unit = 'm'.*radius_m"):
        pipeline.analyse(_scaled(bed_tracers, pos=1e3), _cfg())


def test_check_metre_data_with_a_mm_radius_claim(bed_tracers):
    with pytest.raises(TrajectoryError, match="the data span only"):
        pipeline.analyse(_scaled(bed_tracers, pos=1e-3), _cfg())


def test_check_ms_data_declared_as_seconds(bed_tracers):
    with pytest.raises(TrajectoryError, match="time_unit = 'ms'"):
        pipeline.analyse(_scaled(bed_tracers, t=1e3), _cfg(data__time_unit="s"))


def test_check_species_ids_that_match_nothing(bed_tracers):
    with pytest.raises(TrajectoryError, match=r"small_ids = \[9999\] leaves no small tracers"):
        pipeline.analyse(bed_tracers, _cfg(species__small_ids=[9999]))


def test_check_centre_far_from_the_data(bed_tracers):
    with pytest.raises(TrajectoryError, match=r"centre_m = \[0.5, 0.5\]: \d+ % of the locations"):
        pipeline.analyse(bed_tracers, _cfg(drum__centre_m=[0.5, 0.5]))


@pytest.mark.parametrize(
    "perm, axis, vertical",
    [((0, 1, 2), "y", "z"), ((0, 2, 1), "z", "y"), ((1, 0, 2), "x", "z"), ((2, 1, 0), "y", "x")],
)
def test_axes_are_inferred_and_said(bed_tracers, perm, axis, vertical):
    """The data's lab axes permuted (pept's convention is y up, z along the drum): the drum
    axis and the vertical are found, the summary says so, and the frame comes out the same."""
    tr = Trajectories(
        bed_tracers.t,
        bed_tracers.pos[:, perm],
        bed_tracers.tracer,
        bed_tracers.diameter,
        bed_tracers.error,
    )
    got = checks.infer_axes(tr, 0.02)
    assert got[:2] == (axis, vertical)
    s = pipeline.analyse(tr, _cfg(drum__axis="auto", drum__vertical="auto")).summary
    assert (s["axis"], s["vertical"]) == (axis, vertical)
    assert any(f"axis = {axis!r}" in n for n in s["notes"])
    ref = pipeline.analyse(bed_tracers, _cfg()).summary
    assert s["repose_angle_deg"] == pytest.approx(ref["repose_angle_deg"], abs=1e-6)
    assert s["omega_rad_s"] == pytest.approx(ref["omega_rad_s"], rel=1e-9)


def test_an_axis_pointing_down_is_refused(bed_tracers):
    tr = _scaled(bed_tracers)
    tr = Trajectories(tr.t, tr.pos * np.array([1.0, 1.0, -1.0]), tr.tracer, tr.diameter, tr.error)
    with pytest.raises(TrajectoryError, match="z axis, so that axis points down"):
        pipeline.analyse(tr, _cfg(drum__axis="auto", drum__vertical="auto"))


def test_check_wrong_vertical_axis(bed_tracers):
    with pytest.raises(TrajectoryError, match=r"repose angle is -?\d+\.\d°.*vertical = 'x'"):
        pipeline.analyse(bed_tracers, _cfg(drum__vertical="x"))


def test_check_radius_too_large(bed_tracers):
    with pytest.raises(TrajectoryError, match="near the wall|lie within"):
        pipeline.analyse(bed_tracers, _cfg(drum__radius_m=0.12 * 1.2))


def test_check_long_gap_is_warned(bed_tracers):
    from drumjax.pept import checks

    tr = bed_tracers
    assert checks.long_gaps(tr, 6.25) == []
    t = tr.t.copy()
    first = tr.tracer == tr.tracer[0]
    k = np.flatnonzero(first)[len(np.flatnonzero(first)) // 2]
    t[k:][tr.tracer[k:] == tr.tracer[0]] += 3600.0
    w = checks.long_gaps(Trajectories(t, tr.pos, tr.tracer, tr.diameter, tr.error), 6.25)
    assert len(w) == 1 and "gap of 3600 s" in w[0] and "two runs" in w[0]


@pytest.mark.parametrize(
    "section, key, value, expect",
    [
        ("analysis", "cell_m", 1e-7, "occupancy cells"),
        ("analysis", "profile_dy_m", 1e-9, "depth bins"),
        ("drum", "vertical", "y", "must be two different lab axes"),
    ],
)
def test_analysis_config_bounds(tmp_path, capsys, section, key, value, expect):
    text = (EXAMPLES / "dem_14p87rpm_analyse.toml").read_text()
    cfg = tmp_path / "a.toml"
    extra = f"{key} = {value!r}".replace("'", '"')
    import re

    if re.search(rf"^{key} = .*$", text, flags=re.M):
        text = re.sub(rf"^{key} = .*$", extra, text, flags=re.M)
    elif f"[{section}]" in text:
        text = text.replace(f"[{section}]", f"[{section}]\n{extra}", 1)
    else:
        text += f"\n[{section}]\n{extra}\n"
    cfg.write_text(text)
    assert main(["analyse", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert expect in err and str(cfg) in err and "Traceback" not in err


# --- file formats as users have them ---------------------------------------------------------


def test_pept_point_data_round_trip(tmp_path):
    import pandas as pd

    from drumjax.pept.files import write_pept_points

    rng = np.random.default_rng(0)
    n = 50
    traj = pd.DataFrame(
        {
            "t_s": np.r_[np.arange(n), np.arange(n)] * 1e-3,
            "x_m": rng.uniform(-0.05, 0.05, 2 * n),
            "y_m": rng.uniform(-0.05, 0.05, 2 * n),
            "z_m": rng.uniform(-0.05, 0.05, 2 * n),
            "error_m": rng.uniform(1e-4, 1e-3, 2 * n),
            "tracer_id": np.repeat([0, 1], n),
        }
    )
    f = tmp_path / "points.csv"
    write_pept_points(traj, f)
    head = f.read_text().splitlines()[0]
    assert head == "# t x y z error label"
    tr = read_trajectories([f], {"id": "label", "error": "error"}, "ms", "mm")
    assert list(np.unique(tr.tracer)) == [0, 1]
    np.testing.assert_allclose(tr.pos, traj[["x_m", "y_m", "z_m"]].to_numpy(), atol=1e-9)
    np.testing.assert_allclose(tr.t, traj.t_s.to_numpy(), atol=1e-9)
    np.testing.assert_allclose(tr.error, traj.error_m.to_numpy(), atol=1e-9)


def test_pept_format_key_sets_units_and_label(tmp_path):
    from drumjax.pept.pipeline import load_analysis_config
    from drumjax.pept.settings import DataSettings

    (tmp_path / "p.csv").write_text("# t x y z error label\n0 1 2 3 0.5 0\n1 1 2 3 0.5 0\n")
    cfg = tmp_path / "a.toml"
    cfg.write_text(
        '[data]\nfiles = ["p.csv"]\nformat = "pept"\n[drum]\nradius_m = 0.05\n'
        "[species]\nsmall_ids = [0]\nfines_fraction = 0.2\n"
    )
    c = load_analysis_config(cfg)
    assert (c["data"]["time_unit"], c["data"]["length_unit"]) == ("ms", "mm")
    assert pipeline._pept_label(DataSettings.of(c["data"]), c["data"]["files"]) == "label"


def test_whitespace_table_with_a_header_row(tmp_path):
    f = tmp_path / "t.txt"
    f.write_text("t   x  y  z\n0.0 1 2 3\n0.01 1 2 4\n")
    tr = read_trajectories([f])
    np.testing.assert_allclose(tr.pos[1], [1, 2, 4])


def test_trajectory_file_that_is_a_folder_or_not_utf8(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(TrajectoryError, match="is a folder"):
        read_trajectories([tmp_path / "d"])
    f = tmp_path / "bad.csv"
    f.write_bytes(b"t,x,y,z\n0,1,2,3\n0.1,1,2,\xff\n")
    with pytest.raises(TrajectoryError, match=r"bad.csv: line 3: not UTF-8"):
        read_trajectories([f])


def test_dataframe_api_without_toml(bed_tracers):
    import pandas as pd

    tr = bed_tracers
    df = pd.DataFrame(
        {
            "time_ms": 1e3 * tr.t,
            "X": 1e3 * tr.pos[:, 0],
            "Y": 1e3 * tr.pos[:, 1],
            "Z": 1e3 * tr.pos[:, 2],
            "tracer": tr.tracer,
        }
    )
    res = dj.pept.analyse(
        df,
        drum={"radius_m": 0.12, "rpm": 9.6},
        species={"small_ids": list(range(1, 101)), "fines_fraction": 0.2},
        units={"time": "ms", "length": "mm"},
        data={
            "t_column": "time_ms",
            "x_column": "X",
            "y_column": "Y",
            "z_column": "Z",
            "id_column": "tracer",
            "max_gap_s": 0.02,
        },
    )
    assert isinstance(res.tables["layer_depths"], pd.DataFrame)
    assert res.summary["omega_rad_s"] == pytest.approx(9.6 * 2 * np.pi / 60, rel=0.02)
    # The same data as SI Trajectories with the same config give the same answer; the
    # DataFrame has no diameter column, so the Trajectories have none either.
    same = dj.pept.analyse(
        dataclasses.replace(tr, diameter=np.full(len(tr), np.nan)),
        res.summary["config"] if "config" in res.summary else None,
        drum={"radius_m": 0.12, "rpm": 9.6},
        species={"small_ids": list(range(1, 101)), "fines_fraction": 0.2},
        data={"max_gap_s": 0.02},
    )
    # Rounding in the unit conversion can move which location is a wall bin's outermost,
    # and so the inferred diameter, by far less than a location's spacing.
    assert same.summary["fill"] == pytest.approx(res.summary["fill"], rel=1e-4)
    assert same.summary["omega_rad_s"] == pytest.approx(res.summary["omega_rad_s"], rel=1e-4)
    with pytest.raises(dj.ConfigError, match="radius_m"):
        dj.pept.analyse(df, drum={}, species={"small_ids": [1], "fines_fraction": 0.2})


def test_an_analysis_of_data_in_memory_is_written_with_its_provenance(bed_tracers, tmp_path):
    import json

    from drumjax.pept.outputs import write_outputs
    from drumjax.pept.pipeline import config_from_dict

    cfg = config_from_dict({"radius_m": 0.12, "rpm": 9.6}, None, {"species": "large"})
    res = dj.pept.analyse(bed_tracers, cfg)
    import warnings

    with warnings.catch_warnings():
        # A record too short for D_z lags draws its MSD figure without an empty legend.
        warnings.simplefilter("error", UserWarning)
        written = write_outputs(res, cfg, tmp_path)
    assert "summary.json" in written and "velocity_profiles.csv" in written
    prov = json.loads((tmp_path / "summary.json").read_text())["provenance"]
    # No file to hash: the record says the data came in memory, and names no input file.
    assert prov["data_in_memory"] is True
    assert not any(k.startswith("data[") for k in prov["input_sha256"])


@pytest.mark.slow
@pytest.mark.parametrize("run", ["dem_7p4rpm", "dem_f18_10rpm"])
def test_other_dem_runs_bed_geometry_against_snapshot_truth(tmp_path, run):
    out = tmp_path / run
    assert main(["analyse", str(EXAMPLES / f"{run}_analyse.toml"), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    truth = BED_TRUTH["dem_drum_" + run.removeprefix("dem_")]
    assert abs(s["repose_angle_deg"] - truth["repose_angle_deg"]) < 1.0
    assert abs(s["fill"] - truth["fill"]) < 0.01


@pytest.mark.skipif(not SHARED.exists(), reason="../shared DEM snapshots not present")
def test_snapshot_truth_script_reproduces_the_committed_numbers(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "t.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bed_truth_from_snapshots.py"), "--out", str(out)],
        check=True,
        capture_output=True,
    )
    got = json.loads(out.read_text())
    for run, want in BED_TRUTH.items():
        assert got[run]["fill"] == pytest.approx(want["fill"], abs=1e-9)
        assert got[run]["repose_angle_deg"] == pytest.approx(want["repose_angle_deg"], abs=1e-9)


def test_counting_error_of_a_cell_one_species_never_visited_is_not_zero():
    from drumjax.pept import concentration_from_occupancy

    occ_s = np.array([0.05, 5e-4, 0.0])
    occ_l = np.array([0.05, 0.0, 0.04])
    vis_s = np.array([400.0, 5.0, 0.0])
    vis_l = np.array([400.0, 0.0, 300.0])
    c, e = concentration_from_occupancy(occ_s, occ_l, 0.2, vis_s, vis_l)
    np.testing.assert_allclose(c, [0.2, 1.0, 0.0])
    # Well visited: the plain delta-method error C(1 - C) sqrt(1/n_s + 1/n_L), to 1 %.
    assert e[0] == pytest.approx(0.16 * np.sqrt(2 / 400), rel=0.01)
    # Five fines visits and no large one: C = 1, but far from exact.
    assert e[1] > 0.2
    # Many large visits and no fines: C = 0 with a small, non-zero error.
    assert 0 < e[2] < 0.01


def test_delta_at_the_chord_ends_is_read_at_the_station_not_over_the_band(model):
    """δ(x) falls steeply to the chord ends; a band's average profile reads it deep there.
    The local fit in x reads it at the station: checked against the model's δ."""
    import copy

    p = synth.uniform_bed_points(model, 300, seed=1)
    t, x, y, z = synth.simulate_bed(
        model, p[:, 0], p[:, 1], 6.0, 0.002, percolate=False, save_every=5
    )
    tr = synth.to_lab(model, t, x, y, z, sense=1, centre=(0.0, 0.0))
    stations = (0.1, 0.5, 0.9)
    cfg = copy.deepcopy(SYNTH_CFG)
    cfg["analysis"].update(
        profile_positions=list(stations),
        profile_half_width=0.08,
        profile_dy_m=0.002,
        bootstrap_replicates=30,
        stationarity=False,
    )
    L2 = 2 * float(model.geometry.half_chord)
    truth = np.array([float(model.flow.delta(L2 * s)) for s in stations])
    bias = {}
    for centre in (True, False):
        cfg["analysis"]["delta_at_centre"] = centre
        d = np.array(pipeline.analyse(tr, cfg).summary["delta_m"]["value"])
        bias[centre] = d / truth - 1
    ends = [0, 2]
    assert np.all(bias[False][ends] > 0.15)  # the band average reads δ 15-30 % deep
    assert np.all(np.abs(bias[True][ends]) < 0.15)
    assert np.all(np.abs(bias[True][ends]) < 0.5 * bias[False][ends])
    assert abs(bias[True][1]) < 0.05
