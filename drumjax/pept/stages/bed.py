"""The first stage of `drumjax analyse`: checks, species, the drum frame and the bootstrap units
(the :class:`Bed` every later stage reads), and the binned statistics the stages share."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .. import checks, fields, quality
from ..bootstrap import Resampler, replicate_spread
from ..frame import (
    CENTRE_METHODS,
    OMEGA_BANDS,
    AutoCentre,
    DrumFrame,
    estimate_frame,
    plane_indices,
    species_bed_weights,
)
from ..records import SPECIES, frame_disagreements, known_diameters, merge_runs, species_masks
from ..settings import AnalysisConfig, AnalysisSettings, DataSettings, DrumSettings, SpeciesSettings
from ..trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    location_noise,
    segments,
    steps_ok,
    time_weights,
)


@dataclass
class Bed:
    """The trajectories in the drum's bed frame and what every stage shares: species masks
    of the species present (``code`` 0 small, 1 large), gap-free segments, time weights (s),
    lab velocities (m/s), bed-frame positions x, y, z (m) and velocities u, v (m/s),
    s = x/2L, the bootstrap resampler (None when off), the warnings so far, the lab (axis,
    vertical) used, notes on what was inferred, the run index per location and each run's
    summary (its frame, species and tracer diameter)."""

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
    run: np.ndarray | None = None
    runs: list = field(default_factory=list)
    diameter: np.ndarray | None = None
    quality: dict = field(default_factory=dict)
    #: The :data:`OMEGA_BANDS` object ω was measured with (so a part's frame reads it alike).
    omega_band: object = None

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

    def subset(self, mask, a: AnalysisSettings) -> Bed:
        """The bed restricted to the locations ``mask`` (a part of the record, in the same
        frame), with its own bootstrap units; warnings go to a list of its own."""
        m = np.asarray(mask, bool)
        cut = {
            f.name: getattr(self, f.name)[m]
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
            and getattr(self, f.name).shape[:1] == m.shape
        }
        tr = self.tr.select(m)
        own = []
        period = 2.0 * math.pi / self.frame.omega
        return dataclasses.replace(
            self,
            **cut,
            tr=tr,
            masks={k: v[m] for k, v in self.masks.items()},
            resampler=_resampler(tr, a, period, own),
            warnings=own,
        )

    @property
    def two_species(self) -> bool:
        """True when both species are present, so that a concentration can be formed."""
        return len(self.masks) == 2

    @property
    def groups(self) -> dict:
        """The tracer groups reported on their own: each species present, or "all" when the
        data hold one species that was not named."""
        return self.masks if self.masks else {"all": np.ones(len(self.tr), bool)}


def _window(tr: Trajectories, d: DataSettings, name: str, several: bool) -> Trajectories:
    if d.t_end_s is not None:
        tr = tr.select(tr.t <= d.t_end_s)
    tr = tr.after(d.t_start_s)
    if len(tr) < 100:
        where = f"run {name!r}: " if several else ""
        raise TrajectoryError(
            f"{where}only {len(tr)} locations remain after [data] t_start_s/t_end_s; need at "
            "least 100"
        )
    return tr


def _axes(tr: Trajectories, dr: DrumSettings, gap: float):
    """The lab (axis, vertical), inferred where ``auto``, and the words saying how."""
    if dr.axis != "auto" and dr.vertical != "auto":
        return dr.axis, dr.vertical, None
    axis, vertical, words = checks.infer_axes(tr, gap)
    if dr.axis != "auto" and dr.axis != axis:
        words += f"; [drum] axis = {dr.axis!r} is kept as given"
        axis = dr.axis
    if dr.vertical != "auto" and dr.vertical != vertical:
        words += f"; [drum] vertical = {dr.vertical!r} is kept as given"
        vertical = dr.vertical
    if axis == vertical:
        raise TrajectoryError(f"{words}: the axis and the vertical coincide; give both")
    return axis, vertical, words


def _diameter_notes(frames, runs, sources, groups, run, named) -> tuple[list, list]:
    """Per run, its tracer diameter and where it came from; warnings where none was found."""
    out, warnings = [], []
    for k, (r, src) in enumerate(zip(runs, sources, strict=True)):
        mine = set(np.unique(groups[run == k]).tolist())
        entry = {"source": src}
        found = [(g, dg) for g, dg in frames[k].inferred_diameters if g in mine]
        if found:
            entry["inferred_m"] = {}
            for g, dg in found:
                label = SPECIES[g % 2] if named else "all"
                entry["inferred_m"][label] = dg if math.isfinite(dg) else None
                if not math.isfinite(dg):
                    warnings.append(
                        f"run {r.name!r}: the {label} tracers seldom reach the wall, so "
                        "their diameter cannot be inferred from the wall gap; the wall band and "
                        "the centre fit take 0 for it: give tracer_diameter_m"
                    )
        out.append(entry)
    return out, warnings


def _poor_wall(best_scale: float, radius: float) -> float:
    """The wall scale (m) beyond which a run pins the centre too poorly to keep its own: three
    times the best run's, and at least 0.002 R (records of one drum share its location
    noise, so only a run that seldom touches the wall goes beyond)."""
    return max(3.0 * best_scale, 0.002 * radius)


@dataclass(frozen=True)
class _FrameInputs:
    """What the frame is measured from, per location: lab positions and velocities, time
    weights, tracer diameters (NaN unknown), diameter groups (run and species), the volume
    weights of :func:`species_bed_weights` and the run index; the record's location noise
    (m), which chooses how the centre and ω are found; and the times (s) and gap-free segments
    that a noisy record's ω is read along."""

    pos: np.ndarray
    vel: np.ndarray
    w: np.ndarray
    diam: np.ndarray
    groups: np.ndarray
    bed_weight: np.ndarray
    run: np.ndarray
    noise: float
    t: np.ndarray
    seg: np.ndarray

    def part(self, m) -> _FrameInputs:
        cut = {
            f.name: getattr(self, f.name)[m]
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        }
        return dataclasses.replace(self, **cut)

    def frame(self, dr: DrumSettings, centre, by_volume: bool = True) -> DrumFrame:
        return estimate_frame(
            self.pos,
            self.vel,
            self.w,
            dr.radius_m,
            axis=dr.axis,
            vertical=dr.vertical,
            centre=centre,
            tracer_diameter=self.diam,
            bed_weight=self.bed_weight if by_volume else None,
            diameter_groups=self.groups,
            omega_band=_omega_band(dr),
            centre_method=CENTRE_METHODS[dr.centre_method](),
            location_noise=self.noise,
            tracks=(self.t, self.seg),
        )


