"""Binned fields from located tracers: occupancy, velocity statistics, profiles, concentration.

Every statistic carries a count of *visits* (runs of consecutive locations of one tracer in a
bin), because consecutive PEPT locations are strongly correlated: standard errors use
std/√visits, not std/√locations.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "bin_index",
    "visits",
    "binned_sums",
    "stats_from_sums",
    "binned_stats",
    "occupancy",
    "occupancy_of",
    "path_occupancy",
    "concentration_from_occupancy",
]


#: Locations per chunk of the element-wise passes: their temporaries stay in cache, which on
#: a 2-core machine makes a pass over 10^7 values several times cheaper than one big pass.
CHUNK = 1 << 16


def bin_index(values, edges):
    """Bin of each value (0..len(edges)-2), or -1 outside the edges (or NaN)."""
    edges = np.asarray(edges, float)
    n = len(edges) - 1
    h = np.diff(edges)
    values = np.asarray(values, float)
    if not np.allclose(h, h[0], rtol=1e-12, atol=0.0):
        k = np.searchsorted(edges, values, side="right") - 1
        k[(k < 0) | (k >= n)] = -1
        return k
    # Uniform bins: arithmetic is ~10x faster than a binary search on 10^7 values. The shift
    # by one bin makes truncation toward zero a floor for every value inside.
    out = np.empty(values.shape, np.int64)
    e0, inv, top = edges[0], 1.0 / h[0], edges[-1]
    flat_v, flat_o = values.reshape(-1), out.reshape(-1)
    for a in range(0, flat_v.size, CHUNK):
        v = flat_v[a : a + CHUNK]
        with np.errstate(invalid="ignore"):
            k = ((v - e0) * inv + 1.0).astype(np.int64)
        k -= 1
        # Values on the top edge belong to the last bin, as in a closed histogram.
        k[(k == n) & (v == top)] = n - 1
        # NaN casts to a huge negative integer: outside, like every value beyond the edges.
        k[(k < 0) | (k >= n)] = -1
        flat_o[a : a + CHUNK] = k
    return out


def flat_index(ia, ib, nb):
    """Flattened 2-D bin index, -1 where either is outside."""
    out = np.empty(np.shape(ia), np.int64)
    for a in range(0, out.shape[0], CHUNK):
        x, y = ia[a : a + CHUNK], ib[a : a + CHUNK]
        out[a : a + CHUNK] = np.where((x >= 0) & (y >= 0), x * nb + y, -1)
    return out


def visits(flat, tracer, segment=None):
    """1 where a location starts a new visit to its bin (a change of bin, tracer or segment)."""
    n = flat.shape[0]
    new = np.ones(n, bool)
    # Segments never span two tracers, so a change of segment covers a change of tracer.
    run = tracer if segment is None else segment
    for a in range(1, n, CHUNK):
        b = min(a + CHUNK, n)
        new[a:b] = (flat[a:b] != flat[a - 1 : b - 1]) | (run[a:b] != run[a - 1 : b - 1])
    return new & (flat >= 0)


def binned_sums(flat, n_bins, values, weights, new_visit):
    """Per flat bin (-1 ignored, locations with a NaN value ignored): the summed weight
    ``time`` (n_bins,), weighted sums of ``values`` ((n, k), or a list of k columns) and of
    their squares (n_bins, k), the location count and the visit count. Sums over disjoint
    sets of tracers add."""
    if isinstance(values, list | tuple):
        # Columns given one by one: no stacked (n, k) copy of 10^7 values.
        cols = [np.asarray(c, float) for c in values]
    else:
        vals = np.asarray(values, float)
        cols = [vals] if vals.ndim == 1 else [vals[:, j] for j in range(vals.shape[1])]
    k = len(cols)
    m = n_bins + 1
    time, count, nvis = np.zeros(m), np.zeros(m), np.zeros(m)
    sums, sqs = np.zeros((k, m)), np.zeros((k, m))
    # Each chunk's bincounts cost a table of m bins: chunk only while that is small.
    step = CHUNK if m <= CHUNK // 4 else max(flat.shape[0], 1)
    for a in range(0, flat.shape[0], step):
        sl = slice(a, a + step)
        fl, wt = flat[sl], weights[sl]
        vv = [c[sl] for c in cols]
        ok = (fl >= 0) & (wt > 0)
        for c in vv:
            ok &= np.isfinite(c)
        # Invalid locations go to an overflow bin that is dropped.
        f = np.where(ok, fl, n_bins)
        w = np.where(ok, wt, 0.0)
        time += np.bincount(f, w, m)
        count += np.bincount(f, minlength=m)
        nvis += np.bincount(f[new_visit[sl] & ok], minlength=m)
        for j in range(k):
            c0 = np.where(ok, vv[j], 0.0)
            wc = w * c0
            sums[j] += np.bincount(f, wc, m)
            wc *= c0
            sqs[j] += np.bincount(f, wc, m)
    return {
        "time": time[:n_bins],
        "sum": sums[:, :n_bins].T.copy(),
        "sq": sqs[:, :n_bins].T.copy(),
        "count": count[:n_bins],
        "visits": nvis[:n_bins],
    }


def stats_from_sums(sums: dict) -> dict:
    """Weighted mean, standard deviation, standard error (std/√visits), counts and time per
    bin from :func:`binned_sums` (NaN in empty bins)."""
    sw, nv = sums["time"], sums["visits"]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sums["sum"] / sw[:, None]
        std = np.sqrt(np.clip(sums["sq"] / sw[:, None] - mean**2, 0.0, None))
        se = std / np.sqrt(np.maximum(nv, 1.0))[:, None]
    empty = sw <= 0
    mean[empty], std[empty], se[empty] = np.nan, np.nan, np.nan
    return {
        "mean": mean,
        "std": std,
        "se": se,
        "count": sums["count"].astype(np.int64),
        "visits": nv,
        "time": sw,
    }


def binned_stats(flat, n_bins, values, weights, new_visit):
    """Weighted mean, standard deviation, standard error, location count and visit count of
    ``values`` (n,) or (n, k) per flat bin (-1 ignored, NaN values ignored)."""
    st = stats_from_sums(binned_sums(flat, n_bins, values, weights, new_visit))
    if not isinstance(values, list | tuple) and np.ndim(values) == 1:
        st = {**st, "mean": st["mean"][:, 0], "std": st["std"][:, 0], "se": st["se"][:, 0]}
    return st


def occupancy(a, b, edges_a, edges_b, weights):
    """Fraction of the total time spent in each (a, b) cell: shape (len(edges_a)-1,
    len(edges_b)-1), summing to the fraction of time spent inside the grid."""
    na, nb = len(edges_a) - 1, len(edges_b) - 1
    flat = flat_index(bin_index(a, edges_a), bin_index(b, edges_b), nb)
    return occupancy_of(flat, na, nb, weights)


def occupancy_of(flat, na, nb, weights):
    """Occupancy (na, nb) from flat cell indices (-1 outside) and time weights."""
    ok = flat >= 0
    occ = np.bincount(np.where(ok, flat, na * nb), weights, na * nb + 1)[:-1].reshape(na, nb)
    return occ / max(float(np.sum(weights)), 1e-300)


def _sunflower(n):
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    th = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(n)
    return r * np.cos(th), r * np.sin(th)


def path_occupancy(a, b, step_ok, dt, edges_a, edges_b, radius=0.0, n_disc=16, max_sub=64):
    """Occupancy that shares each step's time between the cells its path crosses.

    Step i runs from location i to i+1 over ``dt[i]`` s (only where ``step_ok[i]``); it is cut
    into sub-steps no longer than a quarter of the smaller cell side, and with ``radius`` > 0
    each sub-step's time is spread over a disc of that radius (an equal-area sunflower of
    ``n_disc`` points), a finite-tracer-size mode like that of the pept library.
    """
    a0, a1 = a[:-1][step_ok], a[1:][step_ok]
    b0, b1 = b[:-1][step_ok], b[1:][step_ok]
    d = dt[step_ok]
    h = 0.25 * min(np.min(np.diff(edges_a)), np.min(np.diff(edges_b)))
    n_sub = np.clip(np.ceil(np.hypot(a1 - a0, b1 - b0) / h).astype(int), 1, max_sub)
    rep = np.repeat(np.arange(a0.size), n_sub)
    start = np.cumsum(n_sub) - n_sub
    frac = (np.arange(rep.size) - start[rep] + 0.5) / n_sub[rep]
    pa = a0[rep] + frac * (a1 - a0)[rep]
    pb = b0[rep] + frac * (b1 - b0)[rep]
    w = (d / n_sub)[rep]
    if radius > 0:
        ox, oy = _sunflower(n_disc)
        pa = (pa[:, None] + radius * ox[None, :]).ravel()
        pb = (pb[:, None] + radius * oy[None, :]).ravel()
        w = np.repeat(w / n_disc, n_disc)
    na, nb = len(edges_a) - 1, len(edges_b) - 1
    flat = flat_index(bin_index(pa, edges_a), bin_index(pb, edges_b), nb)
    ok = flat >= 0
    occ = np.bincount(flat[ok], w[ok], na * nb).reshape(na, nb)
    return occ / max(float(np.sum(d)), 1e-300)


def concentration_from_occupancy(
    occ_small, occ_large, fines_fraction, visits_small=None, visits_large=None
):
    """C_f = C_f0 O_s / (C_f0 O_s + (1 - C_f0) O_L) per cell (Section 3), with a counting
    error C(1 - C) sqrt(1/n_s + 1/n_L) from the visit counts when given (NaN where empty)."""
    num = fines_fraction * occ_small
    den = num + (1.0 - fines_fraction) * occ_large
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(den > 0, num / den, np.nan)
        if visits_small is None or visits_large is None:
            return c, None
        err = (
            c
            * (1 - c)
            * np.sqrt(1.0 / np.maximum(visits_small, 0.5) + 1.0 / np.maximum(visits_large, 0.5))
        )
    return c, err
