"""Measured profiles for calibration, read from the `drumjax analyse` tables (SI units).

The schema is the one in docs/data_formats.md; hand-digitised CSVs must use the same column
names, with the units in the names (``x_m``, ``u_m_s``, ...). Missing or non-positive errors
get documented defaults: 5 % of |value| for velocities and depths (the paper's PEPT velocity
error), and counting statistics C(1 - C) sqrt(1/n_s + 1/n_L) for occupancy-derived
concentrations (n_s, n_L: visits of each species). A layer-depth table's ``delta_sys_m`` is
added to ``delta_err_m`` in quadrature.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import equinox as eqx
import numpy as np

from ..errors import InputError, read_text, rows, show
from ..flow import DELTA_THRESHOLD

__all__ = [
    "DepartureDepth",
    "InterfaceDepth",
    "Observations",
    "observations_from_tables",
    "read_profiles",
    "PROFILE_TABLES",
    "ObservationError",
]

KINDS = ("velocity", "surface", "delta", "concentration")
UNITS = {"velocity": "m/s", "surface": "m/s", "delta": "m", "concentration": "1"}

PROFILE_TABLES = {
    "velocity": "velocity_profiles.csv",
    "surface": "surface_velocity.csv",
    "delta": "layer_depths.csv",
    "concentration": "concentration_profiles.csv",
}
# Columns each table must have (errors and counts are optional).
REQUIRED = {
    "velocity": ("x_m", "y_m", "u_m_s"),
    "surface": ("x_m", "us_m_s"),
    "delta": ("x_m", "delta_m"),
    "concentration": ("x_over_2L", "y_over_Hw", "concentration"),
}
_UNIT_SUFFIX = re.compile(r"_(mm|cm|um|km|in|ft|mm_s|cm_s|m_min|mm_ms|ms|s|deg|pct|percent)$")


class ObservationError(InputError):
    """A profile table is missing, empty, or has the wrong columns or units."""


class InterfaceDepth(eqx.Module):
    """The model's δ observed as its interface y = δ(x) of Eq. 5 (m)."""

    def __call__(self, flow, x):
        return flow.delta(x)

    @property
    def label(self):
        return "interface"


class DepartureDepth(eqx.Module):
    """The model's δ observed by the analysis' rule (m): the deepest departure of u(y) from the
    rigid rotation by more than ``threshold`` of its speed (:meth:`FlowModel.departure_depth`)."""

    threshold: float = eqx.field(static=True, default=DELTA_THRESHOLD)

    def __call__(self, flow, x):
        return flow.departure_depth(x, self.threshold)

    @property
    def label(self):
        return f"departure > {self.threshold:g} of the rigid speed"


