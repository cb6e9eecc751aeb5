"""The flowing layer's rheology law: the root it solves, Froude similarity, derivatives."""

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import drumjax as dj
from drumjax.cli import main
from drumjax.closures import DingDiffusion, Material, SavageLunPercolation
from drumjax.fitting.parameters import build_parametrisation
from drumjax.flow import FlowError, check_flow, make_flow
from drumjax.geometry import G_DEFAULT, DrumGeometry
from drumjax.model import DrumModel
from drumjax.rheology import LayerRheology, mixture_diameter
from drumjax.segregation import solve_steady
from drumjax.transfer import SurfaceVelocityLaw

ROOT = Path(__file__).resolve().parents[1]
XI = np.deg2rad(26.0)
D_S, D_L, CF = 1.5e-3, 3.0e-3, 0.2
LAMBDA = dj.Spline((0.1, 0.5, 0.9), jnp.asarray([0.7, 0.78, 0.72]))


def rheology_flow(radius=0.05, omega=0.8, scale=1.0, c=0.07, beta=0.5, fill=0.26):
    d = mixture_diameter(D_S * scale, D_L * scale, CF)
    law = LayerRheology(c, beta, d, XI)
    return make_flow(DrumGeometry(radius, fill), omega, LAMBDA, law, surface_floor=True)


def model_of(flow, scale=1.0):
    mat = Material(D_S * scale, D_L * scale, CF)
    return DrumModel(flow, mat, SavageLunPercolation(mat, 1.0), DingDiffusion(mat, 0.05), XI)


def test_the_root_satisfies_the_shear_law_and_eq5():
    flow = rheology_flow()
    check_flow(flow)
    geo, law = flow.geometry, flow.surface_velocity
    L = float(geo.half_chord)
    x = jnp.linspace(0.2, 1.8, 9) * L
    d = flow.delta(x)
    us = flow.surface_velocity_at(x)
    W = flow.interface_speed(x, d)
    assert np.all(np.asarray(us > 1.06 * flow.zero_shear_surface_velocity(x)))
    rate = (us + W) / d
    np.testing.assert_allclose(rate, law.shear_rate(d), rtol=1e-10)
    # Eq. 5: the layer carries what the rigid bed returns below it.
    back = 0.5 * flow.omega * (geo.radius**2 - geo.radius_at(x, d) ** 2)
    np.testing.assert_allclose(flow.active_flux(x), back, rtol=1e-10)
    # A constant shear rate (β = 0) is c √(g cosξ/d) everywhere.
    # Where it is above the floor (the zero-shear u_s of Eq. 10), the law holds as given.
    flat = rheology_flow(beta=0.0, c=0.25)
    dd = flat.delta(x)
    us0 = flat.surface_velocity_at(x)
    free = np.asarray(us0 > 1.06 * flat.zero_shear_surface_velocity(x))
    assert free.sum() >= 5
    rate0 = (us0 + flat.interface_speed(x, dd)) / dd
    dm = mixture_diameter(D_S, D_L, CF)
    want = 0.25 * np.sqrt(G_DEFAULT * np.cos(XI) / dm)
    np.testing.assert_allclose(np.asarray(rate0)[free], want, rtol=1e-10)
    # Below, the floor lifts u_s, and the shear rate exceeds the law's.
    assert np.all(np.asarray(rate0)[~free] >= want * (1 - 1e-12))


