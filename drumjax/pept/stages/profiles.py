"""Depth profiles of u and v at the stations (Fig. 6, 7, 10), with their bootstrap errors and
the check that the bootstrap blocks are long enough."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from .. import structure
from ..bootstrap import Resampler, replicate_spread
from ..settings import AnalysisSettings
from .bed import (
    Bed,
    binned_error,
    species_binned,
)


def depth_edges(bed: Bed, a: AnalysisSettings):
    """Depth bin edges (m) from the surface to the deepest point of the bed."""
    dy = a.profile_dy_m
    return np.arange(0.0, float(bed.geometry.bed_depth(bed.half_chord)) + dy, dy)


def _at_centre(means, half_width):
    """u at the station's centre from a bin's weighted means of (u, v, dx, dx², u dx, dx³,
    dx⁴, u dx²), dx the offset in x/2L from the centre: the intercept of a local quadratic fit
    of u in x. A band average misses it where δ changes fast along x (towards the chord ends
    the bed thins and δ falls, so the band's far side weighs in deeper). Where the visits span
    too little of the band for a quadratic, a line; for a line, the band mean."""
    mu, m1, m2, mu1 = means[..., 0], means[..., 2], means[..., 3], means[..., 4]
    m3, m4, mu2 = means[..., 5], means[..., 6], means[..., 7]
    var = m2 - m1 * m1
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (mu1 - mu * m1) / var
    linear = np.where(np.isfinite(slope) & (var > (0.1 * half_width) ** 2), mu - slope * m1, mu)
    one = np.ones_like(m1)
    A = np.stack(
        [np.stack([one, m1, m2], -1), np.stack([m1, m2, m3], -1), np.stack([m2, m3, m4], -1)],
        -2,
    )
    b = np.stack([mu, mu1, mu2], -1)
    ok = np.isfinite(A).all((-1, -2)) & np.isfinite(b).all(-1) & (var > (0.2 * half_width) ** 2)
    A = np.where(ok[..., None, None], A, np.eye(3))
    ok &= np.abs(np.linalg.det(A)) > 1e-12 * half_width**6
    A = np.where(ok[..., None, None], A, np.eye(3))
    coef = np.linalg.solve(A, np.where(ok[..., None], b, 0.0)[..., None])[..., 0]
    return np.where(ok & np.isfinite(coef[..., 0]), coef[..., 0], linear)


def profile_statistics(bed: Bed, a: AnalysisSettings) -> dict:
    """u(y), v(y) per station (Fig. 6, 7, 10), per species and pooled: a dict by group of
    (n_s, n_y) arrays ``u``, ``v``, ``u_err``, ``v_err``, ``u_se_visits``, ``u_std``,
    ``visits``, ``count``, ``time`` (s), ``units``, ``u_centre`` (u at the station's centre,
    :func:`_at_centre`), and the bootstrap replicates ``u_boot``, ``u_centre_boot``
    (B, n_s, n_y)."""
    pos_s = np.asarray(a.profile_positions, float)
    y_edges = depth_edges(bed, a)
    n_s, n_y = pos_s.size, len(y_edges) - 1
    B = bed.resampler.replicates if bed.resampler is not None else 0
    keys = ("u", "v", "u_err", "v_err", "u_se_visits", "u_std", "visits", "count", "time", "units")
    keys += ("u_centre",)
    out = {g: {k: np.full((n_s, n_y), np.nan) for k in keys} for g in ("small", "large", "all")}
    for g in out:
        out[g]["u_boot"] = np.full((B, n_s, n_y), np.nan)
        out[g]["u_centre_boot"] = np.full((B, n_s, n_y), np.nan)
        out[g]["y"] = 0.5 * (y_edges[1:] + y_edges[:-1])
    hw = a.profile_half_width
    for flat, grp in structure.profile_bins(bed.s, bed.y, pos_s, hw, y_edges):
        dx = np.where(flat >= 0, bed.s - pos_s[np.maximum(flat, 0) // n_y], 0.0)
        dx2 = dx * dx
        # Columns, not an (n, 8) stack: the sums read them one at a time.
        values = [bed.u, bed.v, dx, dx2, bed.u * dx, dx2 * dx, dx2 * dx2, bed.u * dx2]
        res = species_binned(bed, flat, n_s * n_y, values)
        for g, st in res.items():
            o = out[g]
            for k in grp:
                sl = slice(k * n_y, (k + 1) * n_y)
                o["u"][k], o["v"][k] = st["mean"][sl, 0], st["mean"][sl, 1]
                o["u_centre"][k] = _at_centre(st["mean"][sl], hw)
                o["u_err"][k], o["v_err"][k] = binned_error(st, 0)[sl], binned_error(st, 1)[sl]
                o["u_se_visits"][k] = st["se"][sl, 0]
                o["u_std"][k] = st["std"][sl, 0]
                o["visits"][k], o["count"][k] = st["visits"][sl], st["count"][sl]
                o["time"][k] = st["time"][sl]
                if "boot" in st:
                    o["u_boot"][:, k] = st["boot"][:, sl, 0]
                    o["u_centre_boot"][:, k] = _at_centre(st["boot"][:, sl], hw)
                    o["units"][k] = st["units"][sl]
    return out


def check_block_length(bed: Bed, a: AnalysisSettings, prof: dict) -> float | None:
    """With blocks shorter than whole records, redo the u(y) bootstrap with blocks twice as
    long: errors that grow mean that streamlines persist longer than a block, so that the
    errors are still too small. Warns, and returns the median ratio (None when not run)."""
    r = bed.resampler
    if r is None or bed.records_resampled:
        return None
    block = r.block_s
    longer = Resampler.of_blocks(
        bed.tr.t, bed.tr.tracer, 2.0 * block, r.replicates, a.bootstrap_seed + 1
    )
    if longer.n_units < 8:
        return None
    twice = dataclasses.replace(bed, resampler=longer)
    long = profile_statistics(twice, a)["all"]
    one = replicate_spread(prof["all"]["u_boot"])
    two = replicate_spread(long["u_boot"])
    ok = np.isfinite(one) & np.isfinite(two) & (one > 0) & (prof["all"]["visits"] >= a.min_visits)
    if ok.sum() < 5:
        return None
    ratio = float(np.median(two[ok] / one[ok]))
    if ratio > 1.2:
        bed.warnings.append(
            f"the bootstrap errors of u(y) grow by {100 * (ratio - 1):.0f} % when the blocks "
            f"double from {block:.3g} s: tracers keep their streamlines longer than a block, "
            "so the errors are still too small; set [analysis] bootstrap_block_revolutions "
            "longer (or track more tracers)"
        )
    return ratio


def velocity_profile_table(
    prof: dict, L: float, a: AnalysisSettings, species=("small", "large")
) -> pd.DataFrame:
    """The velocity-profile table: bins with at least ``min_visits`` visits, per species
    present (``species``) and pooled. With no species named, the pooled rows' small-tracer
    fraction is unknown (NaN)."""
    pos_s = np.asarray(a.profile_positions, float)
    hw, dy = a.profile_half_width, a.profile_dy_m
    with np.errstate(invalid="ignore", divide="ignore"):
        small = prof["small"]["time"] / prof["all"]["time"]
    if not species:
        small = np.full_like(small, np.nan)
    share = {"small": np.ones_like(small), "large": np.zeros_like(small), "all": small}
    parts = []
    for g, o in prof.items():
        if g != "all" and g not in species:
            continue
        k, j = np.nonzero(o["visits"] >= a.min_visits)
        parts.append(
            pd.DataFrame(
                {
                    "x_over_2L": pos_s[k],
                    "x_m": 2 * L * pos_s[k],
                    "y_m": o["y"][j],
                    "x_lo_m": 2 * L * np.clip(pos_s[k] - hw, 0.0, 1.0),
                    "x_hi_m": 2 * L * np.clip(pos_s[k] + hw, 0.0, 1.0),
                    "y_lo_m": o["y"][j] - 0.5 * dy,
                    "y_hi_m": o["y"][j] + 0.5 * dy,
                    "small_fraction": share[g][k, j],
                    "species": g,
                    "u_m_s": o["u"][k, j],
                    "u_err_m_s": o["u_err"][k, j],
                    "u_err_visits_m_s": o["u_se_visits"][k, j],
                    "u_std_m_s": o["u_std"][k, j],
                    "v_m_s": o["v"][k, j],
                    "v_err_m_s": o["v_err"][k, j],
                    "visits": o["visits"][k, j],
                    "count": o["count"][k, j],
                    "units": o["units"][k, j],
                }
            )
        )
    return pd.concat(parts, ignore_index=True)
