"""One configuration schema for every verb: the keys, their types, bounds and defaults, and
the validator that checks a TOML file against them.

Each section is a ``key -> Key`` table. :func:`validate_sections` checks a parsed TOML against
one, with errors that name the file, the section, the key and the value; the cross-key checks
follow in :func:`validate_config` (model), :func:`validate_analysis` (``analyse``) and the fit
loader. ``scripts/make_config_reference.py`` turns the same tables into
``docs/config_reference.md`` and ``docs/config.schema.json``, so the documentation states the
bounds the code enforces.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from .closures import DIFFUSIONS, M_OVER_N, PERCOLATIONS
from .errors import InputError, read_text
from .flow import DELTA_THRESHOLD
from .segregation.boundaries import BOUNDARIES
from .segregation.options import DEFAULT_OPTIONS, STRETCHINGS
from .segregation.schemes import SCHEMES

__all__ = [
    "ConfigError",
    "Key",
    "CONFIG_SCHEMA",
    "FIT_SCHEMA",
    "CONDITION_SCHEMA",
    "ANALYSIS_SCHEMA",
    "RUN_SCHEMA",
    "OPTIMIZERS",
    "Choices",
    "Section",
    "SectionsConfig",
    "section_class",
    "file_units",
    "single_run",
    "GROUPS",
    "read_toml",
    "validate_sections",
    "validate_config",
    "validate_analysis",
    "json_schema",
]


class Choices:
    """The names of a registry of choice objects elsewhere in drumjax (``module.attr``, a dict
    name -> class), read on first use: the schema names no choice a second time, and loading
    it does not load the fit."""

    def __init__(self, module: str, attr: str):
        self.module, self.attr = module, attr

    def _names(self) -> tuple:
        import importlib

        return tuple(getattr(importlib.import_module(self.module), self.attr))

    def __iter__(self):
        return iter(self._names())

    def __len__(self):
        return len(self._names())

    def __contains__(self, name):
        return name in self._names()

    def __repr__(self):
        return f"Choices({self._names()!r})"


class Section(Mapping):
    """A validated config section, frozen. Read its keys as attributes; it reads as a mapping
    too (``section["key"]``, ``dict(section)``), so code written for the TOML's tables keeps
    working, but it cannot be written to."""

    def __getitem__(self, key):
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(self._keys())

    def __len__(self):
        return len(self._keys())

    @classmethod
    def _keys(cls) -> tuple:
        return tuple(cls._schema)

    @classmethod
    def of(cls, section):
        """``section`` itself, or the section of a validated table of its keys. A key the
        table lacks (one built by hand) takes the schema's default; a required one is an
        error."""
        if isinstance(section, cls):
            return section
        section = section or {}
        unknown = sorted(set(section) - set(cls._keys()))
        if unknown:
            raise KeyError(f"{cls.__name__}: unknown keys {unknown}")
        values = {}
        for k, key in cls._schema.items():
            if k not in section and key.required:
                raise KeyError(f"{cls.__name__}: the table lacks the required key {k}")
            values[k] = section.get(k, copy.deepcopy(key.default))
        return cls(**values)

    def replace(self, **changes):
        """A copy with ``changes`` (key = value)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The section as a plain table, in the schema's key order."""
        return {k: getattr(self, k) for k in self._keys()}


class SectionsConfig(Mapping):
    """The base of a frozen config dataclass whose fields are its sections (and optional
    values such as its source): it reads as a mapping of the fields that are not None, and a
    changed copy comes from ``replace``."""

    def __getitem__(self, key):
        if key not in self._fields() or getattr(self, key) is None:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return (k for k in self._fields() if getattr(self, k) is not None)

    def __len__(self):
        return sum(1 for _ in self)

    @classmethod
    def _fields(cls) -> tuple:
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **changes):
        """A copy with ``changes`` (field = value)."""
        return dataclasses.replace(self, **changes)


def file_units(fmt: str, time_unit, length_unit) -> tuple[str, str]:
    """The [data] (time, length) units, where not given: ms and mm for pept's files, else s
    and m."""
    pept = fmt == "pept"
    return time_unit or ("ms" if pept else "s"), length_unit or ("mm" if pept else "m")


def single_run(files, species, tracer_diameter_m) -> dict:
    """The one record of a config that gives its [data] files rather than [[data.run]]."""
    return {
        "files": files,
        "species": species,
        "tracer_diameter_m": tracer_diameter_m,
        "name": "run1",
    }


