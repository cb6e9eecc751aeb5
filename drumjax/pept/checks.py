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

from .frame import AutoCentre, WholeBand, plane_indices
from .settings import SpeciesSettings
from .trajectories import Trajectories, TrajectoryError

__all__ = [
    "infer_axes",
    "check_time_steps",
    "check_extent",
    "check_centre",
    "check_species",
    "one_species_of_split",
    "check_repose_angle",
    "long_gaps",
    "noisy_wall_band",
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


def _rotation_coherence(P, V):
    """|⟨r × v⟩| / ⟨|r||v|⟩ in a plane (P, V: (n, 2) positions about their centre, velocities):
    near 1 for a body turning about the plane's normal, near 0 for motion along it."""
    cross = P[:, 0] * V[:, 1] - P[:, 1] * V[:, 0]
    norm = np.hypot(P[:, 0], P[:, 1]) * np.hypot(V[:, 0], V[:, 1])
    return float(abs(np.mean(cross)) / max(np.mean(norm), 1e-300))


def infer_axes(tr: Trajectories, max_gap: float, max_points: int = 200_000):
    """The drum's lab axis and the lab's up axis from the data: (axis, vertical, words).

    The axis is the lab axis about which the tracers turn most coherently (the passive bed
    turns as a rigid body). The vertical is, of the other two, the one along which the bed
    sits furthest off the middle of the data's extent: the bed lies in the lower part of the
    drum, tilted by its repose angle but not by 45°. Raises when the bed lies on the positive
    side of that axis (an axis that points down)."""
    step = max(1, len(tr) // max_points)
    idx = np.arange(0, len(tr) - 1, step)
    dt = tr.t[idx + 1] - tr.t[idx]
    ok = (tr.tracer[idx + 1] == tr.tracer[idx]) & (dt > 0) & (dt <= max_gap)
    idx, dt = idx[ok], dt[ok]
    if idx.size < 100:
        raise TrajectoryError(
            "too few steps within [data] max_gap_s to infer [drum] axis and vertical; "
            "give them in the config"
        )
    pos = tr.pos[idx]
    vel = (tr.pos[idx + 1] - pos) / dt[:, None]
    lo, hi = np.percentile(tr.pos, 0.5, axis=0), np.percentile(tr.pos, 99.5, axis=0)
    mid = 0.5 * (lo + hi)
    names = "xyz"
    score = []
    for a in range(3):
        plane = [j for j in range(3) if j != a]
        score.append(_rotation_coherence(pos[:, plane] - mid[plane], vel[:, plane]))
    a = int(np.argmax(score))
    plane = [j for j in range(3) if j != a]
    off = [(float(np.mean(tr.pos[:, j])) - mid[j]) / max(hi[j] - lo[j], 1e-300) for j in plane]
    big = int(np.argmax(np.abs(off)))
    v, h = plane[big], plane[1 - big]
    offset, other = off[big], off[1 - big]
    words = (
        f"inferred [drum] axis = {names[a]!r} (rotation coherence {score[a]:.2f}, against "
        f"{', '.join(f'{names[j]} {score[j]:.2f}' for j in range(3) if j != a)}) and vertical = "
        f"{names[v]!r} (the bed's centroid sits {100 * abs(offset):.0f} % of the data's extent "
        f"off its middle along {names[v]}, {100 * abs(other):.0f} % along {names[h]})"
    )
    if score[a] < 0.2 or sorted(score)[1] > 0.5 * score[a]:
        raise TrajectoryError(
            f"cannot tell the drum's axis from the data ({words}): give [drum] axis and vertical"
        )
    # The two offsets stand about as tan ξ: beyond ξ ≈ 40° the vertical is not clear.
    if abs(other) > 0.85 * abs(offset):
        raise TrajectoryError(
            f"cannot tell the vertical from the data ({words}): give [drum] vertical"
        )
    if offset > 0:
        raise TrajectoryError(
            f"the bed lies on the positive side of the lab's {names[v]} axis, so that axis "
            f"points down ({words}); drumjax needs an up axis: negate the "
            f"{names[v]} column, or give [drum] axis and vertical"
        )
    return names[a], names[v], words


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


def check_species(masks: dict, sp: SpeciesSettings) -> None:
    """Raise when the species split leaves either species without locations."""
    how = (
        f"[species] small_ids = {sp.small_ids!r}"
        if sp.small_ids is not None
        else f"[species] split_diameter_m = {sp.split_diameter_m!r}"
    )
    for name in ("small", "large"):
        if not masks[name].any():
            raise TrajectoryError(
                f"{how} leaves no {name} tracers: check the ids or diameters against the data"
            )


def one_species_of_split(masks: dict, sp: SpeciesSettings) -> tuple[dict, list[str]]:
    """A diameter split that leaves one species empty is a record of one species: the masks
    of the species present, and a warning that says so (the concentration is then absent)."""
    empty = [name for name in ("small", "large") if not masks[name].any()]
    if not empty:
        return masks, []
    if len(empty) == 2:
        raise TrajectoryError(f"[species] split_diameter_m = {sp.split_diameter_m!r}: no data")
    kept = next(n for n in ("small", "large") if n not in empty)
    return {kept: masks[kept]}, [
        f"[species] split_diameter_m = {sp.split_diameter_m!r} leaves no {empty[0]} "
        f"tracers: the data are a record of {kept} tracers only, analysed as such (no "
        "concentration)"
    ]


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


def noisy_wall_band(frame, omega_band) -> list[str]:
    """Warnings when the location noise passes :class:`AutoCentre`'s limit and the frame
    still uses what noise biases: a centre fitted to the wall (asked for, or the rotation
    centre found too few locations), or ω read from the whole wall band (``omega_band``, an
    :data:`~drumjax.pept.frame.OMEGA_BANDS` object)."""
    noise, limit = frame.location_noise, AutoCentre().limit(frame.radius)
    if not noise > limit:
        return []
    said = f"the locations carry {1e3 * noise:.2g} mm of noise (more than {1e3 * limit:.2g} mm)"
    out = []
    if frame.centre_method == "wall":
        out.append(
            f"{said}, which carries the outermost locations outwards and moves the wall circle "
            "the centre was fitted to (by 2-3 mm at 1 mm of noise): the fill and ω follow it; "
            '[drum] centre_method = "rotation" (or centre_m) avoids it'
        )
    if isinstance(omega_band, WholeBand):
        out.append(
            f"{said}, which blurs the wall band into the slower flowing layer and creep beside "
            "it: ω from the whole band reads low (by 0.6-2.7 % at 1 mm on the DEM beds); "
            '[drum] omega_band = "middle" reads it where noise does not bias it'
        )
    return out
