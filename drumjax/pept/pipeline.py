"""The `drumjax analyse` pipeline, in stages: :func:`prepare` (checks, species, the drum frame,
the bootstrap units), then one function per output table, each taking the :class:`Bed`;
:func:`analyse` runs them in order. Files are written by :mod:`drumjax.pept.outputs`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..schema import ANALYSIS_SCHEMA, read_toml, validate_analysis
from . import checks, dispersion, fields, structure
from .bootstrap import Resampler, replicate_spread
from .files import (
    DEFAULT_COLUMNS,
    LENGTH_UNITS,
    TIME_UNITS,
    _first_line,
    _validate_frame,
    read_trajectories,
)
from .frame import DrumFrame, estimate_frame, species_bed_weights
from .trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    segments,
    steps_ok,
    time_weights,
)

__all__ = [
    "ANALYSIS_SCHEMA",
    "load_analysis_config",
    "config_from_dict",
    "AnalysisResult",
    "analyse",
    "run_config",
]


def load_analysis_config(path) -> dict:
    """Read and validate an analysis TOML; file paths become absolute."""
    path = Path(path)
    cfg = validate_analysis(read_toml(path), str(path))
    cfg["data"]["files"] = [str((path.parent / f).resolve()) for f in cfg["data"]["files"]]
    cfg["source"] = str(path)
    return cfg


@dataclass
class AnalysisResult:
    """Everything `drumjax analyse` computes: the frame, the summary, tables (name →
    DataFrame, the CSV files' contents) and arrays for the figures."""

    frame: DrumFrame
    summary: dict
    tables: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)


def _species_masks(tr: Trajectories, sp: dict):
    if sp["small_ids"] is not None:
        small = np.isin(tr.tracer, np.asarray(sp["small_ids"], int))
    else:
        small = tr.diameter < sp["split_diameter_m"]
    return {"small": small, "large": ~small}


def config_from_dict(
    drum: dict, species: dict, data: dict | None = None, analysis: dict | None = None
) -> dict:
    """A validated ``analyse`` config from Python dicts of the TOML sections (the same keys
    and checks; ``[data] files`` is not needed when the data are given directly)."""
    raw = {"data": dict(data or {}), "drum": dict(drum), "species": dict(species)}
    if analysis:
        raw["analysis"] = dict(analysis)
    raw["data"].setdefault("files", ["<DataFrame>"])
    return validate_analysis(raw, "<config>")


def _frame_to_trajectories(df, cfg) -> Trajectories:
    d = cfg["data"]
    cols = dict(DEFAULT_COLUMNS)
    names = {"t": "t_column", "x": "x_column", "y": "y_column", "z": "z_column"}
    cols.update({k: d[v] for k, v in names.items()})
    for k, v in (("id", "id_column"), ("diameter", "diameter_column"), ("error", "error_column")):
        if d[v]:
            cols[k] = d[v]
    t, pos, ids, diam, err = _validate_frame(
        df, "<DataFrame>", cols, TIME_UNITS[d["time_unit"]], LENGTH_UNITS[d["length_unit"]], 0
    )
    order = np.lexsort((t, ids))
    return Trajectories(t[order], pos[order], ids[order], diam[order], err[order])


def analyse(data, cfg: dict | None = None, /, *, drum=None, species=None, units=None, **sections):
    """Run the whole analysis. ``data``: :class:`Trajectories` (SI) or a pandas DataFrame
    (columns t, x, y, z, and optionally id, diameter, error, or as ``sections["data"]`` maps
    them). ``cfg``: a validated config; or build it from ``drum`` and ``species`` dicts (the
    TOML sections' keys), ``units`` = {"time": "s"|"ms", "length": "m"|"mm"|"cm"} and optional
    ``data=``/``analysis=`` dicts. Returns an :class:`AnalysisResult` whose tables are
    DataFrames."""
    if cfg is None:
        if drum is None or species is None:
            raise InputError("analyse needs a config, or drum= and species= dicts")
        dsec = dict(sections.pop("data", None) or {})
        if units:
            bad = set(units) - {"time", "length"}
            if bad:
                raise InputError(f"units keys {sorted(bad)!r}: use 'time' and 'length'")
            dsec.setdefault("time_unit", units.get("time", "s"))
            dsec.setdefault("length_unit", units.get("length", "m"))
        extra = set(sections) - {"analysis"}
        if extra:
            raise InputError(f"unknown sections {sorted(extra)!r}: data, analysis")
        cfg = config_from_dict(drum, species, dsec, sections.get("analysis"))
    if not isinstance(data, Trajectories):
        data = _frame_to_trajectories(data, cfg)
    return _analyse(data, cfg)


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


