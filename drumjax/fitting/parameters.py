"""Fit parameters: names, bounds by smooth transforms, fixed/free, priors, shared/per condition.

Every parameter has a physical value and an unconstrained coordinate θ:
- Λ knots: Λ = Λ_min + (1 - Λ_min) sigmoid(θ), so Λ_min < Λ < 1;
- u_m, u_s knots, k_D, k_p: value = exp(θ) (positive);
- fill: f = f_lo + (f_hi - f_lo) sigmoid(θ) with (f_lo, f_hi) = (0.02, 0.49);
- the repose-angle offset (deg): θ itself;
- the creep slip ε: ε = 0.95 sigmoid(θ); its depth fraction λ: exp(θ);
- the Froude exponents of k_D and k_p: θ itself;
- the layer rheology's c: exp(θ); its exponent β: θ itself; μ_s, μ_2 of "mu_i": logits
  within (0, min tan ξ) and (max tan ξ, 2) of the fitted conditions.
Material-level parameters (with ``share_prefactors``/``share_lambda``/``share_creep``, k_D and
k_p, the Λ knots and the creep) are shared by all conditions; condition-level ones (u_m or the
u_s knots, Λ, the creep or the prefactors when not shared, fill, offset) carry ``@condition``
in their names when there is more than one condition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError, choice
from ..flow import PassiveCreep, make_flow
from ..geometry import DrumGeometry
from ..model import DrumModel
from ..profiles import Spline
from ..rheology import LayerRheology
from ..schema import GROUPS
from ..transfer import froude_factor
from .param import Param, parameter_name, split_name
from .surfaces import (
    FRICTION_NAMES,
    LAW_NAMES,
    LAW_SURFACES,
    RHEOLOGY_NAMES,
    SURFACES,
    FitSurface,
    make_surface,
    mean_diameter,
)

__all__ = [
    "Param",
    "Parametrisation",
    "GROUPS",
    "CREEP_NAMES",
    "CREEP_DECAYS",
    "parameter_name",
    "split_name",
    "LAW_NAMES",
    "FROUDE_NAMES",
    "SURFACES",
    "LAW_SURFACES",
    "RHEOLOGY_NAMES",
    "FRICTION_NAMES",
    "build_parametrisation",
]

FILL_BOUNDS = (0.02, 0.49)
#: The creep's slip ε lies in (0, SLIP_MAX).
SLIP_MAX = 0.95
#: The parameters of a creeping passive region: slip ε (-) and decay depth fraction λ (-)
#: (``creep_decay = "passive_depth"``) or decay length ℓ/d in bead diameters ("diameters").
CREEP_NAMES = ("creep_slip", "creep_depth_fraction", "creep_decay_diameters")
#: The shared exponents a_D, a_p of k = k_ref (Fr/Fr_ref)^a for k_D and k_p (group
#: "prefactor_froude"); present only where ``free`` names them, and then k_D, k_p are the
#: values at Fr_ref.
FROUDE_NAMES = ("diffusion_froude_exponent", "percolation_froude_exponent")


def _mid_passive_depth(base):
    """H_w - δ at mid-chord (m) of a base model: where a creep's λ and ℓ are compared."""
    flow = base.flow
    L = flow.geometry.half_chord
    return float(flow.geometry.bed_depth(L) - flow.delta(L))


@dataclass(frozen=True)
class CreepDecay:
    """How a fitted creep's decay length is parametrised. ``name`` is its [fit] creep_decay
    and params.json key, ``parameter`` the name of its fitted length."""

    name: ClassVar[str]
    parameter: ClassVar[str]

    def creep(self, slip, value, material) -> PassiveCreep:
        """The creep of slip ε = ``slip`` and decay length parameter ``value``."""
        raise NotImplementedError

    def start(self, base) -> float:
        """The decay length parameter of the base model's creep (or a default)."""
        raise NotImplementedError


