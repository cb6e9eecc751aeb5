"""Fines concentration profiles fitted as log-odds: C is a bounded fraction counted in finite
visits, so it is compared as logit C with the binomial error of its two species' visits (or
the bootstrap's, where larger), through the same steady solve of Eq. 1."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from ...tables import CONCENTRATION_PROFILES, regularised_concentration
from .base import ObservationError, column, read_bins
from .concentration import Concentration

__all__ = ["ConcentrationLogit", "logit", "expit"]

#: The model's C is kept inside [C_MIN, 1 − C_MIN] before its logit: the κ scheme may
#: overshoot 0 or 1 by round-off-sized amounts, where the logit has no value.
C_MIN = 1e-6
#: The smallest logit error: 0.05 is a relative error of 5 % in C/(1 − C).
LOGIT_SIGMA_FLOOR = 0.05
#: How closely the cells' odds C O_L / ((1 − C) O_s) must agree to be the table's C_f0 odds.
ODDS_RTOL = 1e-6


def logit(c):
    """ln(C / (1 − C)) (-)."""
    return np.log(c) - np.log1p(-c)


def expit(z):
    """1 / (1 + e^−z) (-), the inverse of :func:`logit`."""
    return 1.0 / (1.0 + np.exp(-np.asarray(z, float)))


def _table_odds(c, o_s, o_l, where):
    """C_f0/(1 − C_f0) as the table's own concentrations were made with it: every cell both
    species visited gives it exactly, C O_L / ((1 − C) O_s)."""
    ok = np.isfinite(c) & (c > 0) & (c < 1) & (o_s > 0) & (o_l > 0)
    if not ok.any():
        raise ObservationError(
            f"{where}: no cell that both species visited (0 < concentration < 1 with both "
            "occupancies > 0): the logit fit cannot recover the table's fines fraction"
        )
    w = c[ok] * o_l[ok] / ((1.0 - c[ok]) * o_s[ok])
    mid = float(np.median(w))
    if np.max(np.abs(w / mid - 1.0)) > ODDS_RTOL:
        raise ObservationError(
            f"{where}: the cells' concentrations do not follow from their occupancies with one "
            f"fines fraction (odds {w.min():.6g} to {w.max():.6g}): columns concentration and "
            "occupancy_small/occupancy_large disagree"
        )
    return mid


class ConcentrationLogit(Concentration):
    """logit C' (-) in cells at s = x/2L and η = y/H_w: C' the concentration with half a visit
    of each species added (as the analysis' counting error takes it), its error
    √(1/n_s' + 1/n_L'), or the table's error over C'(1 − C') where larger, floored at 0.05.
    Needs the table's occupancy and visit columns."""

    name: ClassVar[str] = "concentration_logit"
    display: ClassVar[str] = "fines concentration, as logit C"

    @classmethod
    def from_table(cls, table, *, species="all", delta_sys=True):
        t = CONCENTRATION_PROFILES
        where = t.file
        need = ("occupancy_small", "occupancy_large", "visits_small", "visits_large")
        missing = [n for n in need if t.col(n) not in table]
        if missing:
            raise ObservationError(
                f"{where}: kind {cls.name!r} needs columns {', '.join(missing)} (the visit "
                "counts and occupancies that `drumjax analyse` writes)"
            )
        c = column(table, t, "concentration")
        o_s, o_l = column(table, t, "occupancy_small"), column(table, t, "occupancy_large")
        n_s, n_l = column(table, t, "visits_small"), column(table, t, "visits_large")
        for n, v in zip(need, (o_s, o_l, n_s, n_l), strict=True):
            bad = ~np.isfinite(v) | (v < 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ObservationError(f"{where}: line {k + 2}: {n} = {float(v[k])!r}: must be ≥ 0")
        odds = _table_odds(c, o_s, o_l, where)
        c_r, ns_r, nl_r = regularised_concentration(o_s, o_l, odds, n_s, n_l)
        counting = np.sqrt(1.0 / ns_r + 1.0 / nl_r)
        err = column(table, t, "concentration_err", np.nan) / (c_r * (1.0 - c_r))
        err = np.where(np.isfinite(err) & (err > counting), err, counting)
        ok = np.isfinite(c)
        edges = ("x_lo_over_2L", "x_hi_over_2L", "y_lo_over_Hw", "y_hi_over_Hw")
        return cls(
            column(table, t, "x_over_2L")[ok],
            column(table, t, "y_over_Hw")[ok],
            logit(c_r[ok]),
            np.maximum(err[ok], LOGIT_SIGMA_FLOOR),
            read_bins(table, t, edges, ok) or None,
        )

    def observe(self, sol, model, sampling):
        c = super().observe(sol, model, sampling)
        c = jnp.clip(c, C_MIN, 1.0 - C_MIN)
        return jnp.log(c) - jnp.log1p(-c)

    def fit_figure(self, table, model, condition):
        """C(y/H_w) at each station, measured (C' and its error carried back from logit C')
        and fitted."""
        c = expit(table.measured.to_numpy())
        linear = table.assign(measured=c, sigma=table.sigma.to_numpy() * c * (1.0 - c))
        return super().fit_figure(linear, model, condition)

    @classmethod
    def metrics(cls, rows, mask, Jp, cov):
        """The mid-chord peak and centroid of C, carried back from logit C (their parameter
        sds by the chain rule, dC = C(1 − C) d logit C)."""
        co, cp = expit(rows["observed"]), expit(rows["predicted"])
        back = {**rows, "observed": co, "predicted": cp}
        back["sd_param"] = np.asarray(rows["sd_param"]) * cp * (1.0 - cp)
        return super().metrics(back, mask, np.asarray(Jp) * (cp * (1.0 - cp))[:, None], cov)