def section_class(name: str, keys: dict, doc: str, module: str = __name__) -> type:
    """A frozen :class:`Section` class with one attribute per key of ``keys`` (a schema
    section), in the schema's order."""
    cls = dataclasses.make_dataclass(
        name, [(k, object) for k in keys], bases=(Section,), frozen=True, eq=True
    )
    cls.__doc__ = doc
    cls.__module__ = module
    cls._schema = keys
    # A section holds lists (files, knots): equal by value, but not a dict key.
    cls.__hash__ = None
    return cls


#: Optimisers of ``drumjax fit``.
OPTIMIZERS = Choices("drumjax.fitting.optimisers", "OPTIMIZERS")
#: Where along the wall `drumjax analyse` measures ω.
OMEGA_BANDS = Choices("drumjax.pept.frame", "OMEGA_BANDS")
CENTRE_METHODS = Choices("drumjax.pept.frame", "CENTRE_METHODS")
CREEP_DECAYS = Choices("drumjax.fitting.parameters", "CREEP_DECAYS")
#: Parameter groups that ``[fit] free`` and ``fixed`` accept.
GROUPS = (
    "Lambda",
    "u_s",
    "diffusion_prefactor",
    "percolation_prefactor",
    "repose_offset",
    "fill",
    "u_law_fill",
    "creep",
    "prefactor_froude",
)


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


#: The ±1σ of the measured drum inputs, which `drumjax predict --params` and validate carry
#: into their bands (0: known exactly).
INPUT_SD_DOCS = {
    "rpm_sd": "±1σ of the measured speed (rev/min)",
    "fill_sd": "±1σ of the measured fill",
    "repose_angle_sd_deg": "±1σ of the measured repose angle (degrees)",
}

