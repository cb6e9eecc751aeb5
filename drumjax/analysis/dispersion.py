"""Axial dispersion (Eq. 12): mean-squared axial displacement against lag, and D_z from its slope.

For each tracer, MSD(τ) = <(z(t + τ) - z(t))²> over all pairs of locations τ apart (to 1 % of
the median step) within one gap-free segment. D_z = slope / 2 of a least-squares line
MSD = 2 D_z τ + b over lags in [τ_min, τ_max]; the intercept b absorbs location noise (2σ²).
Its uncertainty comes from splitting the tracer's record into blocks and taking the spread of
the per-block D_z; a species' D_z is the mean over its tracers ± their standard error.
"""

from __future__ import annotations

import numpy as np

__all__ = ["msd", "fit_dz", "dispersion_per_tracer"]


def msd(t, z, segment, lags):
    """MSD (m²) and pair counts at each lag (s) for one tracer's locations."""
    dt = np.median(np.diff(t)) if t.size > 1 else np.nan
    out = np.full(len(lags), np.nan)
    cnt = np.zeros(len(lags), int)
    for k, lag in enumerate(lags):
        m = int(round(lag / dt))
        if m < 1 or m >= t.size:
            continue
        d_t = t[m:] - t[:-m]
        ok = (np.abs(d_t - lag) < 0.01 * dt + 1e-12) & (segment[m:] == segment[:-m])
        if ok.sum() == 0:
            continue
        dz = (z[m:] - z[:-m])[ok]
        out[k] = np.mean(dz**2)
        cnt[k] = ok.sum()
    return out, cnt


def fit_dz(lags, msd_values):
    """(D_z (m²/s), intercept (m²)) of MSD = 2 D_z τ + b by least squares over finite points."""
    ok = np.isfinite(msd_values)
    if ok.sum() < 2:
        return np.nan, np.nan
    A = np.stack([2.0 * np.asarray(lags)[ok], np.ones(ok.sum())], 1)
    (dz, b), *_ = np.linalg.lstsq(A, msd_values[ok], rcond=None)
    return float(dz), float(b)


def dispersion_per_tracer(t, z, tracer, segment, tau_min=0.5, tau_max=5.0, n_lags=20, n_blocks=4):
    """Per tracer: D_z, its block standard error, the lags and the MSD curve (dict by id)."""
    lags = np.linspace(tau_min, tau_max, n_lags)
    result = {}
    for tid in np.unique(tracer):
        m = tracer == tid
        tt, zz, ss = t[m], z[m], segment[m]
        curve, cnt = msd(tt, zz, ss, lags)
        dz, b = fit_dz(lags, curve)
        # Blocks of the record give an error bar that respects the correlation of the pairs.
        edges = np.linspace(tt[0], tt[-1], n_blocks + 1)
        block = []
        for j in range(n_blocks):
            mb = (tt >= edges[j]) & (tt <= edges[j + 1])
            if mb.sum() > 10 and edges[j + 1] - edges[j] > 1.5 * tau_max:
                c, _ = msd(tt[mb], zz[mb], ss[mb], lags)
                block.append(fit_dz(lags, c)[0])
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
