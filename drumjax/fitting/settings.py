"""A fit config's [fit] section as typed settings: the choices as objects from their registries
(the optimiser, the error model, the sampling, the δ rule), the rest as typed values. Built once
from the validated section; nothing reads the section's strings again to choose."""

from __future__ import annotations

from dataclasses import dataclass

from .error_models import ErrorModel, make_error_model
from .observations import DELTA_RULES
from .optimisers import Optimizer, make_optimizer
from .sampling import make_sampling

__all__ = ["FitSettings"]


@dataclass(frozen=True)
class FitSettings:
    """How a fit runs: which kinds it uses and for which species, how the model is observed
    (``sampling``, ``delta_rule``: a class from ``DELTA_RULES``), how it is minimised
    (``optimizer``, ``error_model``, ``max_steps``, multi-start ``starts``), and the optional
    profile likelihood (``profile_parameter`` over ``profile_points`` within ±``profile_span``
    standard errors)."""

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

    @classmethod
    def from_section(cls, f: dict) -> FitSettings:
        """From a validated [fit] section (``drumjax.schema.FIT_SCHEMA``)."""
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
        )

    def fit_kwargs(self) -> dict:
        """The keyword arguments of :func:`~drumjax.fitting.fit` these settings give."""
        return {
            "optimizer": self.optimizer,
            "error_model": self.error_model,
            "max_steps": self.max_steps,
        }
