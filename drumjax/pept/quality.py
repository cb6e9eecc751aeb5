"""Tracers that misbehave: location outliers (jumps no granular flow makes), tracers that
stop or stick to the wall, and two tracers' labels swapped where a tracker confused them.
Outliers are dropped before anything is measured; the rest are flagged, with their tracer
and time, in ``summary["quality"]``."""

from __future__ import annotations

import math

import numpy as np

from .trajectories import Trajectories

__all__ = [
    "JUMP_FACTOR",
    "drop_outliers",
    "stuck_tracers",
    "swapped_labels",
]

#: A step faster than this many times the median step speed is a jump: the drum's fastest
#: flow (the surface of the active layer) runs at a few times the median tracer speed.
JUMP_FACTOR = 10.0


def _step_speeds(tr: Trajectories, max_gap: float):
    dt = np.diff(tr.t)
    same = (tr.tracer[1:] == tr.tracer[:-1]) & (dt > 0) & (dt <= max_gap)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.linalg.norm(np.diff(tr.pos, axis=0), axis=1) / dt
    return np.where(same, v, np.nan), same


def drop_outliers(tr: Trajectories, max_gap: float) -> tuple[np.ndarray, dict]:
    """The locations to keep: not those that the tracer left and came back from at a speed
    above :data:`JUMP_FACTOR` times the median step speed (a spike: both steps fast, the step
    over it not). Returns (mask, {dropped, threshold_m_s, jumps}), ``jumps`` counting the fast
    steps that do not come back (swaps or tracker restarts, kept)."""
    v, same = _step_speeds(tr, max_gap)
    med = float(np.nanmedian(v)) if np.isfinite(v).any() else math.nan
    if not math.isfinite(med) or med <= 0:
        return np.ones(len(tr), bool), {"dropped": 0, "threshold_m_s": None, "jumps": 0}
    thr = JUMP_FACTOR * med
    fast = np.nan_to_num(v, nan=0.0) > thr
    n = len(tr)
    spike = np.zeros(n, bool)
    inner = np.arange(1, n - 1)
    both = fast[inner - 1] & fast[inner]
    k = inner[both]
    if k.size:
        dt2 = tr.t[k + 1] - tr.t[k - 1]
        over = np.linalg.norm(tr.pos[k + 1] - tr.pos[k - 1], axis=1) / np.maximum(dt2, 1e-300)
        spike[k[(tr.tracer[k + 1] == tr.tracer[k - 1]) & (over <= thr)]] = True
    # A fast first or last location of a segment, away from its neighbour, is a spike too.
    ends = np.zeros(n, bool)
    ends[:-1] |= fast & ~np.r_[False, same[:-1]]
    ends[1:] |= fast & ~np.r_[same[1:], False]
    spike |= ends
    kept = tr.select(~spike)
    v2, _ = _step_speeds(kept, max_gap)
    jumps = int(np.count_nonzero(np.nan_to_num(v2, nan=0.0) > thr))
    return ~spike, {"dropped": int(spike.sum()), "threshold_m_s": thr, "jumps": jumps}


def _runs(mask):
    """(start, end) index pairs, end inclusive, of the runs of True in ``mask``."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1


def stuck_tracers(
    tr: Trajectories, X, Z, speed, omega: float, radius: float, *, sense: int
) -> list[dict]:
    """Tracers that stop (speed below 2 % of the wall's, ωR, for longer than a revolution) or
    turn with the wall (their angle about the centre climbs a full turn above its lowest
    value so far: a free tracer falls back down the surface every revolution, so its angle
    stays within the passive arc). ``X``, ``Z``: positions about the centre (m); ``speed``:
    per location (m/s, NaN unknown). Each flag gives the tracer, what, when (s) and for how
    long (s); at most one of each kind per tracer."""
    period = 2.0 * math.pi / omega
    out = []
    starts = np.flatnonzero(np.r_[True, tr.tracer[1:] != tr.tracer[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(tr)], strict=True):
        t, tid = tr.t[a:b], int(tr.tracer[a])
        slow = np.nan_to_num(speed[a:b], nan=np.inf) < 0.02 * omega * radius
        lo, hi = _runs(slow)
        long = np.flatnonzero(t[hi] - t[lo] > period)
        if long.size:
            k = long[np.argmax(t[hi[long]] - t[lo[long]])]
            out.append(
                {
                    "tracer": tid,
                    "what": "stopped",
                    "t_s": float(t[lo[k]]),
                    "duration_s": float(t[hi[k]] - t[lo[k]]),
                }
            )
        phi = sense * np.unwrap(np.arctan2(Z[a:b], X[a:b]))
        climb = phi - np.minimum.accumulate(phi)
        over = np.flatnonzero(climb >= 2.0 * math.pi)
        if over.size:
            j = int(over[0])
            j0 = int(np.argmin(phi[: j + 1]))
            out.append(
                {
                    "tracer": tid,
                    "what": "turns with the wall",
                    "t_s": float(t[j0]),
                    "duration_s": float(t[j] - t[j0]),
                }
            )
    return out


def swapped_labels(tr: Trajectories, max_gap: float, threshold: float) -> list[dict]:
    """Pairs of tracers that jump at the same time step onto each other's track: a tracker
    that swapped their labels. ``threshold``: the jump speed (m/s) of :func:`drop_outliers`.
    Labels swapped where the tracks touch make no jump and are not found."""
    v, _ = _step_speeds(tr, max_gap)
    fast = np.flatnonzero(np.nan_to_num(v, nan=0.0) > threshold)
    fast = fast[np.argsort(tr.t[fast], kind="stable")]
    out = []
    for i, a in enumerate(fast):
        for b in fast[i + 1 :]:
            if tr.t[b] - tr.t[a] > 0.5 * max_gap:
                break
            if tr.tracer[a] == tr.tracer[b]:
                continue
            step = np.linalg.norm(tr.pos[a + 1] - tr.pos[a])
            cross = max(
                np.linalg.norm(tr.pos[a + 1] - tr.pos[b]), np.linalg.norm(tr.pos[b + 1] - tr.pos[a])
            )
            if cross < 0.25 * step:
                out.append(
                    {"tracers": [int(tr.tracer[a]), int(tr.tracer[b])], "t_s": float(tr.t[a + 1])}
                )
    return out
