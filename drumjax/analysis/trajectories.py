"""PEPT-style trajectories in SI units: time weights, gap-free segments and velocities.

Inside drumjax a trajectory set is a :class:`Trajectories` of flat NumPy arrays in SI units
(s, m), sorted by tracer and then by time. Units are converted here, at the I/O boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = [
    "TrajectoryError",
    "Trajectories",
    "segments",
    "time_weights",
    "local_polynomial_velocity",
]


class TrajectoryError(InputError):
    """A trajectory file is unreadable or invalid; the message names the file, row and column."""


@dataclass(frozen=True)
class Trajectories:
    """Tracer locations: t (s), pos (n, 3) lab frame (m), tracer id, diameter (m, NaN if
    unknown) and location error (m, NaN if unknown); sorted by (tracer, t)."""

    t: np.ndarray
    pos: np.ndarray
    tracer: np.ndarray
    diameter: np.ndarray
    error: np.ndarray
    sources: tuple = field(default=())

    def __len__(self):
        return self.t.shape[0]

    @property
    def tracer_ids(self):
        return np.unique(self.tracer)

    def select(self, mask) -> Trajectories:
        m = np.asarray(mask, bool)
        return Trajectories(
            self.t[m], self.pos[m], self.tracer[m], self.diameter[m], self.error[m], self.sources
        )

    def after(self, t_start: float) -> Trajectories:
        return self.select(self.t >= t_start)


def segments(tr: Trajectories, max_gap: float) -> np.ndarray:
    """Segment label per location: a new segment starts at each new tracer and after each
    time step longer than ``max_gap`` (s)."""
    new = np.ones(len(tr), bool)
    new[1:] = (tr.tracer[1:] != tr.tracer[:-1]) | (np.diff(tr.t) > max_gap)
    return np.cumsum(new) - 1


def time_weights(tr: Trajectories, max_gap: float) -> np.ndarray:
    """Time (s) represented by each location: half of each neighbouring step, not counting steps
    across gaps longer than ``max_gap`` or between tracers."""
    dt = np.diff(tr.t)
    ok = (tr.tracer[1:] == tr.tracer[:-1]) & (dt <= max_gap) & (dt > 0)
    half = np.where(ok, 0.5 * dt, 0.0)
    w = np.zeros(len(tr))
    w[:-1] += half
    w[1:] += half
    return w


def local_polynomial_velocity(
    tr: Trajectories, window: int = 7, max_gap: float = 0.05, degree: int = 2
) -> np.ndarray:
    """Velocity (n, 3) in m/s: the slope at each location of a least-squares polynomial of
    ``degree`` (1 or 2) in time over ``window`` (odd) consecutive locations centred on it,
    within one gap-free segment; NaN within window//2 of a segment end."""
    if window < 3 or window % 2 == 0:
        raise InputError(f"window = {window}: must be an odd integer >= 3")
    if degree not in (1, 2):
        raise InputError(f"degree = {degree}: must be 1 or 2")
    if window < degree + 2:
        raise InputError(f"window = {window} is too short for degree {degree}")
    n = len(tr)
    k = window // 2
    seg = segments(tr, max_gap)
    vel = np.full((n, 3), np.nan)
    if n < window:
        return vel
    # Windows entirely inside one segment, centred on location i = start + k.
    starts = np.arange(n - window + 1)
    same = seg[starts] == seg[starts + window - 1]
    chunk = 1 << 18
    offs = np.arange(window)
    for a in range(0, starts.size, chunk):
        s = starts[a : a + chunk][same[a : a + chunk]]
        if s.size == 0:
            continue
        idx = s[:, None] + offs[None, :]
        c = s + k
        tau = tr.t[idx] - tr.t[c][:, None]
        # Centring and scaling tau keeps the normal equations well conditioned.
        sc = np.max(np.abs(tau), axis=1, keepdims=True)
        tau = tau / sc
        X = tr.pos[idx] - tr.pos[c][:, None, :]
        if degree == 1:
            s0, s1, s2 = window, tau.sum(1), (tau**2).sum(1)
            b0 = X.sum(1)
            b1 = (tau[:, :, None] * X).sum(1)
            det = s0 * s2 - s1 * s1
            slope = (s0 * b1 - s1[:, None] * b0) / det[:, None]
        else:
            m = [np.full(s.size, float(window))] + [(tau**p).sum(1) for p in range(1, 5)]
            b = [(tau[:, :, None] ** p * X).sum(1) for p in range(3)]
            A = np.stack(
                [
                    np.stack([m[0], m[1], m[2]], -1),
                    np.stack([m[1], m[2], m[3]], -1),
                    np.stack([m[2], m[3], m[4]], -1),
                ],
                -2,
            )
            B = np.stack(b, axis=1)  # (s, 3 coeffs, 3 dims)
            coef = np.linalg.solve(A, B)
            slope = coef[:, 1, :]
        vel[c] = slope / sc
    return vel
