"""Velocity profiles u(y) at stations along the chord (Fig. 6, 7, 10 of the paper)."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import numpy as np

from ...tables import VELOCITY_PROFILES
from .base import (
    POINT_LABEL,
    DepthBins,
    ObservationKind,
    bins_tuple,
    chord_positions,
    column,
    default_sigma,
    read_bins,
    small_fraction,
)

__all__ = ["DepthAveraged", "Velocity"]


@eqx.filter_jit
def _u_at(flow, x, y):
    # Compiled: op by op, each station's profile dispatches hundreds of small programs.
    return flow.u(x, y)


class DepthAveraged(ObservationKind):
    """A velocity kind whose rows the sampling may average over their bins (``bins``, a
    :class:`DepthBins`); those of a condition share one batch of flow evaluations."""

    def depth_bins(self):
        return bins_tuple(self.bins)

    @abc.abstractmethod
    def point_values(self, ctx):
        """The model at the rows' bin centres."""

    def predict(self, ctx):
        if ctx.sampling.reads(self.depth_bins()):
            return ctx.depth_average(self)
        return self.point_values(ctx)

    def sampling_label(self, sampling):
        return sampling.label if sampling.reads(self.depth_bins()) else POINT_LABEL


class Velocity(DepthAveraged):
    """Bed-frame x-velocity u (m/s) at depth y below the surface (m) at chord position x (m),
    with its error; the default error is 5 % of |u| (the paper's PEPT velocity error)."""

    name: ClassVar[str] = "velocity"
    unit: ClassVar[str] = "m/s"
    display: ClassVar[str] = "velocity profiles u(y)"
    table: ClassVar = VELOCITY_PROFILES
    correlated_along: ClassVar[str] = "depth"

    x: np.ndarray
    y: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    bins: DepthBins | None = None

    def __init__(self, x, y, value, sigma, bins=None):
        self.x, self.y = np.asarray(x, float), np.asarray(y, float)
        self.value, self.sigma = np.asarray(value, float), np.asarray(sigma, float)
        self.bins = bins if bins is None or isinstance(bins, DepthBins) else DepthBins(*bins)

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        t = VELOCITY_PROFILES
        u = column(table, t, "u_m_s")
        sp = np.asarray(table[t.col("species")]) if "species" in table else None
        m = np.isfinite(u) if sp is None else (sp == species) & np.isfinite(u)
        err = column(table, t, "u_err_m_s", np.nan)
        edges = ("x_lo_m", "x_hi_m", "y_lo_m", "y_hi_m")
        bins = read_bins(table, t, edges, m, small_fraction(table, t, m, species))
        return cls(
            column(table, t, "x_m")[m],
            column(table, t, "y_m")[m],
            u[m],
            default_sigma(u[m], err[m]),
            bins or None,
        )

    def point_values(self, ctx):
        return ctx.sampling.velocity(ctx.model, self.x, self.y, (), ctx.offset)

    def positions(self, geometry):
        return chord_positions(geometry, self.x, self.y)

    def fit_figure(self, table, model, condition):
        """u(y) at each station, measured and fitted."""
        from ...plots import plot_velocity_profiles

        if not len(table):
            return None
        L = float(model.geometry.half_chord)
        pos = sorted({round(float(v), 6) for v in table.x_over_2L})
        rows = {
            "x_over_2L": table.x_over_2L.round(6).to_numpy(),
            "y_m": table.y_m.to_numpy(),
            "species": np.array(["all"] * len(table)),
            "u_m_s": table.measured.to_numpy(),
            "u_err_m_s": table.sigma.to_numpy(),
        }
        x = 2 * L * np.asarray(pos)
        yy = np.linspace(0.0, 1.0, 80) * np.asarray(model.geometry.bed_depth(x))[:, None]
        u = np.asarray(_u_at(model.flow, np.broadcast_to(x[:, None], yy.shape), yy))
        mp = {p: (yy[k], u[k]) for k, p in enumerate(pos)}
        fig = plot_velocity_profiles(rows, pos, model_profiles=mp, data_style="o")
        fig.suptitle(f"{condition.name}: u(y), measured and fitted")
        return "velocity_profiles_fit", fig
