"""Steady and transient segregation solves: conservation, gradients, grid, options."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import paper_model

import drumjax as dj
from drumjax.fitting import fit_kinetics
from drumjax.linsolve import cross_colouring, probe_band
from drumjax.segregation import (
    SegregationError,
    column_profiles,
    fitted_flux,
    interface_concentration,
    make_residual,
    segregation_index,
    solve_steady,
    solve_transient,
    steady_outputs,
)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
GRID = dict(nx=32, n_active=8, n_passive=8)
G16 = dict(nx=16, n_active=4, n_passive=4)


@pytest.fixture(scope="module")
def model():
    m = paper_model()
    return m


def test_advective_fluxes_are_divergence_free(model):
    """With no percolation/diffusion a uniform field is an exact steady state."""
    res = make_residual(nx=16, n_active=4, n_passive=4)
    m = eqx.tree_at(lambda m: m.percolation.prefactor, model, jnp.asarray(0.0))
    r = res(jnp.full((16, 8), 0.2), m)
    assert float(jnp.max(jnp.abs(r))) < 1e-16


@pytest.mark.parametrize("scheme", ["hybrid", "kappa", "upwind"])
def test_steady_mass_and_segregation(model, scheme):
    sol = solve_steady(model, scheme=scheme, **GRID)
    c = np.asarray(sol.concentration)
    assert abs(float(sol.mass_error)) < 1e-10
    assert float(sol.residual_norm) < 1e-12
    # Fines collect in the core: the mid-chord column peaks well above C_f0.
    assert c.max() > 0.25
    assert c.min() > -0.01 and c.max() < 1.0


def test_higher_order_scheme_is_less_diffusive(model):
    up = np.asarray(solve_steady(model, scheme="upwind", **GRID).concentration)
    ka = np.asarray(solve_steady(model, scheme="kappa", **GRID).concentration)
    assert ka.max() - ka.min() > 1.3 * (up.max() - up.min())


def test_nonconvergence_raises_with_history(model):
    with pytest.raises(SegregationError, match=r"residual history .*\[\d"):
        solve_steady(model, max_steps=1, continuation=(), **GRID)


@pytest.mark.parametrize("scheme", ["hybrid", "limited"])
def test_limited_schemes_are_bounded(model, scheme):
    """The default (limited in the passive region) and the fully limited scheme keep
    0 <= C <= 1 on a grid where the unlimited scheme undershoots."""
    grid = dict(nx=64, n_active=16, n_passive=16, stretching="uniform")
    c = np.asarray(solve_steady(model, scheme=scheme, **grid).concentration)
    assert c.min() >= 0.0 and c.max() <= 1.0
    assert c.max() > 0.5
    assert float(solve_steady(model, scheme="kappa", **grid).concentration.min()) < 0


def test_outputs_and_turnover_balance(model):
    """Fines plus large influx is the whole influx, so C_f0/t_S + (1-C_f0)/t_L = 1/t_mono."""
    sol = solve_steady(model, **GRID)
    out = steady_outputs(sol, model)
    c0 = float(model.material.fines_fraction)
    lhs = c0 / float(out["turnover_small_s"]) + (1 - c0) / float(out["turnover_large_s"])
    assert lhs == pytest.approx(1.0 / float(dj.turnover.turnover_mono(model.flow)), rel=1e-8)
    eta = jnp.linspace(0.01, 0.99, 400)
    prof = np.asarray(column_profiles(sol, model, [0.5], eta))[0]
    assert float(out["peak_concentration"]) >= prof.max() - 1e-3
    assert 0.0 < float(out["peak_y_over_Hw_mid"]) < 1.0
    assert 0.0 < float(out["segregation_index"]) < 1.0
    # A uniform field has index 0, a fully segregated one index 1.
    area = sol.grid.area
    assert float(segregation_index(jnp.full_like(area, c0), area, c0)) == pytest.approx(0.0)
    xc, ci = interface_concentration(sol)
    assert xc.shape == ci.shape == (GRID["nx"],)


def test_transient_conserves_mass_and_reaches_the_steady_state(model):
    grid = dict(nx=16, n_active=4, n_passive=4)
    tr = solve_transient(model, 400.0, 80, **grid)
    assert float(tr.max_mass_error) < 1e-10
    idx = np.asarray(tr.index)
    assert idx[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(idx) > -1e-9)
    steady = solve_steady(model, **grid).concentration
    np.testing.assert_allclose(np.asarray(tr.concentration), np.asarray(steady), atol=1e-6)
    assert float(tr.revolutions[-1]) == pytest.approx(400.0 * float(model.flow.omega) / 2 / np.pi)


def test_fit_kinetics_recovers_both_forms():
    t = np.linspace(0.0, 60.0, 121)
    first = 0.4 * (1 - np.exp(-t / 12.0))
    k = fit_kinetics(t, first)
    assert k["better"] == "first_order"
    assert k["first_order"]["tau_s"] == pytest.approx(12.0, rel=1e-4)
    assert k["first_order"]["index_inf"] == pytest.approx(0.4, rel=1e-4)
    zeroth = 0.3 * np.minimum(t / 25.0, 1.0)
    k = fit_kinetics(t, zeroth)
    assert k["better"] == "zeroth_order"
    assert k["zeroth_order"]["t_saturation_s"] == pytest.approx(25.0, rel=1e-3)


@pytest.mark.slow
def test_output_gradients_match_fd(model):
    def outs(p):
        kp, lam = p
        flow = dj.make_flow(model.geometry, model.flow.omega, lam)
        m = eqx.tree_at(lambda m: (m.percolation.prefactor, m.flow), model, (kp, flow))
        o = steady_outputs(solve_steady(m, **GRID), m)
        return jnp.stack([o["peak_concentration"], o["turnover_small_s"]])

    p = jnp.array([1.0, 0.8])
    J = np.asarray(jax.jacrev(outs)(p))
    for i, eps in enumerate([1e-4, 1e-5]):
        e = jnp.zeros(2).at[i].set(eps)
        fd = (np.asarray(outs(p + e)) - np.asarray(outs(p - e))) / (2 * eps)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-5)


def test_jit_and_vmap_over_a_prefactor(model):
    def peak(kp):
        m = eqx.tree_at(lambda m: m.percolation.prefactor, model, kp)
        return jnp.max(solve_steady(m, **GRID).concentration)

    kps = jnp.array([0.9, 1.1])
    batched = np.asarray(jax.jit(jax.vmap(peak))(kps))
    np.testing.assert_allclose(batched, [float(peak(k)) for k in kps], rtol=1e-9)
    assert batched[1] > batched[0]


def _column_solution(n, scheme):
    """Closed column of height H with constant v_p and D, mean C_f0: cell values."""
    H, v, D, c0 = 0.01, 2e-3, 2e-6, 0.3
    dy = H / n

    def residual(c, _):
        if scheme == "fitted":
            f = fitted_flux(c[:-1], c[1:], D, dy, v * dy / D)
        else:  # upwind percolation (into +y, donor = upper cell) + central diffusion
            f = v * c[:-1] * (1 - c[1:]) - D * (c[1:] - c[:-1]) / dy
        F = jnp.concatenate([jnp.zeros(1), f, jnp.zeros(1)])
        r = F[:-1] - F[1:]
        return r.at[-1].set(jnp.mean(c) - c0)

    sol = optx.root_find(residual, optx.Newton(1e-13, 1e-15), jnp.full(n, c0), max_steps=60)
    y = (jnp.arange(n) + 0.5) * dy
    # Exact: logistic with slope v/D whose mean over [0, H] is c0 (centre from a 1-D root).
    a = v / D

    def mean_minus(y0, _):
        return (jnp.log1p(jnp.exp(a * (H - y0))) - jnp.log1p(jnp.exp(-a * y0))) / (a * H) - c0

    y0 = optx.root_find(mean_minus, optx.Newton(1e-14, 1e-16), jnp.asarray(H / 2)).value
    exact = 1.0 / (1.0 + jnp.exp(-a * (y - y0)))
    return float(jnp.max(jnp.abs(sol.value - exact)))


def test_one_dimensional_logistic_order_of_accuracy():
    """Fitted flux: second order (only the mass constraint's midpoint rule errs); the
    upwind + central scheme: first order."""
    for scheme, order in [("fitted", 2.0), ("upwind", 1.0)]:
        e = [_column_solution(n, scheme) for n in (40, 80, 160)]
        observed = np.log2(e[1] / e[2])
        assert observed == pytest.approx(order, abs=0.25), (scheme, e)


def test_steady_state_independent_of_speed(model):
    """Every term of Eq. 1 scales with ω for these closures, so C does not depend on rpm."""
    a = solve_steady(model, **GRID).concentration
    m = eqx.tree_at(lambda m: m.flow.omega, model, model.flow.omega * 3.0)
    b = solve_steady(m, **GRID).concentration
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-10)


def test_implicit_gradient_matches_fd(model):
    def loss(p):
        kp, kd, lam, fill = p
        flow = dj.make_flow(dj.DrumGeometry(0.12, fill), model.flow.omega, lam)
        m = eqx.tree_at(
            lambda m: (m.percolation.prefactor, m.diffusion.prefactor, m.flow),
            model,
            (kp, kd, flow),
        )
        c = solve_steady(m, **GRID).concentration
        return jnp.sum(c**2 * m.geometry.bed_area)

    p = jnp.array([1.0, 1.0, 0.8, 0.26])
    # Eager grad (the path with the continuation fallback); the FD values reuse one compilation.
    g = np.asarray(jax.grad(loss)(p))
    f = jax.jit(loss)
    for i, eps in enumerate([1e-4, 1e-4, 1e-5, 1e-5]):
        e = jnp.zeros(4).at[i].set(eps)
        fd = (float(f(p + e)) - float(f(p - e))) / (2 * eps)
        assert g[i] == pytest.approx(fd, rel=1e-5)


def test_fitted_flux_exact_on_logistic_and_consistent():
    """Zero flux on the 1-D logistic v C(1-C) = D dC/dy; the continuum flux for small Pe."""
    v, D = 2e-3, 1e-6
    y = jnp.linspace(0.0, 0.01, 41)
    c = 1.0 / (1.0 + jnp.exp(-(v / D) * (y - 0.005)))
    dy = y[1] - y[0]
    f = fitted_flux(c[:-1], c[1:], D, dy, v * dy / D)
    assert float(jnp.max(jnp.abs(f))) < 1e-15
    # Small cells: F -> v C(1 - C) - D dC/dy on an arbitrary smooth profile.
    h = 1e-7
    cu, cl = 0.3, 0.3 + 0.05 * h / 1e-3
    f = float(fitted_flux(cu, cl, D, h, v * h / D))
    cm = 0.5 * (cu + cl)
    assert f == pytest.approx(v * cm * (1 - cm) - D * (cl - cu) / h, rel=1e-5)


def test_eq9_dirichlet_keeps_the_inventory_and_drains_the_surface(model):
    """Eq. 9: the surface loses fines (returned uniformly), so C there drops below the zero-flux
    solution; mass is kept to round-off in the steady and the transient solve."""
    # On the uniform grid, where this was measured; on 16 x 8 clustered cells one chord-end
    # column differs by 1e-4 the other way.
    zf = solve_steady(model, stretching="uniform", **G16)
    di = solve_steady(model, boundary="dirichlet", stretching="uniform", **G16)
    assert abs(float(di.mass_error)) < 1e-10
    assert float(di.residual_norm) < 1e-12
    c_zf, c_di = np.asarray(zf.concentration), np.asarray(di.concentration)
    assert np.all(c_di[:, 0] < c_zf[:, 0])
    assert c_di.min() > 0.0
    # On the well-mixed bed the surface faces carry fines out (the top row loses on balance,
    # every deeper cell gains the uniform return) and the balance still sums to zero.
    c0 = jnp.full((16, 8), 0.2)
    d = make_residual(nx=16, n_active=4, n_passive=4, constrained=False, boundary="dirichlet")(
        c0, model
    )
    d = d - make_residual(nx=16, n_active=4, n_passive=4, constrained=False)(c0, model)
    assert float(jnp.sum(d[:, 0])) < 0 and np.all(np.asarray(d[:, 1:]) > 0)
    assert abs(float(jnp.sum(d))) < 1e-12 * float(jnp.sum(jnp.abs(d)))
    tr = solve_transient(model, 200.0, 20, nx=16, n_active=4, n_passive=4, boundary="dirichlet")
    assert float(tr.max_mass_error) < 1e-10


# The zero-flux implicit gradient is checked in the default run; this is its Eq. 9 twin.
@pytest.mark.slow
def test_eq9_gradient_matches_fd(model):
    def loss(kp):
        m = eqx.tree_at(lambda m: m.percolation.prefactor, model, kp)
        c = solve_steady(m, boundary="dirichlet", **G16).concentration
        return jnp.sum(c[:, :4] ** 2)

    # Jitted: one traced solve carries the implicit gradient, and the FD values reuse one
    # compilation (half the compile time of the eager path).
    g = float(jax.jit(jax.grad(loss))(1.0))
    f = jax.jit(loss)
    fd = (float(f(1.0 + 1e-4)) - float(f(1.0 - 1e-4))) / 2e-4
    assert g == pytest.approx(fd, rel=1e-5)


def test_unknown_boundary_is_an_error(model):
    with pytest.raises(ValueError, match="boundary must be one of"):
        solve_steady(model, boundary="periodic", **G16)


@pytest.mark.parametrize("stretching", ["interface", "streamline"])
def test_stretched_grids_conserve_and_keep_uniform_state(model, stretching):
    """Both stretched grids: a uniform field is still an exact steady state of the advection,
    and the solve keeps the fines inventory to round-off."""
    opts = dj.DEFAULT_OPTIONS.replace(nx=16, n_active=6, n_passive=4, stretching=stretching)
    m0 = eqx.tree_at(lambda m: m.percolation.prefactor, model, jnp.asarray(0.0))
    m0 = eqx.tree_at(lambda m: m.diffusion.prefactor, m0, jnp.asarray(1.0))
    r = make_residual(opts, constrained=False)(jnp.full(opts.shape, 0.2), m0)
    assert float(jnp.max(jnp.abs(r))) < 1e-16
    sol = solve_steady(model, opts)
    assert abs(float(sol.mass_error)) < 1e-12
    assert float(jnp.min(sol.grid.area)) > 0


def test_streamline_rows_follow_the_rigid_body_circles(model):
    """Passive rows lie on circles about the drum axis wherever they are below the interface
    band, so no advective flux crosses them there; elsewhere they stay ordered under δ(x)."""
    from drumjax.segregation.grid import build_grid

    opts = dj.DEFAULT_OPTIONS.replace(nx=48, n_active=8, n_passive=8, stretching="streamline")
    g = build_grid(model, opts.nx, opts.n_active, opts.n_passive, opts.stretching)
    geo = model.geometry
    X = np.broadcast_to(np.asarray(g.xv)[:, None], g.yv.shape)
    r = np.asarray(geo.radius_at(X, g.yv))
    d = np.asarray(model.flow.delta(g.xv))
    hw = np.asarray(geo.bed_depth(g.xv))
    na = opts.n_active
    # The interface is the grid line n_active (the concentration map draws δ from it).
    np.testing.assert_allclose(g.yv[:, na], d, rtol=1e-13, atol=1e-16)
    free = 0
    for k in range(na + 1, na + opts.n_passive):
        frac = (np.asarray(g.yv[:, k]) - d) / np.where(hw > d, hw - d, 1.0)
        on = frac > 2 * opts.stretching.band
        free += on.sum()
        if not on.any():
            continue
        # On its circle: constant radius and (nearly) constant ψ along the row.
        assert np.ptp(r[on, k]) < 1e-6 * geo.radius
        psi = np.asarray(g.psi[on, k])
        assert np.ptp(psi) < 1e-3 * np.abs(psi).max()
    assert free > 0.25 * opts.nx * (opts.n_passive - 1)
    assert np.all(np.diff(np.asarray(g.yv[1:-1]), axis=1) > 0)


def test_interface_clustering_follows_the_layer_length(model):
    """The interface-clustered grid (its conservation is tested with the streamline grid
    above): rows cluster toward the interface from both sides, with the map strength set by
    the layer length."""
    from drumjax.segregation.grid import build_grid

    opts = dj.DEFAULT_OPTIONS.replace(nx=16, n_active=6, n_passive=4, stretching="interface")
    g = build_grid(model, opts.nx, opts.n_active, opts.n_passive, opts.stretching)
    # Rows are clustered toward the interface from both sides.
    dy = np.diff(np.asarray(g.yv[8]))
    assert dy[5] < 0.6 * dy[0] and dy[6] < 0.6 * dy[-1]
    # The map strength comes from the layer length: beta = ln(1 + 2 h / l) / 2.
    ba, bp = opts.stretching.strengths(model)
    L = model.geometry.half_chord
    h = float(model.flow.delta(L)) / float(dj.segregation.layer_length(model))
    assert float(ba) == pytest.approx(0.5 * np.log1p(2 * h), rel=1e-12)
    assert 1.5 < float(ba) < 2.5 and 1.2 < float(bp) < 2.2


def test_jitted_and_eager_solves_agree(model):
    eager = solve_steady(model, **GRID).concentration
    jitted = jax.jit(lambda m: solve_steady(m, **GRID).concentration)(model)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-12, rtol=0)


def test_continuation_inside_the_compiled_solve(model):
    """The in-graph continuation in k_p reaches the same root as Newton from the start."""
    from drumjax.segregation.steady import _continued

    opts = dj.DEFAULT_OPTIONS.replace(continuation=(0.3, 0.6), **G16)
    direct = solve_steady(model, opts).concentration
    c, ok, steps = eqx.filter_jit(_continued)(model, opts)
    assert bool(ok) and int(steps) > 3
    np.testing.assert_allclose(np.asarray(c), np.asarray(direct), atol=1e-10)
    # With continuation on, the solve still converges and its gradient still holds.
    sol = solve_steady(model, opts)
    assert bool(sol.result == optx.RESULTS.successful)


def test_cross_colouring_reads_the_exact_band(model):
    """10 probes (instead of 25) read the Jacobian band of the kappa stencil exactly."""
    assert cross_colouring(2, 2) == (10, 3)
    opts = dj.DEFAULT_OPTIONS.replace(**G16)
    res = make_residual(opts)
    c = jnp.asarray(0.2 + 0.05 * np.random.default_rng(1).standard_normal(opts.shape))
    J = jax.jit(jax.jacfwd(lambda v: res(v, model)))(c).reshape(opts.shape + opts.shape)
    band = jax.jit(
        lambda c: probe_band(
            lambda v: jax.jvp(lambda w: res(w, model), (c,), (v,))[1], opts.shape, 2, 2, cross=True
        )
    )(c)
    nx, ny = opts.shape
    J, band = np.asarray(J), np.asarray(band)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    for di in range(-2, 3):
        for dj_ in range(-2, 3):
            ok = (ii + di >= 0) & (ii + di < nx) & (jj + dj_ >= 0) & (jj + dj_ < ny)
            ok[-1, -1] = False  # the last row is the mass constraint, read separately
            want = np.zeros((nx, ny))
            want[ok] = J[ii[ok], jj[ok], ii[ok] + di, jj[ok] + dj_]
            np.testing.assert_allclose(np.where(ok, band[di + 2, dj_ + 2], 0.0), want, atol=1e-18)


def test_options_round_trip_and_refine():
    o = dj.DEFAULT_OPTIONS.replace(scheme="kappa", boundary="dirichlet", nx=40)
    assert dj.SegregationOptions.from_dict(o.to_dict()) == o
    r = o.refined(2)
    assert (r.nx, r.n_active, r.n_passive) == (80, 2 * o.n_active, 2 * o.n_passive)
    with pytest.raises(ValueError, match="scheme must be one of"):
        dj.DEFAULT_OPTIONS.replace(scheme="quick")
    with pytest.raises(ValueError, match="unknown segregation option 'grid'"):
        dj.DEFAULT_OPTIONS.replace(grid=3)


def test_interface_value_is_exact_on_the_zero_flux_logistic(model):
    """The interface node of the profiles extrapolates along logit C = y/l, exactly."""
    from drumjax.segregation import interface_value, logistic_extrapolation

    ell, y0 = 1.8e-3, 0.01
    c = 1.0 / (1.0 + np.exp(-(0.004 - y0) / ell))
    out = float(logistic_extrapolation(c, 0.003, ell))
    assert out == pytest.approx(1.0 / (1.0 + np.exp(-(0.007 - y0) / ell)), rel=1e-13)
    sol = solve_steady(model, **GRID)
    ci = np.asarray(interface_value(sol, model))
    last = np.asarray(sol.concentration[:, GRID["n_active"] - 1])
    # Percolation piles fines against the interface: the edge value lies above the last cell's.
    assert np.all(ci >= last) and np.all(ci <= 1.0)


def _creeping(model, slip, frac=0.25):
    return eqx.tree_at(
        lambda m: m.flow.creep,
        model,
        dj.PassiveCreep(jnp.asarray(slip), jnp.asarray(frac)),
        is_leaf=lambda x: x is None,
    )


def _sheared_divergence(model, c):
    """Net inflow by percolation and diffusion alone: both closures scale with their
    prefactors and ℓ = D/v_p (so the grid) does not change when both double."""
    res = make_residual(constrained=False, **G16)
    twice = eqx.tree_at(
        lambda m: (m.percolation.prefactor, m.diffusion.prefactor),
        model,
        (2.0 * model.percolation.prefactor, 2.0 * model.diffusion.prefactor),
    )
    return np.asarray(res(c, twice) - res(c, model))


def test_a_creeping_bed_carries_percolation_and_diffusion_below_the_interface(model):
    """With a rigid passive region no fines cross δ but by advection; a creep shears the bed
    below δ, and the closures, which follow the local shear rate, act there too. Every flux
    is still a difference across a face: the cell balances sum to zero."""
    na = G16["n_active"]
    c = jnp.asarray(np.random.default_rng(0).uniform(0.05, 0.95, (16, 8)))
    rigid = _sheared_divergence(model, c)
    assert np.all(rigid[:, na:] == 0.0)
    creeping = _creeping(model, 0.3)
    crept = _sheared_divergence(creeping, c)
    assert np.abs(crept[:, na:]).max() > 1e-3 * np.abs(crept[:, :na]).max()
    net = make_residual(constrained=False, **G16)(c, creeping)
    assert abs(float(jnp.sum(net))) < 1e-15 * float(jnp.sum(jnp.abs(net)))


def test_a_vanishing_creep_gives_the_rigid_steady_state(model):
    rigid = solve_steady(model, **GRID)
    crept = solve_steady(_creeping(model, 1e-9), **GRID)
    assert abs(float(crept.mass_error)) < 1e-12
    np.testing.assert_allclose(
        np.asarray(crept.concentration), np.asarray(rigid.concentration), atol=1e-6
    )
    # A real creep moves fines below δ: the steady field changes.
    strong = solve_steady(_creeping(model, 0.4), **GRID).concentration
    assert np.abs(np.asarray(strong) - np.asarray(rigid.concentration)).max() > 0.01


def test_implicit_gradient_in_the_creep_matches_fd(model):
    def loss(p):
        slip, frac = p
        c = solve_steady(_creeping(model, slip, frac), **G16).concentration
        return jnp.sum(c**2 * model.geometry.bed_area)

    p = jnp.array([0.3, 0.25])
    # One compiled function for the gradient and the differences' values.
    vg = jax.jit(jax.value_and_grad(loss))
    g = np.asarray(vg(p)[1])
    for i in range(2):
        e = jnp.zeros(2).at[i].set(1e-5)
        fd = (float(vg(p + e)[0]) - float(vg(p - e)[0])) / 2e-5
        assert g[i] == pytest.approx(fd, rel=1e-5)