def _omega_band(dr: DrumSettings):
    """The [drum] omega_band object."""
    return OMEGA_BANDS[dr.omega_band]()


def _run_frames(fi: _FrameInputs, dr: DrumSettings, centre, n_runs: int):
    """Each run's own frame; a run that pins the centre too poorly takes the best run's.
    Returns (frames, {run: (the run lent from, the borrower's wall scale)})."""
    frames = [fi.part(fi.run == k).frame(dr, centre, by_volume=False) for k in range(n_runs)]
    scales = [f.wall_scale for f in frames]
    best = int(np.argmin(scales))
    borrowed = {}
    for k, f in enumerate(frames):
        if centre is None and k != best and f.wall_scale > _poor_wall(scales[best], f.radius):
            # Too few wall contacts to pin a centre: take the run that pins it best.
            frames[k] = fi.part(fi.run == k).frame(dr, frames[best].centre, by_volume=False)
            borrowed[k] = (best, f.wall_scale)
    return frames, borrowed


def _pooled_frame(fi: _FrameInputs, dr: DrumSettings, frames) -> DrumFrame:
    """ξ, fill and ω of all runs together, each run moved onto the first one's centre, with
    the diameters the runs' frames used."""
    d_all = np.array(fi.diam)
    pos = np.array(fi.pos)
    c0 = frames[0].centre
    for k, f in enumerate(frames):
        m = fi.run == k
        for g, dg in f.inferred_diameters:
            d_all[m & (fi.groups == g)] = dg if math.isfinite(dg) else 0.0
        pos[m, f.ix] += c0[0] - f.centre[0]
        pos[m, f.iz] += c0[1] - f.centre[1]
    moved = dataclasses.replace(fi, pos=pos, diam=d_all)
    pooled = dataclasses.replace(moved, groups=np.zeros_like(fi.groups)).frame(dr, c0)
    return dataclasses.replace(
        pooled,
        inferred_diameters=tuple(p for f in frames for p in f.inferred_diameters),
        centre_method=frames[0].centre_method,
    )


