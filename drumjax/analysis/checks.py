"""Sanity checks of trajectory data against the analysis config, run before any analysis.

Each check catches one way that real files go wrong: lengths in the wrong unit or the wrong
radius, times in the wrong unit, the wrong vertical axis, species ids that match nothing, a
centre far from the data, a gap that joins two runs. It raises :class:`TrajectoryError` with the
likely cause, or returns a warning in words. Checks of the config alone (grid sizes bounded by
memory) are in :func:`drumjax.schema.validate_analysis`.
"""

from __future__ import annotations

import math

import numpy as np

from .frame import plane_indices
from .trajectories import Trajectories, TrajectoryError

__all__ = [
    "check_time_steps",
    "check_extent",
    "check_centre",
    "check_species",
    "check_repose_angle",
    "long_gaps",
]


def check_time_steps(tr: Trajectories, max_gap: float, time_unit: str) -> None:
    """Raise when the median time step is not shorter than ``max_gap_s`` (a unit mistake)."""
    same = tr.tracer[1:] == tr.tracer[:-1]
    dt = np.diff(tr.t)[same]
    dt = dt[dt > 0]
    if dt.size == 0:
        raise TrajectoryError("no tracer has two locations at different times")
    med = float(np.median(dt))
    if med > max_gap:
        hint = (
            " The times look like milliseconds: set [data] time_unit = 'ms'."
            if time_unit == "s" and 1e-4 <= med * 1e-3 <= max_gap
            else ""
        )
        raise TrajectoryError(
            f"the median time step is {med:.4g} s, longer than [data] max_gap_s = {max_gap!r}, "
            f"so every step would be a gap (time_unit = {time_unit!r}).{hint}"
        )


def check_extent(tr: Trajectories, radius: float, axis: str, vertical: str, unit: str) -> None:
    """Raise when the data's extent in the transverse plane does not match ``radius_m``."""
    _, ix, iz = plane_indices(axis, vertical)
    X, Z = tr.pos[:, ix], tr.pos[:, iz]
    span = max(np.percentile(X, 99.5) - np.percentile(X, 0.5), 0.0)
    span = max(span, np.percentile(Z, 99.5) - np.percentile(Z, 0.5))
    if span > 2.2 * radius:
        raise TrajectoryError(
            f"the data span {span:.4g} m across the drum but [drum] radius_m = {radius!r} "
            f"(diameter {2 * radius:.4g} m): check [data] length_unit = {unit!r}, radius_m, "
            "and [drum] axis"
        )
    if span < 0.2 * radius:
        raise TrajectoryError(
            f"the data span only {span:.4g} m across a drum of radius_m = {radius!r}: check "
            f"[data] length_unit = {unit!r} (positions in mm given as m?), radius_m, and "
            "[drum] axis"
        )


def check_centre(tr: Trajectories, radius: float, centre, axis: str, vertical: str) -> None:
    """Raise when a given ``centre_m`` leaves most locations outside the drum."""
    if centre is None:
        return
    _, ix, iz = plane_indices(axis, vertical)
    r = np.hypot(tr.pos[:, ix] - centre[0], tr.pos[:, iz] - centre[1])
    outside = float(np.mean(r > 1.05 * radius))
    if outside > 0.05:
        mid = (float(np.median(tr.pos[:, ix])), float(np.median(tr.pos[:, iz])))
        raise TrajectoryError(
            f"[drum] centre_m = {list(centre)!r}: {100 * outside:.0f} % of the locations lie "
            f"outside the drum of radius {radius!r} m about it (the data's median is near "
            f"[{mid[0]:.4g}, {mid[1]:.4g}])"
        )


def check_species(masks: dict, sp: dict) -> None:
    """Raise when the species split leaves either species without locations."""
    how = (
        f"[species] small_ids = {sp['small_ids']!r}"
        if sp["small_ids"] is not None
        else f"[species] split_diameter_m = {sp['split_diameter_m']!r}"
    )
    for name in ("small", "large"):
        if not masks[name].any():
            raise TrajectoryError(
                f"{how} leaves no {name} tracers: check the ids or diameters against the data"
            )


def check_repose_angle(xi_rad: float, vertical: str) -> None:
    """Raise when a measured repose angle lies outside (0°, 90°): the wrong vertical axis."""
    deg = math.degrees(xi_rad)
    if not 0.0 < deg < 90.0:
        raise TrajectoryError(
            f"the measured repose angle is {deg:.1f}°, outside (0°, 90°): [drum] vertical = "
            f"{vertical!r} is probably not the lab's up axis (or the data are not a rolling bed)"
        )


def long_gaps(tr: Trajectories, period_s: float, factor: float = 5.0) -> list[str]:
    """Warnings for gaps within one tracer longer than ``factor`` drum revolutions."""
    same = tr.tracer[1:] == tr.tracer[:-1]
    dt = np.diff(tr.t)
    big = np.flatnonzero(same & (dt > factor * period_s))
    out = []
    for k in big[:3]:
        out.append(
            f"tracer {int(tr.tracer[k])} has a gap of {dt[k]:.4g} s ({dt[k] / period_s:.1f} "
            f"revolutions) after t = {tr.t[k]:.4g} s: are these two runs in one file?"
        )
    if big.size > 3:
        out.append(f"... and {big.size - 3} more gaps longer than {factor:g} revolutions")
    return out