#: Every accepted key: section -> key -> Key. Used for validation and the config reference.
CONFIG_SCHEMA: dict[str, dict[str, Key]] = {
    "drum": {
        "radius_m": Key("number", True, low=0.0, doc="drum inner radius R (m)"),
        "fill": Key("number", True, low=0.0, high=0.5, doc="volumetric fill f, in (0, 0.5)"),
        "rpm": Key("number", True, low=0.0, doc="rotational speed (rev/min)"),
        "repose_angle_deg": Key(
            "number",
            low=0.0,
            high=90.0,
            doc="dynamic repose angle ξ (degrees); required, except by `predict --params` of a "
            "μ(I) fit, which predicts it where it is omitted",
        ),
        "sense": Key("string", default="ccw", choices=("ccw", "cw"), doc="sense of rotation"),
        **{
            k: Key("number", default=0.0, low=0.0, open_low=False, doc=doc)
            for k, doc in INPUT_SD_DOCS.items()
        },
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
            "string",
            default="paper",
            choices=Choices("drumjax.config", "CONFIG_SURFACES"),
            doc="u_s(x): u_m_m_s × the Fig. 9 shape; law: u_m from the u_law_* keys at this "
            "drum's speed, radius and fill, times that shape; rheology: from the layer's "
            "shear-rate law (layer_shear_* keys) and Eq. 5 at this drum, ξ and bead size; or a "
            "spline on us_knots",
        ),
        "layer_shear_coefficient": Key(
            "number",
            low=0.0,
            doc="rheology: c in (u_s + ω(h+δ))/δ · √(d/(g cosξ)) = c (δ/d)^β, d the mixture's "
            "volume-weighted mean diameter",
        ),
        "layer_shear_exponent": Key(
            "number", default=0.5, doc="rheology: β (1/2 is the μ(I) scaling, 0 a constant rate)"
        ),
        "u_law_ref_m_s": Key(
            "number", low=0.0, doc="law: u_m at q = ωL²/2 = 1e-3 m²/s and fill 0.25 (m/s)"
        ),
        "u_law_exponent": Key("number", doc="law: exponent b of q"),
        "u_law_fill_exponent": Key("number", default=0.0, doc="law: exponent c of fill/0.25"),
        "u_m_m_s": Key("number", low=0.0, doc="mid-chord surface velocity u_m (m/s)"),
        "us_knots": Key("numbers", doc="x/2L knots of a spline u_s(x)"),
        "us_values_m_s": Key("numbers", doc="u_s at those knots (m/s)"),
        "creep_slip": Key(
            "number",
            default=0.0,
            low=0.0,
            high=1.0,
            open_low=False,
            doc="creeping passive region: lag ε of the bed under δ as a fraction of its rigid "
            "speed ω(h+δ), decaying with depth over creep_depth_fraction of the passive depth "
            "H_w - δ or over creep_decay_diameters bead diameters, and zero on the wall; 0 is "
            "the rigid bed",
        ),
        "creep_depth_fraction": Key(
            "number",
            low=0.0,
            doc="decay length of the creep as a fraction λ of the passive depth H_w - δ; needs "
            "creep_slip > 0 (or give creep_decay_diameters)",
        ),
        "creep_decay_diameters": Key(
            "number",
            low=0.0,
            doc="decay length of the creep in the mixture's mean bead diameters, ℓ = n d; "
            "needs creep_slip > 0 (or give creep_depth_fraction)",
        ),
        "surface_floor": Key(
            "bool",
            default=True,
            doc="raise u_s smoothly to the zero-surface-shear value of Eq. 10 where it falls "
            "below (the velocity maximum stays at the surface); false rejects such a u_s",
        ),
    },
    "closures": {
        "percolation": Key(
            "string", default="savage_lun", choices=tuple(PERCOLATIONS), doc="v_p closure"
        ),
        "diffusion": Key("string", default="ding", choices=tuple(DIFFUSIONS), doc="D_y closure"),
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
            doc="equal rows; rows clustered toward the interface y = δ(x) from both sides by "
            "the fines layer length ℓ = D/v_p; or those active rows with passive rows on the "
            "rigid-body circles (see docs/segregation.md)",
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
    "prediction": {
        "surface_layer_m": Key(
            "number",
            default=0.004,
            low=0.0,
            doc="depth (m) of the top layer whose mean u predict writes as "
            "surface_velocity_observed_m_s: the analysis' [analysis] surface_layer_m",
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
    if spec.kind == "number_or_auto":
        if value == "auto":
            return value
        return _check_value(where, key, replace(spec, kind="number"), value)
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


FIT_SCHEMA = {
    "profiles_dir": Key("string", doc="folder with the `drumjax analyse` tables (one condition)"),
    "species": Key(
        "string",
        default="all",
        choices=("all", "small", "large"),
        doc="which velocity profiles to fit",
    ),
    "use": Key(
        "strings",
        default=["velocity", "surface", "delta"],
        doc="observations: velocity, surface, delta, concentration (or concentration_logit, "
        "the same table fitted as log-odds)",
    ),
    "lambda_knots": Key("numbers", default=[0.1, 0.3, 0.5, 0.7, 0.9], doc="x/2L knots of Λ(x)"),
    "lambda_min": Key("number", default=0.34, low=0.0, high=1.0, doc="lower bound of Λ"),
    "share_lambda": Key(
        "bool", default=True, doc="one Λ(x) for all conditions (else one per condition)"
    ),
    "share_creep": Key(
        "bool",
        default=True,
        doc="one creep (ε, ℓ) for all conditions (else one per condition); a creep is fitted "
        "when [flow] has one or free names 'creep'",
    ),
    "creep_decay": Key(
        "string",
        default="diameters",
        choices=CREEP_DECAYS,
        doc="how a fitted creep's decay length is parametrised: 'diameters', a length in "
        "mean bead diameters shared across drums (creep_decay_diameters), or "
        "'passive_depth', a fraction of the passive depth H_w - δ (creep_depth_fraction)",
    ),
    "share_prefactors": Key(
        "bool",
        default=True,
        doc="one k_D and one k_p for all conditions (else one pair per condition, which "
        "cannot be carried to a new condition)",
    ),
    "surface_velocity": Key(
        "string",
        default="paper",
        choices=Choices("drumjax.fitting.parameters", "SURFACES"),
        doc="u_s(x): u_m per condition × the Fig. 9 shape; law: u_m = u_ref (ωL²/2 / 1e-3 "
        "m²/s)^b (fill/0.25)^c shared by all conditions, which carries to new ones (c is "
        "free only if listed in free); rheology: the layer's shear rate (u_s + ω(h+δ))/δ = "
        "c √(g cosξ/d) (δ/d)^β with c, β shared, which carries to other drums and beads; mu_i: "
        "the same anchored at mid-chord, I(ξ) √(g cosξ δ_L)/d (δ/δ_L)^β with μ(I) = tan ξ there "
        "(μ_s, μ_2 and β shared); a free positive curve on us_knots; or none (Eq. 10)",
    ),
    "us_knots": Key("numbers", default=[0.1, 0.3, 0.5, 0.7, 0.9], doc="x/2L knots of u_s(x)"),
    "delta_definition": Key(
        "string",
        default="departure",
        choices=Choices("drumjax.fitting.observations", "DELTA_RULES"),
        doc="how the model's δ is read for the δ data: departure: by the analysis' rule (the "
        "deepest departure of u from rigid rotation by more than delta_threshold); interface: "
        "the model's y = δ(x), with the table's delta_sys_m added to the data's error",
    ),
    "delta_threshold": Key(
        "number",
        low=0.0,
        high=1.0,
        doc="the departure threshold the analysis used (default: the layer-depth table's "
        "delta_threshold column, else 0.1, `drumjax analyse`'s default)",
    ),
    "sampling": Key(
        "string",
        default="bins",
        choices=Choices("drumjax.fitting.sampling", "SAMPLINGS"),
        doc="how the model is compared with velocity, surface and concentration rows: bins: "
        "averaged over each row's bin (the table's x_lo/x_hi/y_lo/y_hi columns; point values "
        "for a table without them, said in the report); points: at the bin centres",
    ),
    "exclusion": Key(
        "bool",
        default=False,
        doc="with sampling = bins: tracer centres stay d/2 (each species' own diameter) inside "
        "the wall; worth it where the measured frame puts the wall to better than d/2 near "
        "the chord ends (docs/paper_notes.md §15)",
    ),
    "sampling_points": Key(
        "integer",
        default=8,
        low=1,
        high=16,
        doc="Gauss points a side of each bin (and each part of a depth bin split at δ)",
    ),
    "free": Key(
        "strings",
        doc="groups or names to fit (default: Lambda, u_s, and the two prefactors when "
        "concentration is used); groups: " + ", ".join(GROUPS),
    ),
    "fixed": Key("strings", doc="groups or names held at their start values"),
    "optimizer": Key(
        "string",
        default="lm",
        choices=OPTIMIZERS,
        doc="Levenberg-Marquardt, L-BFGS or Adam (optax), all through optimistix",
    ),
    "error_model": Key(
        "string",
        default="chi2",
        choices=Choices("drumjax.fitting.error_models", "ERROR_MODELS"),
        doc="chi2: errors as measured, standard errors scaled by χ²/dof; discrepancy: a model "
        "discrepancy per observation kind fitted by maximum likelihood, errors not rescaled; "
        "correlated: that discrepancy AR(1)-correlated along each profile, its correlation "
        "fitted too",
    ),
    "shared_discrepancy": Key(
        "bool",
        default=True,
        doc="fit the misfit every fitted condition shares, as a Gaussian process over the bed "
        "coordinates x/2L, y/H_w, to the fit's residuals; predict and validate take it off "
        "a prediction and add its posterior sd to the band",
    ),
    "max_steps": Key("integer", default=200, low=1, high=1000000, doc="iteration limit"),
    "rtol": Key(
        "number",
        default=1e-8,
        low=0.0,
        doc="relative tolerance on each θ and each residual (in units of its error)",
    ),
    "atol": Key(
        "number",
        default=1e-10,
        low=0.0,
        doc="absolute tolerance on each θ and each residual (in units of its error)",
    ),
    "learning_rate": Key("number", default=0.02, low=0.0, doc="Adam step size (in θ)"),
    "starts": Key("integer", default=1, low=1, high=5, doc="multi-start: number of starts"),
    "profile_parameter": Key("string", doc="name of a parameter to profile (likelihood)"),
    "profile_points": Key("integer", default=11, low=3, high=101, doc="points of the profile"),
    "profile_span": Key("number", default=3.0, low=0.0, doc="profile half-width (std errors)"),
    "progress": Key("bool", default=True, doc="print each optimiser step to stderr"),
}

CONDITION_SCHEMA = {
    "name": Key("string", True, doc="condition name (used in parameter names)"),
    "profiles_dir": Key("string", doc="folder with this condition's tables"),
    "analysis": Key(
        "string",
        doc="a `drumjax analyse` output folder, instead of profiles_dir: its tables, and the "
        "measured rpm, sense, fill and repose angle (unless given here)",
    ),
    "analyse_config": Key(
        "string",
        doc="the `drumjax analyse` TOML that made this condition's tables (relative to this "
        "config): `drumjax bootstrap` resamples its tracers and re-analyses it",
    ),
    "rpm": Key("number", low=0.0, doc="overrides [drum] rpm"),
    "radius_m": Key("number", low=0.0, doc="overrides [drum] radius R (m): another drum"),
    "sense": Key("string", choices=("ccw", "cw"), doc="overrides [drum] sense"),
    "fill": Key("number", low=0.0, high=0.5, doc="overrides [drum] fill"),
    "repose_angle_deg": Key("number", low=0.0, high=90.0, doc="overrides [drum] repose angle"),
    **{
        k: Key("number", low=0.0, open_low=False, doc=f"{doc}; overrides [drum] and the analysis")
        for k, doc in INPUT_SD_DOCS.items()
    },
    "fines_fraction": Key("number", low=0.0, high=1.0, doc="overrides [material] C_f0"),
    "d_small_m": Key("number", low=0.0, doc="overrides [material] small-particle diameter (m)"),
    "d_large_m": Key("number", low=0.0, doc="overrides [material] large-particle diameter (m)"),
    "u_m_m_s": Key("number", low=0.0, doc="start value of u_m (overrides [flow])"),
    "location_noise_m": Key(
        "number",
        low=0.0,
        open_low=False,
        doc="the record's location noise (m, one sd), through which the fit observes the "
        "model's bin averages; default: the analysis' location_noise_m, none without it",
    ),
}


ANALYSIS_SCHEMA = {
    "data": {
        "files": Key(
            "strings",
            doc="trajectory files (CSV or Parquet), relative to the config; or give "
            "[[data.run]] tables, one per record",
        ),
        "species": Key(
            "string",
            choices=("small", "large"),
            doc="a record of one species: which it is (without [species] split_diameter_m or "
            "small_ids); optional",
        ),
        "tracer_diameter_m": Key(
            "number",
            low=0.0,
            doc="diameter of every tracer (m), for the wall band and the centre fit; default: "
            "the diameter column, else inferred from the wall gap",
        ),
        "format": Key(
            "string",
            default="table",
            choices=("table", "pept"),
            doc="`table`: CSV or whitespace text with a header row, Parquet, HDF5; `pept`: "
            "pept's PointData text (`# t x y z error label`, ms and mm, `label` the tracer id)",
        ),
        "time_unit": Key(
            "string", choices=("s", "ms"), doc="unit of the time column (default s; pept: ms)"
        ),
        "length_unit": Key(
            "string", choices=("m", "mm", "cm"), doc="position unit (default m; pept: mm)"
        ),
        "t_column": Key("string", default="t", doc="time column"),
        "x_column": Key("string", default="x", doc="lab x column"),
        "y_column": Key("string", default="y", doc="lab y column"),
        "z_column": Key("string", default="z", doc="lab z column"),
        "id_column": Key("string", default="", doc="tracer id column ('' = one tracer per file)"),
        "diameter_column": Key("string", default="", doc="tracer diameter column (same unit)"),
        "error_column": Key("string", default="", doc="location error column (same unit)"),
        "t_start_s": Key(
            "number_or_auto",
            default=0.0,
            low=0.0,
            open_low=False,
            doc="discard before (s); 'auto': the end of the start-up transient, found from the "
            "drift of the segregation and the surface flow",
        ),
        "t_end_s": Key("number", low=0.0, doc="discard after (s); optional"),
        "max_gap_s": Key("number", default=0.05, low=0.0, doc="longer steps are gaps (s)"),
    },
    "drum": {
        "radius_m": Key("number", True, low=0.0, doc="drum inner radius R (m)"),
        "axis": Key(
            "string",
            default="auto",
            choices=("x", "y", "z", "auto"),
            doc="lab axis of the drum; auto: the axis the tracers turn about",
        ),
        "vertical": Key(
            "string",
            default="auto",
            choices=("x", "y", "z", "auto"),
            doc="lab axis pointing up; auto: inferred from where the bed lies",
        ),
        "rpm": Key("number", low=0.0, doc="stated speed (rev/min), checked against the data"),
        "centre_m": Key("numbers", doc="drum centre (X, Z) in the transverse plane (m); optional"),
        "fill": Key("number", low=0.0, high=0.5, doc="fill; measured when absent"),
        "repose_angle_deg": Key("number", low=0.0, high=90.0, doc="ξ (deg); measured when absent"),
        "omega_band": Key(
            "string",
            default="whole",
            choices=OMEGA_BANDS,
            doc="where along the wall ω is measured: 'whole' band, or its 'middle' (within 45° "
            "of the bed's centroid direction), which location noise does not bias",
        ),
        "centre_method": Key(
            "string",
            default="auto",
            choices=CENTRE_METHODS,
            doc="how the centre is found when centre_m is absent: the 'wall' circle through the "
            "outermost locations, the centre the bed next to the wall turns about "
            "('rotation', which location noise does not bias), or 'auto': the wall's unless "
            "the location noise exceeds 0.002 R",
        ),
    },
    "species": {
        "split_diameter_m": Key("number", low=0.0, doc="tracers below this diameter are small"),
        "small_ids": Key("numbers", doc="ids of small tracers (instead of a diameter column)"),
        "fines_fraction": Key(
            "number",
            low=0.0,
            high=1.0,
            doc="C_f0 of the bed; needed with two species (for the concentration)",
        ),
        "tracer_diameter_m": Key(
            "number", low=0.0, doc="as [data] tracer_diameter_m (give it in one place)"
        ),
    },
    "analysis": {
        "velocity_window": Key("integer", default=7, low=3, high=1001, doc="locations per fit"),
        "velocity_degree": Key("integer", default=2, low=1, high=2, doc="local polynomial degree"),
        "cell_m": Key("number", default=0.0025, low=0.0, doc="lab occupancy cell (m)"),
        "occupancy_mode": Key(
            "string", default="point", choices=("point", "path"), doc="time per location or path"
        ),
        "tracer_radius_m": Key("number", default=0.0, low=0.0, open_low=False, doc="path mode"),
        "profile_positions": Key("numbers", default=[0.1, 0.3, 0.5, 0.7, 0.9], doc="x/2L"),
        "profile_half_width": Key("number", default=0.05, low=0.0, high=0.5, doc="band in x/2L"),
        "profile_dy_m": Key("number", default=0.002, low=0.0, doc="depth bin (m)"),
        "min_visits": Key(
            "integer", default=5, low=1, high=100000, doc="visits for a bin to count"
        ),
        "delta_threshold": Key(
            "number",
            default=DELTA_THRESHOLD,
            low=0.0,
            high=1.0,
            doc="relative departure from rigid rotation",
        ),
        "delta_at_centre": Key(
            "bool",
            default=True,
            doc="read δ from u(y) at each station's centre (a local linear fit in x across the "
            "band); false: from the band average, biased deep where δ changes fast",
        ),
        "surface_layer_m": Key("number", default=0.004, low=0.0, doc="depth of the u_s layer (m)"),
        "dz_tau_min_s": Key(
            "number", low=0.0, doc="shortest MSD lag (s); default one drum revolution"
        ),
        "dz_tau_max_s": Key(
            "number",
            low=0.0,
            doc="longest MSD lag (s); default five revolutions, at most a third of the "
            "longest record",
        ),
        "turnover_min_dwell_s": Key("number", default=0.2, low=0.0, open_low=False, doc="s"),
        "rpm_tolerance": Key("number", default=0.05, low=0.0, doc="relative ω mismatch allowed"),
        "bootstrap_replicates": Key(
            "integer",
            default=200,
            low=0,
            high=100000,
            open_low=False,
            doc="bootstrap resamples for the errors; 0: counting errors only",
        ),
        "bootstrap_block_revolutions": Key(
            "number",
            low=0.0,
            doc="resample blocks of this many drum revolutions of each record; default: whole "
            "records with 8 or more tracers, else blocks of 5 revolutions",
        ),
        "bootstrap_seed": Key("integer", default=0, low=0, open_low=False, doc="random seed"),
        "stationarity": Key(
            "bool",
            default=True,
            doc="compare the record's halves (summary stationarity) and estimate the record "
            "length needed (summary precision)",
        ),
        "target_rel_error": Key(
            "number",
            default=0.05,
            low=0.0,
            high=1.0,
            doc="relative error the precision estimate aims at",
        ),
    },
}


#: The keys of one ``[[data.run]]`` table: a record made separately (the paper's protocol,
#: one tracer size per run). The other ``[data]`` keys apply to every run.
RUN_SCHEMA = {
    "files": Key("strings", True, doc="this record's trajectory files, relative to the config"),
    "species": Key(
        "string", choices=("small", "large"), doc="the species of this record's tracers"
    ),
    "tracer_diameter_m": Key("number", low=0.0, doc="this record's tracer diameter (m)"),
    "name": Key("string", doc="a label for the record (default run1, run2, ...)"),
}


#: Bound on the lab occupancy grid of ``analyse``: (2R / cell_m)² cells, a few maps per species.
MAX_LAB_CELLS = 4_000_000
#: Bound on the depth bins of a profile: R / profile_dy_m.
MAX_DEPTH_BINS = 100_000


def validate_analysis(raw: dict, source: str = "<config>") -> dict:
    """Check an ``analyse`` config against :data:`ANALYSIS_SCHEMA` and its cross-key rules
    (one species rule, axis ≠ vertical, grid sizes bounded by memory); fill in defaults."""
    raw = dict(raw)
    runs_raw = None
    if isinstance(raw.get("data"), dict) and "run" in raw["data"]:
        raw["data"] = dict(raw["data"])
        runs_raw = raw["data"].pop("run")
    cfg = validate_sections(raw, ANALYSIS_SCHEMA, source, ("data", "drum"))
    sp, dr, a, d = cfg["species"], cfg["drum"], cfg["analysis"], cfg["data"]
    d["time_unit"], d["length_unit"] = file_units(d["format"], d["time_unit"], d["length_unit"])
    cfg["runs"] = _analysis_runs(source, d, sp, runs_raw)
    _check_species_rule(source, cfg)
    c = dr["centre_m"]
    if c is not None and len(c) != 2:
        raise ConfigError(f"{source}: [drum] centre_m = {c!r}: expected two numbers [X, Z]")
    if dr["axis"] == dr["vertical"] != "auto":
        raise ConfigError(
            f"{source}: [drum] axis = {dr['axis']!r} and vertical = {dr['vertical']!r}: "
            "must be two different lab axes"
        )
    if a["velocity_window"] % 2 == 0:
        raise ConfigError(
            f"{source}: [analysis] velocity_window = {a['velocity_window']!r}: must be odd"
        )
    lo, hi = a["dz_tau_min_s"], a["dz_tau_max_s"]
    if lo is not None and hi is not None and hi <= lo:
        raise ConfigError(
            f"{source}: [analysis] dz_tau_max_s = {a['dz_tau_max_s']!r} must exceed "
            f"dz_tau_min_s = {a['dz_tau_min_s']!r}"
        )
    R = dr["radius_m"]
    n = (2.0 * math.ceil(R / a["cell_m"])) ** 2
    if n > MAX_LAB_CELLS:
        raise ConfigError(
            f"{source}: [analysis] cell_m = {a['cell_m']!r} gives {n:.3g} occupancy cells for "
            f"radius_m = {R!r}; at most {MAX_LAB_CELLS} fit in memory "
            f"(cell_m >= {2.0 * R / math.sqrt(MAX_LAB_CELLS):.3g})"
        )
    nd = R / a["profile_dy_m"]
    if nd > MAX_DEPTH_BINS:
        raise ConfigError(
            f"{source}: [analysis] profile_dy_m = {a['profile_dy_m']!r} gives {nd:.3g} depth "
            f"bins; at most {MAX_DEPTH_BINS} (profile_dy_m >= {R / MAX_DEPTH_BINS:.3g})"
        )
    return cfg


def _analysis_runs(source: str, d: dict, sp: dict, runs_raw) -> list[dict]:
    """The records of an ``analyse`` config: the ``[[data.run]]`` tables, or one run made of
    ``[data] files``; each with files, species (or None), tracer_diameter_m (or None), name."""
    if sp["tracer_diameter_m"] is not None and d["tracer_diameter_m"] is not None:
        raise ConfigError(
            f"{source}: tracer_diameter_m is given in both [data] and [species]: give it once"
        )
    diameter = (
        d["tracer_diameter_m"] if d["tracer_diameter_m"] is not None else sp["tracer_diameter_m"]
    )
    if runs_raw is None:
        if d["files"] is None:
            raise ConfigError(f"{source}: [data] give files, or [[data.run]] tables")
        return [single_run(d["files"], d["species"], diameter)]
    if d["files"] is not None:
        raise ConfigError(f"{source}: [data] files and [[data.run]] both given: give one")
    if d["species"] is not None:
        raise ConfigError(
            f"{source}: [data] species = {d['species']!r} with [[data.run]]: say each run's "
            "species in its own table"
        )
    if (
        not isinstance(runs_raw, list)
        or not runs_raw
        or not all(isinstance(r, dict) for r in runs_raw)
    ):
        raise ConfigError(f"{source}: [data] run must be one or more [[data.run]] tables")
    runs = []
    for i, r in enumerate(runs_raw):
        # The section name "[data.run]" prints as "[[data.run]]" in validate_sections' messages.
        sec = "[data.run]"
        run = validate_sections({sec: r}, {sec: RUN_SCHEMA}, f"{source}: run {i + 1}")[sec]
        run["name"] = run["name"] or f"run{i + 1}"
        if run["tracer_diameter_m"] is None:
            run["tracer_diameter_m"] = diameter
        runs.append(run)
    names = [r["name"] for r in runs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{source}: [[data.run]] name {dup[0]!r} is used twice")
    return runs


def _check_species_rule(source: str, cfg: dict) -> None:
    """One way to tell the species apart: per run, or by [species] ids or diameters; and
    C_f0 wherever the data hold two species."""
    sp, d, runs = cfg["species"], cfg["data"], cfg["runs"]
    split = sp["split_diameter_m"] is not None
    if split and sp["small_ids"] is not None:
        raise ConfigError(f"{source}: [species] give one of split_diameter_m, small_ids, not both")
    said = [r["species"] for r in runs]
    if split or sp["small_ids"] is not None:
        if any(s is not None for s in said):
            which = "[data] species" if len(runs) == 1 and d["species"] else "[[data.run]] species"
            raise ConfigError(
                f"{source}: {which} and [species] "
                f"{'split_diameter_m' if split else 'small_ids'} both tell the species: give one"
            )
        if split and not d["diameter_column"]:
            raise ConfigError(f"{source}: [species] split_diameter_m needs [data] diameter_column")
        two = True
    else:
        if len(runs) > 1 and any(s is None for s in said):
            name = next(r["name"] for r in runs if r["species"] is None)
            raise ConfigError(
                f"{source}: [[data.run]] {name!r} has no species: with several runs, say "
                "species = 'small' or 'large' on each"
            )
        two = len({s for s in said if s is not None}) == 2
    if two and sp["fines_fraction"] is None:
        raise ConfigError(
            f"{source}: [species] fines_fraction (C_f0) is needed: the data hold two species"
        )


_JSON_TYPES = {
    "number": {"type": "number"},
    "number_or_auto": {"oneOf": [{"type": "number"}, {"const": "auto"}]},
    "integer": {"type": "integer"},
    "bool": {"type": "boolean"},
    "string": {"type": "string"},
    "strings": {"type": "array", "items": {"type": "string"}, "minItems": 1},
    "numbers": {"type": "array", "items": {"type": "number"}, "minItems": 1},
}


def _json_key(k: Key) -> dict:
    out = copy.deepcopy(_JSON_TYPES[k.kind])
    if k.doc:
        out["description"] = k.doc
    if k.default is not None:
        out["default"] = k.default
    if k.choices:
        out["enum"] = list(k.choices)
    if k.kind == "integer":
        # Integer bounds are closed, whatever open_low/open_high say.
        if k.low is not None:
            out["minimum"] = k.low
        if k.high is not None:
            out["maximum"] = k.high
    elif k.kind in ("number", "number_or_auto"):
        num = out if k.kind == "number" else out["oneOf"][0]
        if k.low is not None:
            num["exclusiveMinimum" if k.open_low else "minimum"] = k.low
        if k.high is not None:
            num["exclusiveMaximum" if k.open_high else "maximum"] = k.high
    return out


def _json_sections(schema: dict, required=()) -> dict:
    props = {}
    for section, keys in schema.items():
        props[section] = {
            "type": "object",
            "additionalProperties": False,
            "properties": {n: _json_key(k) for n, k in keys.items()},
            "required": [n for n, k in keys.items() if k.required],
        }
    return {"properties": props, "required": list(required)}


def _json_table_array(keys: dict) -> dict:
    """The JSON Schema of a TOML array of tables (``[[...]]``) with these keys."""
    return {
        "type": "array",
        "items": {
            "type": "object",
            "additionalProperties": False,
            "properties": {n: _json_key(k) for n, k in keys.items()},
            "required": [n for n, k in keys.items() if k.required],
        },
    }


def json_schema() -> dict:
    """A JSON Schema (draft 2020-12) of every verb's TOML config, for editors (taplo, VS Code):
    the model config with ``[fit]`` and ``[[fit.condition]]``, and the ``analyse`` config."""
    model = _json_sections(CONFIG_SCHEMA, _REQUIRED_SECTIONS)
    model["properties"]["name"] = {"type": "string"}
    model["properties"]["description"] = {"type": "string"}
    fit = {n: _json_key(k) for n, k in FIT_SCHEMA.items()}
    fit["condition"] = _json_table_array(CONDITION_SCHEMA)
    fit["priors"] = {
        "type": "object",
        "additionalProperties": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 2,
            "maxItems": 2,
        },
    }
    model["properties"]["fit"] = {
        "type": "object",
        "additionalProperties": False,
        "properties": fit,
    }
    analysis = _json_sections(ANALYSIS_SCHEMA, ("data", "drum"))
    analysis["properties"]["data"]["properties"]["run"] = _json_table_array(RUN_SCHEMA)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "drumjax configuration",
        "oneOf": [
            {
                "title": "predict, sensitivity, fit",
                "type": "object",
                **model,
                "additionalProperties": False,
            },
            {"title": "analyse", "type": "object", **analysis, "additionalProperties": False},
        ],
    }
