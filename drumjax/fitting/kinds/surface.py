"""Surface velocity u_s(x): the mean u of the layer above ``surface_layer_m`` (Fig. 8, 9)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ...tables import SURFACE_VELOCITY
from .base import (
    DepthBins,
    chord_positions,
    column,
    default_sigma,
    read_bins,
    small_fraction,
)
from .velocity import DepthAveraged

__all__ = ["SurfaceVelocity"]


class SurfaceVelocity(DepthAveraged):
    """u_s (m/s) at chord position x (m), with its error (default 5 % of |u_s|)."""

    name: ClassVar[str] = "surface"
    unit: ClassVar[str] = "m/s"
    display: ClassVar[str] = "surface velocity u_s(x)"
    table: ClassVar = SURFACE_VELOCITY

    x: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    bins: DepthBins | None = None

    def __init__(self, x, value, sigma, bins=None):
        self.x = np.asarray(x, float)
        self.value, self.sigma = np.asarray(value, float), np.asarray(sigma, float)
        self.bins = bins if bins is None or isinstance(bins, DepthBins) else DepthBins(*bins)

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        t = SURFACE_VELOCITY
        us = column(table, t, "us_m_s")
        ok = np.isfinite(us)
        err = column(table, t, "us_err_m_s", np.nan)
        edges = ("x_lo_m", "x_hi_m", "y_lo_m", "y_hi_m")
        bins = read_bins(table, t, edges, ok, small_fraction(table, t, ok, "all"))
        return cls(
            column(table, t, "x_m")[ok], us[ok], default_sigma(us[ok], err[ok]), bins or None
        )

    def point_values(self, ctx):
        return ctx.sampling.surface(ctx.model, self.x, (), ctx.offset)

    def positions(self, geometry):
        return chord_positions(geometry, self.x)