class Observations(eqx.Module):
    """Measured profiles in the bed frame (SI): each entry is a tuple of equal-length arrays.

    The arrays are pytree leaves, so a compiled fit objective takes them as traced arguments: a
    second data set of the same sizes reuses its compilation. ``concentration_cells`` holds the
    distinct s and η of the concentration rows and each row's index into them."""

    velocity: tuple = ()  # (x_m, y_m, u_m_s, sigma_m_s)
    surface: tuple = ()  # (x_m, us_m_s, sigma_m_s)
    delta: tuple = ()  # (x_m, delta_m, sigma_m)
    concentration: tuple = ()  # (x_over_2L, y_over_Hw, C, sigma)
    concentration_cells: tuple = ()  # (s unique, η unique, row index into s, into η)
    velocity_bins: tuple = ()  # (x_lo_m, x_hi_m, y_lo_m, y_hi_m, small time fraction)
    surface_bins: tuple = ()  # (x_lo_m, x_hi_m, y_lo_m, y_hi_m, small time fraction)
    concentration_bins: tuple = ()  # (x_lo/2L, x_hi/2L, y_lo/H_w, y_hi/H_w)

    def __init__(
        self,
        velocity=(),
        surface=(),
        delta=(),
        concentration=(),
        velocity_bins=(),
        surface_bins=(),
        concentration_bins=(),
    ):
        def arrays(part):
            return tuple(np.asarray(a, float) for a in part)

        self.velocity = arrays(velocity)
        self.surface = arrays(surface)
        self.delta = arrays(delta)
        self.concentration = arrays(concentration)
        self.velocity_bins = arrays(velocity_bins)
        self.surface_bins = arrays(surface_bins)
        self.concentration_bins = arrays(concentration_bins)
        for kind in ("velocity", "surface", "concentration"):
            b = getattr(self, f"{kind}_bins")
            n = len(getattr(self, kind)[0]) if getattr(self, kind) else 0
            if b and any(len(a) != n for a in b):
                raise ObservationError(f"{kind}: {len(b[0])} bins for {n} rows")
        if self.concentration:
            sv, eta = self.concentration[:2]
            su, eu = np.unique(sv), np.unique(eta)
            self.concentration_cells = (
                su,
                eu,
                np.searchsorted(su, sv).astype(np.int32),
                np.searchsorted(eu, eta).astype(np.int32),
            )
        else:
            self.concentration_cells = ()

    def parts(self):
        """(kind, tuple) for every kind present, in the residual order."""
        return [(k, getattr(self, k)) for k in KINDS if getattr(self, k)]

    def count(self):
        return sum(len(p[0]) for _, p in self.parts())

    def sigmas(self):
        """The measurement errors of every row, in the residual order (numpy)."""
        parts = [np.asarray(p[-1]) for _, p in self.parts()]
        return np.concatenate(parts) if parts else np.zeros(0)


def _default_sigma(value, err, rel=0.05, floor=1e-4):
    """Given errors where finite and positive; else rel·|value|, never below ``floor``."""
    value = np.asarray(value, float)
    err = np.asarray(err, float) if err is not None else np.full(value.shape, np.nan)
    out = np.where(np.isfinite(err) & (err > 0), err, rel * np.abs(value))
    return np.maximum(out, floor)


def _col(table, name, default=None):
    if name in table:
        return np.asarray(table[name], float)
    if default is None:
        return None
    return np.full(len(table[next(iter(table))]), default, dtype=float)


#: Bin edges of each table, when it gives them (docs/data_formats.md).
BIN_COLUMNS = {
    "velocity": ("x_lo_m", "x_hi_m", "y_lo_m", "y_hi_m"),
    "surface": ("x_lo_m", "x_hi_m", "y_lo_m", "y_hi_m"),
    "concentration": ("x_lo_over_2L", "x_hi_over_2L", "y_lo_over_Hw", "y_hi_over_Hw"),
}
#: A pooled row's share of small-tracer time where the table does not give it.
SMALL_FRACTION_DEFAULT = 0.5


def _bins(table, kind, rows, small=None):
    """The rows' bin edges (and, for velocities, the small tracers' time fraction), or ()
    for a table without all of the kind's edge columns."""
    cols = BIN_COLUMNS[kind]
    if not all(c in table for c in cols):
        return ()
    edges = []
    for c in cols:
        try:
            edges.append(np.asarray(table[c], float)[rows])
        except (TypeError, ValueError):
            raise ObservationError(
                f"{PROFILE_TABLES[kind]}: column {c!r} holds values that are not numbers"
            ) from None
    lo, hi = edges[::2], edges[1::2]
    bad = ~np.all([np.isfinite(a) for a in edges], axis=0)
    bad |= np.any([h <= a for a, h in zip(lo, hi, strict=True)], axis=0)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        line = int(np.flatnonzero(rows)[k]) + 2
        raise ObservationError(
            f"{PROFILE_TABLES[kind]}: line {line}: bin edges {', '.join(cols)} = "
            f"{', '.join(f'{a[k]:g}' for a in edges)}: need finite edges with lo < hi"
        )
    if small is None:
        return tuple(edges)
    f = np.asarray(small, float)
    return (*edges, np.where(np.isfinite(f), np.clip(f, 0.0, 1.0), SMALL_FRACTION_DEFAULT))


