"""Block bootstrap over tracers and revolutions: errors that allow for revisits.

A passive tracer revisits the same bin on the same streamline every revolution, and
neighbouring bins share passes, so the locations (and even the visits) in a bin are not
independent. The resampling unit is therefore one tracer's record over a block of
``block_s`` seconds (a few revolutions): units are drawn with replacement, B times, and every
reported quantity is recomputed from each draw. One tracer followed for hours gives many
blocks; many short records give one unit per tracer.

For speed, nothing is recomputed from locations: each binned statistic is a ratio of sums, so
the per-unit sums per bin are formed once (one ``bincount``), and replicate b's sums are the
draw counts K[b] (B × units) times that table. Quantities derived from profiles (δ, α, Λ,
u_m) are recomputed per replicate from the replicated profiles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Resampler", "resampling_units", "replicate_spread", "resample_records"]


def resampling_units(t, tracer, block_s: float) -> np.ndarray:
    """Unit number (0..n-1) of each location: its tracer and its block of ``block_s`` s counted
    from the start of that tracer's record (``t`` sorted by tracer, then time)."""
    t = np.asarray(t, float)
    tracer = np.asarray(tracer)
    start = np.ones(t.size, bool)
    start[1:] = tracer[1:] != tracer[:-1]
    first = np.maximum.accumulate(np.where(start, np.arange(t.size), 0))
    block = np.floor((t - t[first]) / block_s).astype(np.int64)
    new = start.copy()
    new[1:] |= block[1:] != block[:-1]
    return np.cumsum(new) - 1


@dataclass(frozen=True)
class Resampler:
    """B draws of ``n_units`` units with replacement: ``counts`` (B, n_units), how often each
    unit is drawn; ``unit`` is the unit of each location; ``block_s`` the block length the
    units were cut with (inf: whole records)."""

    unit: np.ndarray
    counts: np.ndarray
    block_s: float = math.inf

    @classmethod
    def draw(cls, unit, replicates: int, seed: int = 0, block_s: float = math.inf) -> Resampler:
        unit = np.asarray(unit, np.int64)
        n = int(unit.max()) + 1 if unit.size else 0
        rng = np.random.default_rng(seed)
        counts = rng.multinomial(n, np.full(n, 1.0 / n), size=replicates).astype(float)
        return cls(unit, counts, block_s)

    @classmethod
    def of_blocks(cls, t, tracer, block_s: float, replicates: int, seed: int = 0) -> Resampler:
        """Draws of the (tracer, ``block_s`` block) units of locations sorted by tracer, time."""
        return cls.draw(resampling_units(t, tracer, block_s), replicates, seed, block_s)

    @property
    def n_units(self) -> int:
        return self.counts.shape[1]

    @property
    def replicates(self) -> int:
        return self.counts.shape[0]

    def unit_sums(self, flat, n_bins, weights, unit=None) -> np.ndarray:
        """Per-unit sums of ``weights`` (n,) or (n, k) per flat bin (-1 ignored): shape
        (n_units, n_bins) or (n_units, n_bins, k)."""
        unit = self.unit if unit is None else unit
        w = np.asarray(weights, float)
        one = w.ndim == 1
        if one:
            w = w[:, None]
        ok = flat >= 0
        idx = np.where(ok, unit * n_bins + flat, self.n_units * n_bins)
        m = self.n_units * n_bins + 1
        out = np.stack(
            [np.bincount(idx, np.where(ok, w[:, j], 0.0), m)[:-1] for j in range(w.shape[1])],
            -1,
        ).reshape(self.n_units, n_bins, w.shape[1])
        return out[..., 0] if one else out

    def replicate(self, per_unit) -> np.ndarray:
        """Replicate sums (B, ...) from per-unit sums (n_units, ...)."""
        per_unit = np.asarray(per_unit, float)
        flat = per_unit.reshape(self.n_units, -1)
        return (self.counts @ flat).reshape((self.replicates,) + per_unit.shape[1:])

    def units_per_bin(self, per_unit_weight) -> np.ndarray:
        """Number of distinct units with weight in each bin."""
        return np.count_nonzero(np.asarray(per_unit_weight) > 0, axis=0)


def replicate_spread(reps, axis=0, min_finite=0.8):
    """Standard deviation over bootstrap replicates (ddof 1), NaN where fewer than
    ``min_finite`` of them are finite (the quantity is then not reliably defined)."""
    reps = np.asarray(reps, float)
    fin = np.isfinite(reps)
    n = fin.sum(axis=axis)
    x = np.where(fin, reps, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = x.sum(axis=axis) / n
        dev = np.where(fin, reps - np.expand_dims(mean, axis), 0.0)
        sd = np.sqrt((dev**2).sum(axis=axis) / (n - 1))
    return np.where(n >= max(2, min_finite * reps.shape[axis]), sd, np.nan)


def resample_records(tr, block_s: float, seed) -> object:
    """A bootstrap copy of a record (:class:`~drumjax.pept.trajectories.Trajectories`, sorted
    by tracer and time): as many units (each tracer's record, cut into blocks of ``block_s`` s;
    inf: whole records) drawn with replacement as it has, each drawn copy a tracer of its own,
    for a whole re-analysis (the frame, the tables, their errors) of resampled data. ``seed``
    is anything :func:`numpy.random.default_rng` takes."""
    from .trajectories import Trajectories

    unit = resampling_units(tr.t, tr.tracer, block_s)
    n = int(unit.max()) + 1 if unit.size else 0
    if n == 0:
        return tr
    starts = np.flatnonzero(np.r_[True, unit[1:] != unit[:-1]])
    lengths = np.diff(np.r_[starts, unit.size])
    drawn = np.random.default_rng(seed).integers(0, n, n)
    idx = np.concatenate([np.arange(starts[u], starts[u] + lengths[u]) for u in drawn])
    tracer = np.repeat(np.arange(n), lengths[drawn])
    return Trajectories(tr.t[idx], tr.pos[idx], tracer, tr.diameter[idx], tr.error[idx], tr.sources)