def _error(st: dict, j: int = 0):
    """The error a table reports for column j of a binned statistic: the larger of the
    bootstrap spread and the visit-counting error (the counting error is a floor where few
    units fill a bin; NaN bootstrap spreads fall back to it)."""
    se = st["se"][:, j]
    if "boot_se" not in st:
        return se
    return np.fmax(st["boot_se"][:, j], se)


def occupancy_table(bed: Bed, a: dict, max_gap: float):
    """Occupancy in the lab transverse plane (Fig. 11) per species: the table and the maps,
    plus the axial occupancy (Fig. 12)."""
    tr, frame, w = bed.tr, bed.frame, bed.w
    R, cell = frame.radius, a["cell_m"]
    n = int(math.ceil(R / cell))
    edges = np.linspace(-n * cell, n * cell, 2 * n + 1)
    X, Z = frame.plane(tr.pos)
    nb = len(edges) - 1
    flat_lab = fields.flat_bins(X, edges, Z, edges)
    occ, vis = {}, {}
    for name, m in bed.masks.items():
        f = np.where(m, flat_lab, -1)
        if a["occupancy_mode"] == "point":
            occ[name] = fields.occupancy_of(f, nb, nb, np.where(m, w, 0.0))
        else:
            keep = m[:-1] & m[1:] & steps_ok(tr, max_gap)
            occ[name] = fields.path_occupancy(
                X, Z, keep, np.diff(tr.t), edges, edges, a["tracer_radius_m"]
            )
        new = fields.visits(f, tr.tracer, bed.seg)
        vis[name] = np.bincount(f[new], minlength=nb * nb).astype(float).reshape(nb, nb)
    cX = 0.5 * (edges[1:] + edges[:-1])
    GX, GZ = np.meshgrid(cX, cX, indexing="ij")
    names = list(occ)
    table = pd.DataFrame(
        {
            "X_m": np.tile(GX.ravel(), len(names)),
            "Z_m": np.tile(GZ.ravel(), len(names)),
            "species": np.repeat(names, GX.size),
            "occupancy": np.concatenate([occ[k].ravel() for k in names]),
            "visits": np.concatenate([vis[k].ravel() for k in names]),
        }
    )
    zc = tr.pos[:, frame.axial]
    z_edges = np.linspace(np.min(zc), np.max(zc), 41)
    axial = {
        k: np.histogram(zc[m], z_edges, weights=w[m])[0] / max(w[m].sum(), 1e-300)
        for k, m in bed.masks.items()
    }
    arrays = {
        "lab_edges_m": edges,
        "occupancy": occ,
        "axial_edges_m": z_edges,
        "axial_occupancy": axial,
        "_flat_lab": flat_lab,
        "_cell_centres": (GX, GZ),
    }
    return table, arrays


def velocity_field_table(bed: Bed, flat_lab, centres):
    """Velocity vector field in the lab plane (Fig. 5): mean, std and count per cell."""
    frame = bed.frame
    nb2 = centres[0].size
    st = fields.binned_stats(
        flat_lab,
        nb2,
        (bed.vel[:, frame.ix], bed.vel[:, frame.iz], bed.u, bed.v),
        bed.w,
        fields.visits(flat_lab, bed.tr.tracer, bed.seg),
    )
    return pd.DataFrame(
        {
            "X_m": centres[0].ravel(),
            "Z_m": centres[1].ravel(),
            "vX_m_s": st["mean"][:, 0],
            "vZ_m_s": st["mean"][:, 1],
            "vX_std_m_s": st["std"][:, 0],
            "vZ_std_m_s": st["std"][:, 1],
            "u_bed_m_s": st["mean"][:, 2],
            "v_bed_m_s": st["mean"][:, 3],
            "count": st["count"],
            "visits": st["visits"],
        }
    )


