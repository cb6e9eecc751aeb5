"""Fines concentration C(y/H_w) from the two species' occupancies (Section 3, Fig. 14, 15)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .. import fields, structure
from ..bootstrap import replicate_spread
from ..settings import AnalysisSettings
from .bed import (
    Bed,
)

#: Bins of y/H_w for the concentration profiles.
N_ETA = 10


def concentration_table(bed: Bed, a: AnalysisSettings, fines_fraction: float) -> pd.DataFrame:
    """Concentration C_f (Section 3, from the two species' occupancies) against y/H_w per
    station (Fig. 14, 15), with bootstrap errors (floored by the counting error)."""
    L = bed.half_chord
    eta = bed.y / np.maximum(np.asarray(bed.geometry.bed_depth(np.clip(bed.x, 0.0, 2 * L))), 1e-9)
    eta_edges = np.linspace(0.0, 1.0, N_ETA + 1)
    pos_s = np.asarray(a.profile_positions, float)
    n_s = pos_s.size
    occ = np.zeros((2, n_s, N_ETA))
    vis = np.zeros((2, n_s, N_ETA))
    tot = np.array([bed.w[bed.code == c].sum() for c in (0, 1)])
    r = bed.resampler
    if r is not None:
        occ_b = np.zeros((r.replicates, 2, n_s, N_ETA))
        tot_u = np.bincount(r.unit * 2 + bed.code, bed.w, 2 * r.n_units).reshape(-1, 2)
        tot_b = r.replicate(tot_u)
    for flat, grp in structure.profile_bins(bed.s, eta, pos_s, a.profile_half_width, eta_edges):
        nb = n_s * N_ETA
        f2 = np.where(flat >= 0, bed.code * nb + flat, -1)
        ok = f2 >= 0
        t_bins = np.bincount(f2[ok], bed.w[ok], 2 * nb).reshape(2, n_s, N_ETA)
        new = fields.visits(f2, bed.tr.tracer, bed.seg)
        v_bins = np.bincount(f2[new], minlength=2 * nb).astype(float).reshape(2, n_s, N_ETA)
        for k in grp:
            occ[:, k] = t_bins[:, k] / tot[:, None]
            vis[:, k] = v_bins[:, k]
        if r is not None:
            per = r.unit_sums(f2, 2 * nb, bed.w).reshape(r.n_units, 2, n_s, N_ETA)
            rep = r.replicate(per)
            with np.errstate(invalid="ignore", divide="ignore"):
                for k in grp:
                    occ_b[:, :, k] = rep[:, :, k] / tot_b[:, :, None]
    c, e = fields.concentration_from_occupancy(occ[0], occ[1], fines_fraction, vis[0], vis[1])
    if r is not None:
        cb, _ = fields.concentration_from_occupancy(occ_b[:, 0], occ_b[:, 1], fines_fraction)
        e = np.fmax(replicate_spread(cb), e)
    k, j = np.meshgrid(np.arange(n_s), np.arange(N_ETA), indexing="ij")
    k, j = k.ravel(), j.ravel()
    hw = a.profile_half_width
    return pd.DataFrame(
        {
            "x_over_2L": pos_s[k],
            "y_over_Hw": 0.5 * (eta_edges[j] + eta_edges[j + 1]),
            "x_lo_over_2L": np.clip(pos_s[k] - hw, 0.0, 1.0),
            "x_hi_over_2L": np.clip(pos_s[k] + hw, 0.0, 1.0),
            "y_lo_over_Hw": eta_edges[j],
            "y_hi_over_Hw": eta_edges[j + 1],
            "occupancy_small": occ[0][k, j],
            "occupancy_large": occ[1][k, j],
            "visits_small": vis[0][k, j],
            "visits_large": vis[1][k, j],
            "concentration": c[k, j],
            "concentration_err": e[k, j],
        }
    )
