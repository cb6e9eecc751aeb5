"""Calibration: recovery on synthetic profiles, optimisers, multi-start, priors,
profile likelihoods, several conditions, uncertainties and gradients through the objective."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_model

import drumjax as dj
from drumjax.errors import InputError
from drumjax.fitting import (
    Condition,
    Observations,
    Problem,
    build_parametrisation,
    fit,
    fit_multistart,
    observations_from_tables,
    profile_likelihood,
    start_points,
)
from drumjax.fitting.kinds import KINDS, SurfaceVelocity
from drumjax.pept.synthetic import synthetic_profiles

ROOT = Path(__file__).resolve().parents[1]
LAM = np.array([0.72, 0.78, 0.82, 0.80, 0.75])


def _base():
    base = paper_model()
    return base


def _truth_model(base, lam=LAM, u_m=0.2):
    flow = dj.make_flow(
        base.geometry,
        base.flow.omega,
        ((0.1, 0.3, 0.5, 0.7, 0.9), lam),
        dj.PaperSurfaceVelocity(u_m),
    )
    return eqx.tree_at(lambda m: m.flow, base, flow)


def _obs(model, seed, **kw):
    t = synthetic_profiles(model, seed=seed, **kw)
    return observations_from_tables(
        {k: t.get(k) for k in ("velocity", "surface", "delta", "concentration")}
    )


def _problem(obs, base=None, **kw):
    base = _base() if base is None else base
    start = _truth_model(base, np.full(5, 0.8), 0.15)
    par = build_parametrisation([("c", start)], **kw)
    return Problem(par, (Condition("c", start, obs),))


@pytest.fixture(scope="module")
def prob():
    """One flow-only problem shared by several tests, so its objective is compiled once."""
    return _problem(_obs(_truth_model(_base()), seed=0))


def test_recovers_lambda_knots_and_um_within_errors(prob):
    r = fit(prob)
    assert r.converged and not r.warnings
    assert 0.6 < r.reduced_chi2 < 1.5
    truth = dict(zip(r.names, [*LAM, 0.2], strict=True))
    for name, value in truth.items():
        assert abs(r.values[name] - value) < 3 * r.stderr[name], name
    assert np.allclose(np.diag(r.correlation), 1.0)
    assert r.evaluations == r.steps + 1 and r.fixed["fill"] == pytest.approx(0.26)


def test_covariance_comes_from_the_jacobian_at_the_optimum(prob):
    """LM's covariance reuses the solver's linearisation at its last accepted point: it must
    equal (JᵀJ)⁻¹ χ²_red with J the forward-mode Jacobian at the returned θ."""
    r = fit(prob)
    J = np.asarray(prob.jacobian(jnp.asarray(r.theta)))
    ref = np.linalg.pinv(J.T @ J) * r.chi2 / r.dof
    np.testing.assert_allclose(r.covariance_theta, ref, rtol=1e-8)
    # The reported residuals are LM's own at that point, too.
    np.testing.assert_allclose(r.residuals, prob.residuals(jnp.asarray(r.theta)), atol=1e-12)


def test_objective_gradient_matches_central_differences(prob):
    th = prob.par.theta0() + 0.05

    def loss(t):
        return 0.5 * jnp.sum(prob.residuals(t) ** 2)

    g = jax.grad(loss)(th)
    h = 1e-6
    fd = np.array(
        [(loss(th.at[i].add(h)) - loss(th.at[i].add(-h))) / (2 * h) for i in range(th.size)]
    )
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("method", [pytest.param("lbfgs", marks=pytest.mark.slow), "adam"])
def test_optax_optimisers_reach_the_lm_optimum(prob, method):
    lm = fit(prob)
    kw = dict(max_steps=400) if method == "lbfgs" else dict(max_steps=3000, learning_rate=0.02)
    r = fit(prob, optimizer=method, **kw)
    # Adam is a first-order method: close to the optimum, not onto it.
    tol = 1e-6 if method == "lbfgs" else 1e-2
    assert r.chi2 == pytest.approx(lm.chi2, rel=tol)
    assert r.optimizer == method


def test_iteration_limit_is_reported(prob):
    r = fit(prob, max_steps=2)
    assert not r.converged and "iteration limit" in r.stop_reason


def test_multistart_uses_the_documented_starts_and_keeps_the_best(prob, capsys):
    starts = start_points(prob.par, 3)
    assert len(starts) == 3 and not np.allclose(starts[0], starts[1])
    r = fit_multistart(prob, starts=3, progress=True)
    assert len(r.starts) == 3
    assert r.chi2 == pytest.approx(min(s["chi2"] for s in r.starts))
    # One compiled solve serves every start; each start's steps follow its own header.
    err = capsys.readouterr().err
    heads = [err.index(f"[start {k}]") for k in range(3)]
    assert heads == sorted(heads)
    for a, b in zip(heads, [*heads[1:], len(err)], strict=True):
        assert "    step " in err[a:b]
    assert "rejected so far" in err
    with pytest.raises(ValueError, match="between 1 and 5"):
        start_points(prob.par, 6)


def test_prior_pulls_a_parameter_and_shrinks_its_error(prob):
    obs = prob.conditions[0].obs
    free = fit(prob)
    prior = fit(_problem(obs, priors={"u_m_m_s": (0.25, 0.001)}))
    assert prior.values["u_m_m_s"] > free.values["u_m_m_s"] + 0.01
    assert prior.stderr["u_m_m_s"] < free.stderr["u_m_m_s"]
    assert prior.chi2_total > prior.chi2


def test_profile_likelihood_agrees_with_the_standard_error(prob):
    r = fit(prob)
    p = profile_likelihood(prob, r, "u_m_m_s", n=7, span=2.0)
    k = int(np.argmin(p["chi2"]))
    assert k == 3 and p["chi2"][k] == pytest.approx(r.chi2, rel=1e-6)
    lo, hi = p["interval_1sigma"]
    # For a nearly linear model the 1σ profile interval is the ±1σ Gauss-Newton interval.
    assert (hi - lo) / 2 == pytest.approx(r.stderr["u_m_m_s"], rel=0.1)


def test_near_singular_direction_is_named():
    # Surface velocities alone cannot see Λ: every Λ knot is unidentifiable.
    m = _truth_model(_base())
    t = synthetic_profiles(m, seed=0)
    obs = observations_from_tables(surface=t["surface"])
    r = fit(_problem(obs))
    assert r.warnings and "Lambda" in r.warnings[0]


def test_two_conditions_share_lambda_and_keep_their_own_um():
    base = _base()
    fast = eqx.tree_at(lambda m: m.flow.omega, base, base.flow.omega * 1.5)
    obs = [_obs(_truth_model(base, u_m=0.2), seed=7), _obs(_truth_model(fast, u_m=0.3), seed=8)]
    starts = [_truth_model(b, np.full(5, 0.8), 0.15) for b in (base, fast)]
    par = build_parametrisation([("slow", starts[0]), ("fast", starts[1])])
    assert par.names() == [
        *(f"Lambda[{k:g}]" for k in (0.1, 0.3, 0.5, 0.7, 0.9)),
        "u_m_m_s@slow",
        "u_m_m_s@fast",
    ]
    prob = Problem(
        par, (Condition("slow", starts[0], obs[0]), Condition("fast", starts[1], obs[1]))
    )
    r = fit(prob)
    assert r.converged
    assert abs(r.values["u_m_m_s@slow"] - 0.2) < 3 * r.stderr["u_m_m_s@slow"]
    assert abs(r.values["u_m_m_s@fast"] - 0.3) < 3 * r.stderr["u_m_m_s@fast"]
    assert prob.labels()[-1][0] == "fast"


def test_free_surface_velocity_knots_are_positive_and_fit():
    obs = _obs(_truth_model(_base()), seed=9)
    r = fit(_problem(obs, surface="knots"))
    assert r.converged
    assert all(r.values[f"u_s_m_s[{k:g}]"] > 0 for k in (0.1, 0.3, 0.5, 0.7, 0.9))
    # The paper's shape times 0.2 m/s at x/2L = 0.5.
    assert abs(r.values["u_s_m_s[0.5]"] - 0.2) < 3 * r.stderr["u_s_m_s[0.5]"]


def test_repose_offset_and_fill_can_be_freed():
    obs = _obs(_truth_model(_base()), seed=10)
    r = fit(_problem(obs, free=("Lambda", "u_s", "repose_offset", "fill")))
    assert r.converged
    assert abs(r.values["repose_offset_deg"]) < 3 * r.stderr["repose_offset_deg"]
    assert abs(r.values["fill"] - 0.26) < 3 * r.stderr["fill"]


def test_bad_parameter_names_and_all_fixed():
    obs = _obs(_truth_model(_base()), seed=0)
    with pytest.raises(ValueError, match="unknown parameter 'lambda'"):
        _problem(obs, free=("lambda",))
    with pytest.raises(ValueError, match="all parameters are fixed"):
        _problem(obs, free=("Lambda", "u_s"), fixed=("Lambda", "u_s"))
    with pytest.raises(ValueError, match="prior on unknown"):
        _problem(obs, priors={"k": (1.0, 0.1)})


def test_too_few_observations_is_an_error():
    obs = Observations(SurfaceVelocity([0.1, 0.2], [0.1, 0.1], [0.01] * 2))
    with pytest.raises(ValueError, match="cannot pin down 6 parameters"):
        fit(_problem(obs))


def test_default_errors_from_tables():
    vel = {
        "species": ["all", "all", "small"],
        "x_m": [0.1, 0.1, 0.1],
        "y_m": [0.0, 0.01, 0.0],
        "u_m_s": [0.2, -0.1, 0.3],
        "u_err_m_s": [np.nan, 0.004, 0.01],
    }
    obs = observations_from_tables(velocity=vel)
    np.testing.assert_allclose(obs.get("velocity").sigma, [0.01, 0.004])  # 5 % default, then given
    conc = {
        "x_over_2L": [0.5, 0.5],
        "y_over_Hw": [0.1, 0.2],
        "concentration": [0.2, 0.5],
        "visits_small": [10, 40],
        "visits_large": [40, 60],
    }
    obs = observations_from_tables(concentration=conc)
    # Two populations: C(1 - C) sqrt(1/n_s + 1/n_L), floored at 0.01.
    np.testing.assert_allclose(
        obs.get("concentration").sigma,
        [0.16 * np.sqrt(1 / 10 + 1 / 40), 0.25 * np.sqrt(1 / 40 + 1 / 60)],
    )
    depths = {"x_m": [0.02, 0.05], "delta_m": [0.015, 0.02], "delta_err_m": [3e-4, 4e-4]}
    np.testing.assert_allclose(
        observations_from_tables(delta=depths).get("delta").sigma, [3e-4, 4e-4]
    )
    # The threshold systematic adds in quadrature; a missing one adds nothing.
    depths["delta_sys_m"] = [4e-4, np.nan]
    np.testing.assert_allclose(
        observations_from_tables(delta=depths).get("delta").sigma, [5e-4, 4e-4]
    )


@pytest.mark.slow
def test_concentration_fit_recovers_percolation_prefactor():
    base = _base()
    truth = eqx.tree_at(lambda m: m.percolation.prefactor, _truth_model(base), jnp.asarray(0.7))
    grid = dj.DEFAULT_OPTIONS.replace(nx=16, n_active=4, n_passive=4)
    obs = _obs(truth, seed=11, concentration_options=grid, concentration_noise=0.01)
    start = _truth_model(base)
    par = build_parametrisation([("c", start)], free=("percolation_prefactor",))
    prob = Problem(par, (Condition("c", start, obs, grid),))
    r = fit(prob)
    assert r.converged
    assert abs(r.values["percolation_prefactor"] - 0.7) < 3 * r.stderr["percolation_prefactor"]
    assert r.stderr["percolation_prefactor"] < 0.2
    # The refined-grid check takes the fit grid's values from the residuals: they must be
    # those of a fresh solve there, and the 2x refined grid must move them.
    from drumjax.fitting.diagnostics import discretisation_check
    from drumjax.segregation import column_profiles, solve_steady

    chk = discretisation_check(prob, r)["conditions"]["c"]
    m = prob.models(jnp.asarray(r.theta))["c"]
    rows = obs.get("concentration")
    sv, eta, cd, sig = rows.s, rows.eta, rows.value, rows.sigma
    su, eu = np.unique(sv), np.unique(eta)
    prof = np.asarray(column_profiles(solve_steady(m, grid), m, jnp.asarray(su), jnp.asarray(eu)))
    fresh = prof[np.searchsorted(su, sv), np.searchsorted(eu, eta)]
    mine = np.array([lab == ("c", "concentration") for lab in prob.labels()])
    np.testing.assert_allclose(cd + r.residuals[: mine.size][mine] * sig, fresh, atol=1e-9)
    assert chk["refined"] == grid.refined(2).label and chk["max_change"] > 1e-4


@pytest.mark.slow
def test_recovery_within_2_sigma_in_90_percent_of_20_trials():
    hits = total = 0
    m = _truth_model(_base())
    for seed in range(20):
        r = fit(_problem(_obs(m, seed=100 + seed)))
        assert r.converged
        for name, value in zip(r.names, [*LAM, 0.2], strict=True):
            hits += abs(r.values[name] - value) < 2 * r.stderr[name]
            total += 1
    # Counted per parameter (all six at once would be 0.95⁶ = 74 % for a Gaussian estimator).
    assert hits / total >= 0.9


@pytest.mark.slow
def test_quick_recovery_within_2_sigma_over_3_trials():
    hits = total = 0
    m = _truth_model(_base())
    for seed in range(3):
        r = fit(_problem(_obs(m, seed=200 + seed)))
        for name, value in zip(r.names, [*LAM, 0.2], strict=True):
            hits += abs(r.values[name] - value) < 2 * r.stderr[name]
            total += 1
    assert hits / total >= 0.75


@pytest.mark.slow
def test_recovery_from_a_richer_flow_on_a_finer_grid_and_its_bias():
    """Data made on the 2× refined grid, fitted on the default one, with the discrepancy error
    model; k_D is held at its true value, since only k_p/k_D is identified (with both free, LM
    crawls along the ridge). From a rigid bed the flow parameters are recovered within 2σ, and
    the flow discrepancies go to their bound τ = 0; k_p carries the default grid's
    discretisation bias, which the refined-grid check measures: its first-order refined
    estimate is within 1.5σ of the truth. From a creeping bed (ε = 0.2, λ = 0.25), which the
    rigid fit cannot represent, u_m is still recovered and Λ is biased low, by the amounts
    docs/fitting.md reports; k_p is not biased by the creep, since the fines percolate
    through the creep's shear in the truth as in the data."""
    from drumjax.fitting.diagnostics import discretisation_check

    base = _base()
    truth = eqx.tree_at(
        lambda m: (m.diffusion.prefactor, m.percolation.prefactor),
        _truth_model(base),
        (jnp.asarray(1.5), jnp.asarray(0.7)),
    )
    creeping = eqx.tree_at(
        lambda m: m.flow.creep,
        truth,
        dj.PassiveCreep(jnp.asarray(0.2), jnp.asarray(0.25)),
        is_leaf=lambda x: x is None,
    )
    start = eqx.tree_at(
        lambda m: m.diffusion.prefactor,
        _truth_model(base, np.full(5, 0.8), 0.15),
        jnp.asarray(1.5),
    )
    par = build_parametrisation([("c", start)], free=("Lambda", "u_s", "percolation_prefactor"))
    fine = dj.DEFAULT_OPTIONS.refined(2)
    values = dict(zip(par.names(), [*LAM, 0.2, 0.7], strict=True))
    z, est, shift = {}, {}, {}
    for name, tm in (("rigid", truth), ("creeping", creeping)):
        obs = _obs(tm, seed=21, concentration_options=fine, concentration_noise=0.02)
        prob = Problem(par, (Condition("c", start, obs),))
        r = fit(prob, error_model="discrepancy")
        assert r.converged, (name, r.stop_reason)
        shift[name] = discretisation_check(prob, r)["parameters"]
        print(name, r.steps, r.tau, r.tau_at_bound)
        for n in r.names:
            print(f"  {n} {r.values[n]:.4f} ± {r.stderr[n]:.4f}", shift[name][n])
        z[name] = {n: (r.values[n] - v) / r.stderr[n] for n, v in values.items()}
        est[name] = r
    r, zr = est["rigid"], z["rigid"]
    assert {"velocity", "surface", "delta"} <= set(r.tau_at_bound)
    assert all(abs(zr[n]) < 2.0 for n in r.names[:6]), zr
    se = r.stderr["percolation_prefactor"]
    refined = shift["rigid"]["percolation_prefactor"]
    assert zr["percolation_prefactor"] > 1.0 and refined["shift_over_stderr"] < -1.0
    assert abs(refined["refined_estimate"] - 0.7) < 1.5 * se
    assert any("percolation_prefactor: a fit on the 2x refined" in w for w in r.warnings)
    r, zc = est["creeping"], z["creeping"]
    assert abs(zc["u_m_m_s"]) < 2.0
    lam = np.array([r.values[n] for n in r.names[:5]])
    assert np.all(LAM - lam > 0.01) and np.all(LAM - lam < 0.1) and np.mean(LAM - lam) > 0.03
    kp_refined = shift["creeping"]["percolation_prefactor"]["refined_estimate"]
    assert abs(kp_refined - 0.7) < 1.5 * r.stderr["percolation_prefactor"]