class DepthFractionDecay(CreepDecay):
    """The creep decays over a fraction λ of each column's passive depth H_w - δ: λ carries
    to another drum only as a shape, the decay length growing with the bed."""

    name = "passive_depth"
    parameter = CREEP_NAMES[1]

    def creep(self, slip, value, material):
        return PassiveCreep(slip, depth_fraction=value)

    def start(self, base):
        """λ (-) of the base model's creep, converted at mid-chord, or 0.2."""
        creep = base.flow.creep
        if creep is None:
            return 0.2
        if creep.fixed_fraction:
            return float(creep.depth_fraction)
        return float(creep.decay_length) / _mid_passive_depth(base)


class DiameterDecay(CreepDecay):
    """The creep decays over ℓ = n d, n bead diameters of the mixture's mean diameter d
    (:func:`~drumjax.rheology.mixture_diameter`): a granular length, the same in any drum."""

    name = "diameters"
    parameter = CREEP_NAMES[2]

    def creep(self, slip, value, material):
        d = mean_diameter(material)
        return PassiveCreep(slip, decay_length=value * d)

    def start(self, base):
        """n (-) of the base model's creep, or that of λ = 0.2 at mid-chord."""
        mat = base.material
        d = float(mean_diameter(mat))
        creep = base.flow.creep
        if creep is not None and not creep.fixed_fraction:
            return float(creep.decay_length) / d
        lam = 0.2 if creep is None else float(creep.depth_fraction)
        return lam * _mid_passive_depth(base) / d


#: How a fitted creep's decay length is parametrised ([fit] creep_decay).
CREEP_DECAYS = {c.name: c() for c in (DiameterDecay, DepthFractionDecay)}


def make_creep_decay(spec) -> CreepDecay:
    """The creep decay ``spec`` names (a key of :data:`CREEP_DECAYS`), or ``spec`` itself."""
    return spec if isinstance(spec, CreepDecay) else choice(CREEP_DECAYS, spec, "creep_decay")


def _creep_params(names, base, cond, decay):
    """Creep parameters (ε, then ``decay``'s length) started from the base model's creep, or
    ε = 0.1 and λ = 0.2."""
    creep = base.flow.creep
    slip = 0.1 if creep is None else float(creep.slip)
    slip = min(max(slip, 1e-3), SLIP_MAX - 1e-3)
    return (
        Param(names[0], slip, "logit", "creep", cond, 0.0, SLIP_MAX),
        Param(names[1], decay.start(base), "log", "creep", cond, 0.0),
    )