def depth_edges(bed: Bed, a: dict):
    """Depth bin edges (m) from the surface to the deepest point of the bed."""
    dy = a["profile_dy_m"]
    return np.arange(0.0, float(bed.geometry.bed_depth(bed.half_chord)) + dy, dy)


def profile_statistics(bed: Bed, a: dict) -> dict:
    """u(y), v(y) per station (Fig. 6, 7, 10), per species and pooled: a dict by group of
    (n_s, n_y) arrays ``u``, ``v``, ``u_err``, ``v_err``, ``u_se_visits``, ``u_std``,
    ``visits``, ``count``, ``time`` (s), ``units``, and the bootstrap replicates ``u_boot``
    (B, n_s, n_y)."""
    pos_s = np.asarray(a["profile_positions"], float)
    y_edges = depth_edges(bed, a)
    n_s, n_y = pos_s.size, len(y_edges) - 1
    B = bed.resampler.replicates if bed.resampler is not None else 0
    keys = ("u", "v", "u_err", "v_err", "u_se_visits", "u_std", "visits", "count", "time", "units")
    out = {g: {k: np.full((n_s, n_y), np.nan) for k in keys} for g in ("small", "large", "all")}
    for g in out:
        out[g]["u_boot"] = np.full((B, n_s, n_y), np.nan)
        out[g]["y"] = 0.5 * (y_edges[1:] + y_edges[:-1])
    for flat, grp in structure.profile_bins(bed.s, bed.y, pos_s, a["profile_half_width"], y_edges):
        res = species_binned(bed, flat, n_s * n_y, np.stack([bed.u, bed.v], 1))
        for g, st in res.items():
            o = out[g]
            for k in grp:
                sl = slice(k * n_y, (k + 1) * n_y)
                o["u"][k], o["v"][k] = st["mean"][sl, 0], st["mean"][sl, 1]
                o["u_err"][k], o["v_err"][k] = _error(st, 0)[sl], _error(st, 1)[sl]
                o["u_se_visits"][k] = st["se"][sl, 0]
                o["u_std"][k] = st["std"][sl, 0]
                o["visits"][k], o["count"][k] = st["visits"][sl], st["count"][sl]
                o["time"][k] = st["time"][sl]
                if "boot" in st:
                    o["u_boot"][:, k] = st["boot"][:, sl, 0]
                    o["units"][k] = st["units"][sl]
    return out


def check_block_length(bed: Bed, a: dict, prof: dict) -> float | None:
    """With blocks shorter than whole records, redo the u(y) bootstrap with blocks twice as
    long: errors that grow mean that streamlines persist longer than a block, so that the
    errors are still too small. Warns, and returns the median ratio (None when not run)."""
    r = bed.resampler
    if r is None or bed.records_resampled:
        return None
    block = r.block_s
    longer = Resampler.of_blocks(
        bed.tr.t, bed.tr.tracer, 2.0 * block, r.replicates, a["bootstrap_seed"] + 1
    )
    if longer.n_units < 8:
        return None
    twice = dataclasses.replace(bed, resampler=longer)
    long = profile_statistics(twice, a)["all"]
    one = replicate_spread(prof["all"]["u_boot"])
    two = replicate_spread(long["u_boot"])
    ok = (
        np.isfinite(one) & np.isfinite(two) & (one > 0) & (prof["all"]["visits"] >= a["min_visits"])
    )
    if ok.sum() < 5:
        return None
    ratio = float(np.median(two[ok] / one[ok]))
    if ratio > 1.2:
        bed.warnings.append(
            f"the bootstrap errors of u(y) grow by {100 * (ratio - 1):.0f} % when the blocks "
            f"double from {block:.3g} s: tracers keep their streamlines longer than a block, "
            "so the errors are still too small; set [analysis] bootstrap_block_revolutions "
            "longer (or track more tracers)"
        )
    return ratio


