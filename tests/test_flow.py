import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drumjax import DrumGeometry, FlowError, PassiveCreep, check_flow, make_flow, rpm_to_omega
from drumjax.profiles import Function, PaperSurfaceVelocity, Spline

GL_X, GL_W = np.polynomial.legendre.leggauss(40)


def flows(geometry, omega):
    lam_spline = Spline([0.0, 0.3, 0.7, 1.0], [0.82, 0.78, 0.8, 0.86])
    return {
        "low_const": make_flow(geometry, omega, 0.8),
        "low_spline": make_flow(geometry, omega, lam_spline),
        "us_paper": make_flow(geometry, omega, 0.8, PaperSurfaceVelocity(0.2), True),
        "us_spline": make_flow(
            geometry, omega, lam_spline, Spline([0, 0.5, 1], [0.0, 0.18, 0.0]), True
        ),
    }


X_TEST = np.array([0.005, 0.03, 0.08, 0.11, 0.15, 0.2, 0.215])


@pytest.mark.parametrize("name", ["low_const", "low_spline", "us_paper", "us_spline"])
def test_continuity_at_interface(paper_geometry, paper_omega, name):
    flow = flows(paper_geometry, paper_omega)[name]
    check_flow(flow)
    x = jnp.asarray(X_TEST)
    d = flow.delta(x)
    # Just inside the active layer: v must match the rigid-body value ω(x - L).
    v = flow.v(x, d * (1.0 - 1e-13))
    np.testing.assert_allclose(
        np.asarray(v), np.asarray(paper_omega * (x - paper_geometry.half_chord)), atol=1e-10
    )
    u = flow.u(x, d * (1.0 - 1e-13))
    np.testing.assert_allclose(
        np.asarray(u), np.asarray(-paper_omega * (paper_geometry.h + d)), atol=1e-10
    )
    # u vanishes at the flow-reversal depth (Eq. 9b).
    np.testing.assert_allclose(np.asarray(flow.u(x, flow.alpha(x))), 0.0, atol=1e-12)


@pytest.mark.parametrize("name", ["low_const", "low_spline", "us_paper", "us_spline"])
def test_eq5_integrated_numerically(paper_geometry, paper_omega, name):
    flow = flows(paper_geometry, paper_omega)[name]
    g, w = paper_geometry, paper_omega
    L, h = g.half_chord, g.h

    def q(x):  # ∫₀^δ u dy by Gauss quadrature of the velocity field itself
        d = flow.delta(x)
        y = 0.5 * d * (jnp.asarray(GL_X) + 1.0)
        return jnp.sum(0.5 * d * jnp.asarray(GL_W) * flow.u(jnp.full_like(y, x), y))

    for x in X_TEST:
        d = float(flow.delta(x))
        lhs = float(q(x))
        rhs = 0.5 * w * ((2 * L * x - x**2) - 2 * h * d - d**2)
        assert lhs == pytest.approx(float(rhs), rel=1e-10)
        # Eq. 5 in differential form, with central differences of the quadrature.
        eps = 1e-6
        dq = (float(q(x + eps)) - float(q(x - eps))) / (2 * eps)
        dd = float(jax.grad(flow.delta)(x))
        assert dq == pytest.approx(float(w * ((L - x) - (h + d) * dd)), rel=1e-6, abs=1e-10)


def test_stream_function_boundaries_and_divergence(paper_geometry, paper_omega):
    flow = flows(paper_geometry, paper_omega)["us_spline"]
    g = paper_geometry
    x = jnp.asarray(X_TEST)
    np.testing.assert_allclose(np.asarray(flow.psi(x, 0.0 * x)), 0.0, atol=1e-16)
    np.testing.assert_allclose(np.asarray(flow.psi(x, g.bed_depth(x))), 0.0, atol=1e-15)
    d = flow.delta(x)
    above = flow.psi(x, d * (1 - 1e-14))
    below = flow.psi(x, d)
    np.testing.assert_allclose(np.asarray(above), np.asarray(below), atol=1e-14)

    def div(xx, yy):
        du = jax.grad(lambda a: flow.u(a, yy))(xx)
        dv = jax.grad(lambda b: flow.v(xx, b))(yy)
        return du + dv

    for xx in [0.04, 0.1, 0.17]:
        for frac in [0.2, 0.6, 1.3]:
            yy = float(flow.delta(xx)) * frac
            assert abs(float(div(xx, yy))) < 1e-12


def test_low_speed_profile_properties(paper_geometry, paper_omega):
    flow = make_flow(paper_geometry, paper_omega, 0.8)
    L = paper_geometry.half_chord
    dudy0 = jax.grad(lambda y: flow.u(L, y))(0.0)
    assert abs(float(dudy0)) < 1e-14
    # Eq. 10c with the u_s that Eq. 10 implies reproduces Eq. 10a.
    us_implied = Function(lambda s: flow.surface_velocity_at(s * 2 * L))
    flow_b = make_flow(paper_geometry, paper_omega, 0.8, us_implied)
    x = jnp.asarray(X_TEST)
    np.testing.assert_allclose(np.asarray(flow_b.delta(x)), np.asarray(flow.delta(x)), rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(flow_b.u(x, 0.3 * flow.delta(x))),
        np.asarray(flow.u(x, 0.3 * flow.delta(x))),
        rtol=1e-12,
    )


