"""A fit config's [fit] section as typed settings: the choices as objects from their registries
(the optimiser, the error model, the sampling, the δ rule), the rest as typed values. Built once
from the validated section; nothing reads the section's strings again to choose."""

from __future__ import annotations

from dataclasses import dataclass

from .error_models import ErrorModel, make_error_model
from .observations import DELTA_RULES
from .optimisers import Optimizer, make_optimizer
from .parameters import CreepDecay, make_creep_decay
from .sampling import make_sampling
from .surfaces import FitSurface, make_surface

__all__ = ["FitSettings", "default_groups"]


def default_groups(f: dict) -> dict:
    """[fit] free and fixed, the defaults where the config gives none: Λ, u_s where a
    surface velocity is fitted, and the two closure prefactors where a kind needs the
    concentration solve."""
    from .kinds import KINDS

    free, fixed = f["free"], f["fixed"]
    if free is None:
        free = ["Lambda"] + (["u_s"] if make_surface(f["surface_velocity"]).fitted else [])
        if any(KINDS[u].needs_solve for u in f["use"] if u in KINDS):
            free += ["diffusion_prefactor", "percolation_prefactor"]
    return {"free": list(free), "fixed": [] if fixed is None else list(fixed)}


#: The settings that are keyword arguments of ``build_parametrisation``, by the same names.
_PARAMETRISATION_KEYS = (
    "lambda_knots",
    "lambda_min",
    "surface",
    "us_knots",
    "share_lambda",
    "share_creep",
    "share_prefactors",
    "creep_decay",
    "free",
    "fixed",
)


@dataclass(frozen=True)
class FitSettings:
    """How a fit runs: which kinds it uses and for which species, how the model is observed
    (``sampling``, ``delta_rule``: a class from ``DELTA_RULES``), how it is minimised
    (``optimizer``, ``error_model``, ``max_steps``, multi-start ``starts``), and the optional
    profile likelihood (``profile_parameter`` over ``profile_points`` within ±``profile_span``
    standard errors); and what the parametrisation is: the surface velocity's and the creep
    decay's objects, Λ's and u_s's knots, what is shared, free and fixed."""

    use: tuple
    species: str
    sampling: object
    delta_rule: type
    delta_threshold: float | None
    optimizer: Optimizer
    error_model: ErrorModel
    max_steps: int
    starts: int
    progress: bool
    profile_parameter: str | None
    profile_points: int
    profile_span: float
    surface: FitSurface
    creep_decay: CreepDecay
    lambda_knots: tuple
    lambda_min: float
    us_knots: tuple
    share_lambda: bool
    share_creep: bool
    share_prefactors: bool
    free: tuple
    fixed: tuple

    @classmethod
    def from_section(cls, f: dict) -> FitSettings:
        """From a validated [fit] section (``drumjax.schema.FIT_SCHEMA``); free and fixed
        default as :func:`default_groups` says."""
        groups = default_groups(f)
        return cls(
            use=tuple(f["use"]),
            species=f["species"],
            sampling=make_sampling(f["sampling"], f["sampling_points"], f["exclusion"]),
            delta_rule=DELTA_RULES[f["delta_definition"]],
            delta_threshold=f["delta_threshold"],
            optimizer=make_optimizer(f["optimizer"], f["rtol"], f["atol"], f["learning_rate"]),
            error_model=make_error_model(f["error_model"]),
            max_steps=int(f["max_steps"]),
            starts=int(f["starts"]),
            progress=bool(f["progress"]),
            profile_parameter=f["profile_parameter"],
            profile_points=int(f["profile_points"]),
            profile_span=float(f["profile_span"]),
            surface=make_surface(f["surface_velocity"]),
            creep_decay=make_creep_decay(f["creep_decay"]),
            lambda_knots=tuple(f["lambda_knots"]),
            lambda_min=float(f["lambda_min"]),
            us_knots=tuple(f["us_knots"]),
            share_lambda=bool(f["share_lambda"]),
            share_creep=bool(f["share_creep"]),
            share_prefactors=bool(f["share_prefactors"]),
            free=tuple(groups["free"]),
            fixed=tuple(groups["fixed"]),
        )

    def parametrisation_kwargs(self) -> dict:
        """The keyword arguments of :func:`~drumjax.fitting.build_parametrisation` these
        settings give (all but the priors)."""
        return {k: getattr(self, k) for k in _PARAMETRISATION_KEYS}

    def fit_kwargs(self) -> dict:
        """The keyword arguments of :func:`~drumjax.fitting.fit` these settings give."""
        return {
            "optimizer": self.optimizer,
            "error_model": self.error_model,
            "max_steps": self.max_steps,
        }