def velocity_profile_table(prof: dict, L: float, a: dict) -> pd.DataFrame:
    """The velocity-profile table: bins with at least ``min_visits`` visits, per group."""
    pos_s = np.asarray(a["profile_positions"], float)
    hw, dy = a["profile_half_width"], a["profile_dy_m"]
    with np.errstate(invalid="ignore", divide="ignore"):
        small = prof["small"]["time"] / prof["all"]["time"]
    share = {"small": np.ones_like(small), "large": np.zeros_like(small), "all": small}
    parts = []
    for g, o in prof.items():
        k, j = np.nonzero(o["visits"] >= a["min_visits"])
        parts.append(
            pd.DataFrame(
                {
                    "x_over_2L": pos_s[k],
                    "x_m": 2 * L * pos_s[k],
                    "y_m": o["y"][j],
                    "x_lo_m": 2 * L * np.clip(pos_s[k] - hw, 0.0, 1.0),
                    "x_hi_m": 2 * L * np.clip(pos_s[k] + hw, 0.0, 1.0),
                    "y_lo_m": o["y"][j] - 0.5 * dy,
                    "y_hi_m": o["y"][j] + 0.5 * dy,
                    "small_fraction": share[g][k, j],
                    "species": g,
                    "u_m_s": o["u"][k, j],
                    "u_err_m_s": o["u_err"][k, j],
                    "u_err_visits_m_s": o["u_se_visits"][k, j],
                    "u_std_m_s": o["u_std"][k, j],
                    "v_m_s": o["v"][k, j],
                    "v_err_m_s": o["v_err"][k, j],
                    "visits": o["visits"][k, j],
                    "count": o["count"][k, j],
                    "units": o["units"][k, j],
                }
            )
        )
    return pd.concat(parts, ignore_index=True)


#: Departure thresholds, relative to the configured one, over which the δ systematic is taken.
THRESHOLD_SCAN = (0.5, 1.0, 2.0)


def layer_depth_table(bed: Bed, prof: dict, a: dict) -> pd.DataFrame:
    """δ, α and Λ = α/δ per station from the pooled u(y) (m): bootstrap errors, and the
    systematic of δ and Λ from the threshold choice (half the range of δ over the
    configured threshold × 0.5, 1, 2)."""
    pooled = prof["all"]
    pos_s = np.asarray(a["profile_positions"], float)
    L, geo, thr = bed.half_chord, bed.geometry, a["delta_threshold"]
    rows = []
    for k, sk in enumerate(pos_s):
        Hw = float(geo.bed_depth(2 * L * sk))

        def depths(u, threshold=thr, k=k, Hw=Hw):
            return structure.layer_depths(
                pooled["y"],
                u,
                pooled["u_err"][k],
                bed.frame.rigid_u,
                threshold,
                a["min_visits"],
                pooled["visits"][k],
                Hw,
            )

        dlt, sd, alp, sa = depths(pooled["u"][k])
        lam = alp / dlt
        lam_err = abs(lam) * np.hypot(sa / alp, sd / dlt)
        scan = np.array([depths(pooled["u"][k], f * thr)[0] for f in THRESHOLD_SCAN])
        d_sys = 0.5 * float(np.ptp(scan)) if np.all(np.isfinite(scan)) else np.nan
        l_sys = 0.5 * float(np.ptp(alp / scan)) if np.all(np.isfinite(scan)) else np.nan
        if bed.resampler is not None:
            reps = np.array([depths(ub)[::2] for ub in pooled["u_boot"][:, k]])
            sd_b = replicate_spread(reps[:, 0])
            sa_b = replicate_spread(reps[:, 1])
            sl_b = replicate_spread(reps[:, 1] / reps[:, 0])
            sd = float(np.fmax(sd_b, sd)) if np.isfinite(sd_b) else sd
            sa = float(np.fmax(sa_b, sa)) if np.isfinite(sa_b) else sa
            lam_err = float(np.fmax(sl_b, lam_err)) if np.isfinite(sl_b) else lam_err
        rows.append(
            {
                "x_over_2L": float(sk),
                "x_m": 2 * L * float(sk),
                "delta_m": float(dlt),
                "delta_err_m": float(sd),
                "delta_sys_m": d_sys,
                "alpha_m": float(alp),
                "alpha_err_m": float(sa),
                "Lambda": float(lam),
                "Lambda_err": float(lam_err),
                "Lambda_sys": l_sys,
                "delta_threshold": float(thr),
                "bed_depth_m": Hw,
            }
        )
    return pd.DataFrame(rows)