def test_concentration_residual_jacobian_matches_central_differences():
    # The quick default-run check of fitting through the steady solve (the full concentration
    # fit is a slow test): d residual / d θ of k_D and k_p by forward-mode implicit JVPs.
    base = _base()
    truth = _truth_model(base)
    obs = _obs(truth, seed=12, concentration_options=dict(nx=12, n_active=3, n_passive=3))
    obs = Observations(obs.get("concentration"))
    par = build_parametrisation(
        [("c", truth)], free=("diffusion_prefactor", "percolation_prefactor")
    )
    opts = dj.DEFAULT_OPTIONS.replace(nx=12, n_active=3, n_passive=3)
    prob = Problem(par, (Condition("c", truth, obs, opts),))
    th = prob.par.theta0() + jnp.asarray([0.2, -0.1])
    fx = prob.par.fixed_values()
    J = np.asarray(prob.jacobian(th, fx))
    h = 1e-6
    f = jax.jit(lambda t, fx: prob.residuals(t, fx))
    fd = np.stack(
        [
            (np.asarray(f(th.at[i].add(h), fx)) - np.asarray(f(th.at[i].add(-h), fx))) / (2 * h)
            for i in range(2)
        ],
        axis=1,
    )
    assert np.abs(J).max() > 0.1
    np.testing.assert_allclose(J, fd, atol=1e-6 * np.abs(fd).max())


