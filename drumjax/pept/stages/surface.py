"""Surface velocity u_s(x), v_s(x) (Fig. 8, 9) and u_m at mid-chord."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import fields
from ..bootstrap import replicate_spread
from ..settings import AnalysisSettings
from .bed import (
    Bed,
    binned_error,
    species_binned,
)


def surface_velocity_table(bed: Bed, a: AnalysisSettings):
    """Surface velocity u_s(x) and v_s(x) in 20 bins of x/2L (Fig. 8, 9), and u_m = u_s at
    mid-chord with its bootstrap error (m/s)."""
    s_edges = np.linspace(0.0, 1.0, 21)
    flat = np.where(bed.y < a.surface_layer_m, fields.bin_index(bed.s, s_edges), -1)
    groups = species_binned(bed, flat, 20, [bed.u, bed.v])
    st = groups["all"]
    with np.errstate(invalid="ignore", divide="ignore"):
        small = groups["small"]["time"] / st["time"] if bed.masks else np.full(20, np.nan)
    sc = 0.5 * (s_edges[1:] + s_edges[:-1])
    L = bed.half_chord
    good = st["visits"] >= a.min_visits
    mid = np.flatnonzero(good)

    def at_mid(us):
        ok = mid[np.isfinite(us[mid])]
        return float(np.interp(0.5, sc[ok], us[ok])) if ok.size >= 2 else np.nan

    u_m = at_mid(st["mean"][:, 0])
    u_m_err = np.nan
    if "boot" in st:
        u_m_err = float(replicate_spread(np.array([at_mid(b[:, 0]) for b in st["boot"]])))
    table = pd.DataFrame(
        {
            "x_over_2L": sc[good],
            "x_over_L": 2 * sc[good],
            "x_m": 2 * L * sc[good],
            "x_lo_m": 2 * L * s_edges[:-1][good],
            "x_hi_m": 2 * L * s_edges[1:][good],
            "y_lo_m": 0.0,
            "y_hi_m": a.surface_layer_m,
            "small_fraction": small[good],
            "us_m_s": st["mean"][good, 0],
            "us_err_m_s": binned_error(st, 0)[good],
            "us_over_um": st["mean"][good, 0] / u_m,
            "vs_m_s": st["mean"][good, 1],
            "vs_err_m_s": binned_error(st, 1)[good],
            "visits": st["visits"][good],
        }
    )
    return table, u_m, u_m_err