@dataclass(frozen=True)
class Parametrisation:
    """All parameters of a fit and how they map onto the models of the conditions.

    ``surface`` (a :class:`~drumjax.fitting.surfaces.FitSurface`, or its name, converted on
    construction) is "paper" (u_m per condition times the Fig. 9 shape), "law" (u_m from one
    :class:`~drumjax.transfer.SurfaceVelocityLaw` shared by all conditions, so it carries to
    new ones), "rheology" (u_s(x) from the layer's shear-rate law with two shared
    dimensionless constants, :class:`~drumjax.rheology.LayerRheology`: it carries to other
    drums and beads), "knots" (a free positive curve on ``us_knots``) or "none" (the low-speed
    Eq. 10). ``surface_floor`` keeps the velocity maximum at the surface (see ``FlowModel``).
    ``share_creep`` makes one creeping passive region (``PassiveCreep``) for all conditions;
    there is a creep only where the parameters hold :data:`CREEP_NAMES`. ``share_prefactors``
    (default) makes k_D and k_p material constants; without it each condition has its own.
    """

    params: tuple
    conditions: tuple
    lambda_knots: tuple
    lambda_min: float
    surface: FitSurface
    us_knots: tuple
    share_lambda: bool
    surface_floor: bool = True
    share_creep: bool = True
    share_prefactors: bool = True
    creep_decay: CreepDecay = "passive_depth"

    def __post_init__(self):
        object.__setattr__(self, "surface", make_surface(self.surface))
        object.__setattr__(self, "creep_decay", make_creep_decay(self.creep_decay))

    @property
    def free(self):
        return tuple(p for p in self.params if p.free)

    def names(self):
        """Names of the free parameters, in θ order."""
        return [p.name for p in self.free]

    def index(self, name):
        for i, p in enumerate(self.params):
            if p.name == name:
                return i
        raise KeyError(name)

    def theta0(self):
        return jnp.asarray([p.to_theta(p.value) for p in self.free], float)

    def theta_of(self, values: dict):
        """θ for a dict of physical values of the free parameters."""
        return jnp.asarray([p.to_theta(values[p.name]) for p in self.free], float)

    def fixed_values(self):
        """Values of the fixed parameters, in parameter order (a traced argument of the fit,
        so that refits with other fixed values reuse the compiled objective)."""
        return jnp.asarray([p.value for p in self.params if not p.free], float)

    def values(self, theta, fixed=None) -> dict:
        """Physical values (JAX scalars) of every parameter, fixed ones included."""
        fixed = self.fixed_values() if fixed is None else fixed
        out, i, j = {}, 0, 0
        for p in self.params:
            if p.free:
                out[p.name] = p.from_theta(theta[i])
                i += 1
            else:
                out[p.name] = fixed[j]
                j += 1
        return out

    def priors(self):
        """(index, mean, sd) arrays of the parameters with a Gaussian prior, in parameter order."""
        k = [i for i, p in enumerate(self.params) if p.prior is not None]
        mu = np.asarray([self.params[i].prior[0] for i in k], float)
        sd = np.asarray([self.params[i].prior[1] for i in k], float)
        return k, mu, sd

    def with_fixed(self, name, value):
        """The same parametrisation with ``name`` fixed at ``value`` (profile likelihoods)."""
        ps = tuple(
            replace(p, free=False, value=float(value)) if p.name == name else p for p in self.params
        )
        return replace(self, params=ps)

    def with_values(self, values: dict):
        """The same parametrisation started from the physical ``values`` (a dict by name)."""
        ps = tuple(
            replace(p, value=float(values[p.name])) if p.name in values else p for p in self.params
        )
        return replace(self, params=ps)

    def _key(self, base, cond, shared):
        return parameter_name(base, None if shared or len(self.conditions) == 1 else cond)

    def lambda_names(self, cond):
        return [self._key(f"Lambda[{k:g}]", cond, self.share_lambda) for k in self.lambda_knots]

    def creep_names(self, cond):
        """Names of (ε, the decay length's parameter) for condition ``cond``."""
        names = (CREEP_NAMES[0], self.creep_decay.parameter)
        return [self._key(n, cond, self.share_creep) for n in names]

    def prefactor_names(self, cond):
        """Names of (k_D, k_p) for condition ``cond``."""
        return [
            self._key(n, cond, self.share_prefactors)
            for n in ("diffusion_prefactor", "percolation_prefactor")
        ]

    def us_names(self, cond):
        """Names of condition ``cond``'s own u_s parameters (none for a carried surface)."""
        return self.surface.condition_names(self, cond)

    def lambda_profile(self, vals, cond):
        return Spline(self.lambda_knots, jnp.stack([vals[n] for n in self.lambda_names(cond)]))

    def with_inputs(self, vals: dict, base: DrumModel, cond: str | None, d):
        """(``vals``, ``base``) with the drum inputs of the condition moved by
        d = (Δrpm in rev/min, Δfill, Δξ in degrees): what a measured input's error does to a
        prediction. A condition's fill parameter, where it has one, takes the fill's share."""
        flow = base.flow
        base = eqx.tree_at(
            lambda m: (m.flow.geometry.fill, m.flow.omega, m.repose_angle),
            base,
            (
                flow.geometry.fill + d[1],
                flow.omega + d[0] * (2.0 * jnp.pi / 60.0),
                base.repose_angle + jnp.deg2rad(d[2]),
            ),
        )
        vals = dict(vals)
        if "rpm" in vals:
            vals["rpm"] = vals["rpm"] + d[0]
        key = self._key("fill", cond, False) if cond is not None else None
        if key in vals:
            vals[key] = vals[key] + d[1]
        return vals, base

    def apply(self, vals: dict, base: DrumModel, cond: str | None = None, *, anchor=True):
        """``base`` with the physical values ``vals`` applied; returns (model, names applied).

        The one map from fitted values to a model, used by fit, predict and sensitivity. The
        material-level values (shared k_D, k_p, Λ and creep) always apply. With ``cond`` (a
        condition of this parametrisation) its own values apply too, fixed or free: Λ, the
        creep or the prefactors when not shared, u_m or the u_s knots, and the fill. An
        ``rpm`` entry in ``vals`` sets ω. With the Froude exponents (:data:`FROUDE_NAMES`)
        k_D and k_p are scaled to the model's Fr. ``anchor`` False leaves an anchored layer
        rheology unresolved, for :func:`anchor_layers` to resolve many models at once."""
        if cond is not None and cond not in self.conditions:
            raise InputError(
                f"condition {cond!r}: no such condition in the fit ({', '.join(self.conditions)})"
            )
        applied = []
        geo, flow = base.geometry, base.flow
        omega = flow.omega
        if "rpm" in vals:
            omega = vals["rpm"] * (2.0 * jnp.pi / 60.0)
            applied.append("rpm")
        fill_key = self._key("fill", cond, False) if cond is not None else None
        if fill_key in vals:
            geo = DrumGeometry(geo.radius, vals[fill_key])
            applied.append(fill_key)
        lam = flow.Lambda
        if self.share_lambda or cond is not None:
            names = self.lambda_names(cond or self.conditions[0])
            lam = self.lambda_profile(vals, cond or self.conditions[0])
            applied += names
        creep = flow.creep
        if self.share_creep or cond is not None:
            names = self.creep_names(cond or self.conditions[0])
            if names[0] in vals:
                creep = self.creep_decay.creep(vals[names[0]], vals[names[1]], base.material)
                applied += names
        us, floor = flow.surface_velocity, flow.surface_floor
        made = self.surface.surface_velocity(self, vals, base, geo, omega, cond)
        if made is not None:
            us, floor = made[0], self.surface_floor
            applied += made[1]
        flow = make_flow(geo, omega, lam, us, floor, creep)
        if anchor and _anchored(flow):
            # Anchored once per model: each layer evaluation would repeat the mid-chord root.
            flow = _resolve_anchor(flow)
        m = eqx.tree_at(lambda m: m.flow, base, flow, is_leaf=lambda x: x is None)
        kd, kp = base.diffusion.prefactor, base.percolation.prefactor
        names = []
        if self.share_prefactors or cond is not None:
            # Without a condition, per-condition prefactors cannot apply: the base's stay.
            names = self.prefactor_names(cond or self.conditions[0])
            kd, kp = vals[names[0]], vals[names[1]]
        if FROUDE_NAMES[0] in vals:
            # Shared laws in the condition's own Fr: they carry to a new condition too.
            kd = kd * froude_factor(geo, omega, vals[FROUDE_NAMES[0]])
            kp = kp * froude_factor(geo, omega, vals[FROUDE_NAMES[1]])
            applied += list(FROUDE_NAMES)
        m = eqx.tree_at(lambda m: (m.diffusion.prefactor, m.percolation.prefactor), m, (kd, kp))
        return m, applied + names

    def to_dict(self):
        """The parametrisation as JSON-ready data; :meth:`from_dict` inverts it."""
        return {
            "conditions": list(self.conditions),
            "lambda_knots": list(self.lambda_knots),
            "lambda_min": self.lambda_min,
            "surface_velocity": self.surface.name,
            "us_knots": list(self.us_knots),
            "share_lambda": self.share_lambda,
            "surface_floor": self.surface_floor,
            "share_creep": self.share_creep,
            "share_prefactors": self.share_prefactors,
            "creep_decay": self.creep_decay.name,
            "groups": {p.name: p.group for p in self.params},
            "condition_of": {p.name: p.condition for p in self.params},
            "params": [p.to_dict() for p in self.params],
        }

    @classmethod
    def from_dict(cls, d):
        """Inverse of :meth:`to_dict`. A params.json written before ``params`` was recorded
        gives the structure only (enough for :meth:`apply`); one written before the floor
        existed had none."""
        return cls(
            tuple(Param.from_dict(p) for p in d.get("params", ())),
            tuple(d["conditions"]),
            tuple(float(k) for k in d["lambda_knots"]),
            float(d["lambda_min"]),
            d["surface_velocity"],
            tuple(float(k) for k in d["us_knots"]),
            bool(d["share_lambda"]),
            bool(d.get("surface_floor", False)),
            bool(d.get("share_creep", True)),
            bool(d.get("share_prefactors", True)),
            # Files from before the choice: the creep decayed over a fraction of the depth.
            d.get("creep_decay", "passive_depth"),
        )

    def repose_offset(self, vals, cond):
        """Repose-angle offset (rad) of the model's bed frame from the analysed one: a Python
        float where it is pinned (the observation operators then know the frame is unturned),
        else traced."""
        key = self._key("repose_offset_deg", cond, False)
        p = self.params[self.index(key)]
        if p.pinned:
            return math.radians(p.value)
        return jnp.deg2rad(vals[key])