def test_surface_velocity_boundary(paper_geometry, paper_omega):
    flow = make_flow(paper_geometry, paper_omega, 0.8, PaperSurfaceVelocity(0.2))
    x = jnp.asarray(X_TEST)
    np.testing.assert_allclose(
        np.asarray(flow.u(x, 0.0 * x)), np.asarray(flow.surface_velocity_at(x)), rtol=1e-14
    )
    assert float(flow.surface_velocity_at(paper_geometry.half_chord)) == pytest.approx(0.2)


def test_paper_surface_velocity_shape():
    p = PaperSurfaceVelocity(1.0)
    s = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    xl = 2 * s
    expect = np.where(xl <= 1, 1 - (1 - xl) ** 2, (1 - (1 - xl) ** 2) ** (2 / 3))
    np.testing.assert_allclose(np.asarray(p(jnp.asarray(s))), expect, atol=1e-15)


def test_shear_rate_matches_autodiff(paper_geometry, paper_omega):
    flow = flows(paper_geometry, paper_omega)["us_paper"]
    for xx in [0.05, 0.11, 0.18]:
        d = float(flow.delta(xx))
        for yy in [0.1 * d, 0.5 * d, 0.9 * d]:
            ref = abs(float(jax.grad(lambda y, xx=xx: flow.u(xx, y))(yy)))
            assert float(flow.shear_rate(xx, yy)) == pytest.approx(ref, rel=1e-12)
        assert float(flow.shear_rate(xx, 1.2 * d)) == 0.0


def test_delta_mid_grad_matches_fd(paper_geometry, paper_omega):
    L = paper_geometry.half_chord

    for us in [None, PaperSurfaceVelocity(0.2)]:
        f = lambda lam: make_flow(paper_geometry, paper_omega, lam, us).delta(L)  # noqa: E731,B023
        g = float(jax.grad(f)(0.8))
        eps = 1e-5
        fd = (float(f(0.8 + eps)) - float(f(0.8 - eps))) / (2 * eps)
        assert g == pytest.approx(fd, rel=1e-6)
    # Gradient with respect to spline knot values as well.
    f = lambda vals: make_flow(paper_geometry, paper_omega, Spline([0, 0.5, 1], vals)).delta(L)  # noqa: E731
    vals = jnp.array([0.8, 0.8, 0.85])
    g = np.asarray(jax.grad(f)(vals))
    for i in range(3):
        e = jnp.zeros(3).at[i].set(1e-5)
        fd = (float(f(vals + e)) - float(f(vals - e))) / 2e-5
        assert g[i] == pytest.approx(fd, rel=1e-6, abs=1e-12)


def test_jit_vmap_over_rpm_and_lambda(paper_geometry):
    L = paper_geometry.half_chord

    @jax.jit
    def dmid(rpm, lam):
        flow = make_flow(
            paper_geometry, rpm_to_omega(rpm), lam, PaperSurfaceVelocity(0.1 * rpm / 9.6)
        )
        return flow.delta(L)

    rpms = jnp.array([2.0, 5.0, 9.6])
    lams = jnp.array([0.75, 0.8, 0.85, 0.9])
    grid = jax.vmap(lambda r: jax.vmap(lambda l: dmid(r, l))(lams))(rpms)
    assert grid.shape == (3, 4)
    for i, r in enumerate(rpms):
        for j, l in enumerate(lams):
            assert float(grid[i, j]) == pytest.approx(float(dmid(r, l)), rel=1e-14)
    # Larger Λ means a thinner active layer (Eq. 10a), whatever the speed.
    assert np.all(np.diff(np.asarray(grid), axis=1) < 0)


def test_paper_delta_mid_low_speed(paper_geometry, paper_omega):
    """Eq. 10a at mid-chord, evaluated by hand."""
    g = paper_geometry
    L, h, lam = float(g.half_chord), float(g.h), 0.8
    ref = (
        np.sqrt(6 * (1 - lam**2) * (3 * lam**2 + 1) * (L * L - L * L / 2) + 4 * h * h) - 2 * h
    ) / (3 * lam**2 + 1)
    assert float(make_flow(g, paper_omega, lam).delta(L)) == pytest.approx(ref, rel=1e-14)