def test_a_second_data_set_of_the_same_structure_does_not_recompile(prob):
    """The data are traced arguments: refitting other observations (and other start values
    and fixed values) of the same shapes reuses the compiled solve and Jacobian."""
    from drumjax.fitting.objective import TRACES

    fit(prob)
    prob.jacobian(prob.par.theta0())
    before = dict(TRACES)
    other = _problem(_obs(_truth_model(_base(), u_m=0.22), seed=31))
    assert other is not prob and other.n_data == prob.n_data
    r = fit(other)
    other.jacobian(other.par.theta0())
    assert r.converged and abs(r.values["u_m_m_s"] - 0.22) < 3 * r.stderr["u_m_m_s"]
    assert dict(TRACES) == before
    # A different structure (one more free group) does compile anew.
    fit(_problem(other.conditions[0].obs, free=("Lambda", "u_s", "fill")))
    assert TRACES["lm"] == before["lm"] + 1


def test_progress_lines_do_not_change_the_compiled_step(prob, capsys):
    """Levenberg-Marquardt prints its progress between compiled steps: a fit with progress on
    reuses the step compiled without it, gives the same answer, and the Jacobian it returns
    is the problem's own forward-mode Jacobian at the optimum."""
    from drumjax.fitting.objective import TRACES

    quiet = fit(prob)
    before = TRACES["lm"]
    loud = fit(prob, progress=True)
    assert TRACES["lm"] == before
    err = capsys.readouterr().err
    assert "step    0" in err and "chi2" in err
    # It says the step it reuses is compiled, not that a compile of minutes is coming.
    assert "compiled already in this process" in err and "compiles its" not in err
    np.testing.assert_allclose(loud.theta, quiet.theta, rtol=0, atol=1e-12)
    J = np.asarray(prob.jacobian(quiet.theta))
    np.testing.assert_allclose(quiet.jacobian[: J.shape[0]], J, rtol=1e-9, atol=1e-12)


