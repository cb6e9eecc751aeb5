"""Observation operators: the model sampled in the data's bins gives what `drumjax analyse`
measures on tracers made from that model; the d/2 exclusion; gradients, jit and vmap."""

import types
from pathlib import Path

import equinox as eqx
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import synthetic_analysis_config

import drumjax as dj
from drumjax.fitting import BinAverages, PointValues, observations_from_tables
from drumjax.fitting.observations import ObservationError, read_profiles
from drumjax.fitting.sampling import accessible_depth
from drumjax.pept import pipeline
from drumjax.pept import synthetic as synth
from drumjax.pept.settings import AnalysisSettings
from drumjax.segregation import column_profiles, column_values, solve_steady

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "data" / "examples"

ANALYSIS_CFG = synthetic_analysis_config(
    300, velocity_window=5, profile_dy_m=0.004, bootstrap_replicates=50
)


@pytest.fixture(scope="module")
def paper_model():
    return helpers.paper_model()


@pytest.fixture(scope="module")
def dem():
    """The 26 % DEM drum (1.5 and 3 mm beads) and its steady C on the default grid."""
    model = helpers.paper_model()
    geo = dj.DrumGeometry(0.05, 0.26)
    mat = eqx.tree_at(
        lambda m: (m.d_small, m.d_large), model.material, (jnp.asarray(1.5e-3), jnp.asarray(3e-3))
    )
    flow = dj.make_flow(
        geo, dj.rpm_to_omega(14.5), 0.75, dj.PaperSurfaceVelocity(0.18), surface_floor=True
    )
    m = eqx.tree_at(lambda m: (m.material, m.flow), model, (mat, flow))
    return m, solve_steady(m, dj.DEFAULT_OPTIONS)


@eqx.filter_jit
def _sample(sm, kind, *args):
    """``sm.<kind>(*args)``, compiled: dispatched op by op, the quadrature is what is slow."""
    return getattr(sm, kind)(*args)


def _z(pred, rows):
    return (np.asarray(pred) - rows.value) / rows.sigma


def test_velocity_bin_averages_give_the_analysis_answer_on_tracers_of_the_model(paper_model):
    """Tracers advected by the model's flow, through `drumjax analyse`: the velocity and
    surface-velocity bins hold the model's bin averages, which its bin-centre values miss."""
    m = paper_model
    p = synth.uniform_bed_points(m, 600, seed=1)
    t, x, y, z = synth.simulate_bed(
        m, p[:, 0], p[:, 1], 12.0, 0.002, percolate=False, diffuse=False, save_every=5
    )
    res = pipeline.analyse(synth.to_lab(m, t, x, y, z, sense=1), ANALYSIS_CFG)
    obs = observations_from_tables(
        velocity=res.tables["velocity_profiles"], surface=res.tables["surface_velocity"]
    )
    vel, surf = obs.get("velocity"), obs.get("surface")
    assert vel.bins is not None and surf.bins is not None
    xv, yv = jnp.asarray(vel.x), jnp.asarray(vel.y)
    xs = jnp.asarray(surf.x)
    rms = {}
    for name, sm in (("point", PointValues()), ("bins", BinAverages(exclusion=False))):
        zv = _z(_sample(sm, "velocity", m, xv, yv, vel.depth_bins()), vel)
        zs = _z(_sample(sm, "surface", m, xs, surf.depth_bins()), surf)
        rms[name] = (np.sqrt(np.mean(zv**2)), np.sqrt(np.mean(zs**2)))
    # Measured on this set: velocity 4.7 -> 1.5, surface 13.8 -> 0.95 (z = residual / error).
    assert rms["bins"][0] < 2.0 and rms["point"][0] > 2 * rms["bins"][0]
    assert rms["bins"][1] < 1.5 and rms["point"][1] > 5.0


