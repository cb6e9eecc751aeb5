"""Records as labs make them: one or more runs (files of one tracer, or of many), each with
its species said or split by ``[species]``, and its tracer diameter given, read from a column
or inferred. Runs are merged into one trajectory set (tracer ids kept apart), and their drum
frames are checked against each other."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .settings import SpeciesSettings
from .trajectories import Trajectories

__all__ = [
    "SPECIES",
    "Records",
    "merge_runs",
    "species_masks",
    "known_diameters",
    "frame_disagreements",
    "FRAME_TOLERANCE",
]

#: The two species of a binary bed, in the order of ``Bed.code``.
SPECIES = ("small", "large")

#: How far two runs' frames may differ before a warning: relative ω, ξ (deg), centre (× R).
#: ξ is loose because a record of one species sees the bed's upper edge through that
#: species alone (fines-only records of the shared DEM run read ξ 2.6° lower than coarse).
FRAME_TOLERANCE = {"omega": 0.02, "repose_angle_deg": 3.0, "centre_over_R": 0.02}


@dataclass(frozen=True)
class Records:
    """Runs merged into one :class:`Trajectories`: ``run`` (per location, index into
    ``names``), and the tracer ids renumbered where two runs used the same ones (``renamed``:
    run name -> offset added)."""

    tr: Trajectories
    run: np.ndarray
    names: tuple
    renamed: dict


def merge_runs(trs, names) -> Records:
    """One trajectory set from the runs ``trs`` (each sorted by tracer and time): ids that
    clash with an earlier run's are shifted past them, so that no two runs share a tracer."""
    trs = list(trs)
    parts, runs, renamed = [], [], {}
    used = np.zeros(0, np.int64)
    for k, tr in enumerate(trs):
        ids = tr.tracer
        if ids.size and used.size and np.isin(tr.tracer_ids, used).any():
            shift = int(used.max() - ids.min() + 1)
            ids = ids + shift
            renamed[names[k]] = shift
        used = np.union1d(used, np.unique(ids))
        parts.append(Trajectories(tr.t, tr.pos, ids, tr.diameter, tr.error, tr.sources))
        runs.append(np.full(len(tr), k, np.int64))
    if len(parts) == 1:
        return Records(parts[0], runs[0], tuple(names), renamed)
    tracer = np.concatenate([p.tracer for p in parts])
    t = np.concatenate([p.t for p in parts])
    order = np.lexsort((t, tracer))
    merged = Trajectories(
        t[order],
        np.concatenate([p.pos for p in parts])[order],
        tracer[order],
        np.concatenate([p.diameter for p in parts])[order],
        np.concatenate([p.error for p in parts])[order],
        tuple(s for p in parts for s in p.sources),
    )
    return Records(merged, np.concatenate(runs)[order], tuple(names), renamed)


def species_masks(rec: Records, runs: list, sp: SpeciesSettings) -> dict:
    """The species present, name -> location mask: from each run's ``species``, else from
    ``[species] small_ids`` or ``split_diameter_m``. Empty when the data hold one species
    that nobody named."""
    tr = rec.tr
    if sp.small_ids is not None:
        small = np.isin(tr.tracer, np.asarray(sp.small_ids, int))
        return {"small": small, "large": ~small}
    if sp.split_diameter_m is not None:
        small = tr.diameter < sp.split_diameter_m
        return {"small": small, "large": ~small}
    out = {}
    for name in SPECIES:
        m = np.isin(rec.run, [k for k, r in enumerate(runs) if r.species == name])
        if m.any():
            out[name] = m
    return out


def known_diameters(rec: Records, runs: list) -> tuple[np.ndarray, list]:
    """Per-location tracer diameter (m, NaN where unknown) and, per run, where it came from:
    the run's ``tracer_diameter_m``, else the diameter column, else to be inferred."""
    d = np.array(rec.tr.diameter, float)
    source = []
    for k, r in enumerate(runs):
        m = rec.run == k
        if r.tracer_diameter_m is not None:
            d[m] = r.tracer_diameter_m
            source.append("config")
        elif np.isfinite(d[m]).all():
            source.append("column")
        else:
            source.append("inferred from the wall gap")
    bad = np.isfinite(d) & (d <= 0)
    if bad.any():
        d[bad] = np.nan
    return d, source


def frame_disagreements(frames, names) -> list[str]:
    """Warnings where a run's frame (ω, ξ, centre) differs from the first run's by more than
    :data:`FRAME_TOLERANCE`: the runs are then not the same drum condition."""
    out, f0 = [], frames[0]
    tol = FRAME_TOLERANCE
    for f, name in zip(frames[1:], names[1:], strict=True):
        rel = abs(f.omega - f0.omega) / f0.omega
        dxi = abs(math.degrees(f.repose_angle - f0.repose_angle))
        dc = math.hypot(f.centre[0] - f0.centre[0], f.centre[1] - f0.centre[1])
        if rel > tol["omega"]:
            out.append(
                f"run {name!r}: ω = {f.omega:.4f} rad/s differs from run {names[0]!r}'s "
                f"{f0.omega:.4f} by {100 * rel:.1f} % (more than {100 * tol['omega']:g} %)"
            )
        if dxi > tol["repose_angle_deg"]:
            out.append(
                f"run {name!r}: ξ = {math.degrees(f.repose_angle):.2f}° differs from run "
                f"{names[0]!r}'s {math.degrees(f0.repose_angle):.2f}° by {dxi:.2f}°"
            )
        if dc > tol["centre_over_R"] * f0.radius:
            out.append(
                f"run {name!r}: the drum centre lies {1e3 * dc:.2f} mm from run {names[0]!r}'s "
                "(the drum moved between runs?); each run is mapped with its own centre"
            )
    return out