def test_ml_discrepancy_of_known_residuals():
    from drumjax.fitting import ml_discrepancy

    rng = np.random.default_rng(4)
    sigma = rng.uniform(0.5, 1.5, 20000)
    e = rng.normal(0.0, np.sqrt(sigma**2 + 0.8**2))
    assert ml_discrepancy(e, sigma) == pytest.approx(0.8, rel=0.03)
    # Residuals no larger than their errors: no discrepancy.
    assert ml_discrepancy(rng.normal(0.0, 0.5 * sigma), sigma) == 0.0
    assert ml_discrepancy([], []) == 0.0


def test_discrepancy_fit_recovers_an_added_discrepancy():
    """Velocity data with an extra N(0, τ²) scatter that their errors do not report: the
    discrepancy fit finds τ, the other kinds stay near zero, and the standard errors grow to
    cover the truth where the χ² mode's did not need to."""
    m = _truth_model(_base())
    t = synthetic_profiles(m, seed=5)
    rng = np.random.default_rng(6)
    tau_true = 0.01
    vel = dict(t["velocity"])
    vel["u_m_s"] = np.asarray(vel["u_m_s"]) + rng.normal(0.0, tau_true, len(vel["u_m_s"]))
    obs = observations_from_tables(velocity=vel, surface=t["surface"], delta=t["delta"])
    prob = _problem(obs)
    plain = fit(prob)
    r = fit(prob, error_model="discrepancy")
    assert r.converged and r.error_model == "discrepancy"
    assert r.tau["velocity"] == pytest.approx(tau_true, rel=0.25)
    med = np.median(obs.get("surface").sigma)
    assert r.tau["surface"] < med
    assert any("cannot follow the velocity data" in w for w in r.warnings)
    # The velocity kind no longer dominates: its χ²/n is near one.
    kinds = np.array([k for _, k in prob.labels()])
    vel_rows = kinds == "velocity"
    assert np.mean(r.residuals[: vel_rows.size][vel_rows] ** 2) == pytest.approx(1.0, abs=0.15)
    assert np.mean(plain.residuals[: vel_rows.size][vel_rows] ** 2) > 2.0
    truth = dict(zip(r.names, [*LAM, 0.2], strict=True))
    hits = sum(abs(r.values[n] - v) < 2 * r.stderr[n] for n, v in truth.items())
    assert hits >= 5
    # Multi-start and reports compare −2 ln L, which includes the discrepancy's log term.
    assert r.neg2_log_likelihood > r.chi2_total
    # The joint fit's τ is the one-dimensional ML discrepancy of its own residuals (to 1 %, far
    # inside its statistical error: LM stops where −2 ln L is flat to rtol), and its
    # standard error is about τ/√(2 n) for n rows of that kind.
    from drumjax.fitting import ml_discrepancy

    e = r.residuals[: vel_rows.size][vel_rows] * r.sigma_total[vel_rows]
    assert ml_discrepancy(e, obs.get("velocity").sigma) == pytest.approx(
        r.tau["velocity"], rel=0.01
    )
    n = int(vel_rows.sum())
    assert 0.5 < r.tau_stderr["velocity"] / (r.tau["velocity"] / np.sqrt(2 * n)) < 2.0