def _bed(model, X, Y, code):
    """What the analysis' concentration stage reads of a bed: tracer centres as one visit
    each, of one time unit, code 0 small and 1 large."""
    return types.SimpleNamespace(
        half_chord=float(model.geometry.half_chord),
        geometry=model.geometry,
        x=X,
        y=Y,
        s=X / (2 * float(model.geometry.half_chord)),
        w=np.ones(X.size),
        code=code,
        resampler=None,
        tr=types.SimpleNamespace(tracer=np.arange(X.size)),
        seg=np.zeros(X.size, int),
    )


STATIONS = AnalysisSettings.of(
    {"profile_positions": [0.1, 0.3, 0.5, 0.7, 0.9], "profile_half_width": 0.05}
)


def test_concentration_bin_averages_give_the_analysis_answer(dem):
    """Particles drawn from the model's C (point centres), counted by the analysis' own
    concentration stage: the bin averages match within the counting noise, the bin-centre
    values do not."""
    m, sol = dem
    L = float(m.geometry.half_chord)
    P = synth.uniform_bed_points(m, 3_000_000, seed=3)
    eta = P[:, 1] / np.asarray(m.geometry.bed_depth(P[:, 0]))
    c = np.asarray(column_values(sol, m, P[:, 0] / (2 * L), eta))
    code = (np.random.default_rng(0).uniform(size=c.size) >= c).astype(int)
    table = pipeline.concentration_table(_bed(m, P[:, 0], P[:, 1], code), STATIONS, 0.2)
    obs = observations_from_tables(concentration=table)
    rows = obs.get("concentration")
    cells, bins = rows.cells, rows.bins.astuple()
    err = {}
    for name, sm in (("point", PointValues()), ("bins", BinAverages(exclusion=False))):
        err[name] = np.abs(
            np.asarray(_sample(sm, "concentration", sol, m, cells, bins)) - rows.value
        )
    # Counting noise of a bin of ~2e4 particles: ~0.003. Measured: 0.006 against 0.018.
    assert err["bins"].max() < 0.01
    assert err["point"].max() > 2 * err["bins"].max()


def test_exclusion_gives_the_analysis_answer_for_hard_spheres_in_a_mixed_bed(dem):
    """A well-mixed bed whose centres stay d/2 inside the wall (and start at the frame's
    surface, the centres' own): near the chord ends the bottom bins read far from C_f0, since
    the small beads reach where the large cannot. The exclusion operator follows this;
    without it the model reads C_f0 everywhere."""
    m, sol = dem
    cf0 = float(m.material.fines_fraction)
    mixed = eqx.tree_at(lambda s: s.concentration, sol, jnp.full(sol.concentration.shape, cf0))
    geo = m.geometry
    L, R, h = float(geo.half_chord), float(geo.radius), float(geo.h)
    X, Y, code = [], [], []
    for k, d in enumerate((float(m.material.d_small), float(m.material.d_large))):
        Q = synth.uniform_bed_points(m, 3_000_000, seed=5 + k)
        keep = np.hypot(Q[:, 0] - L, Q[:, 1] + h) <= R - d / 2
        X.append(Q[keep, 0])
        Y.append(Q[keep, 1])
        code.append(np.full(keep.sum(), k))
    X, Y, code = map(np.concatenate, (X, Y, code))
    table = pipeline.concentration_table(_bed(m, X, Y, code), STATIONS, cf0)
    obs = observations_from_tables(concentration=table)
    rows = obs.get("concentration")
    measured = rows.value.reshape(5, 10)
    assert measured[[0, -1], -1].min() > 0.9  # near the chord ends no large centre fits
    assert measured[2, -1] > cf0 + 0.03  # at mid-chord the bottom bin is rich in fines
    cells, bins = rows.cells, rows.bins.astuple()
    with_ex = _sample(BinAverages(exclusion=True), "concentration", mixed, m, cells, bins)
    with_ex = np.asarray(with_ex).reshape(5, 10)
    without = np.asarray(
        _sample(BinAverages(exclusion=False), "concentration", mixed, m, cells, bins)
    )
    # Only the bins holding the interface node differ: its logistic reconstruction is not C_f0.
    assert np.allclose(without, cf0, atol=3e-3)
    miss = np.abs(with_ex - measured)
    assert miss.max() < 0.02
    assert np.all(miss[:, -1] < 0.3 * np.abs(measured[:, -1] - cf0))