def test_momentum_residual_consistent(paper_geometry, paper_omega):
    flow = make_flow(paper_geometry, paper_omega, 0.8)
    g = paper_geometry
    xi, beta = np.deg2rad(27.0), np.deg2rad(24.0)
    for xx in [0.05, 0.11, 0.17]:
        eps = 1e-6
        dI = (float(flow.momentum_flux(xx + eps)) - float(flow.momentum_flux(xx - eps))) / (2 * eps)
        d = float(flow.delta(xx))
        dd = (float(flow.delta(xx + eps)) - float(flow.delta(xx - eps))) / (2 * eps)
        w, h, L = float(paper_omega), float(g.h), float(g.half_chord)
        ref = (
            dI
            - w**2 * (h + d) * ((h + d) * dd - (L - xx))
            - 9.81 * np.cos(xi) * (np.tan(xi) - np.tan(beta)) * d
        )
        assert float(flow.momentum_residual(xx, xi, beta)) == pytest.approx(ref, rel=1e-6)
    # ∫u² dy against quadrature of u².
    xx = 0.09
    d = float(flow.delta(xx))
    y = 0.5 * d * (GL_X + 1)
    quad = np.sum(0.5 * d * GL_W * np.asarray(flow.u(np.full_like(y, xx), y)) ** 2)
    assert float(flow.momentum_flux(xx)) == pytest.approx(quad, rel=1e-12)


@pytest.mark.parametrize(
    "lam, us, match",
    [
        (1.0, None, "Lambda must lie in"),
        (1.2, None, "Lambda must lie in"),
        (0.0, None, "Lambda must lie in"),
        (0.5, None, "deeper than the bed"),
        (0.8, Spline([0, 0.5, 1], [0.0, -0.1, 0.0]), "surface velocity must be"),
    ],
)
def test_invalid_flow_rejected(paper_geometry, paper_omega, lam, us, match):
    with pytest.raises(FlowError, match=match):
        check_flow(make_flow(paper_geometry, paper_omega, lam, us))


def test_invalid_fill_rejected(paper_omega):
    with pytest.raises(FlowError, match="fill"):
        check_flow(make_flow(DrumGeometry(0.12, 0.5), paper_omega, 0.8))


def test_spline_interpolates_knots():
    sp = Spline([0.0, 0.2, 0.5, 1.0], [1.0, 2.0, 0.5, 3.0])
    np.testing.assert_allclose(
        np.asarray(sp(jnp.array([0.0, 0.2, 0.5, 1.0]))), [1, 2, 0.5, 3], atol=1e-14
    )
    assert float(sp(1.5)) == pytest.approx(3.0)
    d2 = jax.grad(jax.grad(sp))
    assert abs(float(d2(0.0 + 1e-9))) < 1e-6  # natural end condition
    with pytest.raises(ValueError, match="increasing"):
        Spline([0.0, 0.0, 1.0], [1.0, 2.0, 3.0])


def _surface_shear(flow, x):
    """∂u/∂y at y = 0⁺ (1/s) by autodiff; negative when u falls with depth from the surface."""
    du = jnp.vectorize(jax.grad(lambda a, b: flow.u(a, b), argnums=1))
    return np.asarray(du(jnp.asarray(x), jnp.zeros_like(jnp.asarray(x))))


def test_the_zero_shear_floor_is_where_the_surface_shear_changes_sign(paper_geometry, paper_omega):
    """Below u_0 = Λ²ω(h+δ₁₀)/(1-Λ²) Eq. 10b has its velocity maximum inside the layer, above
    it at the surface; at u_s = u_0 it is the low-speed Eq. 10 profile (same δ)."""
    L = float(paper_geometry.half_chord)
    x = np.linspace(0.02, 1.98, 50) * L
    low = make_flow(paper_geometry, paper_omega, 0.8)
    for um in (0.02, 0.05, 0.1, 0.2):
        raw = make_flow(paper_geometry, paper_omega, 0.8, PaperSurfaceVelocity(um))
        u0 = np.asarray(raw.zero_shear_surface_velocity(jnp.asarray(x)))
        us = np.asarray(raw.surface_velocity_at(jnp.asarray(x)))
        shear = _surface_shear(raw, x)
        far = np.abs(us - u0) > 1e-3 * u0
        assert np.array_equal((shear > 0)[far], (us < u0)[far])
    at_u0 = make_flow(
        paper_geometry, paper_omega, 0.8, Function(lambda s: low.surface_velocity_at(2 * L * s))
    )
    np.testing.assert_allclose(
        np.asarray(at_u0.delta(jnp.asarray(x))), np.asarray(low.delta(jnp.asarray(x))), rtol=1e-12
    )
    np.testing.assert_allclose(_surface_shear(at_u0, x), 0.0, atol=1e-9)