def _frames(fi: _FrameInputs, dr: DrumSettings, centre, n_runs: int):
    """The drum frame of each run, and the frame the stages share: the run's own with one
    run; with several, the pooled frame of :func:`_pooled_frame`. Returns (frame, frames,
    borrowed centres)."""
    if n_runs == 1:
        f = fi.frame(dr, centre)
        return f, [f], {}
    frames, borrowed = _run_frames(fi, dr, centre, n_runs)
    return _pooled_frame(fi, dr, frames), frames, borrowed


def _overrides(frame: DrumFrame, dr: DrumSettings) -> DrumFrame:
    if dr.repose_angle_deg is None:
        checks.check_repose_angle(frame.repose_angle, dr.vertical)
    if dr.fill is None and dr.repose_angle_deg is None:
        return frame
    return dataclasses.replace(
        frame,
        repose_angle=frame.repose_angle
        if dr.repose_angle_deg is None
        else math.radians(dr.repose_angle_deg),
        fill=frame.fill if dr.fill is None else dr.fill,
    )


#: The [species] keys of a config without the section (data of one species).
def _run_summary(rec, k, *, runs, frames, diam_note, masks, borrowed) -> dict:
    """Run k's entry of summary["runs"]: files, species, counts, its own frame, its tracer
    diameter and whose centre it uses."""
    m = rec.run == k
    f = frames[k]
    return {
        "name": runs[k].name,
        "files": list(runs[k].files),
        "species": runs[k].species or ("mixed" if len(masks) == 2 else next(iter(masks), None)),
        "n_locations": int(m.sum()),
        "n_tracers": int(np.unique(rec.tr.tracer[m]).size),
        "tracer_id_offset": rec.renamed.get(runs[k].name, 0),
        "omega_rad_s": f.omega,
        "centre_m": list(f.centre),
        "repose_angle_deg": math.degrees(f.repose_angle),
        "fill": f.fill,
        "tracer_diameter": diam_note,
        "centre_from": rec.names[borrowed[k][0] if k in borrowed else k],
        "centre_method": f.centre_method,
    }


def _records(data, cfg: AnalysisConfig, runs: list):
    """The runs' trajectories, each cut to the time window, merged, and cleared of location
    outliers: (Records, what the outlier check found)."""
    d = cfg.data
    trs = [data] if isinstance(data, Trajectories) else list(data)
    if len(trs) != len(runs):
        raise TrajectoryError(f"{len(trs)} trajectory sets for {len(runs)} [[data.run]] tables")
    names = [r.name for r in runs]
    rec = merge_runs(
        [_window(t, d, n, len(runs) > 1) for t, n in zip(trs, names, strict=True)], names
    )
    keep, outliers = quality.drop_outliers(rec.tr, d.max_gap_s)
    return dataclasses.replace(rec, tr=rec.tr.select(keep), run=rec.run[keep]), outliers


def _checked(tr: Trajectories, d: DataSettings, dr: DrumSettings, centre):
    """The sanity checks of the data against the config, with the lab axes settled: (the
    [drum] table with its axes, the words saying how they were inferred or None)."""
    checks.check_time_steps(tr, d.max_gap_s, d.time_unit)
    axis, vertical, words = _axes(tr, dr, d.max_gap_s)
    checks.check_extent(tr, dr.radius_m, axis, vertical, d.length_unit)
    checks.check_centre(tr, dr.radius_m, centre, axis, vertical)
    return dr.replace(axis=axis, vertical=vertical), words


def _species(rec, runs: list, sp: SpeciesSettings, warnings: list):
    """The species masks present and the code per location (0 small, 1 large)."""
    masks = species_masks(rec, runs, sp)
    if sp.small_ids is not None:
        checks.check_species(masks, sp)
    elif sp.split_diameter_m is not None:
        masks, said = checks.one_species_of_split(masks, sp)
        warnings += said
    code = np.where(masks["small"], 0, 1) if "small" in masks else np.ones(len(rec.tr), int)
    return masks, code