def test_tiny_bins_are_point_values_and_centres_reach_less_than_the_wall(paper_model):
    m = paper_model
    L = float(m.geometry.half_chord)
    x = jnp.asarray(2 * L * np.array([0.2, 0.5, 0.8]))
    y = jnp.asarray([0.004, 0.02, 0.05])
    e = 1e-7
    f = jnp.full(3, 0.3)
    bins = (x - e, x + e, y - e, y + e, f)
    point = _sample(PointValues(), "velocity", m, x, y, ())
    assert np.allclose(
        _sample(BinAverages(exclusion=False), "velocity", m, x, y, bins), point, atol=1e-9
    )
    H = m.geometry.bed_depth(x)
    assert np.allclose(accessible_depth(m.geometry, x, 0.0), H, rtol=1e-12)
    reach = accessible_depth(m.geometry, x, 0.01)
    assert np.all(reach < H - 0.005 + 1e-12)  # the wall is below, and 5 mm off it normally
    # The model's own bin average of a linear rigid rotation is its value at the bin centre.
    xm, Hm = x[1:2], H[1:2]
    assert float(m.flow.delta(xm)[0]) < float(Hm[0]) - 0.03  # the bin is below the layer
    deep = (xm - 0.01, xm + 0.01, Hm - 0.03, Hm - 0.02, f[:1])
    centre = _sample(PointValues(), "velocity", m, xm, Hm - 0.025, ())
    got = _sample(BinAverages(exclusion=False), "velocity", m, xm, Hm, deep)
    assert np.allclose(got, centre, rtol=1e-10)


def test_column_values_are_column_profiles(dem):
    m, sol = dem
    s = np.array([0.07, 0.3, 0.52])
    eta = np.array([0.03, 0.31, 0.66, 0.97])
    grid = np.asarray(column_profiles(sol, m, jnp.asarray(s), jnp.asarray(eta)))
    S, E = np.meshgrid(s, eta, indexing="ij")
    pts = np.asarray(column_values(sol, m, jnp.asarray(S), jnp.asarray(E)))
    assert np.allclose(pts, grid, atol=1e-13)


def _dem_obs():
    return read_profiles(
        ROOT / "data" / "dem_14p87rpm" / "profiles", ["velocity", "surface", "concentration"]
    )[0]