def _condition_params(probe: Parametrisation, cname, base: DrumModel, with_creep):
    """One condition's parameters, started from its base model: the Λ knots, its u_s (a u_m
    or knots), the repose offset, the fill and, ``with_creep``, the creep (shared names where
    ``probe`` shares them, so that later conditions repeat them)."""
    flow = base.flow
    lam_cond = None if probe.share_lambda else cname
    lam0 = np.clip(
        np.asarray(flow.Lambda(jnp.asarray(probe.lambda_knots))),
        probe.lambda_min + 1e-3,
        1 - 1e-3,
    )
    for n, v in zip(probe.lambda_names(cname), lam0, strict=True):
        yield Param(n, float(v), "logit", "Lambda", lam_cond, probe.lambda_min, 1.0)
    yield from probe.surface.condition_params(probe, cname, base)
    yield Param(
        probe._key("repose_offset_deg", cname, False), 0.0, "identity", "repose_offset", cname
    )
    fill = float(base.geometry.fill)
    yield Param(probe._key("fill", cname, False), fill, "logit", "fill", cname, *FILL_BOUNDS)
    if with_creep:
        cond = None if probe.share_creep else cname
        yield from _creep_params(probe.creep_names(cname), base, cond, probe.creep_decay)


def _prefactor_params(probe: Parametrisation, conditions, free):
    """k_D and k_p (shared or per condition, started from each base model) and, where
    ``free`` names them, the Froude exponents of their laws."""
    for cname, base in conditions:
        kd, kp = probe.prefactor_names(cname)
        cond = None if probe.share_prefactors else cname
        yield Param(kd, float(base.diffusion.prefactor), "log", "diffusion_prefactor", cond, 0.0)
        yield Param(
            kp, float(base.percolation.prefactor), "log", "percolation_prefactor", cond, 0.0
        )
    if "prefactor_froude" in free or any(n in free for n in FROUDE_NAMES):
        for n in FROUDE_NAMES:
            yield Param(n, 0.0, "identity", "prefactor_froude", None)