def test_check_flow_rejects_a_velocity_maximum_below_the_surface(paper_geometry, paper_omega):
    raw = make_flow(paper_geometry, paper_omega, 0.8, PaperSurfaceVelocity(0.2))
    msg = r"velocity maximum leaves the free surface .* on \d+% of the chord"
    with pytest.raises(FlowError, match=msg):
        check_flow(raw)
    # The same u_s with the floor: accepted, the maximum at the surface everywhere, and
    # the given u_s untouched wherever it is 5 % or more above the floor.
    floored = make_flow(paper_geometry, paper_omega, 0.8, PaperSurfaceVelocity(0.2), True)
    check_flow(floored)
    L = float(paper_geometry.half_chord)
    x = jnp.asarray(np.linspace(0.001, 1.999, 400) * L)
    assert np.all(_surface_shear(floored, x) <= 1e-12)
    given = np.asarray(floored.given_surface_velocity_at(x))
    u0 = np.asarray(floored.zero_shear_surface_velocity(x))
    used = np.asarray(floored.surface_velocity_at(x))
    keep = given >= 1.05 * u0
    assert keep.any() and (~keep).any()
    np.testing.assert_array_equal(used[keep], given[keep])
    assert np.all(used >= np.maximum(given, u0) - 1e-15)

    # The floor is differentiable: d δ_mid / d u_m by autodiff matches central differences.
    def dmid(um):
        f = make_flow(paper_geometry, paper_omega, 0.8, PaperSurfaceVelocity(um), True)
        return f.delta(0.3 * L)

    # u_m where the given u_s meets u_0 at x = 0.3 L (shape 1 - 0.7² there): check in the blend
    # and above it.
    u_cross = float(floored.zero_shear_surface_velocity(0.3 * L)) / (1.0 - 0.7**2)
    for um in (1.02 * u_cross, 1.2 * u_cross):
        g = float(jax.grad(dmid)(um))
        fd = (float(dmid(um + 1e-7)) - float(dmid(um - 1e-7))) / 2e-7
        assert g == pytest.approx(fd, rel=1e-6) and g < 0.0


def creeping(geometry, omega, slip=0.2, frac=0.2, us=0.2):
    profile = None if us is None else PaperSurfaceVelocity(us)
    return make_flow(geometry, omega, 0.8, profile, True, creep=(slip, frac))


@pytest.mark.parametrize("us", [None, 0.2])
def test_a_creep_of_zero_slip_is_the_rigid_passive_region(paper_geometry, paper_omega, us):
    rigid = make_flow(
        paper_geometry, paper_omega, 0.8, None if us is None else PaperSurfaceVelocity(us), True
    )
    flow = creeping(paper_geometry, paper_omega, slip=0.0, us=us)
    x = jnp.asarray(X_TEST)
    Hw = paper_geometry.bed_depth(x)
    y = jnp.linspace(0.0, 1.0, 7)[:, None] * Hw[None, :]
    X = jnp.broadcast_to(x, y.shape)
    for name in ("u", "psi", "v", "shear_rate"):
        np.testing.assert_allclose(
            np.asarray(getattr(flow, name)(X, y)),
            np.asarray(getattr(rigid, name)(X, y)),
            rtol=1e-11,
            atol=1e-13,
            err_msg=name,
        )


@pytest.mark.parametrize("us", [None, 0.2])
def test_a_creeping_bed_conserves_volume_and_lags_at_the_interface(paper_geometry, paper_omega, us):
    """Eq. 5 with the creep: ψ is continuous at δ and zero at the wall, u = ∂ψ/∂y below δ,
    u is continuous at δ where the bed lags its rigid speed by ε ω(h+δ), decaying over
    λ(H_w - δ) to zero at the wall."""
    slip, frac = 0.2, 0.2
    flow = creeping(paper_geometry, paper_omega, slip, frac, us)
    check_flow(flow)
    g = paper_geometry
    x = jnp.asarray(X_TEST)
    d, Hw = flow.delta(x), g.bed_depth(x)
    np.testing.assert_allclose(
        np.asarray(flow.active_flux(x)), np.asarray(flow.psi(x, d * (1 + 1e-12))), atol=1e-14
    )
    np.testing.assert_allclose(np.asarray(flow.psi(x, Hw)), 0.0, atol=1e-14)
    W = paper_omega * (g.h + d)
    above, below = flow.u(x, d * (1 - 1e-12)), flow.u(x, d * (1 + 1e-12))
    np.testing.assert_allclose(np.asarray(above), np.asarray(below), atol=1e-9)
    np.testing.assert_allclose(np.asarray(below), np.asarray(-(1 - slip) * W), rtol=1e-9)
    dpsi = jnp.vectorize(jax.grad(lambda a, b: flow.psi(a, b), argnums=1))
    ys = d + jnp.asarray([0.3, 0.7])[:, None] * (Hw - d)
    X = jnp.broadcast_to(x, ys.shape)
    np.testing.assert_allclose(np.asarray(dpsi(X, ys)), np.asarray(flow.u(X, ys)), atol=1e-12)
    # Mid-chord: the exponential over λ(H_w - δ), less the end value that zeroes it on the wall.
    L = g.half_chord
    dL = flow.delta(L)
    ell = frac * (g.bed_depth(L) - dL)
    end = float(np.exp(-1.0 / frac))
    for k in (1.0, 2.0):
        lag = flow.u(L, dL + k * ell) + paper_omega * (g.h + dL + k * ell)
        shape = (np.exp(-k) - end) / (1 - end)
        assert float(lag) == pytest.approx(float(slip * paper_omega * (g.h + dL)) * shape, rel=1e-9)
    # The creep's share of the return flux, by quadrature of its lag.
    t, w = np.polynomial.legendre.leggauss(40)
    ys = dL + (g.bed_depth(L) - dL) * 0.5 * (t + 1)
    lagq = np.asarray(flow.u(L, jnp.asarray(ys)) + paper_omega * (g.h + ys))
    share = float(np.sum(w * lagq) * 0.5 * (g.bed_depth(L) - dL))
    k = float(flow.creep.flux_factor())
    assert share == pytest.approx(
        float(slip * paper_omega * (g.h + dL) * k * (g.bed_depth(L) - dL))
    )
    # The creep returns part of the flux, so the layer carries less than over a rigid bed.
    rigid = make_flow(g, paper_omega, 0.8, flow.surface_velocity, True)
    assert float(flow.active_flux(L)) < float(rigid.active_flux(L))


