"""Binned fields from located tracers: occupancy, velocity statistics, profiles, concentration.

Every statistic carries a count of *visits* (runs of consecutive locations of one tracer in a
bin), because consecutive PEPT locations are strongly correlated: standard errors use
std/√visits, not std/√locations.
"""

from __future__ import annotations

import numpy as np

from ..tables import regularised_concentration
from .blocks import BLOCK, CHUNK, map_blocks

__all__ = [
    "bin_index",
    "flat_index",
    "flat_bins",
    "visits",
    "binned_sums",
    "stats_from_sums",
    "binned_stats",
    "occupancy",
    "occupancy_of",
    "path_occupancy",
    "concentration_from_occupancy",
]


def _uniform_bins(v, e0, inv, n, top):
    """Bins of a cache-sized chunk on uniform edges: -1 outside [e0, top] or NaN."""
    q = v - e0
    q *= inv
    # Values on the top edge belong to the last bin, as in a closed histogram; inside, q >= 0,
    # so truncation is a floor.
    np.minimum(q, n - 1, out=q)
    # NaN casts to an arbitrary integer, masked below.
    with np.errstate(invalid="ignore"):
        k = q.astype(np.int64)
    inside = v >= e0
    inside &= v <= top
    return np.where(inside, k, -1)


def _binner(edges):
    edges = np.asarray(edges, float)
    n = len(edges) - 1
    h = np.diff(edges)
    if np.allclose(h, h[0], rtol=1e-12, atol=0.0):
        # Uniform bins: arithmetic is ~10x faster than a binary search on 10^7 values.
        e0, inv, top = edges[0], 1.0 / h[0], edges[-1]
        return lambda v: _uniform_bins(v, e0, inv, n, top)

    def search(v):
        k = np.searchsorted(edges, v, side="right") - 1
        # The top edge belongs to the last bin.
        k[v == edges[-1]] = n - 1
        return np.where((k >= 0) & (k < n), k, -1)

    return search


def bin_index(values, edges):
    """Bin of each value (0..len(edges)-2), or -1 outside the edges (or NaN)."""
    values = np.asarray(values, float)
    binner = _binner(edges)
    out = np.empty(values.shape, np.int64)
    flat_v, flat_o = values.reshape(-1), out.reshape(-1)

    def block(a, b):
        for c in range(a, b, CHUNK):
            e = min(c + CHUNK, b)
            flat_o[c:e] = binner(flat_v[c:e])

    map_blocks(block, flat_v.size)
    return out


def _flat(ia, ib, nb, bin_a=None, bin_b=None):
    """Flattened 2-D index of two index arrays, or of two value arrays binned chunk by chunk
    by ``bin_a`` and ``bin_b``; -1 where either is outside."""
    out = np.empty(np.shape(ia), np.int64)

    def block(lo, hi):
        for c in range(lo, hi, CHUNK):
            e = min(c + CHUNK, hi)
            x = ia[c:e] if bin_a is None else bin_a(ia[c:e])
            y = ib[c:e] if bin_b is None else bin_b(ib[c:e])
            out[c:e] = np.where((x >= 0) & (y >= 0), x * nb + y, -1)

    map_blocks(block, out.shape[0])
    return out


def flat_index(ia, ib, nb):
    """Flattened 2-D bin index, -1 where either is outside."""
    return _flat(ia, ib, nb)


def flat_bins(a, edges_a, b, edges_b):
    """Flattened 2-D bin index of (a, b) on the given edges, -1 where either is outside:
    :func:`flat_index` of two :func:`bin_index` calls in one pass."""
    a, b = np.asarray(a, float).reshape(-1), np.asarray(b, float).reshape(-1)
    return _flat(a, b, len(edges_b) - 1, _binner(edges_a), _binner(edges_b))