def test_gradients_jit_and_vmap_of_the_bin_averages(dem):
    m, sol = dem
    obs = _dem_obs()
    vel, surf, conc_rows = (obs.get(k) for k in ("velocity", "surface", "concentration"))
    xv, yv = jnp.asarray(vel.x), jnp.asarray(vel.y)
    sm = BinAverages(exclusion=True)

    def f(u_m, rows=slice(None)):
        # ``rows``: all of each table, or an index array of some of them.
        flow = eqx.tree_at(lambda fl: fl.surface_velocity.u_m, m.flow, u_m)
        mm = eqx.tree_at(lambda q: q.flow, m, flow)
        vb = tuple(jnp.asarray(b)[rows] for b in vel.depth_bins())
        sb = tuple(jnp.asarray(b)[rows] for b in surf.depth_bins())
        return jnp.concatenate(
            [
                sm.velocity(mm, xv[rows], yv[rows], vb, 0.01),
                sm.surface(mm, jnp.asarray(surf.x)[rows], sb, 0.01),
            ]
        )

    # The surface floor's C¹ blend is active at some x here: a small step keeps the central
    # difference clear of its jump in curvature.
    u0, h = 0.18, 1e-7
    # Compiled: op-by-op dispatch of the quadrature is what makes this test slow; one eager
    # call, on a few rows of each table, checks that jit changes nothing.
    f_j = jax.jit(f)
    fd = (f_j(u0 + h) - f_j(u0 - h)) / (2 * h)
    g = jax.jit(jax.jacfwd(f))(u0)
    assert np.allclose(g, fd, rtol=1e-6, atol=1e-8)
    few = jnp.arange(0, 20, 6)
    assert np.allclose(jax.jit(f)(u0, few), f(u0, few), rtol=1e-12)
    batch = jax.jit(jax.vmap(f))(jnp.asarray([0.16, 0.18]))
    assert np.allclose(batch[1], f_j(0.18), rtol=1e-12)

    def conc(k):
        mm = eqx.tree_at(lambda q: q.diffusion.prefactor, m, k)
        s = solve_steady(mm, dj.DEFAULT_OPTIONS)
        return sm.concentration(s, mm, conc_rows.cells, conc_rows.bins.astuple())

    k0, hk = float(m.diffusion.prefactor), 1e-5
    conc_j = jax.jit(conc)
    fd = (conc_j(k0 + hk) - conc_j(k0 - hk)) / (2 * hk)
    assert np.allclose(jax.jit(jax.jacfwd(conc))(k0), fd, rtol=1e-5, atol=1e-7)


