"""TOML configuration of a drum condition: validation with clear errors, and model assembly.

Units are in the key names (``_m``, ``_deg``, ``_kg_m3``, ``_m_s``); everything is converted to SI
radians/metres here, at the I/O boundary. Unknown keys are errors, so typos are caught.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp

from .closures import (
    M_OVER_N,
    DingDiffusion,
    FanDiffusion,
    Material,
    PackingConstants,
    SavageLunPercolation,
    SchlickPercolation,
)
from .errors import InputError, read_text
from .flow import FlowError, check_flow, make_flow
from .geometry import DrumGeometry, rpm_to_omega
from .model import DrumModel
from .profiles import PaperSurfaceVelocity, Spline
from .segregation.boundaries import BOUNDARIES
from .segregation.options import DEFAULT_OPTIONS, STRETCHINGS, SegregationOptions
from .segregation.schemes import SCHEMES

__all__ = ["ConfigError", "load_config", "model_from_config", "load_model", "CONFIG_SCHEMA"]


class ConfigError(InputError):
    """A configuration file is missing a key, has an unknown key, or holds an invalid value."""


@dataclass(frozen=True)
class Key:
    kind: str  # "number", "integer", "bool", "string", "numbers"
    required: bool = False
    default: object = None
    low: float | None = None
    high: float | None = None
    open_low: bool = True
    open_high: bool = True
    choices: tuple = ()
    doc: str = ""


#: Every accepted key: section -> key -> Key. Used for validation and the config reference.
CONFIG_SCHEMA: dict[str, dict[str, Key]] = {
    "drum": {
        "radius_m": Key("number", True, low=0.0, doc="drum inner radius R (m)"),
        "fill": Key("number", True, low=0.0, high=0.5, doc="volumetric fill f, in (0, 0.5)"),
        "rpm": Key("number", True, low=0.0, doc="rotational speed (rev/min)"),
        "repose_angle_deg": Key(
            "number", True, low=0.0, high=90.0, doc="dynamic repose angle ξ (degrees)"
        ),
        "sense": Key("string", default="ccw", choices=("ccw", "cw"), doc="sense of rotation"),
    },
    "material": {
        "d_small_m": Key("number", True, low=0.0, doc="small-particle diameter (m)"),
        "d_large_m": Key("number", True, low=0.0, doc="large-particle diameter (m)"),
        "fines_fraction": Key(
            "number", True, low=0.0, high=1.0, doc="C_f0, volume fraction of small particles"
        ),
        "particle_density_kg_m3": Key("number", default=2900.0, low=0.0, doc="ρ_p (kg/m³)"),
        "restitution": Key("number", default=0.9, low=0.0, high=1.0, open_high=False, doc="e_p"),
        "friction": Key("number", default=0.15, low=0.0, open_low=False, doc="μ_p, kinetic"),
        "drag_coefficient": Key("number", default=0.44, low=0.0, open_low=False, doc="C_D"),
        "fluid_density_kg_m3": Key(
            "number", default=1.2, low=0.0, open_low=False, doc="interstitial fluid ρ_f (kg/m³)"
        ),
        "internal_friction_angle_deg": Key(
            "number", low=0.0, high=90.0, doc="β for the Eq. 6 residual (degrees); optional"
        ),
    },
    "flow": {
        "profile": Key(
            "string",
            default="low_speed",
            choices=("low_speed", "surface_velocity"),
            doc="Eq. 10/10a (du/dy = 0 at the surface) or Eq. 10b/10c (given u_s)",
        ),
        "Lambda": Key("number", low=0.0, high=1.0, doc="constant Λ = α/δ, in (0, 1)"),
        "Lambda_knots": Key("numbers", doc="x/2L knots of a spline Λ(x)"),
        "Lambda_values": Key("numbers", doc="Λ at those knots"),
        "surface_velocity": Key(
            "string", default="paper", choices=("paper", "knots"), doc="u_s(x) shape"
        ),
        "u_m_m_s": Key("number", low=0.0, doc="mid-chord surface velocity u_m (m/s)"),
        "us_knots": Key("numbers", doc="x/2L knots of a spline u_s(x)"),
        "us_values_m_s": Key("numbers", doc="u_s at those knots (m/s)"),
    },
    "closures": {
        "percolation": Key(
            "string", default="savage_lun", choices=("savage_lun", "schlick"), doc="v_p closure"
        ),
        "diffusion": Key("string", default="ding", choices=("ding", "fan"), doc="D_y closure"),
        "percolation_prefactor": Key("number", default=1.0, low=0.0, doc="k_p"),
        "diffusion_prefactor": Key("number", default=1.0, low=0.0, doc="k_D"),
    },
    "segregation": {
        "solve": Key("bool", default=True, doc="solve the steady Eq. 1 in `drumjax predict`"),
        "scheme": Key(
            "string",
            default=DEFAULT_OPTIONS.scheme.name,
            choices=tuple(SCHEMES),
            doc="advection: κ = 1/3 limited in the passive region only (bounded), unlimited "
            "κ = 1/3, κ = 1/3 limited everywhere, or the paper's upwind (Eq. 11)",
        ),
        "boundary": Key(
            "string",
            default=DEFAULT_OPTIONS.boundary.name,
            choices=tuple(BOUNDARIES),
            doc="no fines cross the surface and the wall, or the paper's Eq. 9 (C = 0 there; "
            "the fines lost are returned uniformly, keeping C_f0 × bed area)",
        ),
        "stretching": Key(
            "string",
            default=DEFAULT_OPTIONS.stretching.to_dict()["kind"],
            choices=tuple(STRETCHINGS),
            doc="rows clustered toward the interface y = δ(x) by the fines layer length "
            "ℓ = D/v_p (see docs/segregation.md), or uniform",
        ),
        "nx": Key(
            "integer", default=DEFAULT_OPTIONS.nx, low=4, high=4096, doc="columns along the chord"
        ),
        "n_active": Key(
            "integer", default=DEFAULT_OPTIONS.n_active, low=2, high=1024, doc="cells across δ(x)"
        ),
        "n_passive": Key(
            "integer",
            default=DEFAULT_OPTIONS.n_passive,
            low=2,
            high=1024,
            doc="cells from δ to H_w",
        ),
    },
    "sensitivity": {
        "inputs": Key(
            "strings",
            doc="inputs to differentiate in `drumjax sensitivity` (default: all; see "
            "drumjax.sensitivity)",
        ),
        "lambda_knots": Key(
            "numbers", default=[0.1, 0.3, 0.5, 0.7, 0.9], doc="x/2L knots at which Λ is varied"
        ),
        "sweep_rpm": Key("numbers", doc="rpm values of the sweep (default 0.5, 1, 1.5 × rpm)"),
        "sweep_fines_fraction": Key(
            "numbers",
            default=[0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4],
            doc="C_f0 values of the sweep",
        ),
    },
    "packing": {
        "m_over_n": Key("number", default=M_OVER_N, low=0.0, doc="M/N"),
        "k_av": Key("number", default=1.0, low=0.0, doc="k_AV"),
        "k_lt": Key("number", default=1.0, low=0.0, doc="k_LT"),
        "e_bar": Key("number", default=0.4, low=0.0, doc="Ē, mean void diameter ratio"),
    },
}

_REQUIRED_SECTIONS = ("drum", "material")


def _check_value(where: str, key: str, spec: Key, value):
    def fail(reason):
        raise ConfigError(f"{where}: {key} = {value!r}: {reason}")

    if spec.kind == "number":
        if isinstance(value, bool) or not isinstance(value, int | float):
            fail("expected a number")
        value = float(value)
        if not math.isfinite(value):
            fail("must be finite")
        if spec.low is not None and (value <= spec.low if spec.open_low else value < spec.low):
            fail(f"must be {'>' if spec.open_low else '>='} {spec.low}")
        if spec.high is not None and (value >= spec.high if spec.open_high else value > spec.high):
            fail(f"must be {'<' if spec.open_high else '<='} {spec.high}")
        return value
    if spec.kind == "integer":
        if isinstance(value, bool) or not isinstance(value, int):
            fail("expected an integer")
        if (spec.low is not None and value < spec.low) or (
            spec.high is not None and value > spec.high
        ):
            fail(f"must lie in [{spec.low:g}, {spec.high:g}]")
        return value
    if spec.kind == "bool":
        if not isinstance(value, bool):
            fail("expected true or false")
        return value
    if spec.kind == "string":
        if not isinstance(value, str):
            fail("expected a string")
        if spec.choices and value not in spec.choices:
            fail(f"must be one of {', '.join(spec.choices)}")
        return value
    if spec.kind == "strings":
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            fail("expected a non-empty list of strings")
        return list(value)
    if spec.kind == "numbers":
        if not isinstance(value, list) or not value:
            fail("expected a non-empty list of numbers")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                fail(f"element {v!r} is not a finite number")
            out.append(float(v))
        return out
    raise AssertionError(spec.kind)


def validate_sections(raw: dict, schema: dict, source: str, required=(), extra=()) -> dict:
    """Check ``raw`` against a section -> key -> :class:`Key` schema; fill in defaults."""
    out = {}
    for section in raw:
        if section not in schema and section not in extra:
            raise ConfigError(f"{source}: unknown section [{section}]; known: {', '.join(schema)}")
    for section in required:
        if section not in raw:
            raise ConfigError(f"{source}: missing section [{section}]")
    for section, keys in schema.items():
        given = raw.get(section, {})
        if not isinstance(given, dict):
            raise ConfigError(f"{source}: {section} must be a table [{section}]")
        for key in given:
            if key not in keys:
                raise ConfigError(
                    f"{source}: [{section}] unknown key {key!r}; known: {', '.join(keys)}"
                )
        sec = {}
        for key, spec in keys.items():
            if key in given:
                sec[key] = _check_value(f"{source}: [{section}]", key, spec, given[key])
            elif spec.required:
                raise ConfigError(f"{source}: [{section}] missing required key {key!r}")
            else:
                sec[key] = spec.default
        out[section] = sec
    return out


def read_toml(path) -> dict:
    """Parse a TOML file, with :class:`ConfigError` naming the file on failure."""
    path = Path(path)
    try:
        text = read_text(path, "TOML config")
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def validate_config(raw: dict, source: str = "<config>") -> dict:
    """Check ``raw`` against :data:`CONFIG_SCHEMA`; return it with defaults filled in."""
    out = validate_sections(raw, CONFIG_SCHEMA, source, _REQUIRED_SECTIONS, ("name", "description"))
    mat = out["material"]
    if mat["d_small_m"] >= mat["d_large_m"]:
        raise ConfigError(
            f"{source}: [material] d_small_m = {mat['d_small_m']} must be smaller than "
            f"d_large_m = {mat['d_large_m']}"
        )
    return out


def load_config(path) -> dict:
    """Read and validate a TOML config file."""
    return validate_config(read_toml(path), str(path))


def _knot_profile(where, fl, kname, vname, low=None, high=None):
    knots, values = fl.get(kname), fl.get(vname)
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


def model_from_config(cfg: dict, source: str = "<config>") -> DrumModel:
    """Assemble and check a :class:`DrumModel` from a validated config dict."""
    drum, mat, fl, clo, pk = (cfg[k] for k in ("drum", "material", "flow", "closures", "packing"))
    where = f"{source}: [flow]"
    geometry = DrumGeometry(drum["radius_m"], drum["fill"])
    omega = rpm_to_omega(drum["rpm"])
    if fl["Lambda"] is not None and fl["Lambda_knots"] is not None:
        raise ConfigError(f"{where}: give either Lambda or Lambda_knots/Lambda_values, not both")
    if fl["Lambda"] is not None:
        lam = fl["Lambda"]
    elif fl["Lambda_knots"] is not None or fl["Lambda_values"] is not None:
        lam = _knot_profile(where, fl, "Lambda_knots", "Lambda_values", 0.0, 1.0)
    else:
        raise ConfigError(f"{where}: missing Lambda (or Lambda_knots and Lambda_values)")
    us = None
    if fl["profile"] == "surface_velocity":
        if fl["surface_velocity"] == "paper":
            if fl["u_m_m_s"] is None:
                raise ConfigError(f"{where}: profile = 'surface_velocity' needs u_m_m_s")
            us = PaperSurfaceVelocity(fl["u_m_m_s"])
        else:
            us = _knot_profile(where, fl, "us_knots", "us_values_m_s", low=None)
    flow = make_flow(geometry, omega, lam, us)
    try:
        check_flow(flow)
    except FlowError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    packing = PackingConstants(pk["m_over_n"], pk["k_av"], pk["k_lt"], pk["e_bar"])
    material = Material(
        d_small=mat["d_small_m"],
        d_large=mat["d_large_m"],
        fines_fraction=mat["fines_fraction"],
        particle_density=mat["particle_density_kg_m3"],
        restitution=mat["restitution"],
        friction=mat["friction"],
        drag_coefficient=mat["drag_coefficient"],
        fluid_density=mat["fluid_density_kg_m3"],
        packing=packing,
    )
    perc_cls = SavageLunPercolation if clo["percolation"] == "savage_lun" else SchlickPercolation
    diff_cls = DingDiffusion if clo["diffusion"] == "ding" else FanDiffusion
    percolation = perc_cls(material, clo["percolation_prefactor"])
    diffusion = diff_cls(material, clo["diffusion_prefactor"])
    k = float(diffusion.coefficient())
    if not (k > 0.0 and math.isfinite(k)):
        raise ConfigError(
            f"{source}: [material] restitution = {mat['restitution']}, friction = "
            f"{mat['friction']}: the Eq. 8e denominator is not positive, so D_y is undefined"
        )
    beta = mat["internal_friction_angle_deg"]
    return DrumModel(
        flow=flow,
        material=material,
        percolation=percolation,
        diffusion=diffusion,
        repose_angle=jnp.deg2rad(drum["repose_angle_deg"]),
        friction_angle=None if beta is None else jnp.deg2rad(beta),
    )


def segregation_options(cfg: dict, source: str = "<config>") -> SegregationOptions:
    """The solver options of a validated config's ``[segregation]`` section."""
    sc = cfg["segregation"]
    keys = ("nx", "n_active", "n_passive", "scheme", "boundary", "stretching")
    try:
        return DEFAULT_OPTIONS.replace(**{k: sc[k] for k in keys})
    except ValueError as exc:
        raise ConfigError(f"{source}: [segregation] {exc}") from None


def load_model(path) -> tuple[DrumModel, dict]:
    """Read, validate and assemble the model of a TOML config file."""
    cfg = load_config(path)
    return model_from_config(cfg, str(path)), cfg
