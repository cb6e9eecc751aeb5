"""Is the record steady, and long enough? The headline quantities of each half of the record
compared with their errors; the end of the start-up transient (``[data] t_start_s = "auto"``)
from the drift of the segregation and the surface flow, one revolution at a time; and the
record length each quantity needs for a relative error the user asks for."""

from __future__ import annotations

import math

import numpy as np

from ..frame import estimate_frame
from ..settings import AnalysisSettings
from ..trajectories import TrajectoryError
from .bed import Bed
from .concentration import concentration_table
from .dispersion import dispersion_table
from .layer import layer_depth_table
from .profiles import profile_statistics
from .surface import surface_velocity_table

__all__ = [
    "Z_WARN",
    "FRAME_BLOCKS",
    "headline",
    "headline_of",
    "frame_headline",
    "halves",
    "stationarity",
    "precision",
    "transient_end",
]

#: |z| between the halves beyond which the record is called not steady.
Z_WARN = 3.0
#: Blocks per half from whose spread the frame quantities' errors are taken.
FRAME_BLOCKS = 4


def halves(bed: Bed) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the first and second half in time of each run's record."""
    first = np.zeros(len(bed.tr), bool)
    run = bed.run if bed.run is not None else np.zeros(len(bed.tr), int)
    for k in np.unique(run):
        m = run == k
        t = bed.tr.t[m]
        first[m] = t < 0.5 * (t.min() + t.max())
    return first, ~first


def _frame_values(bed: Bed, mask) -> dict:
    """ω (rad/s), ξ (deg) and fill of the locations ``mask``, in the record's centre."""
    f0 = bed.frame
    axis, vertical = bed.axes

    def cut(a):
        # The whole record as it is: a masked copy of every column would double the bed.
        return a if whole else a[mask]

    whole = bool(np.all(mask))
    f = estimate_frame(
        cut(bed.tr.pos),
        cut(bed.vel),
        cut(bed.w),
        f0.radius,
        axis=axis,
        vertical=vertical,
        centre=f0.centre,
        tracer_diameter=cut(bed.diameter) if bed.diameter is not None else 0.0,
        omega_band=bed.omega_band,
        location_noise=f0.location_noise,
        tracks=(cut(bed.tr.t), cut(bed.seg)),
    )
    return {
        "omega_rad_s": f.omega,
        "repose_angle_deg": math.degrees(f.repose_angle),
        "fill": f.fill,
    }


def frame_headline(bed: Bed, mask) -> dict:
    """The frame quantities of ``mask`` and their errors, from the spread over
    :data:`FRAME_BLOCKS` consecutive blocks of it (the frame has no bootstrap of its own)."""
    whole = _frame_values(bed, mask)
    t = bed.tr.t
    lo, hi = t[mask].min(), t[mask].max()
    edges = np.linspace(lo, hi, FRAME_BLOCKS + 1)
    blocks = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = mask & (t >= a) & (t <= b)
        try:
            blocks.append(_frame_values(bed, m))
        except TrajectoryError:  # a block too short for a frame: its error is then unknown
            continue
    out = {}
    for key, v in whole.items():
        vals = np.array([blk[key] for blk in blocks])
        err = float(np.std(vals, ddof=1) / math.sqrt(vals.size)) if vals.size > 1 else math.nan
        out[key] = (np.array([v]), np.array([err]))
    return out


def headline_of(depths, surface, concentration, dz) -> dict:
    """The headline quantities of an analysis' tables, with their errors: name -> (values,
    errors), arrays. δ at the profile stations (m), u_s in 20 bins of x/2L (m/s, NaN where
    too few visits), the concentration per cell (two species only), D_z per group (m²/s)."""
    out = {"delta_m": (depths["delta_m"].to_numpy(), depths["delta_err_m"].to_numpy())}
    us, ue = np.full(20, np.nan), np.full(20, np.nan)
    k = np.clip(np.round(surface["x_over_2L"].to_numpy() * 20 - 0.5).astype(int), 0, 19)
    us[k], ue[k] = surface["us_m_s"].to_numpy(), surface["us_err_m_s"].to_numpy()
    out["surface_velocity_m_s"] = (us, ue)
    if concentration is not None:
        c = concentration
        out["concentration"] = (c["concentration"].to_numpy(), c["concentration_err"].to_numpy())
    for name, d in dz.items():
        out[f"Dz_{name}_m2_s"] = (np.array([d["value"]]), np.array([d["err"]]))
    return out


def headline(bed: Bed, a: AnalysisSettings, fines_fraction) -> dict:
    """:func:`headline_of` the tables of ``bed``, computed afresh."""
    depths = layer_depth_table(bed, profile_statistics(bed, a), a)
    surface, _, _ = surface_velocity_table(bed, a)
    conc = None
    if bed.two_species and fines_fraction is not None:
        conc = concentration_table(bed, a, fines_fraction)
    _, dz, _, _ = dispersion_table(bed, a)
    return headline_of(depths, surface, conc, dz)


def _z(first, second):
    (v1, e1), (v2, e2) = first, second
    with np.errstate(invalid="ignore", divide="ignore"):
        return (v2 - v1) / np.hypot(e1, e2)


def _listed(v):
    v = np.asarray(v, float)
    out = [None if not math.isfinite(x) else float(x) for x in v]
    return out[0] if v.size == 1 else out