def surface_velocity_table(bed: Bed, a: dict):
    """Surface velocity u_s(x) and v_s(x) in 20 bins of x/2L (Fig. 8, 9), and u_m = u_s at
    mid-chord with its bootstrap error (m/s)."""
    s_edges = np.linspace(0.0, 1.0, 21)
    flat = np.where(bed.y < a["surface_layer_m"], fields.bin_index(bed.s, s_edges), -1)
    groups = species_binned(bed, flat, 20, np.stack([bed.u, bed.v], 1))
    st = groups["all"]
    with np.errstate(invalid="ignore", divide="ignore"):
        small = groups["small"]["time"] / st["time"]
    sc = 0.5 * (s_edges[1:] + s_edges[:-1])
    L = bed.half_chord
    good = st["visits"] >= a["min_visits"]
    mid = np.flatnonzero(good)

    def at_mid(us):
        ok = mid[np.isfinite(us[mid])]
        return float(np.interp(0.5, sc[ok], us[ok])) if ok.size >= 2 else np.nan

    u_m = at_mid(st["mean"][:, 0])
    u_m_err = np.nan
    if "boot" in st:
        u_m_err = float(replicate_spread(np.array([at_mid(b[:, 0]) for b in st["boot"]])))
    table = pd.DataFrame(
        {
            "x_over_2L": sc[good],
            "x_over_L": 2 * sc[good],
            "x_m": 2 * L * sc[good],
            "x_lo_m": 2 * L * s_edges[:-1][good],
            "x_hi_m": 2 * L * s_edges[1:][good],
            "y_lo_m": 0.0,
            "y_hi_m": a["surface_layer_m"],
            "small_fraction": small[good],
            "us_m_s": st["mean"][good, 0],
            "us_err_m_s": _error(st, 0)[good],
            "us_over_um": st["mean"][good, 0] / u_m,
            "vs_m_s": st["mean"][good, 1],
            "vs_err_m_s": _error(st, 1)[good],
            "visits": st["visits"][good],
        }
    )
    return table, u_m, u_m_err


#: Bins of y/H_w for the concentration profiles.
N_ETA = 10


def concentration_table(bed: Bed, a: dict, fines_fraction: float) -> pd.DataFrame:
    """Concentration C_f (Section 3, from the two species' occupancies) against y/H_w per
    station (Fig. 14, 15), with bootstrap errors (floored by the counting error)."""
    L = bed.half_chord
    eta = bed.y / np.maximum(np.asarray(bed.geometry.bed_depth(np.clip(bed.x, 0.0, 2 * L))), 1e-9)
    eta_edges = np.linspace(0.0, 1.0, N_ETA + 1)
    pos_s = np.asarray(a["profile_positions"], float)
    n_s = pos_s.size
    occ = np.zeros((2, n_s, N_ETA))
    vis = np.zeros((2, n_s, N_ETA))
    tot = np.array([bed.w[bed.code == c].sum() for c in (0, 1)])
    r = bed.resampler
    if r is not None:
        occ_b = np.zeros((r.replicates, 2, n_s, N_ETA))
        tot_u = np.bincount(r.unit * 2 + bed.code, bed.w, 2 * r.n_units).reshape(-1, 2)
        tot_b = r.replicate(tot_u)
    for flat, grp in structure.profile_bins(bed.s, eta, pos_s, a["profile_half_width"], eta_edges):
        nb = n_s * N_ETA
        f2 = np.where(flat >= 0, bed.code * nb + flat, -1)
        ok = f2 >= 0
        t_bins = np.bincount(f2[ok], bed.w[ok], 2 * nb).reshape(2, n_s, N_ETA)
        new = fields.visits(f2, bed.tr.tracer, bed.seg)
        v_bins = np.bincount(f2[new], minlength=2 * nb).astype(float).reshape(2, n_s, N_ETA)
        for k in grp:
            occ[:, k] = t_bins[:, k] / tot[:, None]
            vis[:, k] = v_bins[:, k]
        if r is not None:
            per = r.unit_sums(f2, 2 * nb, bed.w).reshape(r.n_units, 2, n_s, N_ETA)
            rep = r.replicate(per)
            with np.errstate(invalid="ignore", divide="ignore"):
                for k in grp:
                    occ_b[:, :, k] = rep[:, :, k] / tot_b[:, :, None]
    c, e = fields.concentration_from_occupancy(occ[0], occ[1], fines_fraction, vis[0], vis[1])
    if r is not None:
        cb, _ = fields.concentration_from_occupancy(occ_b[:, 0], occ_b[:, 1], fines_fraction)
        e = np.fmax(replicate_spread(cb), e)
    k, j = np.meshgrid(np.arange(n_s), np.arange(N_ETA), indexing="ij")
    k, j = k.ravel(), j.ravel()
    hw = a["profile_half_width"]
    return pd.DataFrame(
        {
            "x_over_2L": pos_s[k],
            "y_over_Hw": 0.5 * (eta_edges[j] + eta_edges[j + 1]),
            "x_lo_over_2L": np.clip(pos_s[k] - hw, 0.0, 1.0),
            "x_hi_over_2L": np.clip(pos_s[k] + hw, 0.0, 1.0),
            "y_lo_over_Hw": eta_edges[j],
            "y_hi_over_Hw": eta_edges[j + 1],
            "occupancy_small": occ[0][k, j],
            "occupancy_large": occ[1][k, j],
            "visits_small": vis[0][k, j],
            "visits_large": vis[1][k, j],
            "concentration": c[k, j],
            "concentration_err": e[k, j],
        }
    )


