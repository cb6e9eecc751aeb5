"""One fit parameter: its name, physical value, bounds by a smooth transform, group, condition,
freedom and prior."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .transforms import Transform, make_transform

__all__ = ["Param", "parameter_name", "split_name"]


def parameter_name(base: str, condition: str | None) -> str:
    """The name a parameter is reported by: ``base``, or ``base@condition`` for one of a
    condition's own (the inverse of :func:`split_name`)."""
    return base if condition is None else f"{base}@{condition}"


def split_name(name: str) -> tuple[str, str | None]:
    """(base name, condition or None) of a reported parameter name."""
    base, _, cond = name.partition("@")
    return base, (cond or None)


@dataclass(frozen=True)
class Param:
    """One parameter: its physical start value, transform, bounds, group, condition (None for
    shared), whether it is free, and an optional Gaussian prior (mean, sd) in physical units.

    The value and the prior are data, not structure: they are left out of equality and hashing,
    so two fits that differ only in them share one compiled objective (both reach it traced)."""

    name: str
    value: float = field(compare=False)
    transform: Transform  # or its name in TRANSFORMS, converted on construction
    group: str
    condition: str | None = None
    low: float = -np.inf
    high: float = np.inf
    free: bool = True
    prior: tuple | None = field(default=None, compare=False)
    # A pinned parameter is fixed as structure: the compiled objective holds its value as a
    # constant, so its value is compared (a fixed, unpinned one is traced data).
    pinned: bool = False
    has_prior: bool = field(init=False, default=False)
    pinned_value: float | None = field(init=False, default=None)

    def __post_init__(self):
        object.__setattr__(self, "transform", make_transform(self.transform))
        object.__setattr__(self, "has_prior", self.prior is not None)
        if self.pinned and self.free:
            raise ValueError(f"parameter {self.name}: a pinned parameter cannot be free")
        object.__setattr__(self, "pinned_value", float(self.value) if self.pinned else None)

    def to_dict(self):
        return {
            "name": self.name,
            "value": float(self.value),
            "transform": self.transform.name,
            "group": self.group,
            "condition": self.condition,
            "low": _finite_or_none(self.low),
            "high": _finite_or_none(self.high),
            "free": self.free,
            "prior": None if self.prior is None else list(self.prior),
            "pinned": self.pinned,
        }

    @classmethod
    def from_dict(cls, d):
        return cls(
            d["name"],
            float(d["value"]),
            d["transform"],
            d["group"],
            d["condition"],
            -np.inf if d["low"] is None else float(d["low"]),
            np.inf if d["high"] is None else float(d["high"]),
            bool(d["free"]),
            None if d["prior"] is None else tuple(map(float, d["prior"])),
            # Files from before the pin: a fixed repose offset was always the constant 0.
            bool(d.get("pinned", d["group"] == "repose_offset" and not d["free"])),
        )

    def to_theta(self, v):
        return self.transform.to_theta(v, self.low, self.high)

    def from_theta(self, t):
        return self.transform.from_theta(t, self.low, self.high)

    def check_value(self, v):
        """Error text if ``v`` is outside the parameter's open range, else None."""
        if not np.isfinite(v):
            return f"{self.name} = {v}: not finite"
        why = self.transform.violation(v, self.low, self.high)
        return None if why is None else f"{self.name} = {v}: {why}"


def _finite_or_none(v):
    return float(v) if np.isfinite(v) else None