def _frame_messages(frame, frames, borrowed, rec, dr, a) -> tuple[list, list]:
    """Notes on borrowed centres; warnings on runs that disagree, long gaps and an ω that
    differs from the stated rpm: (notes, warnings)."""
    names, notes, warnings = rec.names, [], []
    for k, (b, n) in borrowed.items():
        notes.append(
            f"run {names[k]!r}: its outermost locations scatter {1e3 * n:.2f} mm about the "
            f"wall circle (its tracers seldom reach the wall), too much to pin the drum centre; "
            f"it takes run {names[b]!r}'s"
        )
    if frame.centre_method == "rotation":
        notes.append(
            f"the locations carry {1e3 * frame.location_noise:.2g} mm of noise (above "
            f"{1e3 * AutoCentre().limit(frame.radius):.2g} mm), which moves a "
            "circle fitted to the outermost locations: the centre is the one the bed next to "
            "the wall turns about ([drum] centre_method)"
        )
    if len(frames) > 1:
        warnings += frame_disagreements(frames, list(names))
    warnings += checks.long_gaps(rec.tr, 2.0 * math.pi / frame.omega)
    warnings += checks.noisy_wall_band(frame, _omega_band(dr))
    if dr.rpm is not None:
        stated = dr.rpm * 2 * math.pi / 60
        rel = abs(frame.omega - stated) / stated
        if rel > a.rpm_tolerance:
            warnings.append(
                f"measured ω = {frame.omega:.4f} rad/s differs from the stated "
                f"{dr.rpm} rpm ({stated:.4f} rad/s) by {100 * rel:.1f} %"
            )
    return notes, warnings


def _bed_coordinates(tr, frame, frames, run):
    """Bed-frame x, y, z (m) of every location, each run with its own centre."""
    x, y, z = np.empty(len(tr)), np.empty(len(tr)), np.empty(len(tr))
    for k, f in enumerate(frames):
        m = run == k
        own = frame if len(frames) == 1 else dataclasses.replace(frame, centre=f.centre)
        x[m], y[m], z[m] = own.to_bed(tr.pos[m])
    return x, y, z


def prepare(data, cfg) -> Bed:
    """Select the time window, run the sanity checks, merge the runs, split the species, and
    measure the drum frame (ω, sense, centre, repose angle, fill): everything the table
    stages need. ``data``: :class:`Trajectories`, or one per ``cfg.runs``; ``cfg``: an
    :class:`~drumjax.pept.settings.AnalysisConfig` or a validated config table."""
    cfg = AnalysisConfig.of(cfg)
    d, a, sp, runs = cfg.data, cfg.analysis, cfg.species, list(cfg.runs)
    rec, outliers = _records(data, cfg, runs)
    tr, gap = rec.tr, d.max_gap_s
    centre = None if cfg.drum.centre_m is None else tuple(cfg.drum.centre_m)
    dr, words = _checked(tr, d, cfg.drum, centre)
    notes, warnings = ([words] if words else []), []
    masks, code = _species(rec, runs, sp, warnings)
    ok = steps_ok(tr, gap)
    seg = segments(tr, gap, ok)
    w = time_weights(tr, gap, ok)
    vel = local_polynomial_velocity(tr, a.velocity_window, gap, a.velocity_degree)
    diam, sources = known_diameters(rec, runs)
    groups = rec.run * 2 + code
    bed_weight = species_bed_weights(w, masks, sp.fines_fraction) if len(masks) == 2 else w
    _, ix, iz = plane_indices(dr.axis, dr.vertical)
    noise = location_noise(tr, gap, (ix, iz), ok)
    fi = _FrameInputs(tr.pos, vel, w, diam, groups, bed_weight, rec.run, noise, tr.t, seg)
    frame, frames, borrowed = _frames(fi, dr, centre, len(runs))
    frame = _overrides(frame, dr)
    diam_notes, dwarn = _diameter_notes(frames, runs, sources, groups, rec.run, bool(masks))
    warnings += dwarn
    more_notes, more_warnings = _frame_messages(frame, frames, borrowed, rec, dr, a)
    notes += more_notes
    warnings += more_warnings
    flags = _quality(tr, frame, vel, gap, outliers, warnings)
    x, y, z = _bed_coordinates(tr, frame, frames, rec.run)
    u, v, _ = frame.velocity_to_bed(vel)
    summaries = [
        _run_summary(
            rec, k, runs=runs, frames=frames, diam_note=note, masks=masks, borrowed=borrowed
        )
        for k, note in enumerate(diam_notes)
    ]
    return Bed(
        tr,
        frame,
        masks,
        code,
        seg,
        w,
        vel,
        x,
        y,
        z,
        u,
        v,
        x / (2 * float(frame.geometry.half_chord)),
        _resampler(tr, a, 2.0 * math.pi / frame.omega, warnings),
        warnings,
        (dr.axis, dr.vertical),
        notes,
        rec.run,
        summaries,
        _final_diameters(diam, frames, groups, rec.run),
        flags,
        _omega_band(dr),
    )