def dispersion_table(bed: Bed, a: dict):
    """Axial dispersion D_z (Eq. 12) per tracer from the MSD over a lag window of one to five
    revolutions: the table, the per-species summary and the MSD curves."""
    tr, warnings = bed.tr, bed.warnings
    period = 2.0 * math.pi / bed.frame.omega
    longest = max(float(np.ptp(tr.t[tr.tracer == k])) for k in tr.tracer_ids)
    tau = dispersion.lag_window(period, longest, a["dz_tau_min_s"], a["dz_tau_max_s"])
    if tau[1] <= 1.5 * tau[0]:
        warnings.append(
            f"the longest record ({longest:.3g} s) is too short for an MSD lag window of one to "
            f"five revolutions ({period:.3g} s each); D_z uses τ = {tau[0]:.3g}-"
            f"{max(tau[1], 1.5 * tau[0]):.3g} s and may be biased"
        )
        tau = (tau[0], max(tau[1], 1.5 * tau[0]))
    disp = dispersion.dispersion_per_tracer(tr.t, bed.z, tr.tracer, tau[0], tau[1])
    first = {int(t): i for t, i in zip(*np.unique(tr.tracer, return_index=True), strict=True)}
    species_of = {t: "small" if bed.code[first[t]] == 0 else "large" for t in disp}
    table = pd.DataFrame(
        {
            "tracer_id": list(disp),
            "species": [species_of[t] for t in disp],
            "Dz_m2_s": [disp[t]["Dz_m2_s"] for t in disp],
            "Dz_err_m2_s": [disp[t]["Dz_se_m2_s"] for t in disp],
            "intercept_m2": [disp[t]["intercept_m2"] for t in disp],
            "duration_s": [disp[t]["duration_s"] for t in disp],
        }
    )
    summary = {}
    for name in bed.masks:
        ids = [t for t in disp if species_of[t] == name]
        vals = np.asarray([disp[t]["Dz_m2_s"] for t in ids])
        vals = vals[np.isfinite(vals)]
        if not vals.size:
            warnings.append(
                f"D_z of the {name} tracers could not be computed: none of its {len(ids)} "
                f"tracers has two locations τ = {tau[0]:.3g}-{tau[1]:.3g} s apart at two or "
                "more lags (records too short, or [analysis] dz_tau_max_s too long)"
            )
            continue
        if vals.size > 1:
            err = float(np.std(vals, ddof=1) / np.sqrt(vals.size))
        else:
            err = float(disp[ids[0]]["Dz_se_m2_s"])
        lag, mean_msd, _ = dispersion.species_msd(disp, ids)
        ratio = dispersion.linearity(lag, mean_msd)
        summary[name] = {
            "value": float(np.mean(vals)),
            "err": err,
            "n_tracers": int(vals.size),
            "slope_ratio_second_to_first_half": None if np.isnan(ratio) else ratio,
        }
        if np.isfinite(ratio) and not 2.0 / 3.0 <= ratio <= 1.5:
            warnings.append(
                f"the {name} tracers' MSD is not linear over τ = {tau[0]:.3g}-{tau[1]:.3g} s "
                f"(the slope of the second half is {ratio:.2f}× the first): D_z (Eq. 12) "
                "assumes diffusive spreading; set [analysis] dz_tau_min_s/dz_tau_max_s"
            )
    return table, summary, disp, tau