def _small_fraction(table, rows, species):
    if species == "small":
        return np.ones(int(np.sum(rows)))
    if species == "large":
        return np.zeros(int(np.sum(rows)))
    return _col(table, "small_fraction", np.nan)[rows]


def observations_from_tables(
    velocity=None, surface=None, depths=None, concentration=None, species="all", delta_sys=True
) -> Observations:
    """Observations from the `drumjax analyse` tables (dicts or DataFrames of columns, see
    docs/data_formats.md); missing errors get the documented defaults. Rows with a missing
    value are dropped. ``delta_sys``: add the table's threshold systematic to δ's error (for
    a model δ that is not read by the analysis' own threshold rule). Bin edges are read
    where a table gives them."""
    out = {}
    if velocity is not None:
        sp = np.asarray(velocity["species"]) if "species" in velocity else None
        u = np.asarray(velocity["u_m_s"], float)
        m = np.isfinite(u) if sp is None else (sp == species) & np.isfinite(u)
        err = _col(velocity, "u_err_m_s", np.nan)
        out["velocity"] = (
            np.asarray(velocity["x_m"], float)[m],
            np.asarray(velocity["y_m"], float)[m],
            u[m],
            _default_sigma(u[m], err[m]),
        )
        out["velocity_bins"] = _bins(velocity, "velocity", m, _small_fraction(velocity, m, species))
    if surface is not None:
        us = np.asarray(surface["us_m_s"], float)
        ok = np.isfinite(us)
        err = _col(surface, "us_err_m_s", np.nan)
        out["surface"] = (
            np.asarray(surface["x_m"], float)[ok],
            us[ok],
            _default_sigma(us[ok], err[ok]),
        )
        out["surface_bins"] = _bins(surface, "surface", ok, _small_fraction(surface, ok, "all"))
    if depths is not None:
        d = np.asarray(depths["delta_m"], float)
        ok = np.isfinite(d)
        err = _col(depths, "delta_err_m", np.nan)
        # Against a model δ of another definition the threshold's systematic is as real as
        # the statistical error; read by the same rule it is no error at all.
        sys = np.nan_to_num(_col(depths, "delta_sys_m", 0.0)) if delta_sys else 0.0
        err = np.hypot(err, sys)
        out["delta"] = (
            np.asarray(depths["x_m"], float)[ok],
            d[ok],
            _default_sigma(d[ok], err[ok]),
        )
    if concentration is not None:
        c = np.asarray(concentration["concentration"], float)
        ok = np.isfinite(c)
        err = _col(concentration, "concentration_err", np.nan)
        # Two tracer populations: C = C_f0 O_s / (C_f0 O_s + (1 - C_f0) O_L) has the
        # relative errors of O_s and O_L, each counted in its own visits.
        n_s = np.maximum(_col(concentration, "visits_small", 0.0), 0.5)
        n_l = np.maximum(_col(concentration, "visits_large", 0.0), 0.5)
        counting = np.clip(c * (1 - c), 0.0, None) * np.sqrt(1.0 / n_s + 1.0 / n_l)
        err = np.where(np.isfinite(err) & (err > 0), err, counting)
        out["concentration"] = (
            np.asarray(concentration["x_over_2L"], float)[ok],
            np.asarray(concentration["y_over_Hw"], float)[ok],
            c[ok],
            # A floor of 0.01: the counting error of an empty or all-one-species cell is 0.
            np.maximum(err[ok], 0.01),
        )
        out["concentration_bins"] = _bins(concentration, "concentration", ok)
    return Observations(**out)


