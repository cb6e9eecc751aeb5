"""Observation kinds as objects: the built-in kinds' registry order, and a kind defined here
alone (the flow-reversal depth α(x) = Λδ) that a fit takes with no change elsewhere."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_model

import drumjax as dj
from drumjax.fitting import Condition, Observations, Problem, build_parametrisation, fit
from drumjax.fitting.kinds import KINDS, ObservationKind, Velocity
from drumjax.fitting.kinds.base import chord_positions
from drumjax.fitting.report import predicted_table


class ReversalDepth(ObservationKind):
    """Depth α (m) of flow reversal, u = 0, at chord position x (m)."""

    name: ClassVar[str] = "reversal_depth"
    unit: ClassVar[str] = "m"
    display: ClassVar[str] = "flow-reversal depth α(x)"

    x: np.ndarray
    value: np.ndarray
    sigma: np.ndarray

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        return cls(*(np.asarray(table[c], float) for c in ("x_m", "alpha_m", "alpha_err_m")))

    def predict(self, ctx):
        return ctx.model.flow.alpha(jnp.asarray(self.x))

    def positions(self, geometry):
        return chord_positions(geometry, self.x)


def test_builtin_kinds_keep_their_order():
    assert KINDS.names()[:4] == ("velocity", "surface", "delta", "concentration")
    assert KINDS.index("delta") == 2 and KINDS["velocity"] is Velocity


def test_a_kind_must_be_registered_and_an_observation_kind():
    with pytest.raises(TypeError):
        KINDS.register(dict)
    rows = ReversalDepth(np.zeros(1), np.ones(1), np.ones(1))
    with pytest.raises(dj.fitting.ObservationError, match="not registered"):
        Observations(rows)


def _model(lam):
    base = paper_model()
    flow = dj.make_flow(
        base.geometry,
        base.flow.omega,
        ((0.1, 0.3, 0.5, 0.7, 0.9), np.asarray(lam, float)),
        dj.PaperSurfaceVelocity(0.2),
    )
    return eqx.tree_at(lambda m: m.flow, base, flow)


def test_a_kind_defined_in_a_test_file_is_fitted():
    truth = _model([0.72, 0.78, 0.82, 0.80, 0.75])
    L = float(truth.geometry.half_chord)
    x = 2 * L * np.linspace(0.1, 0.9, 9)
    alpha = np.asarray(truth.flow.alpha(jnp.asarray(x)))
    rng = np.random.default_rng(0)
    sigma = np.full(x.size, 2e-4)
    table = {"x_m": x, "alpha_m": alpha + rng.normal(0.0, 2e-4, x.size), "alpha_err_m": sigma}
    start = _model(np.full(5, 0.8))
    with KINDS.registered(ReversalDepth):
        obs = Observations(ReversalDepth.from_table(table))
        par = build_parametrisation([("c", start)], free=("Lambda",))
        prob = Problem(par, (Condition("c", start, obs),))
        assert prob.kinds() == ["reversal_depth"] and len(KINDS) == 5
        r = fit(prob, error_model="discrepancy")
        assert r.converged and set(r.tau) == set(KINDS)
        table_out = predicted_table(prob, r)
    assert "reversal_depth" not in KINDS
    # α = Λδ at the knots pins Λ where δ is known: the fit recovers the truth's Λ(0.5).
    assert abs(r.values["Lambda[0.5]"] - 0.82) < 3 * r.stderr["Lambda[0.5]"]
    assert r.stderr["Lambda[0.5]"] < 0.05
    assert set(table_out.observation) == {"reversal_depth"}
    assert (table_out.unit == "m").all() and np.isfinite(table_out.predicted).all()
