"""Kinetics of segregation: first- and zeroth-order curve fits to a segregation index I(t)
(numpy; for the output of :func:`drumjax.segregation.solve_transient` or measured data)."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["fit_kinetics"]


def fit_kinetics(t, index) -> dict:
    """Fit first-order I = I∞(1 - e^(-t/τ)) and zeroth-order I = I∞ min(t/t_s, 1) kinetics to a
    segregation index I(t) by least squares (I∞ linear, τ or t_s by a log-spaced scan refined by
    golden section). Returns both fits with their rms residuals and the better form."""
    t = np.asarray(t, float)
    y = np.asarray(index, float)
    if t.shape != y.shape or t.size < 4:
        raise InputError("need matching t and index arrays with at least 4 points")
    y = y - y[0]

    def shape_first(tau):
        return 1.0 - np.exp(-t / tau)

    def shape_zeroth(ts):
        return np.minimum(t / ts, 1.0)

    def best(shape):
        def cost(logp):
            f = shape(np.exp(logp))
            amp = float(f @ y / max(f @ f, 1e-300))
            return float(np.sqrt(np.mean((y - amp * f) ** 2))), amp

        span = t[-1] - t[0] if t[-1] > t[0] else 1.0
        grid = np.linspace(np.log(span * 1e-3), np.log(span * 10.0), 200)
        k = int(np.argmin([cost(g)[0] for g in grid]))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        phi = (np.sqrt(5.0) - 1.0) / 2.0
        for _ in range(60):
            c1, c2 = b - phi * (b - a), a + phi * (b - a)
            if cost(c1)[0] < cost(c2)[0]:
                b = c2
            else:
                a = c1
        p = 0.5 * (a + b)
        rms, amp = cost(p)
        return float(np.exp(p)), amp, rms

    tau, a1, r1 = best(shape_first)
    ts, a0, r0 = best(shape_zeroth)
    return {
        "first_order": {"tau_s": tau, "index_inf": a1 + float(index[0]), "rms": r1},
        "zeroth_order": {"t_saturation_s": ts, "index_inf": a0 + float(index[0]), "rms": r0},
        "better": "first_order" if r1 <= r0 else "zeroth_order",
    }
