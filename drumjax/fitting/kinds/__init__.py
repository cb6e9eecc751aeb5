"""Observation kinds: each kind of measured profile is one class, in one file, registered in
:data:`KINDS` (whose order is the residuals' and τ's). To add one, subclass
:class:`ObservationKind` in a file of its own and register it: built-in kinds in
:data:`BUILTIN`, others with :func:`register_kind` (or ``KINDS.registered(cls)`` for the
length of a ``with`` block)."""

from .base import (
    KINDS,
    CellBins,
    DepthBins,
    KindRegistry,
    ObservationContext,
    ObservationError,
    ObservationKind,
    default_sigma,
    register_kind,
)
from .concentration import Concentration
from .concentration_logit import ConcentrationLogit
from .layer_depth import LayerDepth
from .surface import SurfaceVelocity
from .velocity import Velocity

#: The built-in kinds, in the residuals' and τ's order (kept: params.json and fitted τ
#: vectors are read by it).
BUILTIN = (Velocity, SurfaceVelocity, LayerDepth, Concentration, ConcentrationLogit)
for _kind in BUILTIN:
    register_kind(_kind)

__all__ = [
    "BUILTIN",
    "KINDS",
    "CellBins",
    "Concentration",
    "ConcentrationLogit",
    "DepthBins",
    "KindRegistry",
    "LayerDepth",
    "ObservationContext",
    "ObservationError",
    "ObservationKind",
    "SurfaceVelocity",
    "Velocity",
    "default_sigma",
    "register_kind",
]