def test_creep_gradients_match_central_differences(paper_geometry, paper_omega):
    L = paper_geometry.half_chord
    x = jnp.asarray([0.3, 1.0, 1.7]) * L

    def out(p):
        flow = creeping(paper_geometry, paper_omega, p[0], p[1])
        d = flow.delta(x)
        return jnp.concatenate([d, flow.u(x, d + 0.003), flow.psi(x, d + 0.002)])

    # Compiled: op by op, each evaluation dispatches the creep's root step by step.
    out = jax.jit(out)
    p0 = jnp.asarray([0.2, 0.2])
    jac = np.asarray(jax.jit(jax.jacrev(out))(p0))
    for i, h in enumerate((1e-6, 1e-6)):
        e = jnp.zeros(2).at[i].set(h)
        fd = (np.asarray(out(p0 + e)) - np.asarray(out(p0 - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-5, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.vmap(out))(jnp.stack([p0, p0 * 0.5])))))


def length_creeping(geometry, omega, slip=0.2, ell=4e-3, us=0.2):
    profile = None if us is None else PaperSurfaceVelocity(us)
    creep = PassiveCreep(slip, decay_length=ell)
    return make_flow(geometry, omega, 0.8, profile, True, creep=creep)


@pytest.mark.parametrize("us", [None, 0.2])
def test_a_creep_of_fixed_decay_length_solves_eq5_and_matches_the_fraction_where_they_agree(
    paper_geometry, paper_omega, us
):
    """With ℓ fixed, λ = ℓ/(H_w - δ) varies along the chord and Eq. 5 is no longer a quadratic:
    ψ is still continuous at δ, the lag still decays as the exponential over ℓ, and at the x
    where ℓ = λ(H_w - δ) the layer is the fixed-fraction creep's."""
    g = paper_geometry
    slip, ell = 0.3, 4e-3
    flow = length_creeping(g, paper_omega, slip, ell, us)
    check_flow(flow)
    x = jnp.asarray(X_TEST)
    d, Hw = flow.delta(x), g.bed_depth(x)
    np.testing.assert_allclose(
        np.asarray(flow.active_flux(x)), np.asarray(flow.psi(x, d * (1 + 1e-12))), atol=1e-14
    )
    np.testing.assert_allclose(np.asarray(flow.psi(x, Hw)), 0.0, atol=1e-14)
    L = g.half_chord
    dL = flow.delta(L)
    span = float(g.bed_depth(L) - dL)
    end = float(np.exp(-span / ell))
    lag = flow.u(L, dL + ell) + paper_omega * (g.h + dL + ell)
    want = float(slip * paper_omega * (g.h + dL)) * (np.exp(-1.0) - end) / (1 - end)
    assert float(lag) == pytest.approx(want, rel=1e-9)
    for x0 in (0.4 * L, L, 1.6 * L):
        d0 = length_creeping(g, paper_omega, slip, ell, us).delta(x0)
        frac = ell / float(g.bed_depth(x0) - d0)
        same = creeping(g, paper_omega, slip, frac, us)
        assert float(same.delta(x0)) == pytest.approx(float(d0), rel=1e-12)
        for y in (0.5 * float(d0), float(d0) + 0.5 * ell, float(d0) + 2 * ell):
            assert float(same.u(x0, y)) == pytest.approx(float(flow.u(x0, y)), rel=1e-10)
    # One length in a drum 1.5x larger is a smaller share of its passive depth than λ, so the
    # drum turns more nearly rigid under the layer: the decay does not grow with the bed.
    big = DrumGeometry(1.5 * float(g.radius), float(g.fill))
    Lb = big.half_chord
    same_len = length_creeping(big, paper_omega, slip, ell, us)
    db = same_len.delta(Lb)
    assert float(ell / (big.bed_depth(Lb) - db)) < 0.8 * ell / span