def test_a_shear_exponent_at_or_below_minus_one_is_refused_and_out_of_the_fits_reach():
    # At β = -2 a thinner layer moves faster: near the chord end the root leaves Eq. 5's
    # branch for δ -> 0 with u_s above the mid-chord value.
    wild = rheology_flow(beta=-2.0)
    L = float(wild.geometry.half_chord)
    end = jnp.asarray([0.005 * L])
    assert float(wild.surface_velocity_at(end)[0]) > 5.0 * float(wild.surface_velocity_at(L))
    with pytest.raises(FlowError, match="beta = -2 must exceed -1"):
        check_flow(wild)
    tame = rheology_flow(beta=-0.9)
    check_flow(tame)
    assert float(tame.surface_velocity_at(end)[0]) < float(tame.surface_velocity_at(L))
    # The fit's β is -1 + e^θ: no θ reaches the bound, and a start at it is refused.
    problem_par = build_parametrisation(
        [("a", model_of(rheology_flow()))], surface="rheology", lambda_knots=(0.1, 0.5, 0.9)
    )
    beta = problem_par.params[problem_par.index("layer_shear_exponent")]
    assert (beta.transform.name, beta.low) == ("shifted_log", -1.0)
    for t in (-20.0, -3.0, 0.0, 2.0):
        v = float(beta.from_theta(t))
        assert v > -1.0
        np.testing.assert_allclose(beta.to_theta(v), t, rtol=1e-6)
    assert "must exceed -1" in beta.check_value(-1.0)
    assert beta.check_value(-0.5) is None


def test_a_faster_drum_has_a_deeper_faster_layer():
    slow, fast = rheology_flow(omega=0.5), rheology_flow(omega=1.5)
    L = float(slow.geometry.half_chord)
    assert float(fast.delta(L)) > 1.2 * float(slow.delta(L))
    assert float(fast.surface_velocity_at(L)) > 1.3 * float(slow.surface_velocity_at(L))


@pytest.mark.parametrize("lam", [1.5, 2.0])
def test_froude_similar_drums_have_the_same_dimensionless_layer(lam):
    """(R, d, ω) and (λR, λd, ω/√λ): u/√(gd) against y/d and δ/d are the same to round-off;
    the kinematic u_m law, with no g and no d, is not similar."""
    a = rheology_flow(0.05, 0.8, 1.0)
    b = rheology_flow(0.05 * lam, 0.8 / np.sqrt(lam), lam)
    s = jnp.linspace(0.05, 0.95, 19)
    da, db = (mixture_diameter(D_S * k, D_L * k, CF) for k in (1.0, lam))
    xa, xb = (s * 2 * f.geometry.half_chord for f in (a, b))
    np.testing.assert_allclose(a.delta(xa) / da, b.delta(xb) / db, rtol=1e-11)
    eta = jnp.linspace(0.0, 12.0, 25)
    X, E = jnp.meshgrid(s, eta, indexing="ij")
    ua = a.u(X * 2 * a.geometry.half_chord, E * da) / np.sqrt(G_DEFAULT * da)
    ub = b.u(X * 2 * b.geometry.half_chord, E * db) / np.sqrt(G_DEFAULT * db)
    np.testing.assert_allclose(ua, ub, rtol=1e-10, atol=1e-12)

    law = SurfaceVelocityLaw(0.1, 0.72)
    ka, kb = (
        make_flow(f.geometry, f.omega, LAMBDA, law.surface_velocity(f.geometry, f.omega), True)
        for f in (a, b)
    )
    ra = ka.surface_velocity_at(xa) / np.sqrt(G_DEFAULT * da)
    rb = kb.surface_velocity_at(xb) / np.sqrt(G_DEFAULT * db)
    assert float(jnp.max(jnp.abs(rb / ra - 1.0))) > 0.1


def test_froude_similar_drums_segregate_alike():
    """C against (x/2L, y/H_w) of two drums in Froude similarity: the same steady state."""
    lam = 1.5
    a = model_of(rheology_flow(0.05, 0.8, 1.0), 1.0)
    b = model_of(rheology_flow(0.05 * lam, 0.8 / np.sqrt(lam), lam), lam)
    grid = dict(nx=24, n_active=6, n_passive=6)
    ca = np.asarray(solve_steady(a, **grid).concentration)
    cb = np.asarray(solve_steady(b, **grid).concentration)
    assert ca.std() > 0.05
    np.testing.assert_allclose(ca, cb, atol=1e-9)


