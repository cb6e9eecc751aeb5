"""The `drumjax analyse` pipeline: config, trajectories -> drum frame -> fields -> outputs."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import ANALYSIS_SCHEMA, read_toml, validate_analysis
from . import checks, dispersion, fields, structure
from .frame import DrumFrame, estimate_frame, species_bed_weights
from .trajectories import (
    Trajectories,
    TrajectoryError,
    local_polynomial_velocity,
    read_trajectories,
    segments,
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
    from .trajectories import DEFAULT_COLUMNS, LENGTH_UNITS, TIME_UNITS, _validate_frame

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


def _analyse(tr: Trajectories, cfg: dict) -> AnalysisResult:
    d, dr, sp, a = cfg["data"], cfg["drum"], cfg["species"], cfg["analysis"]
    if d["t_end_s"] is not None:
        tr = tr.select(tr.t <= d["t_end_s"])
    tr = tr.after(d["t_start_s"])
    if len(tr) < 100:
        raise TrajectoryError(f"only {len(tr)} locations remain after t_start_s/t_end_s")
    gap = d["max_gap_s"]
    centre = None if dr["centre_m"] is None else tuple(dr["centre_m"])
    checks.check_time_steps(tr, gap, d.get("time_unit", "s"))
    checks.check_extent(tr, dr["radius_m"], dr["axis"], dr["vertical"], d.get("length_unit", "m"))
    checks.check_centre(tr, dr["radius_m"], centre, dr["axis"], dr["vertical"])
    masks = _species_masks(tr, sp)
    checks.check_species(masks, sp)
    seg = segments(tr, gap)
    w = time_weights(tr, gap)
    vel = local_polynomial_velocity(tr, a["velocity_window"], gap, a["velocity_degree"])
    R = dr["radius_m"]
    frame = estimate_frame(
        tr.pos,
        vel,
        w,
        R,
        dr["axis"],
        dr["vertical"],
        centre,
        tracer_diameter=float(np.nanmedian(tr.diameter)) if np.isfinite(tr.diameter).any() else 0.0,
        bed_weight=species_bed_weights(w, masks, sp["fines_fraction"]),
    )
    if dr["repose_angle_deg"] is None:
        checks.check_repose_angle(frame.repose_angle, dr["vertical"])
    if dr["fill"] is not None or dr["repose_angle_deg"] is not None:
        frame = DrumFrame(
            frame.radius,
            frame.centre,
            frame.omega,
            frame.sense,
            frame.repose_angle
            if dr["repose_angle_deg"] is None
            else math.radians(dr["repose_angle_deg"]),
            frame.fill if dr["fill"] is None else dr["fill"],
            frame.axial,
            frame.ix,
            frame.iz,
        )
    warnings = checks.long_gaps(tr, 2.0 * math.pi / frame.omega)
    if dr["rpm"] is not None:
        stated = dr["rpm"] * 2 * math.pi / 60
        rel = abs(frame.omega - stated) / stated
        if rel > a["rpm_tolerance"]:
            warnings.append(
                f"measured ω = {frame.omega:.4f} rad/s differs from the stated "
                f"{dr['rpm']} rpm ({stated:.4f} rad/s) by {100 * rel:.1f} %"
            )
    geo = frame.geometry
    L, h = float(geo.half_chord), float(geo.h)
    x, y, z = frame.to_bed(tr.pos)
    u, v, _ = frame.velocity_to_bed(vel)
    s = x / (2 * L)
    tables, arrays = {}, {}

    # Occupancy in the lab transverse plane (Fig. 11) and along the axis (Fig. 12).
    cell = a["cell_m"]
    n = int(math.ceil(R / cell))
    edges = np.linspace(-n * cell, n * cell, 2 * n + 1)
    X, Z = frame.plane(tr.pos)
    dt = np.diff(tr.t)
    step_ok = (tr.tracer[1:] == tr.tracer[:-1]) & (dt <= gap) & (dt > 0)
    occ, vis = {}, {}
    nb = len(edges) - 1
    flat_lab = fields.flat_index(fields.bin_index(X, edges), fields.bin_index(Z, edges), nb)
    for name, m in masks.items():
        if a["occupancy_mode"] == "point":
            occ[name] = fields.occupancy(X[m], Z[m], edges, edges, w[m])
        else:
            keep = m[:-1] & m[1:] & step_ok
            occ[name] = fields.path_occupancy(X, Z, keep, dt, edges, edges, a["tracer_radius_m"])
        f = np.where(m, flat_lab, -1)
        vis[name] = np.bincount(
            f[f >= 0], fields.visits(f, tr.tracer, seg)[f >= 0].astype(float), nb * nb
        ).reshape(nb, nb)
    arrays["lab_edges_m"] = edges
    arrays["occupancy"] = occ
    zc = tr.pos[:, frame.axial]
    z_edges = np.linspace(np.min(zc), np.max(zc), 41)
    arrays["axial_edges_m"] = z_edges
    arrays["axial_occupancy"] = {
        k: np.histogram(zc[m], z_edges, weights=w[m])[0] / max(w[m].sum(), 1e-300)
        for k, m in masks.items()
    }
    cols = {"X_m": [], "Z_m": [], "species": [], "occupancy": [], "visits": []}
    cX = 0.5 * (edges[1:] + edges[:-1])
    GX, GZ = np.meshgrid(cX, cX, indexing="ij")
    for name in occ:
        cols["X_m"] += list(GX.ravel())
        cols["Z_m"] += list(GZ.ravel())
        cols["species"] += [name] * GX.size
        cols["occupancy"] += list(occ[name].ravel())
        cols["visits"] += list(vis[name].ravel())
    tables["occupancy_lab"] = cols

    # Velocity vector field in the lab plane (Fig. 5): mean, std and count per cell.
    st = fields.binned_stats(
        flat_lab,
        nb * nb,
        np.stack([vel[:, frame.ix], vel[:, frame.iz], u, v], 1),
        w,
        fields.visits(flat_lab, tr.tracer, seg),
    )
    tables["velocity_field"] = {
        "X_m": GX.ravel(),
        "Z_m": GZ.ravel(),
        "vX_m_s": st["mean"][:, 0],
        "vZ_m_s": st["mean"][:, 1],
        "vX_std_m_s": st["std"][:, 0],
        "vZ_std_m_s": st["std"][:, 1],
        "u_bed_m_s": st["mean"][:, 2],
        "v_bed_m_s": st["mean"][:, 3],
        "count": st["count"],
        "visits": st["visits"],
    }

    # u(y) profiles per species and pooled (Fig. 6, 7, 10); δ, α, Λ from the pooled ones.
    pos_s = np.asarray(a["profile_positions"])
    y_edges = np.arange(0.0, float(geo.bed_depth(L)) + a["profile_dy_m"], a["profile_dy_m"])
    prof_rows = {
        k: []
        for k in (
            "x_over_2L",
            "x_m",
            "y_m",
            "species",
            "u_m_s",
            "u_err_m_s",
            "u_std_m_s",
            "v_m_s",
            "v_err_m_s",
            "visits",
            "count",
        )
    }
    depth_rows = {
        k: []
        for k in (
            "x_over_2L",
            "x_m",
            "delta_m",
            "delta_err_m",
            "alpha_m",
            "alpha_err_m",
            "Lambda",
            "Lambda_err",
            "bed_depth_m",
        )
    }
    groups = dict(masks)
    groups["all"] = np.ones(len(tr), bool)
    pooled = None
    for name, m in groups.items():
        pr = structure.velocity_profiles(
            s[m],
            y[m],
            u[m],
            v[m],
            w[m],
            tr.tracer[m],
            seg[m],
            pos_s,
            a["profile_half_width"],
            y_edges,
        )
        if name == "all":
            pooled = pr
        for k, sk in enumerate(pos_s):
            good = pr["visits"][k] >= a["min_visits"]
            for j in np.flatnonzero(good):
                prof_rows["x_over_2L"].append(sk)
                prof_rows["x_m"].append(2 * L * sk)
                prof_rows["y_m"].append(pr["y"][j])
                prof_rows["species"].append(name)
                prof_rows["u_m_s"].append(pr["u"][k, j])
                prof_rows["u_err_m_s"].append(pr["u_se"][k, j])
                prof_rows["u_std_m_s"].append(pr["u_std"][k, j])
                prof_rows["v_m_s"].append(pr["v"][k, j])
                prof_rows["v_err_m_s"].append(pr["v_se"][k, j])
                prof_rows["visits"].append(pr["visits"][k, j])
                prof_rows["count"].append(pr["count"][k, j])
    tables["velocity_profiles"] = prof_rows
    for k, sk in enumerate(pos_s):
        Hw = float(geo.bed_depth(2 * L * sk))
        dlt, sd, alp, sa = structure.layer_depths(
            pooled["y"],
            pooled["u"][k],
            pooled["u_se"][k],
            frame.rigid_u,
            a["delta_threshold"],
            a["min_visits"],
            pooled["visits"][k],
            Hw,
        )
        lam = alp / dlt if np.isfinite(alp) and np.isfinite(dlt) else np.nan
        lam_err = lam * np.hypot(sa / alp, sd / dlt) if np.isfinite(lam) else np.nan
        for key, val in zip(
            depth_rows, (sk, 2 * L * sk, dlt, sd, alp, sa, lam, lam_err, Hw), strict=False
        ):
            depth_rows[key].append(float(val))
    tables["layer_depths"] = depth_rows
    arrays["pooled_profiles"] = pooled

    # Surface velocity (Fig. 8, 9).
    s_edges = np.linspace(0.0, 1.0, 21)
    sv = structure.surface_velocity(s, y, u, v, w, tr.tracer, seg, s_edges, a["surface_layer_m"])
    good = sv["visits"] >= a["min_visits"]
    mid = np.flatnonzero(good)
    u_m = float(np.interp(0.5, sv["s"][mid], sv["us"][mid])) if mid.size >= 2 else np.nan
    tables["surface_velocity"] = {
        "x_over_2L": sv["s"][good],
        "x_over_L": 2 * sv["s"][good],
        "x_m": 2 * L * sv["s"][good],
        "us_m_s": sv["us"][good],
        "us_err_m_s": sv["us_se"][good],
        "us_over_um": sv["us"][good] / u_m,
        "vs_m_s": sv["vs"][good],
        "vs_err_m_s": sv["vs_se"][good],
        "visits": sv["visits"][good],
    }

    # Concentration from occupancy in the bed frame (Fig. 14, 15), as y/H_w profiles.
    conc_rows = {
        k: []
        for k in (
            "x_over_2L",
            "y_over_Hw",
            "occupancy_small",
            "occupancy_large",
            "visits_small",
            "visits_large",
            "concentration",
            "concentration_err",
        )
    }
    if "small" in masks and "large" in masks:
        eta = y / np.maximum(np.asarray(geo.bed_depth(np.clip(x, 0.0, 2 * L))), 1e-9)
        eta_edges = np.linspace(0.0, 1.0, 11)
        ie = fields.bin_index(eta, eta_edges)
        o, vv = {}, {}
        for name in ("small", "large"):
            m = masks[name]
            tot = w[m].sum()
            o[name], vv[name] = [], []
            for sk in pos_s:
                band = (np.abs(s - sk) < a["profile_half_width"]) & m
                f = np.where(band, ie, -1)
                o[name].append(np.bincount(f[f >= 0], w[f >= 0], 10) / tot)
                vv[name].append(
                    np.bincount(
                        f[f >= 0], fields.visits(f, tr.tracer, seg)[f >= 0].astype(float), 10
                    )
                )
        for k, sk in enumerate(pos_s):
            c, e = fields.concentration_from_occupancy(
                o["small"][k], o["large"][k], sp["fines_fraction"], vv["small"][k], vv["large"][k]
            )
            for j in range(10):
                for key, val in zip(
                    conc_rows,
                    (
                        sk,
                        0.5 * (eta_edges[j] + eta_edges[j + 1]),
                        o["small"][k][j],
                        o["large"][k][j],
                        vv["small"][k][j],
                        vv["large"][k][j],
                        c[j],
                        e[j],
                    ),
                    strict=False,
                ):
                    conc_rows[key].append(float(val))
    tables["concentration_profiles"] = conc_rows

    # Axial dispersion (Eq. 12).
    period = 2.0 * math.pi / frame.omega
    longest = max(float(np.ptp(tr.t[tr.tracer == k])) for k in tr.tracer_ids)
    tau = dispersion.lag_window(period, longest, a["dz_tau_min_s"], a["dz_tau_max_s"])
    if tau[1] <= 1.5 * tau[0]:
        warnings.append(
            f"the longest record ({longest:.3g} s) is too short for an MSD lag window of one to "
            f"five revolutions ({period:.3g} s each); D_z uses τ = {tau[0]:.3g}-"
            f"{max(tau[1], 1.5 * tau[0]):.3g} s and may be biased"
        )
        tau = (tau[0], max(tau[1], 1.5 * tau[0]))
    disp = dispersion.dispersion_per_tracer(tr.t, z, tr.tracer, tau[0], tau[1])
    species_of = {
        int(t): (
            "small" if masks.get("small", np.zeros(len(tr), bool))[tr.tracer == t][0] else "large"
        )
        for t in tr.tracer_ids
    }
    tables["dispersion"] = {
        "tracer_id": list(disp),
        "species": [species_of[t] for t in disp],
        "Dz_m2_s": [disp[t]["Dz_m2_s"] for t in disp],
        "Dz_err_m2_s": [disp[t]["Dz_se_m2_s"] for t in disp],
        "intercept_m2": [disp[t]["intercept_m2"] for t in disp],
        "duration_s": [disp[t]["duration_s"] for t in disp],
    }
    arrays["msd"] = disp
    dz_summary = {}
    for name in masks:
        vals = np.asarray([disp[t]["Dz_m2_s"] for t in disp if species_of[t] == name])
        vals = vals[np.isfinite(vals)]
        if vals.size:
            err = (
                float(np.std(vals, ddof=1) / np.sqrt(vals.size))
                if vals.size > 1
                else (float(disp[next(t for t in disp if species_of[t] == name)]["Dz_se_m2_s"]))
            )
            ids = [t for t in disp if species_of[t] == name]
            lag, mean_msd, _ = dispersion.species_msd(disp, ids)
            ratio = dispersion.linearity(lag, mean_msd)
            dz_summary[name] = {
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
        else:
            n_sp = sum(species_of[t] == name for t in disp)
            warnings.append(
                f"D_z of the {name} tracers could not be computed: none of its {n_sp} tracers "
                f"has two locations τ = {tau[0]:.3g}-{tau[1]:.3g} s apart at two or more lags "
                "(records too short, or [analysis] dz_tau_max_s too long)"
            )

    # Turnover from the data: time between entries into the active layer (checked vs Eq. 17).
    ok = np.isfinite(depth_rows["delta_m"])
    turnover = {}
    if ok.sum() >= 2:
        sx = np.asarray(depth_rows["x_m"])[ok]
        sd = np.asarray(depth_rows["delta_m"])[ok]
        # δ vanishes at the chord ends.
        xs = np.r_[0.0, sx, 2 * L]
        ds = np.r_[0.0, sd, 0.0]

        def delta_of_x(xx):
            return np.interp(xx, xs, ds)

        if "small" in masks and "large" in masks:
            turnover["eq17"] = _eq17_from_data(
                frame, x, y, w, masks, delta_of_x, sp["fines_fraction"], a["profile_dy_m"]
            )
        for name, m in masks.items():
            iv, _ = structure.active_layer_entries(
                tr.t[m], x[m], y[m], tr.tracer[m], seg[m], delta_of_x, a["turnover_min_dwell_s"]
            )
            if iv.size:
                turnover[name] = {
                    "value": float(np.mean(iv)),
                    "err": float(np.std(iv, ddof=1) / np.sqrt(iv.size)) if iv.size > 1 else None,
                    "n_intervals": int(iv.size),
                }
    summary = {
        "omega_rad_s": frame.omega,
        "rpm_measured": frame.omega * 60 / (2 * math.pi),
        "rpm_stated": dr["rpm"],
        "sense": "ccw" if frame.sense > 0 else "cw",
        "centre_m": list(frame.centre),
        "repose_angle_deg": math.degrees(frame.repose_angle),
        "fill": frame.fill,
        "h_m": h,
        "half_chord_m": L,
        "delta_m": {
            "x_over_2L": depth_rows["x_over_2L"],
            "value": depth_rows["delta_m"],
            "err": depth_rows["delta_err_m"],
        },
        "alpha_m": {
            "x_over_2L": depth_rows["x_over_2L"],
            "value": depth_rows["alpha_m"],
            "err": depth_rows["alpha_err_m"],
        },
        "Lambda": {
            "x_over_2L": depth_rows["x_over_2L"],
            "value": depth_rows["Lambda"],
            "err": depth_rows["Lambda_err"],
        },
        "u_m_m_s": u_m,
        "Dz_m2_s": dz_summary,
        "Dz_lag_window_s": list(tau),
        "turnover_s": turnover,
        "n_locations": int(len(tr)),
        "n_tracers": int(tr.tracer_ids.size),
        "tracking_time_s": float(w.sum()),
        "warnings": warnings,
    }
    import pandas as pd

    tables = {k: pd.DataFrame(v) for k, v in tables.items()}
    return AnalysisResult(frame, summary, tables, arrays)


def _eq17_from_data(frame, x, y, w, masks, delta_of_x, cf0, band, n_bins=10):
    """(t_br)_S and (t_br)_L of Eq. 15-17 from measured δ(x) and the occupancy-derived
    concentration just below the interface (a ``band`` m thick, passive side) over the first
    half-chord, with the measured geometry and ω (s)."""
    g = frame.geometry
    L, h, area = float(g.half_chord), float(g.h), float(g.bed_area)
    edges = np.linspace(0.0, L, n_bins + 1)
    xc = 0.5 * (edges[1:] + edges[:-1])
    d = delta_of_x(x)
    near = (y > d) & (y < d + band) & (x >= 0) & (x < L)
    ix = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, n_bins - 1)
    occ = {}
    for name in ("small", "large"):
        m = near & masks[name]
        occ[name] = np.bincount(ix[m], w[m], n_bins) / max(w[masks[name]].sum(), 1e-300)
    c, _ = fields.concentration_from_occupancy(occ["small"], occ["large"], cf0)
    ok = np.isfinite(c)
    if ok.sum() < 3:
        return None
    xs = np.linspace(0.0, L, 401)
    dd = delta_of_x(xs)
    slope = np.gradient(dd, xs)
    influx = frame.omega * ((L - xs) - (h + dd) * slope)
    cf = np.interp(xs, xc[ok], c[ok])
    m_s = np.trapezoid(influx * cf, xs)
    m_l = np.trapezoid(influx * (1 - cf), xs)
    return {
        "small_s": area * cf0 / m_s,
        "large_s": area * (1 - cf0) / m_l,
        "interface_concentration_mean": float(np.mean(c[ok])),
    }


def _pept_label(d: dict) -> str | None:
    """pept files number their tracers in a ``label`` column, when they have several."""
    if d["format"] != "pept":
        return None
    from .trajectories import _first_line

    heads = [_first_line(Path(f)).lstrip("#").split() for f in d["files"] if Path(f).is_file()]
    return "label" if heads and all("label" in h for h in heads) else None


def run_config(path):
    """Load an analysis config, read its trajectories and analyse them."""
    cfg = load_analysis_config(path)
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
    return analyse(tr, cfg), cfg


PROFILE_FILES = {
    "velocity_profiles": "velocity_profiles.csv",
    "surface_velocity": "surface_velocity.csv",
    "layer_depths": "layer_depths.csv",
    "concentration_profiles": "concentration_profiles.csv",
}
OTHER_FILES = {
    "occupancy_lab": "occupancy_lab.csv",
    "velocity_field": "velocity_field.csv",
    "dispersion": "dispersion.csv",
}


def _nan_to_none(obj):
    """JSON has no NaN: quantities that could not be measured are written as null."""
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


FIGURE_STEMS = (
    "velocity_field",
    "occupancy",
    "velocity_profiles",
    "surface_velocity",
    "axial_occupancy",
    "msd",
)
#: Every file ``analyse`` writes (figures in the default png format).
OUTPUT_FILES = (
    *PROFILE_FILES.values(),
    *OTHER_FILES.values(),
    "msd.csv",
    "axial_occupancy.csv",
    "summary.json",
    *(f"{s}.png" for s in FIGURE_STEMS),
)


def write_outputs(result: AnalysisResult, cfg: dict, tmp: Path, figures=None) -> list:
    """Write tables (CSV), summary.json and figures into folder ``tmp``; return file names."""
    import pandas as pd

    from .. import plots
    from .._io import provenance, write_json

    written = []
    for key, name in {**PROFILE_FILES, **OTHER_FILES}.items():
        pd.DataFrame(result.tables[key]).to_csv(tmp / name, index=False)
        written.append(name)
    msd_rows = {"tracer_id": [], "lag_s": [], "msd_m2": [], "pairs": []}
    for tid, d in result.arrays["msd"].items():
        msd_rows["tracer_id"] += [tid] * len(d["lags_s"])
        msd_rows["lag_s"] += list(d["lags_s"])
        msd_rows["msd_m2"] += list(d["msd_m2"])
        msd_rows["pairs"] += list(d["pairs"])
    pd.DataFrame(msd_rows).to_csv(tmp / "msd.csv", index=False)
    e = result.arrays["axial_edges_m"]
    ax_rows = {"z_m": 0.5 * (e[1:] + e[:-1])}
    for k, v in result.arrays["axial_occupancy"].items():
        ax_rows[f"occupancy_{k}"] = v
    pd.DataFrame(ax_rows).to_csv(tmp / "axial_occupancy.csv", index=False)
    written += ["msd.csv", "axial_occupancy.csv"]
    summary = _nan_to_none(dict(result.summary))
    summary["config"] = {k: v for k, v in cfg.items() if k != "source"}
    files = {f"data[{i}]": f for i, f in enumerate(cfg["data"].get("files", []))}
    summary["provenance"] = provenance(cfg.get("source"), files)
    write_json(tmp / "summary.json", summary)
    written.append("summary.json")
    R = result.frame.radius
    figs = {
        "velocity_field": plots.plot_velocity_field(result.tables["velocity_field"], R).figure,
        "occupancy": plots.plot_occupancy_maps(
            result.arrays["lab_edges_m"], result.arrays["occupancy"], R
        ),
        "velocity_profiles": plots.plot_velocity_profiles(
            result.tables["velocity_profiles"], cfg["analysis"]["profile_positions"]
        ),
        "surface_velocity": plots.plot_surface_velocity(result.tables["surface_velocity"]).figure,
        "axial_occupancy": plots.plot_axial_occupancy(e, result.arrays["axial_occupancy"]).figure,
        "msd": plots.plot_msd(
            result.arrays["msd"],
            dict(
                zip(
                    result.tables["dispersion"]["tracer_id"],
                    result.tables["dispersion"]["species"],
                    strict=False,
                )
            ),
        ).figure,
    }
    assert tuple(figs) == FIGURE_STEMS
    run = Path(cfg["source"]).stem if cfg.get("source") else "analysis"
    title = f"{run}: {result.summary['rpm_measured']:.2f} rpm measured"
    for stem, fig in figs.items():
        fig.suptitle(title, fontsize=10)
        written += plots.save_figure(fig, tmp, stem, figures)
    return written