def _check_columns(path: Path, df, kind):
    for col in REQUIRED[kind]:
        if col in df.columns:
            continue
        stem = col.split("_")[0]
        other = [c for c in df.columns if c.startswith(stem + "_") and _UNIT_SUFFIX.search(c)]
        if other:
            raise ObservationError(
                f"{path}: column {other[0]!r} is not in SI units: drumjax expects {col!r} "
                "(metres, seconds); convert the column and rename it"
            )
        raise ObservationError(
            f"{path}: missing column {col!r} (columns found: {', '.join(map(str, df.columns))})"
        )
    import pandas as pd

    for col in REQUIRED[kind]:
        if col == "species":
            continue
        raw = df[col]
        vals = np.asarray(pd.to_numeric(raw, errors="coerce"), float)
        text = raw.notna() & np.isnan(vals)
        if text.any():
            k = int(np.flatnonzero(text)[0])
            raise ObservationError(
                f"{path}: line {k + 2}, column {col!r}: value {show(raw.iloc[k])} is not a "
                f"number ({rows(int(text.sum()))} like this)"
            )
        if not np.isfinite(vals).any():
            raise ObservationError(f"{path}: column {col!r} has no finite values")
        df[col] = vals


def read_profiles(profiles_dir, use, species="all", delta_sys=True):
    """Read the tables named in ``use`` from ``profiles_dir``; returns (Observations, tables,
    sha256 hashes by file name). Raises :class:`ObservationError` naming the file."""
    import pandas as pd

    d = Path(profiles_dir)
    tables, hashes = {}, {}
    for kind in use:
        if kind not in PROFILE_TABLES:
            raise ObservationError(
                f"unknown observation kind {kind!r}: must be one of {', '.join(PROFILE_TABLES)}"
            )
        p = d / PROFILE_TABLES[kind]
        if not d.is_dir():
            raise ObservationError(f"{p}: no {PROFILE_TABLES[kind]} in {d}: no such folder")
        if not p.exists():
            raise ObservationError(f"{p}: no {PROFILE_TABLES[kind]} in {d}")
        if p.is_dir():
            raise ObservationError(f"{p}: is a folder, expected a CSV table")
        try:
            df = pd.read_csv(p)
        except pd.errors.EmptyDataError:
            raise ObservationError(f"{p}: empty profile file") from None
        except UnicodeDecodeError:
            read_text(p, "CSV table")  # names the line of the bad byte
            raise
        except pd.errors.ParserError as exc:
            raise ObservationError(f"{p}: not a readable CSV: {exc}") from None
        except OSError as exc:
            raise ObservationError(f"{p}: cannot read: {exc.strerror}") from None
        if len(df) == 0:
            raise ObservationError(f"{p}: empty profile file (a header and no rows)")
        _check_columns(p, df, kind)
        tables[kind] = df
        hashes[p.name] = hashlib.sha256(p.read_bytes()).hexdigest()
    try:
        obs = observations_from_tables(
            tables.get("velocity"),
            tables.get("surface"),
            tables.get("delta"),
            tables.get("concentration"),
            species=species,
            delta_sys=delta_sys,
        )
    except ObservationError as exc:
        raise ObservationError(f"{d}/{exc}") from None
    for kind in KINDS:
        part = getattr(obs, kind)
        if kind in use and (not part or len(part[0]) == 0):
            what = f" for species {species!r}" if kind == "velocity" else ""
            raise ObservationError(f"{d / PROFILE_TABLES[kind]}: no usable rows{what}")
    return obs, tables, hashes


def table_threshold(path, depths):
    """The departure threshold a layer-depth table records in its ``delta_threshold`` column
    (one value), or None for a table without it."""
    if depths is None or "delta_threshold" not in depths:
        return None
    vals = np.unique(np.asarray(depths["delta_threshold"], float))
    vals = vals[np.isfinite(vals)]
    if vals.size != 1 or not 0.0 < vals[0] < 1.0:
        raise ObservationError(
            f"{path}: column 'delta_threshold' holds {vals.tolist()}: need one value in (0, 1)"
        )
    return float(vals[0])
