"""Axial dispersion (Eq. 12): mean-squared axial displacement against lag, and D_z from its slope.

For each tracer, MSD(τ) = <(z(t + τ) - z(t))²> over all pairs of locations τ apart. Pairs are
found by time, not by index: for every location the one nearest t + τ is taken if it lies within
half the median time step of it, so irregular sampling and drop-outs cost pairs but never lags.
A pair needs both ends, not an unbroken record between them. D_z = slope / 2 of a least-squares
line MSD = 2 D_z τ + b over lags in [τ_min, τ_max] (b absorbs location noise, 2σ²).

The lag window defaults to one to five drum revolutions: within one circulation a tracer moves
axially in bursts while it crosses the active layer, so the MSD is linear only over several.
The linearity is checked by the slopes of the window's two halves. Errors come from splitting a
tracer's record into blocks; a species' D_z is the mean over its tracers ± their standard error.
"""

from __future__ import annotations

import numpy as np

__all__ = ["msd", "fit_dz", "lag_window", "dispersion_per_tracer", "species_msd", "linearity"]


def msd(t, z, lags, tol=None):
    """(MSD (m²), pairs, mean actual lag (s)) at each lag (s) of one tracer's time-sorted
    locations, pairing each location with the one nearest t + τ within ``tol`` (default half
    the median step)."""
    t, z = np.asarray(t, float), np.asarray(z, float)
    lags = np.asarray(lags, float)
    out = np.full(lags.size, np.nan)
    cnt = np.zeros(lags.size, int)
    mean_lag = np.full(lags.size, np.nan)
    if t.size < 2:
        return out, cnt, mean_lag
    if tol is None:
        tol = 0.5 * float(np.median(np.diff(t)))
    n = t.size
    for k, lag in enumerate(lags):
        target = t + lag
        j = np.searchsorted(t, target)
        lo, hi = np.clip(j - 1, 0, n - 1), np.clip(j, 0, n - 1)
        jj = np.where(np.abs(t[hi] - target) <= np.abs(t[lo] - target), hi, lo)
        ok = (np.abs(t[jj] - target) <= tol) & (jj > np.arange(n))
        if not ok.any():
            continue
        dz = z[jj[ok]] - z[ok]
        out[k] = np.mean(dz**2)
        cnt[k] = int(ok.sum())
        mean_lag[k] = float(np.mean(t[jj[ok]] - t[ok]))
    return out, cnt, mean_lag


def fit_dz(lags, msd_values):
    """(D_z (m²/s), intercept (m²)) of MSD = 2 D_z τ + b by least squares over finite points."""
    lags, msd_values = np.asarray(lags, float), np.asarray(msd_values, float)
    ok = np.isfinite(msd_values) & np.isfinite(lags)
    if ok.sum() < 2:
        return np.nan, np.nan
    A = np.stack([2.0 * lags[ok], np.ones(ok.sum())], 1)
    (dz, b), *_ = np.linalg.lstsq(A, msd_values[ok], rcond=None)
    return float(dz), float(b)


def lag_window(period_s, duration_s, tau_min=None, tau_max=None):
    """(τ_min, τ_max) (s): as given, else one to five drum revolutions ``period_s``, with τ_max
    at most a third of the longest record ``duration_s`` so that every lag has many pairs."""
    lo = period_s if tau_min is None else tau_min
    hi = min(5.0 * period_s, duration_s / 3.0) if tau_max is None else tau_max
    return float(lo), float(hi)


def dispersion_per_tracer(t, z, tracer, tau_min, tau_max, *, n_lags=20, n_blocks=4):
    """Per tracer: D_z, its block standard error, the lags, the MSD curve and pair counts (a
    dict by tracer id)."""
    lags = np.linspace(tau_min, tau_max, n_lags)
    result = {}
    for tid in np.unique(tracer):
        m = tracer == tid
        tt, zz = t[m], z[m]
        curve, cnt, actual = msd(tt, zz, lags)
        use = np.where(cnt > 0, actual, lags)
        dz, b = fit_dz(use, curve)
        # Blocks of the record give an error bar that respects the correlation of the pairs.
        edges = np.linspace(tt[0], tt[-1], n_blocks + 1)
        block = []
        for j in range(n_blocks):
            mb = (tt >= edges[j]) & (tt <= edges[j + 1])
            if mb.sum() > 10 and edges[j + 1] - edges[j] > 1.5 * tau_max:
                c, _, a = msd(tt[mb], zz[mb], lags)
                block.append(fit_dz(np.where(np.isfinite(a), a, lags), c)[0])
        block = np.asarray([d for d in block if np.isfinite(d)])
        se = float(np.std(block, ddof=1) / np.sqrt(block.size)) if block.size > 1 else np.nan
        result[int(tid)] = {
            "Dz_m2_s": dz,
            "Dz_se_m2_s": se,
            "intercept_m2": b,
            "lags_s": lags,
            "msd_m2": curve,
            "pairs": cnt,
            "duration_s": float(tt[-1] - tt[0]),
        }
    return result


def species_msd(disp: dict, ids) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lags, mean MSD over the tracers ``ids``, its standard error over tracers) (s, m², m²)."""
    ids = [i for i in ids if i in disp]
    if not ids:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    lags = disp[ids[0]]["lags_s"]
    M = np.asarray([disp[i]["msd_m2"] for i in ids])
    n = np.sum(np.isfinite(M), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(M, axis=0) / np.maximum(n, 1), np.nan)
        sd = np.sqrt(np.nansum((M - mean) ** 2, axis=0) / np.maximum(n - 1, 1))
        se = np.where(n > 1, sd / np.sqrt(n), np.nan)
    return lags, mean, se


def linearity(lags, msd_values) -> float:
    """Ratio of the MSD's slope over the second half of the lag window to that over the first;
    1 for a linear MSD, NaN when either half has fewer than two points."""
    lags, msd_values = np.asarray(lags, float), np.asarray(msd_values, float)
    ok = np.isfinite(msd_values)
    lags, msd_values = lags[ok], msd_values[ok]
    if lags.size < 4:
        return np.nan
    mid = 0.5 * (lags[0] + lags[-1])
    first, second = lags <= mid, lags >= mid
    if first.sum() < 2 or second.sum() < 2:
        return np.nan
    s1 = np.polyfit(lags[first], msd_values[first], 1)[0]
    s2 = np.polyfit(lags[second], msd_values[second], 1)[0]
    return float(s2 / s1) if s1 > 0 else np.nan
