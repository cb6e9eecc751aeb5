"""Bed structure from binned bed-frame velocities: u(y) profiles, the active-layer depth δ(x),
the flow-reversal depth α(x), Λ = α/δ, the surface velocity u_s(x) and measured turnover.

Criterion for δ (stated in docs/analysis.md): scanning a profile u(y) up from the wall, δ is the
depth at which the mean u first departs from the rigid-body line u_r = -ω(h + y) by more than
``threshold`` × |u_r| and by more than 3 standard errors, linearly interpolated between bins.
α is the zero crossing of u(y) below the surface, also interpolated.
"""

from __future__ import annotations

import numpy as np

from .blocks import CHUNK, map_blocks
from .fields import _binner, bin_index, binned_stats, visits

__all__ = [
    "profile_bins",
    "velocity_profiles",
    "layer_depths",
    "surface_velocity",
    "active_layer_entries",
]


def profile_bins(s, y, s_positions, half_width, y_edges):
    """Flat bin indices of depth profiles in bands |x/2L - s_k| < half_width: a list of
    (flat (n,), stations) pairs, bin ``k * n_y + j`` for station k and depth bin j (-1 outside).
    Disjoint bands share one index; overlapping bands get one index each."""
    n_y = len(y_edges) - 1
    sp = np.asarray(s_positions, float)
    order = np.argsort(sp)
    disjoint = np.all(np.diff(sp[order]) >= 2 * half_width)
    out = []
    if disjoint:
        # The nearest station is the number of midpoints below s (a handful of comparisons,
        # cheaper than a binary search), then the band test, in cache-sized chunks.
        mids = 0.5 * (sp[order][1:] + sp[order][:-1])
        flat = np.empty(np.shape(s), np.int64)
        ybins = _binner(y_edges)

        def block(lo, hi):
            for a in range(lo, hi, CHUNK):
                e = min(a + CHUNK, hi)
                sc, yc = s[a:e], ybins(y[a:e])
                r = np.zeros(e - a, np.int64)
                for m in mids:
                    r += sc > m
                k = order[r]
                inside = np.abs(sc - sp[k]) < half_width
                inside &= yc >= 0
                k *= n_y
                k += yc
                flat[a:e] = np.where(inside, k, -1)

        map_blocks(block, flat.size)
        out.append((flat, list(range(sp.size))))
        return out
    iy = bin_index(y, y_edges)
    for k in range(sp.size):
        inside = np.abs(s - sp[k]) < half_width
        out.append((np.where(inside & (iy >= 0), k * n_y + iy, -1), [k]))
    return out


def velocity_profiles(s, y, u, v, w, tracer, *, segment, s_positions, half_width, y_edges):
    """u(y) and v(y) statistics in bands |x/2L - s_k| < half_width: a dict of (n_s, n_y) arrays
    (mean/se/std/visits for u and v, and y centres)."""
    n_y = len(y_edges) - 1
    n_s = len(s_positions)
    mean = np.full((n_s, n_y, 2), np.nan)
    se = np.full((n_s, n_y, 2), np.nan)
    std = np.full((n_s, n_y), np.nan)
    nv = np.zeros((n_s, n_y))
    cnt = np.zeros((n_s, n_y))
    uv = (u, v)
    for flat, grp in profile_bins(s, y, s_positions, half_width, y_edges):
        st = binned_stats(flat, n_s * n_y, uv, w, visits(flat, tracer, segment))
        for k in grp:
            sl = slice(k * n_y, (k + 1) * n_y)
            mean[k], se[k] = st["mean"][sl], st["se"][sl]
            std[k] = st["std"][sl, 0]
            nv[k], cnt[k] = st["visits"][sl], st["count"][sl]
    return {
        "u": mean[..., 0],
        "v": mean[..., 1],
        "u_se": se[..., 0],
        "v_se": se[..., 1],
        "u_std": std,
        "visits": nv,
        "count": cnt,
        "y": 0.5 * (y_edges[1:] + y_edges[:-1]),
    }