def test_derivatives_match_central_differences():
    flow = rheology_flow()
    L = float(flow.geometry.half_chord)

    def out(p):
        c, beta, om, xi, d = p
        f = eqx.tree_at(
            lambda m: (
                m.surface_velocity.coefficient,
                m.surface_velocity.exponent,
                m.omega,
                m.surface_velocity.slope,
                m.surface_velocity.diameter,
            ),
            flow,
            (c, beta, om, xi, d),
        )
        x = jnp.asarray([0.1, 0.3, 0.5, 0.8]) * 2 * L
        return jnp.concatenate([f.delta(x) * 1e2, f.surface_velocity_at(x) * 10])

    # Compiled: run op by op, the root's loop dispatches each step separately.
    out = jax.jit(out)
    p0 = jnp.asarray([0.07, 0.5, 0.8, XI, mixture_diameter(D_S, D_L, CF)])
    J = jax.jit(jax.jacfwd(out))(p0)
    Jr = jax.jit(jax.jacrev(out))(p0)
    np.testing.assert_allclose(J, Jr, rtol=1e-9, atol=1e-12)
    for k in range(p0.size):
        h = 1e-6 * float(abs(p0[k]))
        e = jnp.zeros_like(p0).at[k].set(h)
        fd = (out(p0 + e) - out(p0 - e)) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=2e-6, atol=1e-8)


def test_jit_and_vmap_over_the_constants():
    flow = rheology_flow()
    L = flow.geometry.half_chord

    def us_mid(c):
        f = eqx.tree_at(lambda m: m.surface_velocity.coefficient, flow, c)
        return f.surface_velocity_at(L)

    cs = jnp.asarray([0.05, 0.07, 0.09])
    batched = jax.jit(jax.vmap(us_mid))(cs)
    np.testing.assert_allclose(batched, [float(us_mid(c)) for c in cs], rtol=1e-12)
    assert np.all(np.diff(np.asarray(batched)) > 0)


MAIN_PARAMS = ROOT / "fits" / "dem_main" / "params.json"
XI_LINE = "repose_angle_deg = 27.0\n"

NEW_DRUM = """
[drum]
radius_m = {radius}
fill = 0.30
rpm = 6.0
{repose}sense = "cw"
rpm_sd = 0.05
fill_sd = 0.01

[material]
d_small_m = {ds}
d_large_m = {dl}
fines_fraction = 0.25
particle_density_kg_m3 = 2500.0

[flow]
profile = "surface_velocity"
u_m_m_s = 0.1
Lambda = 0.8

[segregation]
solve = false
"""