def visits(flat, tracer, segment=None):
    """1 where a location starts a new visit to its bin (a change of bin, tracer or segment)."""
    n = flat.shape[0]
    new = np.empty(n, bool)
    # Segments never span two tracers, so a change of segment covers a change of tracer.
    run = tracer if segment is None else segment

    def block(a, b):
        for c in range(a, b, CHUNK):
            e = min(c + CHUNK, b)
            if c == 0:
                new[0] = flat[0] >= 0
                c = 1
            x = flat[c:e]
            m = x != flat[c - 1 : e - 1]
            m |= run[c:e] != run[c - 1 : e - 1]
            m &= x >= 0
            new[c:e] = m

    if n:
        map_blocks(block, n)
    return new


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
    # Each chunk's bincounts cost a table of m bins: chunk only while that is small.
    step = CHUNK if m <= CHUNK // 4 else BLOCK

    def block(lo, hi):
        acc = np.zeros((2 + 2 * k, m))
        cv = np.zeros(2 * m)
        for a in range(lo, hi, step):
            sl = slice(a, min(a + step, hi))
            fl, wt = flat[sl], weights[sl]
            vv = [c[sl] for c in cols]
            ok = fl >= 0
            ok &= wt > 0
            for c in vv:
                ok &= np.isfinite(c)
            # Invalid locations go to an overflow bin that is dropped, so their weights and
            # values (NaN included) need no masking.
            f = np.where(ok, fl, n_bins)
            acc[0] += np.bincount(f, wt, m)
            # Locations and visits in one count: index 2f + (starts a visit).
            f2 = f * 2
            f2 += new_visit[sl]
            cv += np.bincount(f2, minlength=2 * m)
            for j in range(k):
                wc = wt * vv[j]
                acc[2 + j] += np.bincount(f, wc, m)
                wc *= vv[j]
                acc[2 + k + j] += np.bincount(f, wc, m)
        acc[1] = cv[0::2] + cv[1::2]
        return acc, cv[1::2]

    parts = map_blocks(block, flat.shape[0])
    acc = np.zeros((2 + 2 * k, m))
    nvis = np.zeros(m)
    for p, v in parts:
        acc += p
        nvis += v
    return {
        "time": acc[0, :n_bins],
        "sum": acc[2 : 2 + k, :n_bins].T.copy(),
        "sq": acc[2 + k :, :n_bins].T.copy(),
        "count": acc[1, :n_bins],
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
    flat = flat_bins(a, edges_a, b, edges_b)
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


def path_occupancy(a, b, step_ok, dt, edges_a, edges_b, *, radius=0.0, n_disc=16, max_sub=64):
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
    flat = flat_bins(pa, edges_a, pb, edges_b)
    ok = flat >= 0
    occ = np.bincount(flat[ok], w[ok], na * nb).reshape(na, nb)
    return occ / max(float(np.sum(d)), 1e-300)


def concentration_from_occupancy(
    occ_small, occ_large, fines_fraction, visits_small=None, visits_large=None
):
    """C_f = C_f0 O_s / (C_f0 O_s + (1 - C_f0) O_L) per cell (Section 3), NaN where empty;
    with visit counts, also its counting error C'(1 - C') √(1/n_s' + 1/n_L').

    The primes add half a visit of each species (n' = n + ½, O' = O + ½ ō, ō the species'
    mean occupancy per visit over all cells; a Jeffreys-type regularisation): without it a cell
    that one species never visited gets C = 0 or 1 with a zero error, however few visits the
    other species made there."""
    num = fines_fraction * occ_small
    den = num + (1.0 - fines_fraction) * occ_large
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(den > 0, num / den, np.nan)
        if visits_small is None or visits_large is None:
            return c, None
        odds = fines_fraction / (1.0 - fines_fraction)
        c_r, n_s, n_l = regularised_concentration(
            occ_small, occ_large, odds, visits_small, visits_large
        )
        err = c_r * (1 - c_r) * np.sqrt(1.0 / n_s + 1.0 / n_l)
        err = np.where(den > 0, err, np.nan)
    return c, err
