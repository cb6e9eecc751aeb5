"""Uncertainties of a fit: the Gauss-Newton covariance at the optimum, the directions the data
do not pin down, and the maximum-likelihood model discrepancy per observation kind.

Error models (``[fit] error_model``):
- ``chi2``: r = (model − data)/σ; the covariance (JᵀJ)⁻¹ is scaled by χ²/dof, as if the
  misfit were noise shared equally by every kind.
- ``discrepancy``: each kind k gets a model discrepancy τ_k, σ_tot² = σ² + τ_k², fitted by
  maximum likelihood jointly with θ (the Kennedy-O'Hagan error model with an uncorrelated
  discrepancy). The covariance (JᵀJ)⁻¹ is then not rescaled: the misfit is already in σ_tot.
"""

from __future__ import annotations

import numpy as np

__all__ = ["gauss_newton_covariance", "ml_discrepancy", "weak_directions"]


def weak_directions(JTJ, names, ratio=1e-10):
    """Warnings naming the parameter combinations along eigenvectors of JᵀJ whose eigenvalue
    is below ``ratio`` times the largest."""
    w, V = np.linalg.eigh(JTJ)
    out = []
    for k in np.flatnonzero(w <= ratio * w.max()):
        v = V[:, k]
        involved = [names[i] for i in np.argsort(-np.abs(v)) if abs(v[i]) > 0.2][:4]
        out.append(
            f"near-singular direction (eigenvalue ratio {w[k] / w.max():.1e}): the data do "
            f"not pin down the combination of {', '.join(involved)}"
        )
    return out


def gauss_newton_covariance(J, scale=1.0):
    """Covariance of θ, (JᵀJ)⁺ × ``scale``, from the Jacobian of the weighted residuals."""
    J = np.asarray(J)
    return np.linalg.pinv(J.T @ J) * scale


def _loglik(t, e2, s2):
    v = s2[None, :] + t[:, None]
    return -0.5 * np.sum(e2[None, :] / v + np.log(v), axis=1)


def ml_discrepancy(e, sigma):
    """The maximum-likelihood discrepancy τ ≥ 0 (units of ``e``) of residuals ``e`` = model −
    data with measurement errors ``sigma``: the maximiser over τ of
    −½ Σ [e²/(σ² + τ²) + ln(σ² + τ²)]. Zero when the residuals are no larger than their
    errors say. A grid in ln τ², refined by golden sections, so a second local maximum is not
    missed."""
    e2 = np.asarray(e, float) ** 2
    s2 = np.asarray(sigma, float) ** 2
    if e2.size == 0:
        return 0.0
    hi = max(float(e2.max()), float(s2.max())) * 10.0
    lo = max(float(s2.min()), 1e-300) * 1e-4
    t = np.concatenate([[0.0], np.geomspace(lo, hi, 241)])
    ll = _loglik(t, e2, s2)
    k = int(np.argmax(ll))
    if k == 0:
        return 0.0
    a, b = t[k - 1], t[min(k + 1, t.size - 1)]
    g = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(80):
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = _loglik(np.array([c, d]), e2, s2)
        if fc >= fd:
            b = d
        else:
            a = c
    t_best = 0.5 * (a + b)
    if _loglik(np.array([0.0]), e2, s2)[0] >= _loglik(np.array([t_best]), e2, s2)[0]:
        return 0.0
    return float(np.sqrt(t_best))
