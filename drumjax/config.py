"""TOML configuration of a drum condition: validation with clear errors, and model assembly.

Units are in the key names (``_m``, ``_deg``, ``_kg_m3``, ``_m_s``); everything is converted to SI
radians/metres here, at the I/O boundary. Unknown keys are errors, so typos are caught.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from .closures import DIFFUSIONS, PERCOLATIONS, Material, PackingConstants
from .flow import FlowError, PassiveCreep, check_flow, make_flow
from .geometry import DrumGeometry, rpm_to_omega
from .model import DrumModel
from .profiles import PaperSurfaceVelocity, Spline
from .rheology import LayerRheology, mixture_diameter
from .schema import (  # noqa: F401  (re-exported: the schema's home was here)
    CONFIG_SCHEMA,
    ConfigError,
    Key,
    SectionsConfig,
    read_toml,
    section_class,
    validate_config,
    validate_sections,
)
from .segregation.options import DEFAULT_OPTIONS, SegregationOptions
from .transfer import SurfaceVelocityLaw

__all__ = [
    "ModelConfig",
    "surface_law",
    "CONFIG_SURFACES",
    "ConfigError",
    "load_config",
    "model_from_config",
    "load_model",
    "segregation_options",
    "CONFIG_SCHEMA",
]


_SECTION_DOCS = {
    "drum": "[drum]: radius, fill, speed, repose angle, sense and the inputs' ±1σ.",
    "material": "[material]: the two bead sizes, C_f0, the beads' density and collisions.",
    "flow": "[flow]: the velocity model, Λ(x), the surface velocity and the creep.",
    "closures": "[closures]: the percolation and diffusion closures and their prefactors.",
    "segregation": "[segregation]: whether and on which grid and scheme Eq. 1 is solved.",
    "prediction": "[prediction]: what predict reads as the observed surface layer.",
    "sensitivity": "[sensitivity]: the inputs and the sweep of `drumjax sensitivity`.",
    "packing": "[packing]: the packing constants of the percolation closure.",
}
#: One frozen section class per [section] of a model config, attributes from the schema.
MODEL_SECTIONS = {
    name: section_class(f"{name.capitalize()}Section", keys, _SECTION_DOCS[name], __name__)
    for name, keys in CONFIG_SCHEMA.items()
}


@dataclasses.dataclass(frozen=True, eq=True)
class ModelConfig(SectionsConfig):
    """A validated model config as typed, frozen sections (one attribute per schema key, in
    the keys' units), and its optional name and description. It reads as a mapping too."""

    drum: object
    material: object
    flow: object
    closures: object
    segregation: object
    prediction: object
    sensitivity: object
    packing: object
    name: str | None = None
    description: str | None = None

    __hash__ = None

    @classmethod
    def of(cls, cfg) -> ModelConfig:
        """``cfg`` itself, or the settings of a validated config table
        (:func:`~drumjax.schema.validate_config`)."""
        if isinstance(cfg, cls):
            return cfg
        sections = {k: MODEL_SECTIONS[k].of(cfg.get(k)) for k in CONFIG_SCHEMA}
        return cls(**sections, name=cfg.get("name"), description=cfg.get("description"))

    def to_dict(self) -> dict:
        """The config as plain tables."""
        out = {k: getattr(self, k).to_dict() for k in CONFIG_SCHEMA}
        out.update({k: getattr(self, k) for k in ("name", "description") if getattr(self, k)})
        return out


def load_config(path) -> dict:
    """Read and validate a TOML config file."""
    return validate_config(read_toml(path), str(path))


def _knot_profile(where, fl, kname, vname, low=None, high=None):
    knots, values = getattr(fl, kname), getattr(fl, vname)
    if knots is None or values is None:
        raise ConfigError(f"{where}: {kname} and {vname} must be given together")
    if len(knots) != len(values):
        raise ConfigError(
            f"{where}: {kname} has {len(knots)} entries but {vname} has {len(values)}"
        )
    for k in knots:
        if not 0.0 <= k <= 1.0:
            raise ConfigError(f"{where}: {kname} entry {k} is outside [0, 1] (knots are x/2L)")
    for v in values:
        if (low is not None and v <= low) or (high is not None and v >= high):
            raise ConfigError(f"{where}: {vname} entry {v} must lie in ({low}, {high})")
    try:
        return Spline(knots, values)
    except ValueError as exc:
        raise ConfigError(f"{where}: {kname}: {exc}") from None


def surface_law(cfg, source: str = "<config>"):
    """The u_m law of [flow] surface_velocity = "law", or None for another u_s."""
    fl = ModelConfig.of(cfg).flow
    if fl.profile != "surface_velocity" or fl.surface_velocity != "law":
        return None
    for k in ("u_law_ref_m_s", "u_law_exponent"):
        if fl[k] is None:
            raise ConfigError(f"{source}: [flow] surface_velocity = 'law' needs {k}")
    return SurfaceVelocityLaw(fl.u_law_ref_m_s, fl.u_law_exponent, fl.u_law_fill_exponent)


def _lambda_of(fl, where: str):
    """Λ of a [flow] section: one number, or a spline through Lambda_knots/Lambda_values."""
    if fl.Lambda is not None and fl.Lambda_knots is not None:
        raise ConfigError(f"{where}: give either Lambda or Lambda_knots/Lambda_values, not both")
    if fl.Lambda is not None:
        return fl.Lambda
    if fl.Lambda_knots is not None or fl.Lambda_values is not None:
        return _knot_profile(where, fl, "Lambda_knots", "Lambda_values", 0.0, 1.0)
    raise ConfigError(f"{where}: missing Lambda (or Lambda_knots and Lambda_values)")


class ConfigSurface:
    """A [flow] surface_velocity choice: the u_s(x) it builds from the config, with the
    keys it needs checked here, where the choice is."""

    name: str

    def build(self, cfg: ModelConfig, geometry, omega, where: str, source: str):
        raise NotImplementedError


class _PaperShape(ConfigSurface):
    """u_m_m_s times the paper's Fig. 9 shape."""

    name = "paper"

    def build(self, cfg, geometry, omega, where, source):
        u_m = cfg.flow.u_m_m_s
        if u_m is None:
            raise ConfigError(f"{where}: profile = 'surface_velocity' needs u_m_m_s")
        return PaperSurfaceVelocity(u_m)


class _LawShape(ConfigSurface):
    """u_m from the u_law_* keys at this drum's speed, radius and fill, times that shape."""

    name = "law"

    def build(self, cfg, geometry, omega, where, source):
        return surface_law(cfg, source).surface_velocity(geometry, omega)


class _LayerRheology(ConfigSurface):
    """u_s(x) from the layer's shear-rate law and Eq. 5 at this drum, ξ and bead size."""

    name = "rheology"

    def build(self, cfg, geometry, omega, where, source):
        mat, fl = cfg.material, cfg.flow
        if fl.layer_shear_coefficient is None:
            raise ConfigError(
                f"{where}: surface_velocity = 'rheology' needs layer_shear_coefficient"
            )
        return LayerRheology(
            fl.layer_shear_coefficient,
            fl.layer_shear_exponent,
            mixture_diameter(mat.d_small_m, mat.d_large_m, mat.fines_fraction),
            math.radians(repose_angle_deg(cfg, source)),
        )


class _KnotCurve(ConfigSurface):
    """A spline through us_values_m_s on us_knots."""

    name = "knots"

    def build(self, cfg, geometry, omega, where, source):
        return _knot_profile(where, cfg.flow, "us_knots", "us_values_m_s", low=None)


#: The [flow] surface_velocity choices, by name.
CONFIG_SURFACES = {c.name: c() for c in (_PaperShape, _LawShape, _LayerRheology, _KnotCurve)}


def _surface_of(cfg: ModelConfig, geometry, omega, where: str, source: str):
    """u_s(x) of a [flow] section, or None for the low-speed profile."""
    fl = cfg.flow
    if fl.profile != "surface_velocity":
        return None
    return CONFIG_SURFACES[fl.surface_velocity].build(cfg, geometry, omega, where, source)


def _creep_of(fl, mat, where: str):
    """The [flow] section's creeping passive region, or None for the rigid bed."""
    if not fl.creep_slip > 0.0:
        return None
    frac, n = fl.creep_depth_fraction, fl.creep_decay_diameters
    if (frac is None) == (n is None):
        raise ConfigError(
            f"{where}: creep_slip = {fl.creep_slip} needs one of creep_depth_fraction "
            f"and creep_decay_diameters (got {frac} and {n})"
        )
    d = mixture_diameter(mat.d_small_m, mat.d_large_m, mat.fines_fraction)
    return PassiveCreep(
        fl.creep_slip, depth_fraction=frac, decay_length=None if n is None else n * d
    )


def _material_of(mat, pk) -> Material:
    """The [material] and [packing] sections as a :class:`Material` (SI)."""
    return Material(
        d_small=mat.d_small_m,
        d_large=mat.d_large_m,
        fines_fraction=mat.fines_fraction,
        particle_density=mat.particle_density_kg_m3,
        restitution=mat.restitution,
        friction=mat.friction,
        drag_coefficient=mat.drag_coefficient,
        fluid_density=mat.fluid_density_kg_m3,
        packing=PackingConstants(pk.m_over_n, pk.k_av, pk.k_lt, pk.e_bar),
    )


def repose_angle_deg(cfg, source: str = "<config>") -> float:
    """The config's [drum] repose angle ξ (degrees), which every model needs."""
    xi = ModelConfig.of(cfg).drum.repose_angle_deg
    if xi is None:
        raise ConfigError(
            f"{source}: [drum] repose_angle_deg is missing: give the measured dynamic repose "
            "angle (degrees), or predict it with `drumjax predict --params` of a μ(I) fit"
        )
    return xi


def model_from_config(cfg, source: str = "<config>") -> DrumModel:
    """Assemble and check a :class:`DrumModel` from a validated config (a table or
    :class:`ModelConfig`)."""
    cfg = ModelConfig.of(cfg)
    drum, mat, fl, clo, pk = cfg.drum, cfg.material, cfg.flow, cfg.closures, cfg.packing
    where = f"{source}: [flow]"
    geometry = DrumGeometry(drum.radius_m, drum.fill)
    omega = rpm_to_omega(drum.rpm)
    lam = _lambda_of(fl, where)
    us = _surface_of(cfg, geometry, omega, where, source)
    creep = _creep_of(fl, mat, where)
    flow = make_flow(
        geometry, omega, lam, us, surface_floor=us is not None and fl.surface_floor, creep=creep
    )
    try:
        check_flow(flow)
    except FlowError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    material = _material_of(mat, pk)
    percolation = PERCOLATIONS[clo.percolation](material, clo.percolation_prefactor)
    diffusion = DIFFUSIONS[clo.diffusion](material, clo.diffusion_prefactor)
    k = float(diffusion.coefficient())
    if not (k > 0.0 and math.isfinite(k)):
        raise ConfigError(
            f"{source}: [material] restitution = {mat.restitution}, friction = "
            f"{mat.friction}: the Eq. 8e denominator is not positive, so D_y is undefined"
        )
    beta = mat.internal_friction_angle_deg
    return DrumModel(
        flow=flow,
        material=material,
        percolation=percolation,
        diffusion=diffusion,
        repose_angle=jnp.deg2rad(repose_angle_deg(cfg, source)),
        friction_angle=None if beta is None else jnp.deg2rad(beta),
    )


def segregation_options(cfg, source: str = "<config>") -> SegregationOptions:
    """The solver options of a validated config's ``[segregation]`` section."""
    sc = ModelConfig.of(cfg).segregation
    keys = ("nx", "n_active", "n_passive", "scheme", "boundary", "stretching")
    try:
        return DEFAULT_OPTIONS.replace(**{k: getattr(sc, k) for k in keys})
    except ValueError as exc:
        raise ConfigError(f"{source}: [segregation] {exc}") from None


def load_model(path) -> tuple[DrumModel, dict]:
    """Read, validate and assemble the model of a TOML config file."""
    cfg = load_config(path)
    return model_from_config(cfg, str(path)), cfg
