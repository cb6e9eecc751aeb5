"""The smooth maps from a fit parameter's unconstrained coordinate θ to its physical value,
which keep it inside its open range (low, high): one class per map, in one registry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import choice

__all__ = ["Transform", "Identity", "Log", "ShiftedLog", "Logit", "TRANSFORMS", "make_transform"]


@dataclass(frozen=True)
class Transform:
    """value = map(θ; low, high) and its inverse. ``name`` is the key in params.json;
    ``positive`` says the value is a positive scale, whose ratios the data pin down."""

    name: ClassVar[str]
    positive: ClassVar[bool] = False

    def to_theta(self, v, low, high):
        """θ of the physical value ``v`` (NumPy)."""
        raise NotImplementedError

    def from_theta(self, t, low, high):
        """The physical value at θ = ``t`` (JAX, differentiable)."""
        raise NotImplementedError

    def violation(self, v, low, high) -> str | None:
        """What is wrong with ``v`` for this map, or None where it lies in range."""
        return None

    def profile_grid(self, v0, se, steps, low, high):
        """Values ``v0`` ± ``steps`` standard errors ``se`` for a profile likelihood, kept in
        range: evenly spaced where the map is unbounded."""
        return v0 + se * steps


class Identity(Transform):
    """value = θ: an unbounded parameter (an exponent, an angle offset)."""

    name = "identity"

    def to_theta(self, v, low, high):
        return np.asarray(v, float)

    def from_theta(self, t, low, high):
        return t


class Log(Transform):
    """value = e^θ: a positive scale."""

    name = "log"
    positive = True

    def to_theta(self, v, low, high):
        return np.log(np.asarray(v, float))

    def from_theta(self, t, low, high):
        return jnp.exp(t)

    def violation(self, v, low, high):
        return None if v > 0 else "must be positive"

    def profile_grid(self, v0, se, steps, low, high):
        return v0 * np.exp((se / v0) * steps)


class ShiftedLog(Transform):
    """value = low + e^θ: bounded below only."""

    name = "shifted_log"

    def to_theta(self, v, low, high):
        return np.log(np.asarray(v, float) - low)

    def from_theta(self, t, low, high):
        return low + jnp.exp(t)

    def violation(self, v, low, high):
        return None if v > low else f"must exceed {low:g}"

    def profile_grid(self, v0, se, steps, low, high):
        return low + (v0 - low) * np.exp((se / (v0 - low)) * steps)


class Logit(Transform):
    """value = low + (high - low) sigmoid(θ): bounded on both sides."""

    name = "logit"

    def to_theta(self, v, low, high):
        z = (np.asarray(v, float) - low) / (high - low)
        return np.log(z / (1.0 - z))

    def from_theta(self, t, low, high):
        return low + (high - low) * jax.nn.sigmoid(t)

    def violation(self, v, low, high):
        return None if low < v < high else f"must lie in ({low:g}, {high:g})"

    def profile_grid(self, v0, se, steps, low, high):
        pad = 1e-6 * (high - low)
        return np.clip(v0 + se * steps, low + pad, high - pad)


#: Every transform by its params.json name.
TRANSFORMS = {c.name: c() for c in (Identity, Log, ShiftedLog, Logit)}


def make_transform(spec) -> Transform:
    """The transform ``spec`` names (a key of :data:`TRANSFORMS`), or ``spec`` itself."""
    return spec if isinstance(spec, Transform) else choice(TRANSFORMS, spec, "transform")
