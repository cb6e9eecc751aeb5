"""Fines concentration profiles C(y/H_w) from the two species' occupancies (Fig. 14, 15),
observed through the steady solve of Eq. 1."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import numpy as np

from ...tables import CONCENTRATION_PROFILES
from .base import (
    POINT_LABEL,
    CellBins,
    ObservationKind,
    bins_tuple,
    column,
    read_bins,
)

__all__ = ["Concentration"]

#: The smallest concentration error: the counting error of an empty or one-species cell is 0.
SIGMA_FLOOR = 0.01
#: Rows at this chord position, within round-off, are validate's mid-chord profile.
MID_CHORD = 0.5


def _centroid(c, eta):
    w = np.clip(c, 0.0, None)
    return float(np.sum(w * eta) / np.sum(w)) if np.sum(w) > 0 else np.nan


@eqx.filter_jit
def _profiles(sol, model, s, eta):
    # Compiled: dispatched op by op, the interpolation runs a hundred small programs.
    from ...segregation import column_profiles

    return column_profiles(sol, model, s, eta)


class Concentration(ObservationKind):
    """C (-) in cells at s = x/2L and η = y/H_w, with its error (default: the counting error
    C(1 − C)√(1/n_s + 1/n_L) of the two species' visits, floored at 0.01). ``cells`` holds the
    distinct s and η and each row's index into them."""

    name: ClassVar[str] = "concentration"
    unit: ClassVar[str] = "1"
    display: ClassVar[str] = "fines concentration C(y/H_w)"
    table: ClassVar = CONCENTRATION_PROFILES
    needs_solve: ClassVar[bool] = True
    correlated_along: ClassVar[str] = "depth"
    value_range: ClassVar[tuple] = (0.0, 1.0)

    s: np.ndarray
    eta: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    bins: CellBins | None
    s_cells: np.ndarray
    eta_cells: np.ndarray
    s_index: np.ndarray
    eta_index: np.ndarray

    def __init__(self, s, eta, value, sigma, bins=None):
        self.s, self.eta = np.asarray(s, float), np.asarray(eta, float)
        self.value, self.sigma = np.asarray(value, float), np.asarray(sigma, float)
        self.bins = bins if bins is None or isinstance(bins, CellBins) else CellBins(*bins)
        self.s_cells, self.eta_cells = np.unique(self.s), np.unique(self.eta)
        self.s_index = np.searchsorted(self.s_cells, self.s).astype(np.int32)
        self.eta_index = np.searchsorted(self.eta_cells, self.eta).astype(np.int32)

    @property
    def cells(self) -> tuple:
        """(s unique, η unique, row index into s, into η), as the sampling takes them."""
        return (self.s_cells, self.eta_cells, self.s_index, self.eta_index)

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        t = CONCENTRATION_PROFILES
        c = column(table, t, "concentration")
        ok = np.isfinite(c)
        err = column(table, t, "concentration_err", np.nan)
        # Two tracer populations: C = C_f0 O_s / (C_f0 O_s + (1 - C_f0) O_L) has the
        # relative errors of O_s and O_L, each counted in its own visits.
        n_s = np.maximum(column(table, t, "visits_small", 0.0), 0.5)
        n_l = np.maximum(column(table, t, "visits_large", 0.0), 0.5)
        counting = np.clip(c * (1 - c), 0.0, None) * np.sqrt(1.0 / n_s + 1.0 / n_l)
        err = np.where(np.isfinite(err) & (err > 0), err, counting)
        edges = ("x_lo_over_2L", "x_hi_over_2L", "y_lo_over_Hw", "y_hi_over_Hw")
        return cls(
            column(table, t, "x_over_2L")[ok],
            column(table, t, "y_over_Hw")[ok],
            c[ok],
            np.maximum(err[ok], SIGMA_FLOOR),
            read_bins(table, t, edges, ok) or None,
        )

    def predict(self, ctx):
        return self.observe(ctx.steady(), ctx.model, ctx.sampling)

    def observe(self, sol, model, sampling):
        """The model C at the rows from an already solved state ``sol``."""
        return sampling.concentration(sol, model, self.cells, bins_tuple(self.bins))

    def positions(self, geometry):
        L = float(geometry.half_chord)
        x = self.s * 2 * L
        return {
            "x_m": x,
            "y_m": self.eta * np.asarray(geometry.bed_depth(x)),
            "x_over_2L": self.s,
            "y_over_Hw": self.eta,
        }

    def fit_figure(self, table, model, condition):
        """C(y/H_w) at each station, measured and fitted (the steady solve on the fit's grid)."""
        import jax.numpy as jnp

        from ...plots import plot_concentration_profiles
        from ...segregation import solve_steady

        if not len(table):
            return None
        sol = solve_steady(model, condition.options)
        pos = sorted({round(float(v), 6) for v in table.x_over_2L})
        eta = np.linspace(0.0, 1.0, 101)
        prof = np.asarray(_profiles(sol, model, jnp.asarray(pos), jnp.asarray(eta)))
        fig = plot_concentration_profiles(
            {
                "x_over_2L": table.x_over_2L.to_numpy(),
                "y_over_Hw": table.y_over_Hw.to_numpy(),
                "concentration": table.measured.to_numpy(),
                "concentration_err": table.sigma.to_numpy(),
            },
            pos,
            model=(eta, prof),
        )
        fig.suptitle(f"{condition.name}: fines concentration C(y/H_w), measured and fitted")
        return "concentration_profiles_fit", fig

    def sampling_label(self, sampling):
        return sampling.label if sampling.reads(bins_tuple(self.bins)) else POINT_LABEL

    @classmethod
    def metrics(cls, rows, mask, Jp, cov):
        mid = np.flatnonzero(mask & (np.abs(rows["x_over_2L"] - MID_CHORD) < 1e-6))
        if not mid.size:
            return {}
        eta = rows["y_over_Hw"][mid]
        co, cp = rows["observed"][mid], rows["predicted"][mid]
        w = np.clip(cp, 0.0, None)
        g = (eta - _centroid(cp, eta)) / np.sum(w) if np.sum(w) > 0 else np.zeros_like(eta)
        gc = g @ Jp[mid]
        ip = int(np.argmax(cp))
        return {
            "peak_observed": float(co.max()),
            "peak_predicted": float(cp[ip]),
            "peak_predicted_sd_param": float(rows["sd_param"][mid][ip]),
            "peak_error": float(cp[ip] - co.max()),
            "centroid_observed_y_over_Hw": _centroid(co, eta),
            "centroid_predicted_y_over_Hw": _centroid(cp, eta),
            "centroid_predicted_sd_param": float(np.sqrt(max(gc @ cov @ gc, 0.0))),
            "centroid_error": _centroid(cp, eta) - _centroid(co, eta),
        }