def _quality(tr, frame, vel, gap, outliers, warnings) -> dict:
    """summary["quality"]: the outliers dropped, stuck tracers and swapped labels, each said
    in a warning too."""
    X, Z = frame.plane(tr.pos)
    speed = np.hypot(vel[:, frame.ix], vel[:, frame.iz])
    stuck = quality.stuck_tracers(tr, X, Z, speed, frame.omega, frame.radius, sense=frame.sense)
    thr = outliers["threshold_m_s"]
    swaps = [] if thr is None else quality.swapped_labels(tr, gap, thr)
    if outliers["dropped"]:
        warnings.append(
            f"{outliers['dropped']} location(s) dropped as outliers: the tracer jumped there and "
            f"back faster than {thr:.3g} m/s ({quality.JUMP_FACTOR:g}× the median step speed)"
        )
    for s in stuck[:5]:
        warnings.append(
            f"tracer {s['tracer']} {s['what']} for {s['duration_s']:.3g} s from t = "
            f"{s['t_s']:.4g} s: a stuck tracer? (its locations are kept; see summary quality)"
        )
    for s in swaps[:5]:
        warnings.append(
            f"tracers {s['tracers'][0]} and {s['tracers'][1]} jump onto each other's track at "
            f"t = {s['t_s']:.4g} s: labels swapped by the tracker?"
        )
    return {"outliers": outliers, "stuck": stuck, "swapped_labels": swaps}


def _final_diameters(diam, frames, groups, run) -> np.ndarray:
    """Per location, the diameter the frame used: given, or inferred (0 where neither)."""
    d = np.array(diam, float)
    for k, f in enumerate(frames):
        for g, dg in f.inferred_diameters:
            sel = ~np.isfinite(d) & (run == k) & (groups == g)
            d[sel] = dg if math.isfinite(dg) else 0.0
    return np.nan_to_num(d)


def _resampler(
    tr: Trajectories, a: AnalysisSettings, period: float, warnings: list
) -> Resampler | None:
    if a.bootstrap_replicates <= 0:
        return None
    block = bootstrap_block_s(a.bootstrap_block_revolutions, tr.tracer_ids.size, period)
    resampler = Resampler.of_blocks(
        tr.t, tr.tracer, block, a.bootstrap_replicates, a.bootstrap_seed
    )
    if resampler.n_units >= 2:
        return resampler
    warnings.append(
        f"one tracer, and its record is one block of {block:.3g} s: no bootstrap, "
        "so the errors count visits as independent"
    )
    return None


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
    """Binned statistics of ``values`` ((n, k), or a list of k columns) over ``flat`` bins per
    species ("small", "large") and pooled ("all"): :func:`fields.stats_from_sums` plus, with
    the bootstrap on, the replicate means ``boot`` (B, n_bins, k), their spread ``boot_se``
    and the number of resampling units per bin ``units``."""
    if isinstance(values, list | tuple):
        cols = [np.asarray(c, float) for c in values]
    else:
        vals = np.asarray(values, float).reshape(len(bed.w), -1)
        cols = [vals[:, j] for j in range(vals.shape[1])]
    f2 = np.where(flat >= 0, bed.code * n_bins + flat, -1)
    sums = fields.binned_sums(
        f2, 2 * n_bins, cols, bed.w, fields.visits(f2, bed.tr.tracer, bed.seg)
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
    ok = bed.w > 0
    for c in cols:
        ok &= np.isfinite(c)
    f2[~ok] = -1
    # One weighted column at a time: an (n, k) stack of 10^7 rows would be gigabytes.
    per = [r.unit_sums(f2, 2 * n_bins, bed.w)]
    for c in cols:
        per.append(r.unit_sums(f2, 2 * n_bins, np.where(ok, bed.w * c, 0.0)))
    per = np.stack(per, -1).reshape(r.n_units, 2, n_bins, -1)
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