def stationarity(bed: Bed, a: AnalysisSettings, fines_fraction) -> tuple[dict, dict, list]:
    """Every headline quantity of the first half against the second: ({quantity: {first,
    second, z, max_abs_z}}, the halves' headline dicts, warnings where |z| >
    :data:`Z_WARN`). Profiles give one z per station or cell."""
    m1, m2 = halves(bed)
    parts = []
    for m in (m1, m2):
        # The half's copy lives only while its tables are made: two halves held at once
        # would cost as much as the whole bed again.
        h = headline(bed.subset(m, a), a, fines_fraction)
        h.update(frame_headline(bed, m))
        parts.append(h)
    out, warnings = {}, []
    for key in parts[0]:
        if key not in parts[1]:
            continue
        z = _z(parts[0][key], parts[1][key])
        finite = np.abs(z[np.isfinite(z)])
        zmax = float(finite.max()) if finite.size else None
        out[key] = {
            "first": _listed(parts[0][key][0]),
            "first_err": _listed(parts[0][key][1]),
            "second": _listed(parts[1][key][0]),
            "second_err": _listed(parts[1][key][1]),
            "z": _listed(z),
            "max_abs_z": zmax,
        }
        if zmax is not None and zmax > Z_WARN:
            warnings.append(
                f"the record is not steady in {key}: its halves differ by up to {zmax:.1f} "
                f"standard errors (more than {Z_WARN:g}); trim the start ([data] t_start_s, "
                "or t_start_s = 'auto') or check the run"
            )
    return out, parts, warnings


def precision(full: dict, parts, duration_s: float, target: float, n_tracers: int) -> dict:
    """For each headline quantity, the record length (s, at the present tracer count) that
    gives a relative error of ``target``, from err ∝ T^-1/2 (the bootstrap's units are
    independent blocks or records). The exponent the halves show against the whole record is
    reported beside it as a check (near 1/2 when the units are independent). Profiles use
    the median station; the concentration's error is relative to its peak."""
    out = {}
    for key, (v, e) in full.items():
        v, e = np.asarray(v, float), np.asarray(e, float)
        ok = np.isfinite(v) & np.isfinite(e) & (np.abs(v) > 0)
        if not ok.any():
            continue
        if key == "concentration":
            r = float(np.median(e[ok]) / np.max(np.abs(v[ok])))
        else:
            r = float(np.median(e[ok] / np.abs(v[ok])))
        ratios = []
        for part in parts:
            if key in part:
                he = np.asarray(part[key][1], float)
                good = ok & np.isfinite(he) & (he > 0) & (e > 0)
                ratios += list(he[good] / e[good])
        measured = math.log(float(np.median(ratios))) / math.log(2.0) if ratios else math.nan
        need = duration_s * (r / target) ** 2
        out[key] = {
            "rel_err": r,
            "target_rel_error": target,
            "record_s_for_target": need,
            "record_now_s": duration_s,
            "scaling_exponent_assumed": 0.5,
            "scaling_exponent_halves": measured if math.isfinite(measured) else None,
            # Tracers tracked at once trade against record length only where they are
            # independent, which whole-record bootstrap units assume.
            "tracer_hours_for_target": need * n_tracers / 3600.0,
            "enough": bool(r <= target),
        }
    return out


def _block_series(bed: Bed, period: float, a: AnalysisSettings) -> dict:
    """Per revolution from the start: the small and large tracers' mean depth y/H_w
    (segregation moves the fines into the core) and the mean u in the surface layer."""
    L = bed.half_chord
    Hw = np.maximum(np.asarray(bed.geometry.bed_depth(np.clip(bed.x, 0.0, 2 * L))), 1e-9)
    inbed = (bed.y >= 0) & (bed.y <= Hw) & (bed.s >= 0.1) & (bed.s <= 0.9)
    eta = bed.y / Hw
    t0 = bed.tr.t.min()
    block = np.floor((bed.tr.t - t0) / period).astype(int)
    n = int(block.max()) + 1
    series = {}
    groups = {f"depth_{k}_over_Hw": m for k, m in bed.masks.items()}
    surface = (bed.y < a.surface_layer_m) & (bed.y >= 0) & (bed.s > 0.2) & (bed.s < 0.8)
    for name, sel, val in [
        *[(k, m & inbed, eta) for k, m in groups.items()],
        ("surface_u_m_s", surface, bed.u),
    ]:
        ok = sel & np.isfinite(val) & (bed.w > 0)
        wsum = np.bincount(block[ok], bed.w[ok], n)
        with np.errstate(invalid="ignore", divide="ignore"):
            series[name] = np.bincount(block[ok], bed.w[ok] * val[ok], n) / wsum
    return series


def transient_end(bed: Bed, a: AnalysisSettings) -> dict:
    """The end of the start-up transient: the start of the second revolution after the last
    one (in the first half of the record) whose segregation or surface-flow measure lies
    more than :data:`Z_WARN` block-to-block standard deviations from the last half's mean.
    Returns
    {t_start_s, revolution, period_s, series, steady_scatter}."""
    period = 2.0 * math.pi / bed.frame.omega
    series = _block_series(bed, period, a)
    n = max(len(v) for v in series.values())
    start = 0
    scatter = {}
    for name, v in series.items():
        tail = v[n // 2 :]
        tail = tail[np.isfinite(tail)]
        if tail.size < 2:
            continue
        ref, sd = float(np.mean(tail)), float(np.std(tail, ddof=1))
        scatter[name] = sd
        off = np.abs(v - ref) > Z_WARN * max(sd, 1e-12)
        off &= np.isfinite(v)
        bad = np.flatnonzero(off[: n // 2 + 1])
        if bad.size:
            # The revolution after the last one off holds the end of the change, averaged
            # with the steady flow: one more revolution is left out for it.
            start = max(start, int(bad.max()) + 2)
    return {
        "t_start_s": float(bed.tr.t.min() + start * period),
        "revolution": start,
        "period_s": period,
        "series": {k: _listed(v) for k, v in series.items()},
        "steady_scatter": scatter,
    }
