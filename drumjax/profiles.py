"""Curves along the chord, as functions of s = x / (2L) in [0, 1]: Λ(x) and u_s(x) inputs.

Each profile is an ``equinox.Module`` called as ``profile(s)``. Values that may be fitted are
array leaves; knot positions and wrapped Python functions are static.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError

__all__ = [
    "Profile",
    "Constant",
    "Spline",
    "Function",
    "PaperSurfaceVelocity",
    "LogSpline",
    "as_profile",
]


class Profile(eqx.Module):
    """Base class: a scalar curve f(s) of the normalised chord position s = x/(2L)."""

    def __call__(self, s):
        raise NotImplementedError

    def chord_value(self, flow, x, lam):
        """The value at chord position x (m) of ``flow``; Λ(x) is unused by a plain curve."""
        return self(flow.s(x))

    def surface_and_depth(self, flow, x, lam):
        """(u_s (m/s) after the flow's floor, δ (m) of Eq. 10c with it) at chord position x."""
        us = flow._floored(x, lam, self.chord_value(flow, x, lam))
        return us, flow._delta_root(x, lam, us)


class Constant(Profile):
    """f(s) = value everywhere."""

    value: jax.Array

    def __init__(self, value):
        self.value = jnp.asarray(value, dtype=float)

    def __call__(self, s):
        return jnp.broadcast_to(self.value, jnp.shape(s)).astype(float)


@functools.lru_cache(maxsize=64)
def _moment_operator(knots: tuple) -> np.ndarray:
    """The (n, n) matrix taking knot values to the natural spline's second derivatives: fixed
    by the (static) knots, so an evaluation costs one matrix product and no traced solve."""
    xk = np.asarray(knots, float)
    n = xk.size
    hk = np.diff(xk)
    A = np.zeros((n - 2, n - 2))
    for i in range(n - 2):
        A[i, i] = 2.0 * (hk[i] + hk[i + 1])
        if i > 0:
            A[i, i - 1] = hk[i]
        if i < n - 3:
            A[i, i + 1] = hk[i + 1]
    # rhs = 6 (Δy_{i+1}/h_{i+1} − Δy_i/h_i) is linear in y: D y.
    D = np.zeros((n - 2, n))
    for i in range(n - 2):
        D[i, i] = 6.0 / hk[i]
        D[i, i + 1] = -6.0 / hk[i] - 6.0 / hk[i + 1]
        D[i, i + 2] = 6.0 / hk[i + 1]
    M = np.zeros((n, n))
    M[1:-1] = np.linalg.solve(A, D)
    return M


class Spline(Profile):
    """Natural cubic spline through values on knots (C², so flow derivatives stay smooth).

    Outside the knot range the end values are held constant.
    """

    knots: tuple = eqx.field(static=True)
    values: jax.Array

    def __init__(self, knots, values):
        knots = np.asarray(knots, dtype=float)
        values = jnp.asarray(values, dtype=float)
        if knots.ndim != 1 or knots.shape != values.shape:
            raise InputError(
                f"spline knots and values must be 1-D and the same length, got {knots.shape} "
                f"and {values.shape}"
            )
        if knots.size < 2 or np.any(np.diff(knots) <= 0):
            raise InputError(
                f"spline knots must be at least two strictly increasing values: {knots}"
            )
        self.knots = tuple(float(k) for k in knots)
        self.values = values

    def __call__(self, s):
        xk = np.asarray(self.knots)
        if xk.size == 2:
            return jnp.interp(s, jnp.asarray(xk), self.values)
        M = jnp.asarray(_moment_operator(self.knots)) @ self.values
        s = jnp.clip(jnp.asarray(s, dtype=float), xk[0], xk[-1])
        # A handful of knots: one comparison each beats the default scan, a loop per call site.
        i = jnp.searchsorted(jnp.asarray(xk), s, side="right", method="compare_all") - 1
        i = jnp.clip(i, 0, xk.size - 2)
        x0, x1 = jnp.asarray(xk)[i], jnp.asarray(xk)[i + 1]
        y0, y1 = self.values[i], self.values[i + 1]
        m0, m1 = M[i], M[i + 1]
        hh = x1 - x0
        a, b = (x1 - s) / hh, (s - x0) / hh
        return a * y0 + b * y1 + ((a**3 - a) * m0 + (b**3 - b) * m1) * hh**2 / 6.0


class Function(Profile):
    """Wraps a user function f(s) written in jax.numpy (static: it is not differentiated through
    its own parameters)."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, s):
        return jnp.asarray(self.fn(s), dtype=float)


class PaperSurfaceVelocity(Profile):
    """The paper's Fig. 9 surface-velocity shape times u_m (m/s), the mid-chord value.

    u_s/u_m = 1 - (1 - x/L)² on the first half, [1 - (1 - x/L)²]^(2/3) on the second.
    """

    u_m: jax.Array

    def __init__(self, u_m):
        self.u_m = jnp.asarray(u_m, dtype=float)

    def __call__(self, s):
        xi = 2.0 * jnp.asarray(s, dtype=float)  # x / L
        base = jnp.clip(1.0 - (1.0 - xi) ** 2, 0.0, 1.0)
        # The 2/3 power has an infinite slope at base = 0; the tiny floor keeps gradients finite.
        second = jnp.where(base > 0, jnp.maximum(base, 1e-300) ** (2.0 / 3.0), 0.0)
        return self.u_m * jnp.where(xi <= 1.0, base, second)


def as_profile(value) -> Profile:
    """Turn a number, a (knots, values) pair, a callable or a Profile into a Profile."""
    if isinstance(value, Profile):
        return value
    if callable(value):
        return Function(value)
    if isinstance(value, tuple) and len(value) == 2:
        return Spline(*value)
    if isinstance(value, (int, float, np.ndarray, jax.Array)) and jnp.ndim(value) == 0:
        return Constant(value)
    raise InputError(
        "a profile must be a number, a (knots, values) pair, a callable or a Profile; "
        f"got {type(value).__name__}"
    )


class LogSpline(Profile):
    """A positive curve: exp of the natural cubic spline through log(values) on knots of s.

    Used for a free surface velocity u_s(x) (m/s) that stays positive by construction.
    Outside the knot range the end values are held.
    """

    log_spline: Spline

    def __init__(self, knots, values):
        self.log_spline = Spline(knots, jnp.log(jnp.asarray(values, dtype=float)))

    @property
    def knots(self):
        return self.log_spline.knots

    def __call__(self, s):
        return jnp.exp(self.log_spline(s))
