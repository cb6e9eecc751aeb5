"""Lab-plane occupancy (Fig. 11) and the lab-frame velocity field (Fig. 5)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .. import fields
from ..settings import AnalysisSettings
from ..trajectories import (
    steps_ok,
)
from .bed import (
    Bed,
)


def occupancy_table(bed: Bed, a: AnalysisSettings, max_gap: float):
    """Occupancy in the lab transverse plane (Fig. 11) per species: the table and the maps,
    plus the axial occupancy (Fig. 12)."""
    tr, frame, w = bed.tr, bed.frame, bed.w
    R, cell = frame.radius, a.cell_m
    n = int(math.ceil(R / cell))
    edges = np.linspace(-n * cell, n * cell, 2 * n + 1)
    X, Z = frame.plane(tr.pos)
    nb = len(edges) - 1
    flat_lab = fields.flat_bins(X, edges, Z, edges)
    occ, vis = {}, {}
    for name, m in bed.groups.items():
        f = np.where(m, flat_lab, -1)
        if a.occupancy_mode == "point":
            occ[name] = fields.occupancy_of(f, nb, nb, np.where(m, w, 0.0))
        else:
            keep = m[:-1] & m[1:] & steps_ok(tr, max_gap)
            occ[name] = fields.path_occupancy(
                X, Z, keep, np.diff(tr.t), edges, edges, radius=a.tracer_radius_m
            )
        new = fields.visits(f, tr.tracer, bed.seg)
        vis[name] = np.bincount(f[new], minlength=nb * nb).astype(float).reshape(nb, nb)
    cX = 0.5 * (edges[1:] + edges[:-1])
    GX, GZ = np.meshgrid(cX, cX, indexing="ij")
    names = list(occ)
    table = pd.DataFrame(
        {
            "X_m": np.tile(GX.ravel(), len(names)),
            "Z_m": np.tile(GZ.ravel(), len(names)),
            "species": np.repeat(names, GX.size),
            "occupancy": np.concatenate([occ[k].ravel() for k in names]),
            "visits": np.concatenate([vis[k].ravel() for k in names]),
        }
    )
    zc = tr.pos[:, frame.axial]
    z_edges = np.linspace(np.min(zc), np.max(zc), 41)
    axial = {
        k: np.histogram(zc[m], z_edges, weights=w[m])[0] / max(w[m].sum(), 1e-300)
        for k, m in bed.groups.items()
    }
    arrays = {
        "lab_edges_m": edges,
        "occupancy": occ,
        "axial_edges_m": z_edges,
        "axial_occupancy": axial,
        "_flat_lab": flat_lab,
        "_cell_centres": (GX, GZ),
    }
    return table, arrays


def velocity_field_table(bed: Bed, flat_lab, centres):
    """Velocity vector field in the lab plane (Fig. 5): mean, std and count per cell."""
    frame = bed.frame
    nb2 = centres[0].size
    st = fields.binned_stats(
        flat_lab,
        nb2,
        (bed.vel[:, frame.ix], bed.vel[:, frame.iz], bed.u, bed.v),
        bed.w,
        fields.visits(flat_lab, bed.tr.tracer, bed.seg),
    )
    return pd.DataFrame(
        {
            "X_m": centres[0].ravel(),
            "Z_m": centres[1].ravel(),
            "vX_m_s": st["mean"][:, 0],
            "vZ_m_s": st["mean"][:, 1],
            "vX_std_m_s": st["std"][:, 0],
            "vZ_std_m_s": st["std"][:, 1],
            "u_bed_m_s": st["mean"][:, 2],
            "v_bed_m_s": st["mean"][:, 3],
            "count": st["count"],
            "visits": st["visits"],
        }
    )


def bed_visits(bed: Bed, a: AnalysisSettings) -> dict:
    """Visits per bed-frame cell (20 bins of x/2L × 10 of y/H_w), all tracers, and the count
    below which a cell is not used (``[analysis] min_visits``): the data-sufficiency map."""
    L = bed.half_chord
    Hw = np.maximum(np.asarray(bed.geometry.bed_depth(np.clip(bed.x, 0.0, 2 * L))), 1e-9)
    s_edges, eta_edges = np.linspace(0.0, 1.0, 21), np.linspace(0.0, 1.0, 11)
    flat = fields.flat_bins(bed.s, s_edges, bed.y / Hw, eta_edges)
    new = fields.visits(flat, bed.tr.tracer, bed.seg)
    ok = new & (flat >= 0)
    counts = np.bincount(flat[ok], minlength=200).astype(float).reshape(20, 10)
    return {
        "s_edges": s_edges,
        "eta_edges": eta_edges,
        "visits": counts,
        "min_visits": a.min_visits,
    }