def turnover_summary(bed: Bed, depths: pd.DataFrame, a: dict, fines_fraction: float) -> dict:
    """Measured turnover: the mean time between entries into the active layer per species,
    with a bootstrap error, and Eq. 15-17 evaluated with the measured δ(x) and interface
    concentration (s)."""
    ok = np.isfinite(depths["delta_m"].to_numpy())
    if ok.sum() < 2:
        return {}
    L = bed.half_chord
    # δ vanishes at the chord ends.
    xs = np.r_[0.0, depths["x_m"].to_numpy()[ok], 2 * L]
    ds = np.r_[0.0, depths["delta_m"].to_numpy()[ok], 0.0]

    def delta_of_x(xx):
        return np.interp(xx, xs, ds)

    out = {"eq17": _eq17_from_data(bed, delta_of_x, fines_fraction, a["profile_dy_m"])}
    r = bed.resampler
    for name, m in bed.masks.items():
        tr = bed.tr
        iv, _, at = structure.active_layer_entries(
            tr.t[m],
            bed.x[m],
            bed.y[m],
            tr.tracer[m],
            bed.seg[m],
            delta_of_x,
            a["turnover_min_dwell_s"],
        )
        if not iv.size:
            continue
        err = float(np.std(iv, ddof=1) / np.sqrt(iv.size)) if iv.size > 1 else np.nan
        method = "intervals"
        if r is not None:
            unit = r.unit[m][at]
            s_u = np.bincount(unit, iv, r.n_units)
            n_u = np.bincount(unit, minlength=r.n_units).astype(float)
            with np.errstate(invalid="ignore", divide="ignore"):
                reps = r.replicate(s_u) / r.replicate(n_u)
            boot = float(replicate_spread(reps))
            if np.isfinite(boot):
                err, method = max(boot, err), "bootstrap"
        out[name] = {
            "value": float(np.mean(iv)),
            "err": None if not np.isfinite(err) else err,
            "err_method": method,
            "n_intervals": int(iv.size),
        }
    return out


def _eq17_from_data(bed: Bed, delta_of_x, cf0, band, n_bins=10):
    """(t_br)_S and (t_br)_L of Eq. 15-17 from measured δ(x) and the occupancy-derived
    concentration just below the interface (a ``band`` m thick, passive side) over the first
    half-chord, with the measured geometry and ω (s)."""
    from ..turnover import influx_density

    g = bed.geometry
    L, h, area = float(g.half_chord), float(g.h), float(g.bed_area)
    x, y, w = bed.x, bed.y, bed.w
    edges = np.linspace(0.0, L, n_bins + 1)
    xc = 0.5 * (edges[1:] + edges[:-1])
    d = delta_of_x(x)
    near = (y > d) & (y < d + band) & (x >= 0) & (x < L)
    ix = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_bins - 1)
    occ = {}
    for name in ("small", "large"):
        m = near & bed.masks[name]
        occ[name] = np.bincount(ix[m], w[m], n_bins) / max(w[bed.masks[name]].sum(), 1e-300)
    c, _ = fields.concentration_from_occupancy(occ["small"], occ["large"], cf0)
    ok = np.isfinite(c)
    if ok.sum() < 3:
        return None
    xs = np.linspace(0.0, L, 401)
    dd = delta_of_x(xs)
    influx = np.asarray(influx_density(bed.frame.omega, L, h, xs, dd, np.gradient(dd, xs)))
    cf = np.interp(xs, xc[ok], c[ok])
    m_s = np.trapezoid(influx * cf, xs)
    m_l = np.trapezoid(influx * (1 - cf), xs)
    return {
        "small_s": area * cf0 / m_s,
        "large_s": area * (1 - cf0) / m_l,
        "interface_concentration_mean": float(np.mean(c[ok])),
    }


def _finite_or_none(v):
    return float(v) if math.isfinite(v) else None


def _curve(depths: pd.DataFrame, col: str) -> dict:
    return {
        "x_over_2L": depths["x_over_2L"].tolist(),
        "value": depths[col].tolist(),
        "err": depths[f"{col}_err" if col == "Lambda" else col.replace("_m", "_err_m")].tolist(),
    }