def test_fixed_length_creep_gradients_match_central_differences(paper_geometry, paper_omega):
    L = paper_geometry.half_chord
    x = jnp.asarray([0.05, 0.3, 1.0, 1.7, 1.97]) * L

    def out(p):
        flow = length_creeping(paper_geometry, p[2], p[0], p[1])
        d = flow.delta(x)
        return jnp.concatenate([d, flow.u(x, d + 0.003), flow.psi(x, d + 0.002)])

    out = jax.jit(out)
    p0 = jnp.asarray([0.25, 4e-3, paper_omega])
    jac = np.asarray(jax.jit(jax.jacrev(out))(p0))
    for i, h in enumerate((1e-6, 1e-8, 1e-6)):
        e = jnp.zeros(3).at[i].set(h)
        fd = (np.asarray(out(p0 + e)) - np.asarray(out(p0 - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-5, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(jax.jit(jax.vmap(out))(jnp.stack([p0, p0 * 0.5])))))
    with pytest.raises(FlowError, match="decay length must be positive"):
        check_flow(length_creeping(paper_geometry, paper_omega, 0.2, 0.0))
    with pytest.raises(ValueError, match="one of depth_fraction and decay_length"):
        PassiveCreep(0.2, 0.2, 1e-3)


@pytest.mark.parametrize(
    "slip,frac,match", [(1.0, 0.2, "slip must lie"), (0.2, 0.0, "fraction must be positive")]
)
def test_check_flow_rejects_a_bad_creep(paper_geometry, paper_omega, slip, frac, match):
    with pytest.raises(FlowError, match=match):
        check_flow(creeping(paper_geometry, paper_omega, slip, frac))


def test_a_creep_in_the_config(tmp_path):
    from pathlib import Path

    import drumjax as dj

    text = (Path(__file__).resolve().parents[1] / "data/examples/ding2002_9p6rpm.toml").read_text()
    p = tmp_path / "creep.toml"
    p.write_text(text.replace('profile = "low_speed"', 'profile = "low_speed"\ncreep_slip = 0.2'))
    with pytest.raises(
        dj.ConfigError, match="creep_slip = 0.2 needs one of creep_depth_fraction and creep_decay"
    ):
        dj.load_model(p)
    p.write_text(text.replace('profile = "low_speed"', 'profile = "low_speed"\ncreep_slip = 1.5'))
    with pytest.raises(dj.ConfigError, match="creep_slip"):
        dj.load_model(p)
    p.write_text(
        text.replace(
            'profile = "low_speed"',
            'profile = "low_speed"\ncreep_slip = 0.2\ncreep_depth_fraction = 0.3',
        )
    )
    model, _ = dj.load_model(p)
    assert float(model.flow.creep.slip) == 0.2 and float(model.flow.creep.depth_fraction) == 0.3
    # A decay length in bead diameters: ℓ = n d with the mixture's mean d.
    p.write_text(
        text.replace(
            'profile = "low_speed"',
            'profile = "low_speed"\ncreep_slip = 0.2\ncreep_decay_diameters = 2.5',
        )
    )
    model, _ = dj.load_model(p)
    mat = model.material
    d = mat.fines_fraction * mat.d_small + (1 - mat.fines_fraction) * mat.d_large
    assert model.flow.creep.depth_fraction is None
    assert float(model.flow.creep.decay_length) == pytest.approx(2.5 * float(d), rel=1e-12)
    p.write_text(
        text.replace(
            'profile = "low_speed"',
            'profile = "low_speed"\ncreep_slip = 0.2\ncreep_decay_diameters = 2.5\n'
            "creep_depth_fraction = 0.3",
        )
    )
    with pytest.raises(dj.ConfigError, match=r"needs one of .* \(got 0\.3 and 2\.5\)"):
        dj.load_model(p)
    rigid, _ = dj.load_model(
        Path(__file__).resolve().parents[1] / "data/examples/ding2002_9p6rpm.toml"
    )
    assert rigid.flow.creep is None


@pytest.mark.parametrize("slip", [0.0, 0.3])
@pytest.mark.parametrize("us", [None, 0.2])
def test_the_departure_depth_is_the_analysis_rule_on_the_model_profile(
    paper_geometry, paper_omega, slip, us
):
    """δ read as `drumjax analyse` reads it: its own rule (structure.layer_depths) applied to
    the model's u(y) on fine bins gives departure_depth; over a rigid bed it lies above δ,
    over a creep that lags by more than the threshold below δ, at the root of ε(h+δ)g = 0.1(h+y)."""
    from scipy.optimize import brentq

    from drumjax.pept.structure import layer_depths

    flow = creeping(paper_geometry, paper_omega, slip=slip, frac=0.25, us=us)
    g = paper_geometry
    dy = 5e-5
    for s in (0.2, 0.5, 0.8):
        x = 2 * g.half_chord * s
        Hw = float(g.bed_depth(x))
        y = np.arange(0.5 * dy, Hw, dy)
        u = np.asarray(flow.u(x, jnp.asarray(y)))
        rigid = lambda yy: -paper_omega * (g.h + yy)  # noqa: E731
        got = layer_depths(y, u, np.full(y.size, 1e-12), rigid, threshold=0.1, bed_depth=Hw)[0]
        dep = float(flow.departure_depth(x, 0.1))
        assert dep == pytest.approx(got, abs=2 * dy)
        d = float(flow.delta(x))
        if slip == 0.0:
            assert dep < d
            assert float(flow.departure_depth(x, 1e-9)) == pytest.approx(d, rel=1e-6)
        else:

            def lag(yy, d=d, Hw=Hw, lam=0.25):
                t = (yy - d) / (Hw - d)
                shape = (np.exp(-t / lam) - np.exp(-1 / lam)) / (1 - np.exp(-1 / lam))
                return slip * (g.h + d) * shape - 0.1 * (g.h + yy)

            assert dep == pytest.approx(brentq(lag, d, Hw, xtol=1e-14), rel=1e-10)
            assert dep > d


@pytest.mark.parametrize("slip", [0.0, 0.3])
def test_the_departure_depth_stays_in_the_bed_at_the_chord_ends(paper_geometry, paper_omega, slip):
    """At and next to the chord ends, where H_w is round-off or a few ulps, the departure rule
    reads a depth in [0, H_w], not the Newton step's overshoot (it gave -h at x = 0)."""
    flow = creeping(paper_geometry, paper_omega, slip=slip, frac=0.25, us=0.2)
    two_l = 2.0 * float(paper_geometry.half_chord)
    x = jnp.asarray([0.0, 1e-15, 1e-9, 1e-6, two_l - 1e-6, two_l - 1e-9, two_l])
    dep = np.asarray(eqx.filter_jit(lambda f, xx: f.departure_depth(xx))(flow, x))
    hw = np.asarray(paper_geometry.bed_depth(x))
    assert np.all(np.isfinite(dep))
    assert np.all(dep >= 0.0)
    assert np.all(dep <= hw + 1e-15)


def test_departure_depth_gradients_match_central_differences(paper_geometry, paper_omega):
    x = jnp.asarray([0.3, 1.0, 1.7]) * paper_geometry.half_chord

    def out(p):
        flow = make_flow(
            paper_geometry, paper_omega, p[2], PaperSurfaceVelocity(p[3]), True, (p[0], p[1])
        )
        return jnp.concatenate([flow.departure_depth(x), flow.departure_depth(x, 0.3)])

    p0 = jnp.asarray([0.2, 0.2, 0.8, 0.2])
    # Compiled: op-by-op dispatch of the departure rule's graph is what makes this test slow.
    out_j = jax.jit(out)
    fd = np.stack(
        [(np.asarray(out_j(p0 + e)) - np.asarray(out_j(p0 - e))) / 2e-6 for e in 1e-6 * jnp.eye(4)],
        axis=1,
    )
    for jac in (jax.jit(jax.jacrev(out))(p0), jax.jit(jax.jacfwd(out))(p0)):
        np.testing.assert_allclose(np.asarray(jac), fd, rtol=1e-5, atol=1e-9)
    batch = jax.jit(jax.vmap(out))(jnp.stack([p0, p0.at[0].set(0.05)]))
    np.testing.assert_allclose(np.asarray(batch[0]), np.asarray(out(p0)), rtol=1e-12)


def test_natural_spline_interpolates_with_continuous_curvature_and_free_ends():
    knots = [0.0, 0.2, 0.45, 0.7, 1.0]
    vals = jnp.asarray([0.82, 0.76, 0.8, 0.79, 0.86])
    sp = Spline(knots, vals)
    np.testing.assert_allclose(np.asarray(sp(jnp.asarray(knots))), vals, atol=1e-15)
    d2 = jax.vmap(jax.grad(jax.grad(lambda s: sp(s))))
    eps = 1e-9
    inner = jnp.asarray(knots[1:-1])
    # C² across interior knots, zero curvature at the natural ends.
    np.testing.assert_allclose(d2(inner - eps), d2(inner + eps), atol=1e-6)
    np.testing.assert_allclose(d2(jnp.asarray([eps, 1.0 - eps])), 0.0, atol=1e-6)
    assert np.max(np.abs(np.asarray(d2(inner)))) > 0.1
    # Linear in the values: the moments are a fixed matrix of them.
    s = jnp.linspace(0.0, 1.0, 23)
    both = Spline(knots, vals + 2.0 * vals[::-1])(s)
    np.testing.assert_allclose(both, sp(s) + 2.0 * Spline(knots, vals[::-1])(s), atol=1e-14)


@pytest.mark.parametrize("creep", [None, (0.3, 0.2)])
@pytest.mark.parametrize("surface", [None, 0.15])
def test_velocity_in_one_pass_is_u_and_v(creep, surface):
    geo = DrumGeometry(0.05, 0.26)
    us = None if surface is None else PaperSurfaceVelocity(surface)
    flow = make_flow(geo, 1.5, 0.8, us, surface_floor=us is not None, creep=creep)
    x = jnp.linspace(0.005, 2 * float(geo.half_chord) - 0.005, 7)[:, None] * jnp.ones((1, 5))
    y = jnp.asarray(np.random.default_rng(1).uniform(0.0, 0.02, x.shape))
    u, v = flow.velocity(x, y)
    np.testing.assert_allclose(u, flow.u(x, y), rtol=0, atol=1e-14)
    np.testing.assert_allclose(v, flow.v(x, y), rtol=0, atol=1e-15)
    assert float(jnp.max(jnp.abs(v))) > 1e-4


@pytest.mark.parametrize("us", [None, 0.2])
def test_the_layer_shear_rate_is_the_active_profile_down_to_delta(paper_geometry, paper_omega, us):
    """|∂u/∂y| of Eq. 10/10b at η = y/δ: shear_rate's value inside the layer, central
    differences of u there, and the layer's own value at η = 1, where shear_rate gives the
    creep's; forward_summary's mid-chord mean is its mean over η."""
    from drumjax import forward_summary

    flow = creeping(paper_geometry, paper_omega, us=us)
    x = jnp.asarray(X_TEST)
    d = flow.delta(x)
    eta = jnp.asarray([0.0, 0.3, 0.7, 0.999])
    got = flow.layer_shear_rate(
        x[:, None], eta[None, :], layer=jax.tree.map(lambda a: a[:, None], flow.layer(x))
    )
    np.testing.assert_allclose(got, flow.shear_rate(x[:, None], eta * d[:, None]), rtol=1e-12)
    y, eps = 0.5 * d, 1e-7
    fd = (flow.u(x, y + eps) - flow.u(x, y - eps)) / (2 * eps)
    np.testing.assert_allclose(flow.layer_shear_rate(x, 0.5), np.abs(fd), rtol=1e-6)
    # At η = 1 the layer's shear is the limit from inside, not the creep's below δ.
    inside = flow.shear_rate(x, d * (1 - 1e-9))
    np.testing.assert_allclose(flow.layer_shear_rate(x, 1.0), inside, rtol=1e-6)
    assert np.all(np.abs(flow.shear_rate(x, d) - inside) > 1e-3 * inside)
    from helpers import paper_model

    model = eqx.tree_at(lambda m: m.flow, paper_model(), flow)
    L = model.geometry.half_chord
    mean = jnp.mean(flow.layer_shear_rate(L, jnp.linspace(0.0, 1.0, 101)))
    got = forward_summary(model)["shear_rate_mid_mean_1_s"]
    assert float(got) == pytest.approx(float(mean), rel=1e-13)


@pytest.mark.parametrize("us", [None, 0.2])
def test_column_velocity_is_the_velocity_at_the_columns_points(paper_geometry, paper_omega, us):
    # (u, v) from one reading of the layer and its x-derivative per column, as velocity gives
    # them point by point; with the pair passed in, the same.
    flow = creeping(paper_geometry, paper_omega, us=us)
    x = jnp.asarray(X_TEST)
    y = jnp.linspace(0.02, 0.98, 9)[None, :] * paper_geometry.bed_depth(x)[:, None]
    ref = flow.velocity(jnp.broadcast_to(x[:, None], y.shape), y)
    got = flow.column_velocity(x, y)
    pair = jax.jvp(flow.layer, (x,), (jnp.ones_like(x),))
    given = flow.column_velocity(x, y, layer=pair)
    for r, g, h in zip(ref, got, given, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(h, g)


@pytest.mark.parametrize("us, floor", [(None, False), (0.2, False), (0.2, True)])
def test_check_flows_compiled_fields_are_the_flows_own(paper_geometry, paper_omega, us, floor):
    # check_flow tests its fields from one compiled call: they are what the flow gives eagerly.
    from drumjax.flow import _check_fields

    profile = None if us is None else PaperSurfaceVelocity(us)
    flow = make_flow(paper_geometry, paper_omega, 0.8, profile, floor, creep=(0.2, 0.2))
    s = jnp.linspace(0.0, 1.0, 41)
    x = s * 2.0 * paper_geometry.half_chord
    got = _check_fields(flow, s)
    want = {
        "Lambda": flow.Lambda(s),
        "delta": flow.delta(x),
        "bed_depth": paper_geometry.bed_depth(x),
    }
    if us is not None:
        want["given"] = flow.given_surface_velocity_at(x)
        want["floored"] = flow.surface_velocity_at(x)
        if not floor:
            want["zero_shear"] = flow.zero_shear_surface_velocity(x)
    assert set(got) == set(want)
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-12, atol=1e-15, err_msg=k)


@pytest.mark.parametrize("us", [False, True])
def test_layers_reads_the_layer_once_and_splits_it(paper_geometry, paper_omega, us, monkeypatch):
    # Three blocks of positions (one a scalar) give what three separate reads give, from one
    # read at them all.
    from helpers import count_layer_reads

    flow = creeping(paper_geometry, paper_omega, us=us)
    a, b, c = jnp.asarray(X_TEST[:3]), jnp.asarray(X_TEST[3:]), paper_geometry.half_chord
    want = [flow.layer(jnp.atleast_1d(p)) for p in (a, b, c)]
    reads = count_layer_reads(monkeypatch)
    got = flow.layers(a, b, c)
    assert reads == [(8,)] and len(got) == 3
    for g, w in zip(got, want, strict=True):
        for gl, wl in zip(jax.tree.leaves(g), jax.tree.leaves(w), strict=True):
            assert gl.shape == wl.shape
            np.testing.assert_allclose(gl, wl, rtol=1e-12, atol=1e-15)
