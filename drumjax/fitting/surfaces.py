"""How a fit parametrises the surface velocity u_s(x): one class per choice of [fit]
surface_velocity, in one registry. Each owns its parameters (shared or per condition), their
start values, the u_s it gives a condition's model, and what the start models' [flow] needs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from ..errors import choice
from ..geometry import G_DEFAULT
from ..model import DrumModel
from ..profiles import LogSpline, PaperSurfaceVelocity
from ..rheology import I_ZERO, FrictionLaw, LayerRheology, mixture_diameter
from ..transfer import Q_REF_M2_S, SurfaceVelocityLaw
from .param import Param

__all__ = [
    "FitSurface",
    "PaperShape",
    "LawSurface",
    "RheologySurface",
    "FrictionSurface",
    "KnotSurface",
    "NoSurface",
    "FIT_SURFACES",
    "SURFACES",
    "LAW_SURFACES",
    "LAW_NAMES",
    "RHEOLOGY_NAMES",
    "FRICTION_NAMES",
    "EXPONENT_MIN",
    "make_surface",
    "mean_diameter",
    "rheology_of",
]

#: The shared parameters of ``surface = "law"``: u_ref (m/s), the flux and the fill exponents.
LAW_NAMES = ("u_law_ref_m_s", "u_law_exponent", "u_law_fill_exponent")
#: The shared dimensionless constants of ``surface = "rheology"``: c and β of the layer's
#: shear-rate law (:class:`~drumjax.rheology.LayerRheology`).
RHEOLOGY_NAMES = ("layer_shear_coefficient", "layer_shear_exponent")
#: The lower bound of β: at β <= -1 a thinner layer would move faster, and Eq. 5 with the law
#: gains a root δ -> 0 with u_s -> ∞ at the chord ends.
EXPONENT_MIN = -1.0
#: The shared constants of ``surface = "mu_i"``: μ_s and μ_2 of the μ(I) law that sets c = I(ξ)
#: from each drum's repose angle, and β.
FRICTION_NAMES = ("friction_static", "friction_dynamic", "layer_shear_exponent")


def _law_params(conditions, exponent=0.75):
    """Shared parameters of the u_m law, started where it passes through the base models'
    mid-chord u_s (their geometric mean) with a flux exponent of 0.75."""
    refs = []
    for _, base in conditions:
        flow = base.flow
        um = float(flow.surface_velocity_at(flow.geometry.half_chord))
        q = float(SurfaceVelocityLaw.flux(flow.geometry, flow.omega))
        refs.append(np.log(max(um, 1e-4)) - exponent * np.log(q / Q_REF_M2_S))
    u_ref, b, c = LAW_NAMES
    return (
        Param(u_ref, float(np.exp(np.mean(refs))), "log", "u_s", None, 0.0),
        Param(b, exponent, "identity", "u_s", None),
        Param(c, 0.0, "identity", "u_law_fill", None),
    )


def mean_diameter(material):
    """The mixture's volume-weighted mean diameter d (m) of a :class:`~drumjax.closures.
    Material`: the d of the layer's shear-rate law and of a creep in bead diameters."""
    return mixture_diameter(material.d_small, material.d_large, material.fines_fraction)


def rheology_of(vals, base: DrumModel, friction: bool = False):
    """The layer rheology of ``surface = "rheology"`` (or, with ``friction``, of "mu_i") at the
    values ``vals`` for the drum and mixture of ``base``: its repose angle and the mixture's
    volume-weighted mean diameter."""
    mat = base.material
    d = mean_diameter(mat)
    if friction:
        law = FrictionLaw(vals[FRICTION_NAMES[0]], vals[FRICTION_NAMES[1]])
        return LayerRheology.with_friction(law, vals[FRICTION_NAMES[2]], d, base.repose_angle)
    return LayerRheology(vals[RHEOLOGY_NAMES[0]], vals[RHEOLOGY_NAMES[1]], d, base.repose_angle)


def _friction_params(conditions, exponent=0.5):
    """μ_s and μ_2 of the μ(I) law, bounded by the conditions' tan ξ (every drum must flow:
    μ_s < tan ξ < μ_2), started from the rheology's start c at mid-range; and β."""
    c, beta = _rheology_params(conditions, exponent)
    t = np.tan([float(b.repose_angle) for _, b in conditions])
    lo, hi = float(t.min()), float(t.max())
    # With μ_s a quarter of the way below the lowest tan ξ, I(ξ_mean) = c fixes μ_2.
    mu_s = lo - 0.25 * max(hi - lo, 0.02)
    tm = float(np.mean(t))
    mu_2 = tm + I_ZERO * (tm - mu_s) / c.value
    return (
        Param(FRICTION_NAMES[0], mu_s, "logit", "u_s", None, 0.0, lo),
        Param(FRICTION_NAMES[1], min(mu_2, 1.9), "logit", "u_s", None, hi, 2.0),
        beta,
    )


def _rheology_params(conditions, exponent=0.5):
    """Shared constants of the layer rheology, c started where the law passes through the base
    models' mid-chord u_s and δ (their geometric mean) with β = 1/2, the μ(I) scaling; β is
    kept above -1, where u_s + W ∝ δ^{1+β} no longer vanishes with the layer."""
    cs = []
    for _, base in conditions:
        flow, mat = base.flow, base.material
        L = flow.geometry.half_chord
        d = float(mean_diameter(mat))
        delta = float(flow.delta(L))
        rate = (float(flow.surface_velocity_at(L)) + float(flow.interface_speed(L, delta))) / delta
        g = G_DEFAULT * float(jnp.cos(base.repose_angle))
        cs.append(np.log(max(rate * np.sqrt(d / g), 1e-6)) - exponent * np.log(delta / d))
    c, beta = RHEOLOGY_NAMES
    return (
        Param(c, float(np.exp(np.mean(cs))), "log", "u_s", None, 0.0),
        Param(beta, exponent, "shifted_log", "u_s", None, EXPONENT_MIN),
    )


@dataclass(frozen=True)
class FitSurface:
    """A parametrisation of u_s(x). ``name`` is its [fit] surface_velocity and params.json
    key; ``carries`` says its u_s needs no condition-level parameter, so it carries to a new
    condition; ``shared_names`` are its shared parameters."""

    name: ClassVar[str]
    carries: ClassVar[bool] = False
    shared_names: ClassVar[tuple] = ()

    def shared_params(self, conditions) -> tuple:
        """The shared parameters, started from the base models of ``conditions``."""
        return ()

    def condition_names(self, par, cond) -> list:
        """The names of condition ``cond``'s own u_s parameters."""
        return []

    def condition_params(self, par, cname, base: DrumModel):
        """Condition ``cname``'s own u_s parameters, started from its base model."""
        return ()

    def surface_velocity(self, par, vals, base: DrumModel, geometry, omega, cond):
        """(u_s, names applied) at the values ``vals`` for a model of ``geometry`` and
        ``omega``, or None where the base model's u_s stays."""
        return None

    def start_flow(self, flow: dict) -> dict:
        """The [flow] the conditions' start models are built from: ``flow`` with the velocity
        model this surface implies and the start values it needs, as a new table."""
        out = {**flow, "profile": "surface_velocity"}
        if out["u_m_m_s"] is None and out["surface_velocity"] == "paper":
            out["u_m_m_s"] = 0.1  # only the start models' u_m; the fit replaces it
        return out

    @property
    def fitted(self) -> bool:
        """Whether the fit gives the model a u_s (false only for the low-speed Eq. 10)."""
        return True


class _PerCondition(FitSurface):
    """u_s from each condition's own positive values at ``s`` = x/2L."""

    def stations(self, par) -> tuple:
        raise NotImplementedError

    def curve(self, par, values):
        raise NotImplementedError

    def condition_params(self, par, cname, base):
        flow = base.flow
        s = jnp.asarray(self.stations(par))
        if flow.surface_velocity is not None:
            us0 = np.asarray(flow.surface_velocity(s))
        else:
            us0 = np.asarray(flow.surface_velocity_at(s * 2.0 * float(base.geometry.half_chord)))
        for n, v in zip(self.condition_names(par, cname), np.maximum(us0, 1e-4), strict=True):
            yield Param(n, float(v), "log", "u_s", cname, 0.0)

    def surface_velocity(self, par, vals, base, geometry, omega, cond):
        if cond is None:
            return None
        names = self.condition_names(par, cond)
        return self.curve(par, [vals[n] for n in names]), names


class PaperShape(_PerCondition):
    """u_m per condition times the paper's Fig. 9 shape."""

    name = "paper"

    def stations(self, par):
        return (0.5,)

    def condition_names(self, par, cond):
        return [par._key("u_m_m_s", cond, False)]

    def curve(self, par, values):
        return PaperSurfaceVelocity(values[0])


class KnotSurface(_PerCondition):
    """A free positive curve on the parametrisation's ``us_knots``, per condition."""

    name = "knots"

    def stations(self, par):
        return par.us_knots

    def condition_names(self, par, cond):
        return [par._key(f"u_s_m_s[{k:g}]", cond, False) for k in par.us_knots]

    def curve(self, par, values):
        return LogSpline(par.us_knots, jnp.stack(values))


class LawSurface(FitSurface):
    """u_m from one :class:`~drumjax.transfer.SurfaceVelocityLaw` shared by all conditions."""

    name = "law"
    carries = True
    shared_names = LAW_NAMES

    def shared_params(self, conditions):
        return _law_params(conditions)

    def law(self, vals):
        """The shared u_m law at the values ``vals``."""
        return SurfaceVelocityLaw(*(vals[n] for n in LAW_NAMES))

    def surface_velocity(self, par, vals, base, geometry, omega, cond):
        # The law needs no condition: this is what carries a fit to a new drum condition.
        return self.law(vals).surface_velocity(geometry, omega), list(LAW_NAMES)


class RheologySurface(FitSurface):
    """u_s(x) from the layer's shear-rate law with two shared dimensionless constants
    (:class:`~drumjax.rheology.LayerRheology`): it carries to other drums and beads."""

    name = "rheology"
    carries = True
    shared_names = RHEOLOGY_NAMES
    friction: ClassVar[bool] = False

    def shared_params(self, conditions):
        return _rheology_params(conditions)

    def surface_velocity(self, par, vals, base, geometry, omega, cond):
        # Dimensionless constants, the drum's ξ and the beads' d: it carries to any drum.
        return rheology_of(vals, base, self.friction), list(self.shared_names)


class FrictionSurface(RheologySurface):
    """The layer rheology with c = I(ξ) from a shared μ(I) law (μ_s, μ_2) and β."""

    name = "mu_i"
    shared_names = FRICTION_NAMES
    friction = True

    def shared_params(self, conditions):
        return _friction_params(conditions)


class NoSurface(FitSurface):
    """No surface velocity: the low-speed profile, Eq. 10."""

    name = "none"

    def start_flow(self, flow):
        return {**flow, "profile": "low_speed"}

    @property
    def fitted(self):
        return False


#: Every surface-velocity parametrisation by its [fit] surface_velocity name.
FIT_SURFACES = {
    c.name: c()
    for c in (PaperShape, LawSurface, RheologySurface, FrictionSurface, KnotSurface, NoSurface)
}
#: The surface-velocity parametrisations of a fit, by name.
SURFACES = tuple(FIT_SURFACES)
#: The surfaces whose u_s needs no condition-level parameter: they carry to a new condition.
LAW_SURFACES = tuple(n for n, s in FIT_SURFACES.items() if s.carries)


def make_surface(spec) -> FitSurface:
    """The surface ``spec`` names (a key of :data:`FIT_SURFACES`), or ``spec`` itself."""
    return spec if isinstance(spec, FitSurface) else choice(FIT_SURFACES, spec, "surface")
