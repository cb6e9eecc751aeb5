"""The block bootstrap against a Monte-Carlo truth: correlated revisits, as PEPT tracers make."""

import numpy as np
import pytest
from scipy.signal import lfilter

from drumjax.pept import Resampler, replicate_spread, resampling_units
from drumjax.pept.fields import binned_stats, visits

PERIOD = 5.0
N_BINS = 8


def _record(rng, n_tracers, duration, rho, dt=0.05, drop=0.05):
    """Tracers cycling through N_BINS bins once per PERIOD. Each pass's value carries a
    streamline offset that persists from one circulation to the next (correlation ``rho``)
    plus AR(1) noise with a 0.5 s memory, so revisits and neighbouring samples are correlated,
    as in a drum. Sampling is irregular, with drop-outs. Returns t, time weights, values, bins
    and tracer ids."""
    out = []
    for k in range(n_tracers):
        t = np.cumsum(rng.uniform(0.5, 1.5, int(duration / dt)) * dt)
        t = t[rng.random(t.size) > drop]
        start = rng.random()
        phase = (t / PERIOD + start) % 1.0
        cycle = np.floor(t / PERIOD + start).astype(int)
        innov = np.sqrt(1 - rho**2) * rng.normal(size=cycle.max() + 1)
        innov[0] = rng.normal()
        off = lfilter([1.0], [1.0, -rho], innov)
        a = np.exp(-dt / 0.5)
        noise = lfilter([np.sqrt(1 - a**2)], [1.0, -a], rng.normal(size=t.size))
        v = np.sin(2 * np.pi * phase) + 0.5 * off[cycle] + 0.5 * noise
        b = np.floor(phase * N_BINS).astype(int)
        out.append((t, np.gradient(t), v, b, np.full(t.size, k)))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(5))


def _bin_means(w, v, b, tracer, resampler=None):
    if resampler is None:
        st = binned_stats(b, N_BINS, v, w, visits(b, tracer))
        return st["mean"], st["se"]
    per = resampler.unit_sums(b, N_BINS, np.stack([w, w * v], 1))
    rep = resampler.replicate(per)
    return rep[..., 1] / rep[..., 0]


def test_units_follow_tracers_and_blocks():
    t = np.r_[np.arange(0, 10, 0.5), np.arange(3, 8, 0.5)]
    tracer = np.r_[np.zeros(20, int), np.ones(10, int)]
    u = resampling_units(t, tracer, 4.0)
    # Tracer 0: blocks [0, 4), [4, 8), [8, 10); tracer 1 (starting at 3 s): [3, 7), [7, 8).
    assert np.array_equal(np.unique(u), np.arange(5))
    assert np.all(u[:8] == 0) and np.all(u[8:16] == 1) and np.all(u[16:20] == 2)
    assert np.all(u[20:28] == 3) and np.all(u[28:] == 4)


def test_replicate_sums_are_counts_times_unit_sums():
    rng = np.random.default_rng(0)
    unit = np.repeat(np.arange(6), 50)
    r = Resampler.draw(unit, 40, seed=3)
    assert r.counts.shape == (40, 6) and np.all(r.counts.sum(1) == 6)
    flat = rng.integers(-1, 4, unit.size)
    w = rng.random(unit.size)
    per = r.unit_sums(flat, 4, w)
    for b in (0, 17, 39):
        # Replicate b directly: every unit's locations repeated counts[b, u] times.
        idx = np.concatenate(
            [np.tile(np.flatnonzero(unit == k), int(r.counts[b, k])) for k in range(6)]
        )
        ok = flat[idx] >= 0
        direct = np.bincount(flat[idx][ok], w[idx][ok], 4)
        assert np.allclose(r.replicate(per)[b], direct)


def test_spread_is_nan_where_too_few_replicates_are_defined():
    reps = np.array([[1.0, np.nan], [2.0, np.nan], [3.0, 1.0], [4.0, np.nan], [5.0, 2.0]])
    sd = replicate_spread(reps)
    assert sd[0] == pytest.approx(np.std([1, 2, 3, 4, 5], ddof=1))
    assert np.isnan(sd[1])


@pytest.mark.parametrize(
    "case",
    [
        # Many tracers whose streamlines persist over circulations: resample whole tracers.
        {"n_tracers": 24, "duration": 100.0, "rho": 0.85, "block": None, "naive_below": 0.8},
        # Few long records, scrambled at each pass through the active layer: resample blocks
        # of two revolutions.
        # Visits are then nearly independent, and the counting error is about right too.
        {"n_tracers": 3, "duration": 800.0, "rho": 0.0, "block": 2 * PERIOD, "naive_below": 1.4},
    ],
    ids=["tracers", "blocks"],
)
def test_bootstrap_error_matches_monte_carlo_spread(case):
    """The spread of bin means over independent realisations is the truth. The bootstrap
    recovers it from one realisation. The visit-counting error, which treats revisits as
    independent, is too small where streamlines persist."""
    rng = np.random.default_rng(11)
    means, boot, naive = [], [], []
    for k in range(40):
        t, w, v, b, tracer = _record(rng, case["n_tracers"], case["duration"], case["rho"])
        m, se = _bin_means(w, v, b, tracer)
        means.append(m)
        if k < 10:
            block = np.inf if case["block"] is None else case["block"]
            r = Resampler.draw(resampling_units(t, tracer, block), 200, seed=k)
            boot.append(replicate_spread(_bin_means(w, v, b, tracer, r)))
            naive.append(se)
    truth = np.std(means, axis=0, ddof=1)
    ratio_boot = np.mean(boot, axis=0) / truth
    ratio_naive = np.mean(naive, axis=0) / truth
    # 40 realisations fix the truth to about ±11 %, 10 bootstrap estimates their mean to ±6 %.
    assert np.all((ratio_boot > 0.7) & (ratio_boot < 1.35)), ratio_boot
    assert np.mean(ratio_boot) == pytest.approx(1.0, abs=0.15)
    assert np.all(ratio_naive < case["naive_below"]), ratio_naive
