"""PEPT-style trajectories in SI units: time weights, gap-free segments and velocities.

Inside drumjax a trajectory set is a :class:`Trajectories` of flat NumPy arrays in SI units
(s, m), sorted by tracer and then by time. Units are converted here, at the I/O boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .blocks import block_ranges, map_blocks

__all__ = [
    "TrajectoryError",
    "Trajectories",
    "segments",
    "steps_ok",
    "time_weights",
    "local_polynomial_velocity",
    "location_noise",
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
        """The locations ``mask``; the same set (no copy of an hour's arrays) where it keeps
        them all, as nothing changes a trajectory set's arrays in place."""
        m = np.asarray(mask, bool)
        if m.shape == self.t.shape and m.all():
            return self
        return Trajectories(
            self.t[m], self.pos[m], self.tracer[m], self.diameter[m], self.error[m], self.sources
        )

    def after(self, t_start: float) -> Trajectories:
        return self.select(self.t >= t_start)


def steps_ok(tr: Trajectories, max_gap: float) -> np.ndarray:
    """True for each step i -> i+1 within one tracer, forward in time and no longer than
    ``max_gap`` (s)."""
    n = len(tr)
    ok = np.empty(max(n - 1, 0), bool)
    t, tracer, chunk = tr.t, tr.tracer, 1 << 16
    for a in range(0, n - 1, chunk):
        b = min(a + chunk, n - 1)
        dt = t[a + 1 : b + 1] - t[a:b]
        ok[a:b] = (tracer[a + 1 : b + 1] == tracer[a:b]) & (dt <= max_gap) & (dt > 0)
    return ok


def segments(tr: Trajectories, max_gap: float, ok: np.ndarray | None = None) -> np.ndarray:
    """Segment label per location: a new segment starts at each new tracer and after each
    time step longer than ``max_gap`` (s). ``ok``: :func:`steps_ok`, when already computed."""
    n = len(tr)
    new = np.ones(n, np.int64)
    new[1:] = ~(steps_ok(tr, max_gap) if ok is None else ok)
    # A running sum by blocks in threads, then each block's offset: a serial cumsum is the
    # slowest pass of the analysis on 10^7 locations.
    ends = map_blocks(lambda a, b: np.cumsum(new[a:b], out=new[a:b])[-1], n)
    starts = [a for a, _ in block_ranges(n)]
    offsets = dict(zip(starts, (np.cumsum([0] + ends[:-1]) - 1).tolist(), strict=True))
    map_blocks(lambda a, b: np.add(new[a:b], offsets[a], out=new[a:b]), n)
    return new


def time_weights(tr: Trajectories, max_gap: float, ok: np.ndarray | None = None) -> np.ndarray:
    """Time (s) represented by each location: half of each neighbouring step, not counting steps
    across gaps longer than ``max_gap`` or between tracers. ``ok``: :func:`steps_ok`, when
    already computed."""
    n = len(tr)
    w = np.empty(n)
    if n == 0:
        return w
    half = np.diff(tr.t)
    np.multiply(half, steps_ok(tr, max_gap) if ok is None else ok, out=half)
    half *= 0.5
    w[0] = 0.0
    w[1:] = half
    w[:-1] += half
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
    M = n - window + 1
    inside = seg[:M] == seg[window - 1 :]
    t, pos = tr.t, tr.pos
    # Chunks of consecutive windows, small enough for the running sums to stay in cache:
    # every sum over the window is a sum of shifted contiguous slices, and the normal
    # equations are solved in closed form (no batched 3 x 3 solve over 10^7 points).
    chunk = 1 << 14
    for a in range(0, M, chunk):
        e = min(a + chunk, M)
        keep = inside[a:e]
        if not keep.any():
            continue
        tc, xc = t[a + k : e + k], pos[a + k : e + k]
        # Centring and scaling tau keeps the normal equations well conditioned.
        sc = np.maximum(t[a + window - 1 : e + window - 1] - tc, tc - t[a:e])
        inv = 1.0 / np.where(keep, sc, 1.0)
        m = [np.full(e - a, float(window))] + [np.zeros(e - a) for _ in range(2 * degree)]
        b = [np.zeros((e - a, 3)) for _ in range(degree + 1)]
        for o in range(window):
            tau = (t[a + o : e + o] - tc) * inv
            X = pos[a + o : e + o] - xc
            b[0] += X
            tp = tau
            for q in range(1, 2 * degree + 1):
                m[q] += tp
                if q <= degree:
                    b[q] += tp[:, None] * X
                if q < 2 * degree:
                    tp = tp * tau
        if degree == 1:
            det = m[0] * m[2] - m[1] * m[1]
            slope = (m[0][:, None] * b[1] - m[1][:, None] * b[0]) / det[:, None]
        else:
            # Row 1 of the inverse of the symmetric [[m0, m1, m2], [m1, m2, m3], [m2, m3, m4]].
            a0, b0, c0, e0, f0 = m[0], m[1], m[2], m[3], m[4]
            r0 = -(b0 * f0 - c0 * e0)
            r1 = a0 * f0 - c0 * c0
            r2 = -(a0 * e0 - b0 * c0)
            det = a0 * (c0 * f0 - e0 * e0) - b0 * (b0 * f0 - c0 * e0) + c0 * (b0 * e0 - c0 * c0)
            slope = (r0[:, None] * b[0] + r1[:, None] * b[1] + r2[:, None] * b[2]) / det[:, None]
        vel[a + k : e + k][keep] = (slope * inv[:, None])[keep]
    return vel


#: Fewest third differences :func:`location_noise` needs to say anything.
MIN_NOISE_SAMPLES = 50


def location_noise(
    tr: Trajectories, max_gap: float, axes=(0, 2), ok: np.ndarray | None = None
) -> float:
    """Location noise (m, one standard deviation per axis) of the lab ``axes``: the robust
    scale of third differences of each tracer's locations over equal time steps, /√20 (a
    third difference of independent noise has variance 20σ²; smooth motion contributes its
    jerk times dt³, which is negligible). NaN with too few equal steps. ``ok``:
    :func:`steps_ok`, when already computed."""
    ok = steps_ok(tr, max_gap) if ok is None else ok
    if ok.size < 3:
        return float("nan")
    dt = np.diff(tr.t)
    # Three consecutive steps of one segment, equal to 1 %: the motion's part stays O(dt³).
    run = ok[2:] & ok[1:-1] & ok[:-2]
    even = (np.abs(dt[1:-1] - dt[:-2]) < 0.01 * dt[1:-1]) & (
        np.abs(dt[2:] - dt[1:-1]) < 0.01 * dt[1:-1]
    )
    use = np.flatnonzero(run & even)
    if use.size < MIN_NOISE_SAMPLES:
        return float("nan")
    scales = []
    for ax in axes:
        x = tr.pos[:, ax]
        d3 = x[use + 3] - 3.0 * x[use + 2] + 3.0 * x[use + 1] - x[use]
        scales.append(1.4826 * float(np.median(np.abs(d3 - np.median(d3)))) / np.sqrt(20.0))
    return float(np.mean(scales))