def _freed(ps, free, fixed):
    """``ps`` with ``free`` set from the groups or names in ``free`` less those in ``fixed``;
    a repose offset that is not fitted is pinned at the analysed frame's zero."""
    names = {p.name for p in ps}
    for entry in (*free, *fixed):
        if entry not in GROUPS and entry not in names:
            raise InputError(
                f"unknown parameter {entry!r}: use a group ({', '.join(GROUPS)}) or a name "
                f"({', '.join(sorted(names))})"
            )

    def named(p, entries):
        return any(e == p.group or e == p.name for e in entries)

    out = []
    for p in ps:
        is_free = named(p, free) and not named(p, fixed)
        out.append(replace(p, free=is_free, pinned=p.group == "repose_offset" and not is_free))
    return out


def _with_priors(ps, priors):
    """``ps`` with their Gaussian priors (name -> (mean, sd)); every start value checked."""
    priors = dict(priors or {})
    names = {p.name for p in ps}
    for name, (mu, sd) in priors.items():
        if name not in names:
            raise InputError(f"prior on unknown parameter {name!r}")
        if not (np.isfinite(mu) and np.isfinite(sd) and sd > 0):
            raise InputError(f"prior on {name}: need a finite mean and sd > 0, got {mu}, {sd}")
    out = [
        replace(p, prior=tuple(map(float, priors[p.name]))) if p.name in priors else p for p in ps
    ]
    for p in out:
        err = p.check_value(p.value)
        if err:
            raise InputError(f"start value {err}")
    return out