def test_a_discrepancy_at_its_bound_converges_to_zero():
    """Errors that overstate the scatter twofold: the likelihood's optimum is τ = 0 for every
    kind. The joint fit converges there (τ_k = s_k |sinh t_k| has a finite optimum at t = 0,
    where ln τ would walk off to −∞ until the step limit) and equals the plain fit with τ = 0."""
    m = _truth_model(_base())
    t = synthetic_profiles(m, seed=8)
    tables = {}
    for part, col in (
        ("velocity", "u_err_m_s"),
        ("surface", "us_err_m_s"),
        ("delta", "delta_err_m"),
    ):
        d = dict(t[part])
        d[col] = 2.0 * np.asarray(d[col])
        tables[part] = d
    obs = observations_from_tables(tables)
    prob = _problem(obs)
    r = fit(prob, error_model="discrepancy", max_steps=100)
    assert r.converged
    sig, kinds = prob.sigmas(), prob.row_kinds()
    for k in ("velocity", "surface", "delta"):
        assert r.tau[k] < 1e-3 * np.median(sig[kinds == k])
    # A plain fit with τ = 0 started there stays there: it is the likelihood's optimum. (This
    # χ² has two local minima, 25.81 and 26.85: which one a path from the default start ends
    # in depends on the error model and its parametrisation.)
    ref = fit(prob, theta0=r.theta, tau=np.zeros(len(KINDS)))
    # τ given by kind is the same; a vector of the wrong length is refused, naming the kinds.
    same = fit(prob, theta0=r.theta, tau={"velocity": 0.0})
    np.testing.assert_allclose(same.theta, ref.theta, rtol=0, atol=1e-12)
    with pytest.raises(InputError, match="give one per kind"):
        fit(prob, theta0=r.theta, tau=np.zeros(len(KINDS) - 1))
    with pytest.raises(InputError, match="no kind 'speed'"):
        fit(prob, theta0=r.theta, tau={"speed": 0.0})
    for n in r.names:
        assert abs(r.values[n] - ref.values[n]) < 0.01 * r.stderr[n]
    assert r.neg2_log_likelihood == pytest.approx(ref.chi2, rel=1e-6)


def test_a_discrepancy_heading_to_its_bound_is_held_early_at_the_same_optimum(monkeypatch):
    """Where a kind's one-dimensional ML τ at the current θ is already at the bound, the first
    run ends there and the kind is held (where without the watch LM crawls t_k to zero by a
    constant factor a step): the same optimum, in fewer steps."""
    from drumjax.fitting import error_models, optimisers

    m = _truth_model(_base())
    t = synthetic_profiles(m, seed=8)
    tables = dict(t)
    d = dict(t["velocity"])
    d["u_err_m_s"] = 2.0 * np.asarray(d["u_err_m_s"])
    tables["velocity"] = d
    prob = _problem(observations_from_tables(tables))
    early = fit(prob, error_model="discrepancy", max_steps=200)
    monkeypatch.setattr(error_models.Discrepancy, "watch", lambda self, ctx: None)
    crawl = fit(prob, error_model="discrepancy", max_steps=200)
    assert early.converged and crawl.converged
    assert "velocity" in early.tau_at_bound and early.tau_at_bound == crawl.tau_at_bound
    assert early.steps < crawl.steps
    # Both reruns end by the stall test on this χ²'s kinks, which promises 0.1 of an error.
    for n in early.names:
        assert abs(early.values[n] - crawl.values[n]) < 0.01 * crawl.stderr[n]
    assert early.neg2_log_likelihood == pytest.approx(
        crawl.neg2_log_likelihood, abs=optimisers.STALL_FALL
    )


def test_parametrisation_round_trips_and_applies_like_the_fit(prob):
    from drumjax.fitting import Parametrisation, apply_params

    par = prob.par
    back = Parametrisation.from_dict(par.to_dict())
    assert back == par
    assert [p.value for p in back.params] == [p.value for p in par.params]
    r = fit(prob)
    rec = {
        "_path": "params.json",
        "parametrisation": par.to_dict(),
        "values": r.values,
        "fixed": r.fixed,
    }
    base = prob.conditions[0].base
    m, applied = apply_params(base, rec)
    fitted = prob.models(jnp.asarray(r.theta))["c"]
    x = jnp.linspace(0.0, 2 * float(base.geometry.half_chord), 9)
    np.testing.assert_allclose(m.flow.delta(x), fitted.flow.delta(x), rtol=1e-12)
    assert "fill" in applied and "u_m_m_s" in applied
    with pytest.raises(ValueError, match="no such condition"):
        par.apply(par.values(jnp.asarray(r.theta)), base, "other")


