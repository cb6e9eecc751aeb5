"""Active-layer depth δ(x), read from the velocity profiles by the departure rule."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from ...tables import LAYER_DEPTHS
from .base import ObservationKind, chord_positions, column, default_sigma

__all__ = ["LayerDepth"]

#: δ errors within this chord range are scored in % by validate.
DELTA_SCORED = (0.1, 0.9)


class LayerDepth(ObservationKind):
    """δ (m) at chord position x (m), with its error: the statistical error, and where the
    model's δ is not read by the analysis' rule, the threshold systematic in quadrature."""

    name: ClassVar[str] = "delta"
    value_range: ClassVar[tuple] = (0.0, np.inf)
    unit: ClassVar[str] = "m"
    display: ClassVar[str] = "active-layer depth δ(x)"
    table: ClassVar = LAYER_DEPTHS

    x: np.ndarray
    value: np.ndarray
    sigma: np.ndarray

    def __init__(self, x, value, sigma):
        self.x = np.asarray(x, float)
        self.value, self.sigma = np.asarray(value, float), np.asarray(sigma, float)

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        t = LAYER_DEPTHS
        d = column(table, t, "delta_m")
        ok = np.isfinite(d)
        err = column(table, t, "delta_err_m", np.nan)
        # Against a model δ of another definition the threshold's systematic is as real as
        # the statistical error; read by the same rule it is no error at all.
        sys = np.nan_to_num(column(table, t, "delta_sys_m", 0.0)) if delta_sys else 0.0
        err = np.hypot(err, sys)
        return cls(column(table, t, "x_m")[ok], d[ok], default_sigma(d[ok], err[ok]))

    def layer_positions(self):
        return self.x

    def predict(self, ctx):
        return ctx.delta_rule(ctx.model.flow, jnp.asarray(self.x), layer=ctx.layer_at(self.name))

    def positions(self, geometry):
        return chord_positions(geometry, self.x)

    @classmethod
    def metrics(cls, rows, mask, Jp, cov):
        lo, hi = DELTA_SCORED
        s = rows["x_over_2L"]
        m = mask & (s >= lo - 1e-9) & (s <= hi + 1e-9)
        if not m.any():
            return {}
        err = rows["predicted"][m] - rows["observed"][m]
        pct = 100.0 * err / rows["observed"][m]
        i = int(np.argmax(np.abs(pct)))
        return {
            "delta_error_pct_max": float(np.abs(pct).max()),
            "delta_error_pct_max_at_x_over_2L": float(s[m][i]),
            "delta_error_pct_rms": float(np.sqrt(np.mean(pct**2))),
            "delta_bias_pct": float(np.mean(pct)),
        }