def _crossing(y, f, k):
    """Linear zero of f between bins k and k+1."""
    f0, f1 = f[k], f[k + 1]
    return y[k] + f0 / (f0 - f1) * (y[k + 1] - y[k])


def layer_depths(
    y, u, u_se, rigid_u, *, threshold=0.1, min_visits=None, visits_=None, bed_depth=None
):
    """(δ, σ_δ, α, σ_α) of one u(y) profile (m); NaN where no crossing is found."""
    y = np.asarray(y)
    good = np.isfinite(u)
    if min_visits is not None and visits_ is not None:
        good &= visits_ >= min_visits
    if bed_depth is not None:
        good &= y < bed_depth
    idx = np.flatnonzero(good)
    if idx.size < 4:
        return (np.nan,) * 4
    yy, uu, se = y[idx], u[idx], u_se[idx]
    ur = rigid_u(yy)
    dev = np.abs(uu - ur) - np.maximum(threshold * np.abs(ur), 3.0 * se)
    delta = sig_d = np.nan
    # Deepest bin that departs, with the next deeper one rigid: the interface lies between.
    dep = np.flatnonzero(dev > 0)
    if dep.size and dep[-1] < yy.size - 1:
        k = dep[-1]
        delta = _crossing(yy, dev, k)
        slope = abs((dev[k + 1] - dev[k]) / (yy[k + 1] - yy[k]))
        sig_d = np.hypot(
            np.hypot(se[k], se[k + 1]) / max(slope, 1e-300), (yy[k + 1] - yy[k]) / np.sqrt(12.0)
        )
    alpha = sig_a = np.nan
    neg = np.flatnonzero((uu[:-1] > 0) & (uu[1:] <= 0))
    if neg.size:
        k = neg[0]
        alpha = _crossing(yy, uu, k)
        slope = abs((uu[k + 1] - uu[k]) / (yy[k + 1] - yy[k]))
        sig_a = np.hypot(se[k], se[k + 1]) / max(slope, 1e-300)
    return delta, sig_d, alpha, sig_a


def surface_velocity(s, y, u, v, w, tracer, *, segment, s_edges, layer):
    """Mean u and v of locations shallower than ``layer`` (m) per x/2L bin: the surface
    velocity u_s(x) and the surface y-velocity (dict of arrays, SI)."""
    n = len(s_edges) - 1
    flat = np.where(y < layer, bin_index(s, s_edges), -1)
    st = binned_stats(flat, n, np.stack([u, v], 1), w, visits(flat, tracer, segment))
    return {
        "s": 0.5 * (s_edges[1:] + s_edges[:-1]),
        "us": st["mean"][:, 0],
        "us_se": st["se"][:, 0],
        "vs": st["mean"][:, 1],
        "vs_se": st["se"][:, 1],
        "visits": st["visits"],
    }


def active_layer_entries(t, x, y, tracer, segment, delta_of_x, *, min_dwell=0.1):
    """Times between successive entries into the active layer (y < δ(x)), per location
    stream: an entry counts after at least ``min_dwell`` s in the passive region. Returns
    (intervals (s), tracer of each interval, index of the location that ends each interval)."""
    active = y < delta_of_x(x)
    passive = ~active
    n = t.size
    idx = np.arange(n)
    same = np.zeros(n, bool)
    same[1:] = (tracer[1:] == tracer[:-1]) & (segment[1:] == segment[:-1])
    # The location at which the current passive run began (runs restart in each stream).
    run_start = passive & ~(same & np.r_[False, passive[:-1]])
    began = np.maximum.accumulate(np.where(run_start, idx, 0))
    prev = np.maximum(idx - 1, 0)
    entry = active & same & np.r_[False, passive[:-1]]
    entry &= t - t[began[prev]] >= min_dwell
    e = np.flatnonzero(entry)
    if e.size < 2:
        return np.zeros(0), np.zeros(0, tracer.dtype), np.zeros(0, np.int64)
    stream = np.cumsum(~same) - 1
    pair = stream[e[1:]] == stream[e[:-1]]
    return (t[e[1:]] - t[e[:-1]])[pair], tracer[e[1:]][pair], e[1:][pair]