def _analyse(tr: Trajectories, cfg: dict) -> AnalysisResult:
    dr, sp, a = cfg["drum"], cfg["species"], cfg["analysis"]
    bed = prepare(tr, cfg)
    frame, L = bed.frame, bed.half_chord
    tables, arrays = {}, {}
    tables["occupancy_lab"], occ = occupancy_table(bed, a, cfg["data"]["max_gap_s"])
    tables["velocity_field"] = velocity_field_table(
        bed, occ.pop("_flat_lab"), occ.pop("_cell_centres")
    )
    arrays.update(occ)
    prof = profile_statistics(bed, a)
    growth = check_block_length(bed, a, prof)
    tables["velocity_profiles"] = velocity_profile_table(prof, L, a)
    depths = layer_depth_table(bed, prof, a)
    tables["layer_depths"] = depths
    arrays["pooled_profiles"] = prof["all"]
    tables["surface_velocity"], u_m, u_m_err = surface_velocity_table(bed, a)
    tables["concentration_profiles"] = concentration_table(bed, a, sp["fines_fraction"])
    tables["dispersion"], dz, arrays["msd"], tau = dispersion_table(bed, a)
    turnover = turnover_summary(bed, depths, a, sp["fines_fraction"])
    r = bed.resampler
    summary = {
        "omega_rad_s": frame.omega,
        "rpm_measured": frame.omega * 60 / (2 * math.pi),
        "rpm_stated": dr["rpm"],
        "sense": "ccw" if frame.sense > 0 else "cw",
        "centre_m": list(frame.centre),
        "repose_angle_deg": math.degrees(frame.repose_angle),
        "fill": frame.fill,
        "h_m": float(bed.geometry.h),
        "half_chord_m": L,
        "delta_m": {**_curve(depths, "delta_m"), "sys": depths["delta_sys_m"].tolist()},
        "alpha_m": _curve(depths, "alpha_m"),
        "Lambda": {**_curve(depths, "Lambda"), "sys": depths["Lambda_sys"].tolist()},
        "u_m_m_s": u_m,
        "u_m_err_m_s": u_m_err,
        "Dz_m2_s": dz,
        "Dz_lag_window_s": list(tau),
        "turnover_s": turnover,
        "errors": {
            "method": "bootstrap" if r is not None else "visits",
            "replicates": 0 if r is None else r.replicates,
            "block_s": None if r is None else _finite_or_none(r.block_s),
            "unit": None if r is None else "record" if bed.records_resampled else "block",
            "units": 0 if r is None else r.n_units,
            "u_err_growth_when_blocks_double": growth,
            "delta_threshold_scan": [f * a["delta_threshold"] for f in THRESHOLD_SCAN],
        },
        "n_locations": int(len(bed.tr)),
        "n_tracers": int(bed.tr.tracer_ids.size),
        "tracking_time_s": float(bed.w.sum()),
        "axis": bed.axes[0],
        "vertical": bed.axes[1],
        "notes": bed.notes,
        "warnings": bed.warnings,
    }
    return AnalysisResult(frame, summary, tables, arrays)


def _pept_label(d: dict) -> str | None:
    """pept files number their tracers in a ``label`` column, when they have several."""
    if d["format"] != "pept":
        return None
    heads = [_first_line(Path(f)).lstrip("#").split() for f in d["files"] if Path(f).is_file()]
    return "label" if heads and all("label" in h for h in heads) else None


def read_data(cfg: dict) -> Trajectories:
    """Read the trajectory files of a validated config (``[data]``) into SI trajectories."""
    d = cfg["data"]
    columns = {
        "t": d["t_column"],
        "x": d["x_column"],
        "y": d["y_column"],
        "z": d["z_column"],
        "id": d["id_column"] or _pept_label(d) or None,
        "diameter": d["diameter_column"] or None,
        "error": d["error_column"] or None,
    }
    tr = read_trajectories(d["files"], columns, d["time_unit"], d["length_unit"])
    if columns["id"] == "label":
        # pept labels points it could not cluster -1: they belong to no tracer.
        tr = tr.select(tr.tracer >= 0)
    return tr


def run_config(path):
    """Load an analysis config, read its trajectories and analyse them."""
    cfg = load_analysis_config(path)
    return analyse(read_data(cfg), cfg), cfg