@pytest.mark.skipif(not MAIN_PARAMS.exists(), reason="fits/dem_main not shipped")
def test_predict_carries_the_main_job_to_another_drum_and_beads(tmp_path):
    """The main job's params.json predicts a drum three times larger with coarser beads, its
    repose angle not given: ξ is predicted, the rheology's constants apply, every band is
    positive, and a Froude-similar pair of new drums gives the same ξ and dimensionless layer."""
    rec = json.loads(MAIN_PARAMS.read_text())
    from drumjax.fitting import FRICTION_NAMES, RHEOLOGY_NAMES

    surface = rec["parametrisation"]["surface_velocity"]
    assert surface in ("rheology", "mu_i")
    constants = set(FRICTION_NAMES if surface == "mu_i" else RHEOLOGY_NAMES)
    out = {}
    for tag, radius, scale in (("a", 0.15, 1.0), ("b", 0.3, 2.0)):
        toml = tmp_path / f"{tag}.toml"
        toml.write_text(NEW_DRUM.format(radius=radius, ds=2e-3 * scale, dl=4e-3 * scale, repose=""))
        if tag == "b":
            # (λR, λd, ω/√λ) with λ = 2.
            text = toml.read_text().replace("rpm = 6.0", f"rpm = {float(6.0 / np.sqrt(2.0))!r}")
            toml.write_text(text)
        folder = tmp_path / f"pred_{tag}"
        assert (
            main(
                [
                    "predict",
                    str(toml),
                    "--params",
                    str(MAIN_PARAMS),
                    "--out",
                    str(folder),
                    "--quiet",
                ]
            )
            == 0
        )
        summary = json.loads((folder / "summary.json").read_text())
        prof = pd.read_csv(folder / "flow_profiles.csv")
        assert set(summary["params_from"]["applied"]) >= constants
        out[tag] = (summary, prof)
    xi = {t: out[t][0]["repose_angle"] for t in out}
    assert xi["a"]["source"].startswith("predicted") and xi["a"]["sd_deg"] > 0
    assert xi["b"]["value_deg"] == pytest.approx(xi["a"]["value_deg"], rel=1e-12)
    assert out["a"][0]["bands"]["input_errors"]["repose_angle_sd_deg"] == xi["a"]["sd_deg"]
    summary, prof = out["a"]
    inner = prof[(prof.x_over_2L > 0.05) & (prof.x_over_2L < 0.95)]
    for col in ("delta_sd_m", "delta_observed_sd_m", "surface_velocity_observed_sd_m_s"):
        assert np.all(inner[col] > 0) and np.all(np.isfinite(inner[col])), col
    assert np.all(inner.surface_velocity_sd_inputs_m_s > 0)
    assert summary["stderr"]["delta_mid_m"] > 0
    # The same dimensionless layer in the similar drum: δ/d and u_s/√(gd) at every x/2L.
    d_a = 0.25 * 2e-3 + 0.75 * 4e-3
    pa, pb = out["a"][1], out["b"][1]
    np.testing.assert_allclose(pb.delta_m / (2 * d_a), pa.delta_m / d_a, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(
        pb.surface_velocity_m_s / np.sqrt(2 * d_a),
        pa.surface_velocity_m_s / np.sqrt(d_a),
        rtol=1e-9,
    )


@pytest.mark.skipif(not MAIN_PARAMS.exists(), reason="fits/dem_main not shipped")
def test_the_creep_in_bead_diameters_carries_to_other_beads_and_keeps_similarity(tmp_path):
    """The main job, creeping, at a new drum and beads: its decay length is n of the new beads'
    mean diameters, and a Froude-similar pair of drums has the same dimensionless velocity
    profile, creep included, where a fixed length in metres would break it."""
    from drumjax.fitting.params_file import apply_params, read_params

    rec = read_params(MAIN_PARAMS)
    n = rec["values"]["creep_decay_diameters"]
    flows, ds = {}, {}
    for tag, radius, scale in (("a", 0.15, 1.0), ("b", 0.3, 2.0)):
        toml = tmp_path / f"{tag}.toml"
        text = NEW_DRUM.format(radius=radius, ds=2e-3 * scale, dl=4e-3 * scale, repose=XI_LINE)
        if tag == "b":
            text = text.replace("rpm = 6.0", f"rpm = {float(6.0 / np.sqrt(2.0))!r}")
        toml.write_text(text)
        model, applied = apply_params(dj.load_model(toml)[0], rec)
        assert "creep_decay_diameters" in applied
        ds[tag] = 0.25 * 2e-3 * scale + 0.75 * 4e-3 * scale
        creep = model.flow.creep
        assert float(creep.decay_length) == pytest.approx(n * ds[tag], rel=1e-12)
        flows[tag] = model.flow
    s = np.array([0.2, 0.5, 0.8])
    fa, fb = flows["a"], flows["b"]
    xa, xb = s * 2 * float(fa.geometry.half_chord), s * 2 * float(fb.geometry.half_chord)
    # Compiled: op by op, each reading of u dispatches the layer's root step by step.
    u = eqx.filter_jit(lambda f, x, y: f.u(x, y))
    da = np.asarray(eqx.filter_jit(lambda f, x: f.delta(x))(fa, jnp.asarray(xa)))
    # Depths from the surface through the layer and 3 decay lengths into the creep.
    eta = np.array([0.3, 0.9, 1.1, 1.5, 2.5])
    ya = da[:, None] * eta[None, :] + np.array([0, 0, 1, 2, 3])[None, :] * n * ds["a"]
    ua = np.asarray(u(fa, jnp.asarray(xa)[:, None], jnp.asarray(ya)))
    ub = np.asarray(u(fb, jnp.asarray(xb)[:, None], jnp.asarray(2.0 * ya)))
    np.testing.assert_allclose(ub / np.sqrt(2.0), ua, rtol=1e-9, atol=1e-12)
    # The same decay length in metres in both drums is not similar.
    metres = eqx.tree_at(lambda f: f.creep.decay_length, fb, fa.creep.decay_length)
    um = np.asarray(u(metres, jnp.asarray(xb)[:, None], jnp.asarray(2.0 * ya)))
    assert np.max(np.abs(um / np.sqrt(2.0) - ua)) > 1e-3 * np.max(np.abs(ua))


def test_the_friction_law_sets_the_shear_rate_from_the_repose_angle():
    """c = I(ξ) inverts μ(I) = tan ξ; a steeper bed shears faster; a bed at or below the static
    friction angle does not flow, and check_flow says so."""
    from drumjax.flow import FlowError
    from drumjax.rheology import FrictionLaw

    law = FrictionLaw(0.40, 0.70)
    xi = jnp.deg2rad(jnp.asarray([23.0, 26.0, 29.0]))
    inertial = law.inertial_number(xi)
    np.testing.assert_allclose(law.mu(inertial), jnp.tan(xi), rtol=1e-13)
    assert np.all(np.diff(np.asarray(inertial)) > 0)
    d = mixture_diameter(D_S, D_L, CF)
    geo = DrumGeometry(0.05, 0.26)
    rates = []
    for x in xi:
        rh = LayerRheology.with_friction(law, 0.5, d, x)
        f = make_flow(geo, 0.8, LAMBDA, rh, surface_floor=True)
        L = geo.half_chord
        dm = f.delta(L)
        rates.append(float((f.surface_velocity_at(L) + f.interface_speed(L, dm)) / dm))
    assert rates[0] < rates[1] < rates[2]
    flat = LayerRheology.with_friction(law, 0.5, d, jnp.arctan(0.39))
    with pytest.raises(FlowError, match="static and dynamic friction"):
        check_flow(make_flow(geo, 0.8, LAMBDA, flat, surface_floor=True))


def test_eq6_holds_at_mid_chord_with_the_friction_law():
    """Anchored at mid-chord, the solved layer's base there has the I at which μ(I) = tan ξ
    (to round-off), and the whole Eq. 6 residual at x = L, with tan β = μ(I), is below 2 % of
    its gravity term g cosξ δ (the along-chord momentum flux of an asymmetric Λ is the rest)."""
    from drumjax.rheology import FrictionLaw

    law = FrictionLaw(0.33, 0.77)
    d = mixture_diameter(D_S, D_L, CF)

    # Compiled once for every β: op by op, each reading dispatches the root step by step.
    @jax.jit
    def layer(beta):
        rh = LayerRheology.with_friction(law, beta, d, XI)
        f = make_flow(DrumGeometry(0.05, 0.26), 0.8, LAMBDA, rh, surface_floor=True)
        L = f.geometry.half_chord
        dm = f.delta(L)
        rate = (f.surface_velocity_at(L) + f.interface_speed(L, dm)) / dm
        inertial = rh.inertial_number(dm, rate)
        res = f.momentum_residual(L, XI, jnp.arctan(law.mu(inertial)))
        x = jnp.asarray([0.3, 0.7]) * 2 * L
        dx = f.delta(x)
        rx = (f.surface_velocity_at(x) + f.interface_speed(x, dx)) / dx
        return dm, rate, law.mu(inertial), res, dx, rx

    for beta in (0.0, 0.25, 0.8):
        dm, rate, mu, res, dx, rx = layer(jnp.asarray(beta))
        np.testing.assert_allclose(mu, np.tan(XI), rtol=1e-10)
        assert abs(float(res)) < 0.02 * float(G_DEFAULT * np.cos(XI) * dm)
        # Along the chord the shear rate follows (δ/δ_L)^β.
        np.testing.assert_allclose(rx / rate, (dx / dm) ** beta, rtol=1e-9)


def test_the_anchored_law_differentiates_like_central_differences():
    from drumjax.rheology import FrictionLaw

    d = mixture_diameter(D_S, D_L, CF)
    geo = DrumGeometry(0.05, 0.26)

    def out(p):
        mu_s, mu_2, beta, xi = p
        rh = LayerRheology.with_friction(FrictionLaw(mu_s, mu_2), beta, d, xi)
        f = make_flow(geo, 0.8, LAMBDA, rh, surface_floor=True)
        x = jnp.asarray([0.2, 0.5, 0.8]) * 2 * geo.half_chord
        return jnp.concatenate([f.delta(x) * 1e2, f.surface_velocity_at(x) * 10])

    out = jax.jit(out)
    p0 = jnp.asarray([0.33, 0.77, 0.25, XI])
    J = jax.jit(jax.jacfwd(out))(p0)
    np.testing.assert_allclose(J, jax.jit(jax.jacrev(out))(p0), rtol=1e-9, atol=1e-12)
    for k in range(p0.size):
        h = 1e-6
        e = jnp.zeros_like(p0).at[k].set(h)
        np.testing.assert_allclose(
            J[:, k], (out(p0 + e) - out(p0 - e)) / (2 * h), rtol=2e-6, atol=1e-8
        )


@pytest.mark.skipif(not MAIN_PARAMS.exists(), reason="fits/dem_main not shipped")
def test_predict_refuses_a_drum_outside_the_friction_law(tmp_path, capsys):
    """A ξ below the main job's static friction angle: exit 2, the file and ξ named, nothing
    written."""
    toml = tmp_path / "steep.toml"
    toml.write_text(
        NEW_DRUM.format(radius=0.15, ds=2e-3, dl=4e-3, repose="repose_angle_deg = 15.0\n")
    )
    out = tmp_path / "pred"
    assert main(["predict", str(toml), "--params", str(MAIN_PARAMS), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "params.json" in err and "xi = 15.000 deg" in err and "Traceback" not in err
    assert not out.exists()


def test_column_evaluations_are_the_pointwise_ones_with_the_root_solved_once_per_x():
    """FlowModel.column_u and column_shear_rate (the bin averages' and the closures' paths)
    give u and |∂u/∂y| of FlowModel.u and shear_rate at the broadcast points, for the
    rheology's root in δ and for a creeping bed, and are jit-compatible."""
    flow = rheology_flow()
    creep = make_flow(DrumGeometry(0.05, 0.26), 0.8, LAMBDA, 0.2, True, creep=(0.2, 0.2))
    for f in (flow, creep):
        two_l = 2.0 * float(f.geometry.half_chord)
        x = jnp.linspace(0.08, 0.92, 7) * two_l
        depth = f.geometry.bed_depth(x)
        y = jnp.stack([depth * t for t in (0.02, 0.1, 0.3, 0.6, 0.95)], -1)  # (7, 5)
        y = jnp.stack([y, 0.5 * y])  # (2, 7, 5): leading axes broadcast
        u = eqx.filter_jit(lambda m, a, b: m.column_u(a, b))(f, x, y)
        rate = eqx.filter_jit(lambda m, a, b: m.column_shear_rate(a, b, m.layer(a)))(f, x, y)
        xb = jnp.broadcast_to(x[:, None], y.shape)
        assert u.shape == rate.shape == y.shape
        assert float(jnp.max(jnp.abs(u))) > 1e-3 and float(jnp.max(rate)) > 1.0
        np.testing.assert_allclose(u, f.u(xb, y), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(rate, f.shear_rate(xb, y), rtol=1e-12, atol=1e-12)
