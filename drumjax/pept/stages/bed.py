"""The first stage of `drumjax analyse`: checks, species, the drum frame and the bootstrap units
(the :class:`Bed` every later stage reads), and the binned statistics the stages share."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .. import checks, fields
from ..bootstrap import Resampler, replicate_spread
from ..frame import DrumFrame, estimate_frame, species_bed_weights
from ..trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    segments,
    steps_ok,
    time_weights,
)


def _species_masks(tr: Trajectories, sp: dict):
    if sp["small_ids"] is not None:
        small = np.isin(tr.tracer, np.asarray(sp["small_ids"], int))
    else:
        small = tr.diameter < sp["split_diameter_m"]
    return {"small": small, "large": ~small}


@dataclass
class Bed:
    """The trajectories in the drum's bed frame and what every stage shares: species masks
    (``code`` 0 small, 1 large), gap-free segments, time weights (s), lab velocities (m/s),
    bed-frame positions x, y, z (m) and velocities u, v (m/s), s = x/2L, the bootstrap
    resampler (None when off), the warnings so far, the lab (axis, vertical) used and notes
    on what was inferred."""

    tr: Trajectories
    frame: DrumFrame
    masks: dict
    code: np.ndarray
    seg: np.ndarray
    w: np.ndarray
    vel: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    u: np.ndarray
    v: np.ndarray
    s: np.ndarray
    resampler: Resampler | None
    warnings: list
    axes: tuple = ("y", "z")
    notes: list = field(default_factory=list)

    @property
    def geometry(self):
        return self.frame.geometry

    @property
    def half_chord(self) -> float:
        return float(self.frame.geometry.half_chord)

    @property
    def records_resampled(self) -> bool:
        """True when the bootstrap units are whole tracer records."""
        return self.resampler is not None and self.resampler.n_units == self.tr.tracer_ids.size


def prepare(tr: Trajectories, cfg: dict) -> Bed:
    """Select the time window, run the sanity checks, split the species, and measure the drum
    frame (ω, sense, centre, repose angle, fill): everything the table stages need."""
    d, dr, sp, a = cfg["data"], cfg["drum"], cfg["species"], cfg["analysis"]
    if d["t_end_s"] is not None:
        tr = tr.select(tr.t <= d["t_end_s"])
    tr = tr.after(d["t_start_s"])
    if len(tr) < 100:
        raise TrajectoryError(
            f"only {len(tr)} locations remain after [data] t_start_s/t_end_s; need at least 100"
        )
    gap = d["max_gap_s"]
    centre = None if dr["centre_m"] is None else tuple(dr["centre_m"])
    checks.check_time_steps(tr, gap, d.get("time_unit", "s"))
    words = None
    if dr["axis"] == "auto" or dr["vertical"] == "auto":
        axis, vertical, words = checks.infer_axes(tr, gap)
        if dr["axis"] != "auto" and dr["axis"] != axis:
            words += f"; [drum] axis = {dr['axis']!r} is kept as given"
            axis = dr["axis"]
        if dr["vertical"] != "auto" and dr["vertical"] != vertical:
            words += f"; [drum] vertical = {dr['vertical']!r} is kept as given"
            vertical = dr["vertical"]
        if axis == vertical:
            raise TrajectoryError(f"{words}: the axis and the vertical coincide; give both")
        cfg = {**cfg, "drum": {**dr, "axis": axis, "vertical": vertical}}
        dr = cfg["drum"]
    checks.check_extent(tr, dr["radius_m"], dr["axis"], dr["vertical"], d.get("length_unit", "m"))
    checks.check_centre(tr, dr["radius_m"], centre, dr["axis"], dr["vertical"])
    masks = _species_masks(tr, sp)
    checks.check_species(masks, sp)
    ok = steps_ok(tr, gap)
    seg = segments(tr, gap, ok)
    w = time_weights(tr, gap, ok)
    vel = local_polynomial_velocity(tr, a["velocity_window"], gap, a["velocity_degree"])
    diameter = float(np.nanmedian(tr.diameter)) if np.isfinite(tr.diameter).any() else 0.0
    frame = estimate_frame(
        tr.pos,
        vel,
        w,
        dr["radius_m"],
        dr["axis"],
        dr["vertical"],
        centre,
        tracer_diameter=diameter,
        bed_weight=species_bed_weights(w, masks, sp["fines_fraction"]),
    )
    if dr["repose_angle_deg"] is None:
        checks.check_repose_angle(frame.repose_angle, dr["vertical"])
    if dr["fill"] is not None or dr["repose_angle_deg"] is not None:
        frame = dataclasses.replace(
            frame,
            repose_angle=frame.repose_angle
            if dr["repose_angle_deg"] is None
            else math.radians(dr["repose_angle_deg"]),
            fill=frame.fill if dr["fill"] is None else dr["fill"],
        )
    period = 2.0 * math.pi / frame.omega
    warnings = checks.long_gaps(tr, period)
    notes = [words] if words else []
    if dr["rpm"] is not None:
        stated = dr["rpm"] * 2 * math.pi / 60
        rel = abs(frame.omega - stated) / stated
        if rel > a["rpm_tolerance"]:
            warnings.append(
                f"measured ω = {frame.omega:.4f} rad/s differs from the stated "
                f"{dr['rpm']} rpm ({stated:.4f} rad/s) by {100 * rel:.1f} %"
            )
    x, y, z = frame.to_bed(tr.pos)
    u, v, _ = frame.velocity_to_bed(vel)
    resampler = None
    if a["bootstrap_replicates"] > 0:
        block = bootstrap_block_s(a["bootstrap_block_revolutions"], tr.tracer_ids.size, period)
        resampler = Resampler.of_blocks(
            tr.t, tr.tracer, block, a["bootstrap_replicates"], a["bootstrap_seed"]
        )
        if resampler.n_units < 2:
            resampler = None
            warnings.append(
                f"one tracer, and its record is one block of {block:.3g} s: no bootstrap, "
                "so the errors count visits as independent"
            )
    return Bed(
        tr,
        frame,
        masks,
        np.where(masks["small"], 0, 1),
        seg,
        w,
        vel,
        x,
        y,
        z,
        u,
        v,
        x / (2 * float(frame.geometry.half_chord)),
        resampler,
        warnings,
        (dr["axis"], dr["vertical"]),
        notes,
    )


#: With this many tracers or more, the bootstrap resamples whole records by default.
MIN_TRACERS_FOR_RECORDS = 8
#: Otherwise, blocks of this many revolutions.
DEFAULT_BLOCK_REVOLUTIONS = 5.0


def bootstrap_block_s(revolutions, n_tracers: int, period: float) -> float:
    """Length (s) of a bootstrap block: ``revolutions`` drum periods when given; else whole
    records (inf) when there are enough tracers to resample them, since a tracer's streamline
    can persist over many circulations; else :data:`DEFAULT_BLOCK_REVOLUTIONS` periods."""
    if revolutions is not None:
        return revolutions * period
    if n_tracers >= MIN_TRACERS_FOR_RECORDS:
        return math.inf
    return DEFAULT_BLOCK_REVOLUTIONS * period


def species_binned(bed: Bed, flat, n_bins, values) -> dict:
    """Binned statistics of ``values`` (n, k) over ``flat`` bins per species ("small",
    "large") and pooled ("all"): :func:`fields.stats_from_sums` plus, with the bootstrap on,
    the replicate means ``boot`` (B, n_bins, k), their spread ``boot_se`` and the number of
    resampling units per bin ``units``."""
    values = np.asarray(values, float).reshape(len(bed.w), -1)
    f2 = np.where(flat >= 0, bed.code * n_bins + flat, -1)
    sums = fields.binned_sums(
        f2, 2 * n_bins, values, bed.w, fields.visits(f2, bed.tr.tracer, bed.seg)
    )
    split = {k: v.reshape((2, n_bins) + v.shape[1:]) for k, v in sums.items()}
    out = {
        "small": fields.stats_from_sums({k: v[0] for k, v in split.items()}),
        "large": fields.stats_from_sums({k: v[1] for k, v in split.items()}),
        "all": fields.stats_from_sums({k: v.sum(0) for k, v in split.items()}),
    }
    r = bed.resampler
    if r is None:
        return out
    ok = np.all(np.isfinite(values), axis=1) & (bed.w > 0)
    vals = np.where(ok[:, None], values, 0.0)
    per = r.unit_sums(
        np.where(ok, f2, -1), 2 * n_bins, np.column_stack([bed.w, bed.w[:, None] * vals])
    )
    per = per.reshape(r.n_units, 2, n_bins, -1)
    for name, sel in (("small", per[:, 0]), ("large", per[:, 1]), ("all", per.sum(1))):
        rep = r.replicate(sel)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = rep[..., 1:] / rep[..., :1]
        out[name]["boot"] = mean
        out[name]["boot_se"] = replicate_spread(mean)
        out[name]["units"] = r.units_per_bin(sel[..., 0])
    return out


def binned_error(st: dict, j: int = 0):
    """The error a table reports for column j of a binned statistic: the larger of the
    bootstrap spread and the visit-counting error (the counting error is a floor where few
    units fill a bin; NaN bootstrap spreads fall back to it)."""
    se = st["se"][:, j]
    if "boot_se" not in st:
        return se
    return np.fmax(st["boot_se"][:, j], se)
