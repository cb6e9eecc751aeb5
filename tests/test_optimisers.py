"""The fit's optimisers: Levenberg-Marquardt's stopping tests on a smooth and on a piecewise
smooth least-squares problem (the kind the main job's concentration residuals make)."""

import jax.numpy as jnp
import numpy as np

from drumjax.fitting import optimisers

X = np.linspace(0.0, 1.0, 50)
SIGMA = 0.05


def _line(theta, args):
    """A straight line through exact data, in units of the data's error."""
    x, y = args
    return (theta[0] + theta[1] * x - y) / SIGMA


def _kinked(theta, args):
    """The line, plus one residual whose square is 2|θ₀ - 1| + 1: a kink at the optimum."""
    return jnp.concatenate([_line(theta, args), jnp.sqrt(2.0 * jnp.abs(theta[:1] - 1.0) + 1.0)])


ARGS = (jnp.asarray(X), jnp.asarray(1.0 + 2.0 * X))
START = jnp.asarray([3.0, -1.0])


def _run(fn, max_steps=200):
    return optimisers.LevenbergMarquardt().run(fn, ARGS, START, max_steps, False)


def test_a_smooth_problem_stops_at_the_optimum_by_round_off_or_the_cauchy_test(monkeypatch):
    out = _run(_line)
    assert out.converged and "round-off" in out.why, out.why
    assert out.decrement <= optimisers.DECREMENT_ROUNDOFF
    assert np.allclose(out.theta, [1.0, 2.0], atol=1e-9)
    # Without the round-off stop the Cauchy test ends it, later, at the same θ.
    monkeypatch.setattr(optimisers, "DECREMENT_ROUNDOFF", -1.0)
    cauchy = _run(_line)
    assert cauchy.converged and "Cauchy" in cauchy.why
    assert out.steps < cauchy.steps < 20
    assert np.allclose(cauchy.theta, out.theta, atol=1e-9)


def test_a_watch_is_asked_only_near_the_optimum_and_ends_the_run_unconverged():
    asked = []

    def watch(theta, r):
        asked.append(np.asarray(theta))
        return True

    out = optimisers.LevenbergMarquardt().run(_kinked, ARGS, START, 200, False, watch=watch)
    assert len(asked) == 1 and np.array_equal(asked[0], out.theta)
    # Asked at the run's last point, which a full Gauss-Newton step leaves within
    # DECREMENT_WARN of the optimum; the start was far outside.
    assert out.decrement <= optimisers.DECREMENT_WARN
    start = np.asarray(_kinked(START, ARGS))
    assert float(start @ start) - 1.0 > 100 * optimisers.DECREMENT_WARN
    assert not out.converged and "watch" in out.why
    assert out.steps < _run(_kinked).steps


def test_a_stall_at_a_kink_stops_as_converged_within_a_tenth_of_an_error(monkeypatch):
    out = _run(_kinked)
    assert out.converged and "fell by" in out.why, out.why
    # θ's standard errors from the line's Jacobian: a stop inside 0.1 of them.
    J = np.stack([np.ones_like(X), X], 1) / SIGMA
    se = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    assert np.all(np.abs(out.theta - [1.0, 2.0]) < 0.1 * se)
    chi2 = float(np.sum(np.asarray(_kinked(out.theta, ARGS)) ** 2))
    assert chi2 - 1.0 < optimisers.STALL_FALL * optimisers.STALL_STEPS
    # Without the stall test the same fit takes many more steps to stop.
    monkeypatch.setattr(optimisers, "STALL_FALL", -1.0)
    longer = _run(_kinked)
    assert longer.steps > out.steps + optimisers.STALL_STEPS
    assert "fell by" not in longer.why


def test_a_plateau_far_from_the_optimum_is_not_a_stall(monkeypatch):
    """Where a full Gauss-Newton step still predicts a fall above DECREMENT_WARN, the stall
    test does not stop the fit, however little its last steps gained."""
    monkeypatch.setattr(optimisers, "STALL_FALL", np.inf)
    monkeypatch.setattr(optimisers, "DECREMENT_WARN", -1.0)
    out = _run(_kinked, max_steps=40)
    assert "fell by" not in out.why
    assert out.steps > optimisers.STALL_STEPS + 1


def test_the_stall_test_waits_for_its_window(monkeypatch):
    """Even where every fall counts as a stall, the fit takes STALL_STEPS steps first."""
    monkeypatch.setattr(optimisers, "STALL_FALL", np.inf)
    out = _run(_kinked)
    assert out.steps == optimisers.STALL_STEPS + 1 and "fell by" in out.why


def _singular(theta, args):
    """The line, plus one residual that is zero but whose gradient is 0/0 at the optimum
    (√|θ₀ - 1| × 0): a model singular where the fit stops."""
    return jnp.concatenate([_line(theta, args), 0.0 * jnp.sqrt(jnp.abs(theta[:1] - 1.0))])


def test_a_stop_where_the_gradient_is_not_finite_is_no_answer(monkeypatch):
    # Without the round-off stop, LM reaches the singular optimum exactly.
    monkeypatch.setattr(optimisers, "DECREMENT_ROUNDOFF", -1.0)
    run = _run(_singular)
    assert not np.all(np.isfinite(run.jacobian))
    assert not run.converged
    assert "non-finite value or gradient" in run.why and "[50]" in run.why
    assert run.decrement == np.inf
    assert optimisers.newton_decrement(run.jacobian, run.residuals) == np.inf


def test_a_stored_lm_step_is_loaded_by_a_later_fit_and_gives_the_same_answer(monkeypatch, tmp_path):
    """With the program store on, the first fit traces its step once and stores it; a fit in
    a fresh process (here: the store's memory cleared) loads it without tracing, to the same
    bits."""
    from drumjax import compile_cache
    from drumjax.fitting.objective import TRACES

    monkeypatch.setattr(compile_cache, "stored_programs_dir", lambda: tmp_path)
    step = optimisers._lm_step
    monkeypatch.setattr(step, "_memo", {})
    monkeypatch.setattr(step, "counts", {"traced": 0, "loaded": 0, "plain": 0})
    first = _run(_kinked)
    assert step.counts["traced"] == 1 and step.counts["plain"] == 0
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    step._memo.clear()
    before = TRACES["lm"]
    again = _run(_kinked)
    assert TRACES["lm"] == before and step.counts["loaded"] == 1
    assert again.steps == first.steps and again.why == first.why
    assert np.array_equal(again.theta, first.theta)
    assert np.array_equal(again.jacobian, first.jacobian)
    # The same program as the one jit traces without the store.
    monkeypatch.setattr(compile_cache, "stored_programs_dir", lambda: None)
    plain = _run(_kinked)
    assert np.array_equal(plain.theta, first.theta) and plain.steps == first.steps
