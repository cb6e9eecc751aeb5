"""The fit's surface-velocity parametrisations: one class each, in one registry."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_model

from drumjax.config import CONFIG_SURFACES
from drumjax.errors import InputError
from drumjax.fitting.config import FIT_SCHEMA
from drumjax.fitting.param import Param
from drumjax.fitting.parameters import Parametrisation, build_parametrisation
from drumjax.fitting.surfaces import (
    FIT_SURFACES,
    LAW_SURFACES,
    FitSurface,
    NoSurface,
    PaperShape,
    make_surface,
)
from drumjax.geometry import DrumGeometry
from drumjax.profiles import PaperSurfaceVelocity
from drumjax.schema import CONFIG_SCHEMA


def _conditions():
    base = paper_model()
    return [("a", base), ("b", eqx.tree_at(lambda m: m.flow.omega, base, 1.3))]


def test_the_registries_are_the_schema_choices():
    assert tuple(FIT_SCHEMA["surface_velocity"].choices) == tuple(FIT_SURFACES)
    assert tuple(CONFIG_SCHEMA["flow"]["surface_velocity"].choices) == tuple(CONFIG_SURFACES)
    assert LAW_SURFACES == ("law", "rheology", "mu_i")
    assert make_surface("paper") is FIT_SURFACES["paper"]
    with pytest.raises(InputError, match="surface must be one of paper, law, .*; got 'spline'"):
        build_parametrisation(_conditions(), surface="spline")


@pytest.mark.parametrize("name", list(FIT_SURFACES))
def test_every_surface_round_trips_through_params_json_and_applies(name):
    conds = _conditions()
    par = build_parametrisation(conds, surface=name, free=("Lambda", "u_s"))
    assert par.surface is FIT_SURFACES[name]
    back = Parametrisation.from_dict(par.to_dict())
    assert back == par and back.to_dict()["surface_velocity"] == name
    vals = par.values(par.theta0())
    own = par.us_names("b")
    assert bool(own) == (par.surface.fitted and not par.surface.carries)
    every = [p.name for p in par.params]
    assert all(n in every for n in (*own, *par.surface.shared_names))
    model, applied = par.apply(vals, conds[1][1], "b")
    assert set(own) | set(par.surface.shared_names) <= set(applied)
    if name != "none":
        x = jnp.linspace(0.2, 1.8, 5) * model.geometry.half_chord
        assert np.all(np.asarray(model.flow.surface_velocity_at(x)) > 0)


def test_the_start_flow_is_a_new_table_with_the_surfaces_needs():
    flow = {"profile": "low_speed", "surface_velocity": "paper", "u_m_m_s": None}
    paper = PaperShape().start_flow(flow)
    assert paper == {"profile": "surface_velocity", "surface_velocity": "paper", "u_m_m_s": 0.1}
    assert flow["profile"] == "low_speed" and flow["u_m_m_s"] is None
    assert NoSurface().start_flow({**flow, "profile": "surface_velocity"})["profile"] == "low_speed"
    assert FIT_SURFACES["law"].start_flow({**flow, "u_m_m_s": 0.3})["u_m_m_s"] == 0.3


class Uniform(FitSurface):
    """A toy surface: one shared u_m times the paper's shape in every drum."""

    name = "uniform"
    carries = True
    shared_names = ("u_uniform_m_s",)

    def shared_params(self, conditions):
        return (Param("u_uniform_m_s", 0.07, "log", "u_s", None, 0.0),)

    def surface_velocity(self, par, vals, base, geometry, omega, cond):
        return PaperSurfaceVelocity(vals["u_uniform_m_s"]), list(self.shared_names)


def test_a_new_surface_is_one_class_and_carries_to_a_new_drum():
    conds = _conditions()
    par = build_parametrisation(conds, surface=Uniform(), free=("Lambda", "u_s"))
    assert "u_uniform_m_s" in par.names() and par.us_names("a") == []
    vals = {**par.values(par.theta0()), "u_uniform_m_s": jnp.asarray(0.11)}
    # No condition named: the shared value still applies, to a drum of another radius.
    wider = eqx.tree_at(lambda m: m.flow.geometry, conds[0][1], DrumGeometry(0.15, 0.3))
    model, applied = par.apply(vals, wider)
    assert "u_uniform_m_s" in applied
    mid = model.flow.surface_velocity_at(model.geometry.half_chord)
    assert float(mid) == pytest.approx(0.11, rel=1e-12)
    # The value is a leaf: its derivative reaches the model.
    g = jax.grad(
        lambda u: par.apply({**vals, "u_uniform_m_s": u}, wider)[0].flow.surface_velocity_at(
            model.geometry.half_chord
        )
    )(0.11)
    assert float(g) == pytest.approx(1.0, rel=1e-9)
