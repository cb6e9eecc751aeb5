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
from drumjax.fitting.kinds import BUILTIN, KINDS, ObservationKind, Velocity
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
        assert prob.kinds() == ["reversal_depth"] and len(KINDS) == len(BUILTIN) + 1
        r = fit(prob, error_model="discrepancy")
        assert r.converged and set(r.tau) == set(KINDS)
        table_out = predicted_table(prob, r)
    assert "reversal_depth" not in KINDS
    # α = Λδ at the knots pins Λ where δ is known: the fit recovers the truth's Λ(0.5).
    assert abs(r.values["Lambda[0.5]"] - 0.82) < 3 * r.stderr["Lambda[0.5]"]
    assert r.stderr["Lambda[0.5]"] < 0.05
    assert set(table_out.observation) == {"reversal_depth"}
    assert (table_out.unit == "m").all() and np.isfinite(table_out.predicted).all()


# --- concentration as log-odds --------------------------------------------------------------


def _shipped_concentration():
    import pandas as pd
    from helpers import ROOT

    p = ROOT / "data" / "dem_14p87rpm" / "profiles" / "concentration_profiles.csv"
    return pd.read_csv(p)


def test_the_logit_kind_reads_the_regularised_concentration_and_its_binomial_error():
    from drumjax.fitting.kinds import Concentration, ConcentrationLogit
    from drumjax.fitting.kinds.concentration_logit import LOGIT_SIGMA_FLOOR, expit
    from drumjax.tables import regularised_concentration

    t = _shipped_concentration()
    lin, lg = Concentration.from_table(t), ConcentrationLogit.from_table(t)
    assert KINDS.index("concentration_logit") == 4
    np.testing.assert_array_equal(lin.s, lg.s)
    np.testing.assert_array_equal(lin.eta, lg.eta)
    ok = np.isfinite(t.concentration.to_numpy())
    # The table's fines fraction is 0.2: odds 0.25, recovered from the cells themselves.
    c_r, ns, nl = regularised_concentration(
        t.occupancy_small, t.occupancy_large, 0.25, t.visits_small, t.visits_large
    )
    np.testing.assert_allclose(expit(lg.value), c_r[ok], rtol=1e-9)
    counting = np.sqrt(1 / ns + 1 / nl)[ok]
    assert np.all(lg.sigma >= np.maximum(counting, LOGIT_SIGMA_FLOOR) * (1 - 1e-12))
    # Where the bootstrap is not larger, the table's error is the counting error at C', so in
    # logit C' it is the binomial √(1/n_s' + 1/n_L') exactly.
    err = t.concentration_err.to_numpy()[ok] / (c_r[ok] * (1 - c_r[ok]))
    same = np.isclose(err, counting, rtol=1e-9) & (counting > LOGIT_SIGMA_FLOOR)
    assert same.sum() > 10
    np.testing.assert_allclose(lg.sigma[same], counting[same], rtol=1e-9)
    # Well-visited interior cells: C' is the measured C within a counting error.
    busy = (ns[ok] > 50) & (nl[ok] > 50)
    c = t.concentration.to_numpy()[ok]
    assert np.all(np.abs(expit(lg.value[busy]) - c[busy]) < lin.sigma[busy])


def test_the_logit_kind_names_what_its_table_lacks():
    from drumjax.fitting.kinds import ConcentrationLogit, ObservationError

    t = _shipped_concentration()
    with pytest.raises(ObservationError, match="visits_small, visits_large") as e:
        ConcentrationLogit.from_table(t.drop(columns=["visits_small", "visits_large"]))
    assert "concentration_profiles.csv" in str(e.value)
    bad = t.copy()
    i = int(np.flatnonzero((bad.concentration > 0.2) & (bad.concentration < 0.8))[0])
    bad.loc[i, "concentration"] = 0.5 * bad.loc[i, "concentration"]
    with pytest.raises(ObservationError, match="one fines fraction"):
        ConcentrationLogit.from_table(bad)
    neg = t.copy()
    neg.loc[3, "visits_large"] = -1.0
    with pytest.raises(ObservationError, match="line 5: visits_large = -1.0"):
        ConcentrationLogit.from_table(neg)


class _GivenC:
    """A sampling that hands back given concentrations, to test the link alone."""

    def __init__(self, c):
        self.c = c

    def concentration(self, sol, model, cells, bins):
        return self.c


def test_the_logit_kind_observes_the_log_odds_of_the_model_and_its_derivative():
    import jax

    from drumjax.fitting.kinds import ConcentrationLogit

    rows = ConcentrationLogit([0.5, 0.5, 0.5], [0.1, 0.5, 0.9], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    c = jnp.asarray([0.02, 0.5, 0.97])
    z = rows.observe(None, None, _GivenC(c))
    np.testing.assert_allclose(z, np.log(c / (1 - c)), rtol=1e-12)
    # An overshoot of the scheme below 0 or above 1 stays finite.
    assert np.all(np.isfinite(rows.observe(None, None, _GivenC(jnp.asarray([-1e-9, 0.5, 1.0])))))

    def f(c):
        return jnp.sum(rows.observe(None, None, _GivenC(c)) ** 2)

    g = jax.jit(jax.grad(f))(c)
    h = 1e-6
    fd = [(f(c.at[i].add(h)) - f(c.at[i].add(-h))) / (2 * h) for i in range(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-7)


def test_the_logit_kinds_validate_metrics_are_those_of_c():
    from drumjax.fitting.kinds import Concentration, ConcentrationLogit
    from drumjax.fitting.kinds.concentration_logit import logit

    eta = np.linspace(0.05, 0.95, 10)
    co = 0.3 * np.exp(-(((eta - 0.3) / 0.2) ** 2)) + 0.01
    cp = 0.35 * np.exp(-(((eta - 0.35) / 0.2) ** 2)) + 0.02
    rng = np.random.default_rng(1)
    Jz = rng.normal(size=(10, 3))
    cov = np.diag([0.1, 0.2, 0.05])
    base = {"x_over_2L": np.full(10, 0.5), "y_over_Hw": eta}
    lin = {**base, "observed": co, "predicted": cp, "sd_param": np.full(10, 0.01)}
    lg = {**base, "observed": logit(co), "predicted": logit(cp)}
    lg["sd_param"] = 0.01 / (cp * (1 - cp))
    mask = np.ones(10, bool)
    want = Concentration.metrics(lin, mask, Jz * (cp * (1 - cp))[:, None], cov)
    got = ConcentrationLogit.metrics(lg, mask, Jz, cov)
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-10), k


def test_a_fit_takes_concentration_once(tmp_path, capsys):
    from helpers import EXAMPLES

    from drumjax.cli import main

    text = (EXAMPLES / "dem_main_fit.toml").read_text()
    use = 'use = ["velocity", "surface", "delta", "concentration"]'
    assert use in text
    toml = tmp_path / "both.toml"
    toml.write_text(text.replace(use, use[:-1] + ', "concentration_logit"]'))
    assert main(["fit", str(toml), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(toml) in err and "read the same table" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