def _jacobian_column_matches_differences(prob, f, th, args, name, h=1e-6):
    """The problem's Jacobian column of ``name`` against central differences of ``f``."""
    J = np.asarray(prob.jacobian(th))
    k = prob.par.names().index(name)
    fd = (np.asarray(f(th.at[k].add(h), args)) - np.asarray(f(th.at[k].add(-h), args))) / (2 * h)
    assert np.abs(fd).max() > 0.01
    np.testing.assert_allclose(J[:, k], fd, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow
def test_conditions_of_one_structure_share_one_batched_solve():
    """Two conditions with concentration data, in tables of different sizes, share one steady
    solve mapped over the stacked models: their residuals and Jacobian equal those of each
    condition on its own."""
    from drumjax.fitting import condition_residuals

    base = _base()
    fast = eqx.tree_at(lambda m: m.flow.omega, base, base.flow.omega * 1.5)
    opts = dj.DEFAULT_OPTIONS.replace(nx=12, n_active=3, n_passive=3)
    ms = [_truth_model(base), _truth_model(fast, u_m=0.3)]
    tables = [
        synthetic_profiles(m, seed=40 + k, concentration_options=opts)["concentration"]
        for k, m in enumerate(ms)
    ]
    tables[1] = {k: np.asarray(v)[::2] for k, v in tables[1].items()}
    obs = [observations_from_tables(concentration=t) for t in tables]
    assert obs[0].count() != obs[1].count()
    par = build_parametrisation(
        [("slow", ms[0]), ("fast", ms[1])],
        free=("diffusion_prefactor", "percolation_prefactor", "u_s"),
    )
    prob = Problem(
        par, (Condition("slow", ms[0], obs[0], opts), Condition("fast", ms[1], obs[1], opts))
    )
    from drumjax.fitting import FitArgs, residuals

    th = par.theta0() + 0.05
    args = FitArgs.of(prob)
    f = eqx.filter_jit(residuals)
    r = np.asarray(f(th, args))
    models = prob.models(th)
    alone = np.concatenate(
        [
            np.asarray(condition_residuals(models[c.name], c.obs, options=opts))
            for c in prob.conditions
        ]
    )
    np.testing.assert_allclose(r, alone, rtol=1e-10, atol=1e-12)
    _jacobian_column_matches_differences(prob, f, th, args, "percolation_prefactor")


def _binned(table, half_width=2e-3):
    """A synthetic velocity or surface table with bin edges around each row."""
    t = {k: np.asarray(v) for k, v in table.items()}
    y = t.get("y_m", np.zeros_like(t["x_m"]))
    t["x_lo_m"], t["x_hi_m"] = t["x_m"] - half_width, t["x_m"] + half_width
    t["y_lo_m"], t["y_hi_m"] = np.maximum(y - half_width, 0.0), y + half_width
    return t


def test_conditions_of_one_layout_are_observed_as_one_batch():
    """Conditions whose models and observation layouts match are observed through one vmap
    over padded tables of different lengths: their residuals and Jacobian equal those of each
    condition on its own, for bin-averaged velocities and surface velocities and for δ, and
    the unturned frame (a pinned repose offset) takes the bin averages' shared-column path."""
    from drumjax.fitting import FitArgs, condition_residuals, residuals
    from drumjax.fitting.objective import _batch_key

    base = _base()
    fast = eqx.tree_at(lambda m: m.flow.omega, base, base.flow.omega * 1.5)
    ms = [_truth_model(base), _truth_model(fast, u_m=0.3)]
    obs = []
    for k, m in enumerate(ms):
        t = synthetic_profiles(m, seed=60 + k)
        step = 1 + k  # the second condition's tables are shorter
        tables = {
            "velocity": {c: np.asarray(v)[::step] for c, v in _binned(t["velocity"]).items()},
            "surface": _binned(t["surface"]),
            "delta": {c: np.asarray(v)[: 5 - k] for c, v in t["delta"].items()},
        }
        # Each with its analysis' location noise (a scalar leaf), which the bin averages read.
        o = observations_from_tables(tables)
        noise = jnp.asarray((2e-4, 8e-4)[k])
        obs.append(eqx.tree_at(lambda o: o.location_noise, o, noise, is_leaf=lambda v: v is None))
    assert obs[0].get("velocity").bins is not None
    assert obs[0].count() != obs[1].count()
    par = build_parametrisation([("slow", ms[0]), ("fast", ms[1])])
    assert isinstance(par.repose_offset(par.values(par.theta0()), "slow"), float)
    prob = Problem(par, (Condition("slow", ms[0], obs[0]), Condition("fast", ms[1], obs[1])))
    th = par.theta0() + 0.05
    args = FitArgs.of(prob)
    f = eqx.filter_jit(residuals)
    r = np.asarray(f(th, args))
    models = prob.models(th)
    keys = [_batch_key(models[c.name], c) for c in prob.conditions]
    assert keys[0] is not None and keys[0] == keys[1]
    alone = [np.asarray(condition_residuals(models[c.name], c.obs)) for c in prob.conditions]
    # The noise enters: without it the first condition's velocity rows move.
    quiet = eqx.tree_at(lambda o: o.location_noise, obs[0], None)
    assert np.abs(np.asarray(condition_residuals(models["slow"], quiet)) - alone[0]).max() > 1e-6
    np.testing.assert_allclose(r, np.concatenate(alone), rtol=1e-10, atol=1e-12)
    # The turned frame's pointwise path gives the same values at a zero offset.
    turned = condition_residuals(models["fast"], obs[1], offset=jnp.asarray(0.0))
    np.testing.assert_allclose(turned, alone[1], rtol=1e-10, atol=1e-12)
    _jacobian_column_matches_differences(prob, f, th, args, "u_m_m_s@fast")


def test_a_repose_offset_not_fitted_is_pinned_and_round_trips():
    """A repose offset that is not free is pinned (structure, held as the constant 0): its
    value is compared, a pinned parameter cannot be free, and params.json keeps the pin."""
    from dataclasses import replace

    from drumjax.fitting.parameters import Param, Parametrisation

    par = build_parametrisation([("c", _truth_model(_base()))])
    p = par.params[par.index("repose_offset_deg")]
    assert p.pinned and not p.free and p.pinned_value == 0.0
    assert replace(p, value=0.5) != p
    freed = build_parametrisation([("c", _truth_model(_base()))], free=("Lambda", "repose_offset"))
    q = freed.params[freed.index("repose_offset_deg")]
    assert q.free and not q.pinned
    assert not isinstance(freed.repose_offset(freed.values(freed.theta0()), "c"), float)
    assert Param.from_dict(p.to_dict()) == p
    # A params.json written before the pin: a fixed repose offset is read as pinned.
    legacy = {k: v for k, v in p.to_dict().items() if k != "pinned"}
    assert Param.from_dict(legacy) == p
    with pytest.raises(ValueError, match="pinned"):
        replace(p, free=True)
    assert Parametrisation.from_dict(par.to_dict()) == par


def test_a_params_json_with_a_free_pinned_parameter_is_refused(tmp_path):
    """A params.json whose pinned repose offset is marked free is bad input: read_params
    names the file and the parameter."""
    import json

    from drumjax.fitting import read_params

    rec = json.loads((ROOT / "fits" / "dem_main" / "params.json").read_text())
    for q in rec["parametrisation"]["params"]:
        if q["group"] == "repose_offset":
            q["free"], q["pinned"] = True, True
    bad = tmp_path / "params.json"
    bad.write_text(json.dumps(rec))
    with pytest.raises(InputError, match=r"params\.json: parametrisation: parameter repose_offset"):
        read_params(bad)


def test_a_creeping_bed_is_recovered_and_a_rigid_fit_cannot_follow_it():
    base = _base()
    truth = _truth_model(base)
    truth = eqx.tree_at(
        lambda m: m.flow.creep,
        truth,
        dj.PassiveCreep(jnp.asarray(0.3), jnp.asarray(0.25)),
        is_leaf=lambda x: x is None,
    )
    obs = _obs(truth, seed=3)
    r = fit(_problem(obs, free=("Lambda", "u_s", "creep"), creep_decay="passive_depth"))
    assert r.converged
    assert 0.6 < r.reduced_chi2 < 1.5
    for name, value in (("creep_slip", 0.3), ("creep_depth_fraction", 0.25)):
        assert abs(r.values[name] - value) < 3 * r.stderr[name], name
        # Identified, not merely bounded: each to better than 40 % from these profiles.
        assert r.stderr[name] < 0.4 * value, name
    # The rigid bed absorbs part of the lag into Λ, but not all: the likelihood ratio of the
    # two extra parameters is far beyond chance (Δχ² > 25 has p < 4e-6 for 2 degrees of freedom).
    rigid = fit(_problem(obs))
    assert rigid.converged
    assert rigid.neg2_log_likelihood - r.neg2_log_likelihood > 25.0


def test_a_creep_decaying_over_bead_diameters_is_recovered():
    """The default creep decays over n mean bead diameters: a truth with ℓ = 3.3 d gives n back,
    and the model that carries it has that length in metres."""
    base = _base()
    mat = base.material
    d = float(mat.fines_fraction * mat.d_small + (1 - mat.fines_fraction) * mat.d_large)
    truth = eqx.tree_at(
        lambda m: m.flow.creep,
        _truth_model(base),
        dj.PassiveCreep(0.3, decay_length=3.3 * d),
        is_leaf=lambda x: x is None,
    )
    prob = _problem(_obs(truth, seed=3), free=("Lambda", "u_s", "creep"))
    assert "creep_decay_diameters" in prob.par.names()
    r = fit(prob)
    assert r.converged and 0.6 < r.reduced_chi2 < 1.5
    for name, value in (("creep_slip", 0.3), ("creep_decay_diameters", 3.3)):
        assert abs(r.values[name] - value) < 3 * r.stderr[name], name
        assert r.stderr[name] < 0.4 * value, name
    m, _ = prob.par.apply({**r.fixed, **r.values}, base, prob.par.conditions[0])
    assert float(m.flow.creep.decay_length) == pytest.approx(r.values["creep_decay_diameters"] * d)


def test_per_condition_creep_names_apply_and_round_trip():
    from drumjax.fitting import Parametrisation

    base = _base()
    mat = base.material
    d = float(mat.fines_fraction * mat.d_small + (1 - mat.fines_fraction) * mat.d_large)
    par = build_parametrisation(
        [("a", base), ("b", base)], free=("Lambda", "u_s", "creep"), share_creep=False
    )
    names = par.names()
    assert {
        "creep_slip@a",
        "creep_decay_diameters@a",
        "creep_slip@b",
        "creep_decay_diameters@b",
    } <= set(names)
    assert Parametrisation.from_dict(par.to_dict()) == par
    vals = par.values(par.theta0())
    vals["creep_slip@b"] = jnp.asarray(0.4)
    m, applied = par.apply(vals, base, "b")
    assert float(m.flow.creep.slip) == pytest.approx(0.4) and "creep_slip@b" in applied
    # Started where λ = 0.2 at mid-chord.
    flow = m.flow
    L = flow.geometry.half_chord
    span = float(flow.geometry.bed_depth(L) - _base().flow.delta(L))
    assert float(vals["creep_decay_diameters@b"]) == pytest.approx(0.2 * span / d, rel=1e-9)
    assert float(m.flow.creep.decay_length) == pytest.approx(0.2 * span, rel=1e-9)
    # A params.json written before the choice has a creep over a fraction of the depth.
    old = par.to_dict()
    del old["creep_decay"]
    assert Parametrisation.from_dict(old).creep_decay.name == "passive_depth"
    frac = build_parametrisation(
        [("a", base)], free=("Lambda", "u_s", "creep"), creep_decay="passive_depth"
    )
    assert "creep_depth_fraction" in frac.names()
    assert float(frac.apply(frac.values(frac.theta0()), base)[0].flow.creep.depth_fraction) == 0.2
    with pytest.raises(InputError, match="creep_decay must be one of diameters, passive_depth"):
        build_parametrisation([("a", base)], creep_decay="metres")
    # Without a condition a per-condition creep cannot be applied: the base's (none) stays.
    assert par.apply(vals, base)[0].flow.creep is None
    shared = build_parametrisation([("a", base)], free=("Lambda", "u_s", "creep"))
    assert shared.apply(shared.values(shared.theta0()), base)[0].flow.creep is not None


def test_choices_are_objects_and_names_give_the_same_fit(prob):
    from drumjax.fitting import FitSettings, LevenbergMarquardt
    from drumjax.fitting.error_models import Discrepancy
    from drumjax.schema import FIT_SCHEMA

    by_name = fit(prob)
    by_object = fit(prob, optimizer=LevenbergMarquardt(rtol=1e-8, atol=1e-10))
    assert by_object.optimizer == by_name.optimizer == "lm"
    np.testing.assert_array_equal(by_object.theta, by_name.theta)
    section = {k: key.default for k, key in FIT_SCHEMA.items()}
    section.update(error_model="discrepancy", optimizer="adam", learning_rate=0.05)
    st = FitSettings.from_section(section)
    assert isinstance(st.error_model, Discrepancy) and st.optimizer.learning_rate == 0.05
    assert st.fit_kwargs()["optimizer"].name == "adam"
    assert list(FIT_SCHEMA["optimizer"].choices) == ["lm", "lbfgs", "adam"]
    from drumjax.errors import InputError

    with pytest.raises(InputError, match="optimizer must be one of"):
        fit(prob, optimizer="newton")


def test_a_condition_of_weight_zero_is_left_out_exactly():
    """Fitting A and B equals fitting A, B and C with C's weight 0, whatever C's data say:
    values, errors, τ, χ², dof and −2 ln L (the structure cross-validation's folds share)."""
    base = _base()
    speeds = (1.0, 1.5, 0.7)
    bases = [eqx.tree_at(lambda m: m.flow.omega, base, base.flow.omega * f) for f in speeds]
    truths = [_truth_model(b, u_m=0.2 * f**0.6) for b, f in zip(bases, speeds, strict=True)]
    obs = [_obs(t, seed=20 + i) for i, t in enumerate(truths)]
    wrong = eqx.tree_at(lambda o: o.rows[0].value, obs[2], 3.0 * obs[2].rows[0].value)
    starts = [_truth_model(b, np.full(5, 0.8), 0.15) for b in bases]
    names = ("a", "b", "c")
    kw = {"surface": "law"}
    par2 = build_parametrisation(list(zip(names[:2], starts[:2], strict=True)), **kw)
    par3 = build_parametrisation(list(zip(names, starts, strict=True)), **kw)
    assert par2.names() == par3.names() and all("@" not in n for n in par3.names())
    two = Problem(
        par2,
        tuple(Condition(n, s, o) for n, s, o in zip(names[:2], starts[:2], obs[:2], strict=True)),
    )
    three = Problem(
        par3,
        tuple(
            Condition(n, s, o, weight=w)
            for n, s, o, w in zip(names, starts, [*obs[:2], wrong], (1.0, 1.0, 0.0), strict=True)
        ),
    )
    assert three.n_data == two.n_data + obs[2].count() and three.n_fitted == two.n_data
    r3 = np.asarray(three.residuals(par3.theta0()))
    assert np.all(r3[two.n_data : three.n_data] == 0.0)
    for em in ("chi2", "discrepancy"):
        a, b = fit(two, error_model=em), fit(three, error_model=em)
        assert a.converged and b.converged and a.dof == b.dof
        # The compiled programs differ (three conditions, not two), so the optimiser's path
        # differs by rounding: with χ² alone both stop within the optimiser's rtol of 1e-8 in
        # θ, about 1e-6 of an error here (1e-7 of one was seen); with the discrepancy, whose
        # likelihood is flat in τ near its optimum, within 1e-3 of an error, 1e-3 in −2 ln L
        # and τ to 1e-2 of its error.
        tol = 1e-5 if em == "chi2" else 1e-3
        for n in a.names:
            assert abs(b.values[n] - a.values[n]) < tol * a.stderr[n], (em, n)
            assert b.stderr[n] == pytest.approx(a.stderr[n], rel=tol), (em, n)
        assert b.neg2_log_likelihood == pytest.approx(a.neg2_log_likelihood, abs=tol)
        for k, se in a.tau_stderr.items():
            assert abs(b.tau[k] - a.tau[k]) < 10 * tol * se, (em, k)


def test_prediction_jacobians_agree_with_the_residuals_and_central_differences(prob):
    """One program gives r, ∂r/∂θ and ∂r/∂(Δrpm, Δfill, Δξ°): the first two as the residuals
    and the Jacobian compiled apart give them, the last as central differences in each
    input."""
    from drumjax.fitting.objective import FitArgs, residuals

    th = prob.par.theta0() + 0.01
    r, J, Jin = prob.prediction_jacobians(th, 0)
    np.testing.assert_allclose(r, prob.residuals(th), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(J, prob.jacobian(th), rtol=1e-10, atol=1e-12)
    assert Jin.shape == (r.size, 3) and np.abs(Jin).max() > 0
    args = FitArgs.of(prob)

    def at(j, d):
        off = jnp.zeros_like(args.input_offsets).at[0, j].set(d)
        moved = eqx.tree_at(lambda a: a.input_offsets, args, off)
        return np.asarray(residuals(jnp.asarray(th), moved))

    for j, h in enumerate((1e-3, 1e-5, 1e-3)):
        fd = (at(j, h) - at(j, -h)) / (2 * h)
        np.testing.assert_allclose(Jin[:, j], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_each_error_model_knows_its_residual_count_or_leaves_it_to_tracing():
    """The LM's init takes the residual vector's length from the error model instead of
    tracing the model for it: that length is the traced one, priors and the discrepancy's
    log-determinant rows included; the correlated model's is left to tracing."""
    from drumjax.fitting import FitArgs
    from drumjax.fitting.error_models import make_error_model

    prob = _problem(_obs(_truth_model(_base()), seed=0), priors={"u_m_m_s": (0.25, 0.01)})
    for name in ("chi2", "discrepancy", "correlated"):
        em = make_error_model(name)
        args = em.prepare(FitArgs.of(prob))
        theta = em.start(jnp.asarray(prob.par.theta0(), float), prob.kinds())
        traced = jax.eval_shape(em.objective(), theta, args).shape[0]
        n = em.residual_count(args)
        assert (n is None) == (name == "correlated")
        if n is not None:
            assert n == traced, name


@pytest.fixture(scope="module")
def main_job():
    """The README's main job (four DEM runs, the μ(I) layer with a creep in bead diameters)
    and its models at the start values."""
    from drumjax.fitting import load_fit_problem

    problem, _, _ = load_fit_problem(ROOT / "data" / "examples" / "dem_main_fit.toml")
    return problem, problem.models(problem.par.theta0())


def test_the_objective_reads_each_layer_once(main_job, monkeypatch):
    # Each read of FlowModel.layer copies the rheology's roots into the compiled program; the
    # main job's conditions form one batch, so its objective reads one layer for the
    # observations (bin averages and δ together) and one for the steady solve's grid.
    from helpers import count_layer_reads

    from drumjax.fitting.objective import FitArgs, residuals

    problem, _ = main_job
    calls = count_layer_reads(monkeypatch)
    jax.eval_shape(residuals, problem.par.theta0(), FitArgs.of(problem))
    nx = problem.conditions[0].options.nx
    assert len(calls) == 2
    assert (2 * nx + 2,) in calls  # the grid: vertices, column centres, mid-chord


def test_one_layer_read_gives_what_separate_reads_give(main_job):
    from drumjax.fitting import BinAverages, DepartureDepth
    from drumjax.fitting.kinds import ObservationContext
    from drumjax.segregation.grid import build_grid
    from drumjax.segregation.residual import closure_fields

    problem, models = main_job
    c = problem.conditions[0]
    m = models[c.name]
    sampling = BinAverages()

    @jax.jit
    def shared(m):
        ctx = ObservationContext(m, c.obs, c.options, 0.0, DepartureDepth(), sampling)
        return ctx.depth_average(c.obs.get("velocity")), c.obs.get("delta").predict(ctx)

    @jax.jit
    def apart(m):
        vel = c.obs.get("velocity")
        return (
            sampling.depth_average(m, vel.depth_bins(), 0.0),
            DepartureDepth()(m.flow, jnp.asarray(c.obs.get("delta").x)),
        )

    for a, b in zip(shared(m), apart(m), strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15)

    o = c.options

    @jax.jit
    def closures(m):
        g = build_grid(m, o.nx, o.n_active, o.n_passive, o.stretching)
        return closure_fields(m, g), closure_fields(m, g._replace(centre_layer=None))

    kept, read_again = closures(m)
    for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(read_again), strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-18)
