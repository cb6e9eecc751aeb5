"""Measured bed turnover times (Eq. 13-17) from active-layer entries and from δ(x)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import fields, structure
from ..bootstrap import replicate_spread
from ..settings import AnalysisSettings
from .bed import (
    Bed,
)


def turnover_summary(
    bed: Bed, depths: pd.DataFrame, a: AnalysisSettings, fines_fraction: float
) -> dict:
    """Measured turnover: the mean time between entries into the active layer per species,
    with a bootstrap error, and Eq. 15-17 evaluated with the measured δ(x) and interface
    concentration (s)."""
    ok = np.isfinite(depths["delta_m"].to_numpy())
    if ok.sum() < 2:
        return {}
    L = bed.half_chord
    # δ vanishes at the chord ends.
    xs = np.r_[0.0, depths["x_m"].to_numpy()[ok], 2 * L]
    ds = np.r_[0.0, depths["delta_m"].to_numpy()[ok], 0.0]

    def delta_of_x(xx):
        return np.interp(xx, xs, ds)

    out = {}
    if bed.two_species:
        out["eq17"] = _eq17_from_data(bed, delta_of_x, fines_fraction, a.profile_dy_m)
    r = bed.resampler
    for name, m in bed.groups.items():
        tr = bed.tr
        iv, _, at = structure.active_layer_entries(
            tr.t[m],
            bed.x[m],
            bed.y[m],
            tr.tracer[m],
            bed.seg[m],
            delta_of_x,
            min_dwell=a.turnover_min_dwell_s,
        )
        if not iv.size:
            continue
        err = float(np.std(iv, ddof=1) / np.sqrt(iv.size)) if iv.size > 1 else np.nan
        method = "intervals"
        if r is not None:
            unit = r.unit[m][at]
            s_u = np.bincount(unit, iv, r.n_units)
            n_u = np.bincount(unit, minlength=r.n_units).astype(float)
            with np.errstate(invalid="ignore", divide="ignore"):
                reps = r.replicate(s_u) / r.replicate(n_u)
            boot = float(replicate_spread(reps))
            if np.isfinite(boot):
                err, method = max(boot, err), "bootstrap"
        out[name] = {
            "value": float(np.mean(iv)),
            "err": None if not np.isfinite(err) else err,
            "err_method": method,
            "n_intervals": int(iv.size),
        }
    return out


def _eq17_from_data(bed: Bed, delta_of_x, cf0, band, n_bins=10):
    """(t_br)_S and (t_br)_L of Eq. 15-17 from measured δ(x) and the occupancy-derived
    concentration just below the interface (a ``band`` m thick, passive side) over the first
    half-chord, with the measured geometry and ω (s)."""
    from ...turnover import influx_density

    g = bed.geometry
    L, h, area = float(g.half_chord), float(g.h), float(g.bed_area)
    x, y, w = bed.x, bed.y, bed.w
    edges = np.linspace(0.0, L, n_bins + 1)
    xc = 0.5 * (edges[1:] + edges[:-1])
    d = delta_of_x(x)
    near = (y > d) & (y < d + band) & (x >= 0) & (x < L)
    ix = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_bins - 1)
    occ = {}
    for name in ("small", "large"):
        m = near & bed.masks[name]
        occ[name] = np.bincount(ix[m], w[m], n_bins) / max(w[bed.masks[name]].sum(), 1e-300)
    c, _ = fields.concentration_from_occupancy(occ["small"], occ["large"], cf0)
    ok = np.isfinite(c)
    if ok.sum() < 3:
        return None
    xs = np.linspace(0.0, L, 401)
    dd = delta_of_x(xs)
    influx = np.asarray(influx_density(bed.frame.omega, L, h, xs, dd, np.gradient(dd, xs)))
    cf = np.interp(xs, xc[ok], c[ok])
    m_s = np.trapezoid(influx * cf, xs)
    m_l = np.trapezoid(influx * (1 - cf), xs)
    return {
        "small_s": area * cf0 / m_s,
        "large_s": area * (1 - cf0) / m_l,
        "interface_concentration_mean": float(np.mean(c[ok])),
    }