def build_parametrisation(
    conditions,
    *,
    lambda_knots=(0.1, 0.3, 0.5, 0.7, 0.9),
    lambda_min=0.34,
    surface="paper",
    us_knots=(0.1, 0.3, 0.5, 0.7, 0.9),
    share_lambda=True,
    free=("Lambda", "u_s"),
    fixed=(),
    priors=None,
    surface_floor=None,
    share_creep=True,
    share_prefactors=True,
    creep_decay="diameters",
) -> Parametrisation:
    """Parameters for ``conditions`` (a sequence of (name, base DrumModel)). Start values come
    from the base models; ``surface_floor`` (None: as the base models have it) keeps the
    velocity maximum at the surface. A creep (see ``CREEP_NAMES``) is fitted where a base
    model has one or ``free`` names the group "creep". ``free`` and ``fixed`` list groups
    (see ``GROUPS``) or parameter names; ``priors`` maps names to (mean, sd).
    ``creep_decay`` (a key of :data:`CREEP_DECAYS`) says how the creep's decay length is
    fitted. Raises ValueError for unknown names."""
    surface = make_surface(surface)
    creep_decay = make_creep_decay(creep_decay)
    names = tuple(c for c, _ in conditions)
    if len(set(names)) != len(names):
        raise InputError(f"condition names must be distinct: {list(names)}")
    floor = all(b.flow.surface_floor for _, b in conditions)
    floor = floor if surface_floor is None else bool(surface_floor)
    probe = Parametrisation(
        (),
        names,
        tuple(lambda_knots),
        lambda_min,
        surface,
        tuple(us_knots),
        share_lambda,
        floor,
        bool(share_creep),
        bool(share_prefactors),
        creep_decay,
    )
    # A creep is fitted where a base model has one or ``free`` asks for it.
    with_creep = any(n in free for n in ("creep", *CREEP_NAMES)) or any(
        b.flow.creep is not None for _, b in conditions
    )
    found = {}
    for cname, base in conditions:
        for p in _condition_params(probe, cname, base, with_creep):
            found.setdefault(p.name, p)
    for p in surface.shared_params(conditions):
        found.setdefault(p.name, p)
    for p in _prefactor_params(probe, conditions, free):
        found.setdefault(p.name, p)
    out = _with_priors(_freed(list(found.values()), free, fixed), priors)
    par = replace(probe, params=tuple(out))
    if not par.free:
        raise InputError("all parameters are fixed: free at least one (see [fit] free)")
    return par


def stack_trees(trees):
    """Pytrees of one structure stacked leaf by leaf along a new leading axis."""
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)


def structure_key(tree):
    """What pytrees must share for :func:`stack_trees`: their structure and leaf shapes."""
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple(np.shape(a) for a in leaves)


def _anchored(flow) -> bool:
    us = flow.surface_velocity
    return isinstance(us, LayerRheology) and us.anchored


def _resolve_anchor(flow):
    return eqx.tree_at(lambda f: f.surface_velocity, flow, flow.surface_velocity.local(flow))


def anchor_layers(models):
    """``models`` with each anchored layer rheology resolved to its local law (the mid-chord
    root of :meth:`~drumjax.rheology.LayerRheology.local`), through one ``vmap`` over the
    models whose flows share a structure: one copy of that root in a compiled program, not
    one per condition."""
    groups = {}
    for i, m in enumerate(models):
        if _anchored(m.flow):
            groups.setdefault(structure_key(m.flow), []).append(i)
    out = list(models)
    for idx in groups.values():
        if len(idx) == 1:
            flows = [_resolve_anchor(models[idx[0]].flow)]
        else:
            done = jax.vmap(_resolve_anchor)(stack_trees([models[i].flow for i in idx]))
            flows = [jax.tree.map(lambda a, j=j: a[j], done) for j in range(len(idx))]
        for i, f in zip(idx, flows, strict=True):
            out[i] = eqx.tree_at(lambda m: m.flow, models[i], f)
    return out