def test_a_bad_bin_is_refused_with_the_file_and_line(tmp_path):
    src = ROOT / "data" / "dem_14p87rpm" / "profiles" / "velocity_profiles.csv"
    lines = src.read_text().splitlines()
    head = lines[0].split(",")
    k = next(i for i, line in enumerate(lines) if ",all," in line)
    row = lines[k].split(",")
    lo, hi = head.index("y_lo_m"), head.index("y_hi_m")
    row[lo], row[hi] = row[hi], row[lo]
    lines[k] = ",".join(row)
    (tmp_path / "velocity_profiles.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ObservationError, match=rf"velocity_profiles.csv: line {k + 1}: bin edges"):
        read_profiles(tmp_path, ["velocity"])


def test_a_table_without_bins_gets_point_values_and_says_so():
    from drumjax.fitting.config import load_fit_problem
    from drumjax.fitting.diagnostics import sampling_labels

    prob = load_fit_problem(EXAMPLES / "synthetic_fit.toml")[0]
    labels = sampling_labels(prob)
    (kinds,) = labels.values()
    assert set(kinds.values()) == {"point values at the bin centres"}
    prob = load_fit_problem(EXAMPLES / "dem_two_rpm_fit.toml")[0]
    for kinds in sampling_labels(prob).values():
        assert all(v.startswith("bin averages") for v in kinds.values())


def test_location_noise_blurs_the_bin_averages_as_a_dense_quadrature_does(paper_model, dem):
    """A record with location noise σ holds, in a depth bin, the locations whose noisy depth
    falls in it: checked against a dense grid over x and the true depth, independently of the
    Gauss rule; σ → 0 gives the plain average, and the gradient is the central difference."""
    from scipy.stats import norm

    m = paper_model
    L = float(m.geometry.half_chord)
    x = np.array([0.1, 0.5, 0.8]) * 2 * L
    top = (x - 0.01, x + 0.01, np.zeros(3), np.full(3, 0.004), np.zeros(3))
    deep = (x - 0.01, x + 0.01, np.full(3, 0.02), np.full(3, 0.024), np.zeros(3))
    sm = BinAverages()
    for bins in (top, deep):
        plain = np.asarray(sm.depth_average(m, bins, 0.0))
        assert np.allclose(sm.depth_average(m, bins, 0.0, 1e-12), plain, rtol=1e-8)
        blurred = np.asarray(sm.depth_average(m, bins, 0.0, 1e-3))
        for i in range(3):
            X, Y = np.meshgrid(
                np.linspace(bins[0][i], bins[1][i], 201), np.linspace(0.0, 0.04, 8001)
            )
            p = norm.cdf((bins[3][i] - Y) / 1e-3) - norm.cdf((bins[2][i] - Y) / 1e-3)
            p *= Y <= np.asarray(m.geometry.bed_depth(jnp.asarray(X)))  # inside the bed
            u = np.asarray(m.flow.u(jnp.asarray(X), jnp.asarray(Y)))
            w = np.ones(X.shape)
            w[[0, -1], :] *= 0.5  # the trapezoid rule
            w[:, [0, -1]] *= 0.5
            dense = (w * u * p).sum() / (w * p).sum()
            # 8 Gauss points a side: within 1e-4 where the bed's bottom cuts the blurred bin.
            assert blurred[i] == pytest.approx(dense, rel=1.5e-4)
            if bins is top:  # the noise-free average misses it by 0.14-0.28 %
                assert abs(plain[i] / dense - 1.0) > 1e-3
    # A top layer takes in slower locations from below and reads slow.
    assert np.all(
        np.asarray(sm.depth_average(m, top, 0.0, 1e-3)) < np.asarray(sm.depth_average(m, top, 0.0))
    )

    m = dem[0]
    x = np.array([0.1, 0.5, 0.8]) * 2 * float(m.geometry.half_chord)
    top = (x - 0.005, x + 0.005, np.zeros(3), np.full(3, 0.002), np.zeros(3))

    def f(u_m):
        mm = eqx.tree_at(lambda q: q.flow.surface_velocity.u_m, m, u_m)
        return sm.depth_average(mm, top, 0.01, 5e-4)

    u0, h = float(m.flow.surface_velocity.u_m), 1e-7
    fd = (jax.jit(f)(u0 + h) - jax.jit(f)(u0 - h)) / (2 * h)
    assert np.allclose(jax.jit(jax.jacfwd(f))(u0), fd, rtol=1e-6, atol=1e-9)


def test_a_conditions_location_noise_comes_from_its_analysis(tmp_path):
    """The analysis' location_noise_m reaches the fit's observations; [[fit.condition]]
    location_noise_m overrides it; a summary without it leaves the bin averages unblurred."""
    import json
    import shutil

    from drumjax.fitting.config import load_fit_problem

    folder = tmp_path / "ana"
    shutil.copytree(ROOT / "data" / "dem_14p87rpm" / "profiles", folder)
    summary = {
        "rpm_measured": 14.5,
        "sense": "ccw",
        "fill": 0.26,
        "repose_angle_deg": 27.0,
        "location_noise_m": 4e-4,
    }
    (folder / "summary.json").write_text(json.dumps(summary))
    text = (
        "[drum]\nradius_m = 0.05\nfill = 0.26\nrpm = 14.5\nrepose_angle_deg = 27.0\n"
        "[material]\nd_small_m = 1.5e-3\nd_large_m = 3e-3\n"
        'fines_fraction = 0.2\n[fit]\nuse = ["velocity", "surface"]\n'
        '[[fit.condition]]\nname = "a"\nanalysis = "ana"\n{extra}'
    )
    cfg = tmp_path / "fit.toml"
    cfg.write_text(text.format(extra=""))
    problem, _, _ = load_fit_problem(cfg)
    assert float(problem.conditions[0].obs.location_noise) == pytest.approx(4e-4)
    cfg.write_text(text.format(extra="location_noise_m = 1e-3\n"))
    problem, _, _ = load_fit_problem(cfg)
    assert float(problem.conditions[0].obs.location_noise) == pytest.approx(1e-3)
    del summary["location_noise_m"]
    (folder / "summary.json").write_text(json.dumps(summary))
    cfg.write_text(text.format(extra=""))
    problem, _, _ = load_fit_problem(cfg)
    assert problem.conditions[0].obs.location_noise is None
