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
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import read_text, rows, show
from ..flow import DELTA_THRESHOLD
from .kinds import KINDS, ObservationError, ObservationKind

__all__ = [
    "KINDS",
    "DepartureDepth",
    "DELTA_RULES",
    "InterfaceDepth",
    "Observations",
    "observations_from_tables",
    "read_profiles",
    "ObservationError",
]

_UNIT_SUFFIX = re.compile(r"_(mm|cm|um|km|in|ft|mm_s|cm_s|m_min|mm_ms|ms|s|deg|pct|percent)$")


class InterfaceDepth(eqx.Module):
    """The model's δ observed as its interface y = δ(x) of Eq. 5 (m)."""

    def __call__(self, flow, x, layer=None):
        """δ(x) (m); ``layer``: the flow's layer at x, if already read."""
        return flow.delta(x) if layer is None else layer[0]

    @property
    def label(self):
        return "interface"


class DepartureDepth(eqx.Module):
    """The model's δ observed by the analysis' rule (m): the deepest departure of u(y) from the
    rigid rotation by more than ``threshold`` of its speed (:meth:`FlowModel.departure_depth`)."""

    threshold: float = eqx.field(static=True, default=DELTA_THRESHOLD)

    def __call__(self, flow, x, layer=None):
        """δ read by the rule at x (m); ``layer``: the flow's layer at x, if already read."""
        return flow.departure_depth(x, self.threshold, layer=layer)

    @property
    def label(self):
        return f"departure > {self.threshold:g} of the rigid speed"


#: How the model's δ is observed, by config name ([fit] delta_definition).
DELTA_RULES = {"departure": DepartureDepth, "interface": InterfaceDepth}


class Observations(eqx.Module):
    """Measured profiles of one condition in the bed frame (SI): one :class:`ObservationKind`
    per kind present, in registry order (the residuals' order).

    The kinds' arrays are pytree leaves, so a compiled fit objective takes them as traced
    arguments: a second data set of the same sizes reuses its compilation. ``location_noise``
    (m, one sd, a leaf; None where not known) is the record's location noise, through which
    the sampling observes the model's bin averages (:meth:`BinAverages.blurred_average`)."""

    rows: tuple
    location_noise: jax.Array | None = None

    def __init__(self, *rows, location_noise=None):
        self.location_noise = (
            None if location_noise is None else jnp.asarray(location_noise, dtype=float)
        )
        given = [r for r in rows if r is not None]
        for r in given:
            if not isinstance(r, ObservationKind):
                raise TypeError(f"Observations takes ObservationKind rows, not {type(r)!r}")
            if r.name not in KINDS:
                raise ObservationError(f"observation kind {r.name!r} is not registered")
        names = [r.name for r in given]
        if len(set(names)) != len(names):
            raise ObservationError(f"one entry per observation kind, got {names}")
        self.rows = tuple(sorted(given, key=lambda r: KINDS.index(r.name)))

    def get(self, name):
        """The rows of kind ``name``, or None."""
        return next((r for r in self.rows if r.name == name), None)

    def __contains__(self, name):
        return self.get(name) is not None

    def names(self):
        """The kinds present, in the residual order."""
        return [r.name for r in self.rows]

    def count(self):
        return sum(r.n for r in self.rows)

    def sigmas(self):
        """The measurement errors of every row, in the residual order (numpy)."""
        parts = [np.asarray(r.sigma) for r in self.rows]
        return np.concatenate(parts) if parts else np.zeros(0)

    def needs_solve(self):
        """Whether any kind present is observed through the steady solve."""
        return any(r.needs_solve for r in self.rows)

    def row_columns(self, geometry):
        """One entry per row, in the residual order, as numpy columns: ``kind``, ``unit``, the
        positions x_m, y_m, x_over_2L, y_over_Hw in ``geometry`` (NaN where one does not
        apply), ``value`` and ``sigma``."""
        pos = [r.positions(geometry) for r in self.rows]
        out = {
            "kind": np.asarray([r.name for r in self.rows for _ in range(r.n)], dtype=str),
            "unit": np.asarray([r.unit for r in self.rows for _ in range(r.n)], dtype=str),
        }
        for k in ("x_m", "y_m", "x_over_2L", "y_over_Hw"):
            out[k] = np.concatenate([p[k] for p in pos]) if pos else np.zeros(0)
        for k in ("value", "sigma"):
            parts = [np.asarray(getattr(r, k)) for r in self.rows]
            out[k] = np.concatenate(parts) if parts else np.zeros(0)
        return out


def observations_from_tables(tables=None, /, species="all", delta_sys=True, **by_kind):
    """Observations from the `drumjax analyse` tables (dicts or DataFrames of columns, see
    docs/data_formats.md), given by kind name (``velocity=``, ``surface=``, ``delta=``,
    ``concentration=``, or a dict of them); missing errors get each kind's default. Rows with
    a missing value are dropped. ``delta_sys``: add the table's threshold systematic to δ's
    error (for a model δ that is not read by the analysis' own threshold rule). Bin edges are
    read where a table gives them."""
    given = {**(tables or {}), **by_kind}
    rows = []
    for name, table in given.items():
        if table is None:
            continue
        if name not in KINDS:
            raise ObservationError(
                f"unknown observation kind {name!r}: must be one of {', '.join(KINDS)}"
            )
        rows.append(KINDS[name].from_table(table, species=species, delta_sys=delta_sys))
    return Observations(*rows)


def _check_columns(path: Path, df, kind):
    required = KINDS[kind].table.required
    for col in required:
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

    for col in required:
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
    readable = KINDS.with_tables()
    for kind in use:
        if kind not in readable:
            raise ObservationError(
                f"unknown observation kind {kind!r}: must be one of {', '.join(readable)}"
            )
        name = readable[kind].table.file
        p = d / name
        if not d.is_dir():
            raise ObservationError(f"{p}: no {name} in {d}: no such folder")
        if not p.exists():
            raise ObservationError(f"{p}: no {name} in {d}")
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
        obs = observations_from_tables(tables, species=species, delta_sys=delta_sys)
    except ObservationError as exc:
        raise ObservationError(f"{d}/{exc}") from None
    for kind in KINDS:
        part = obs.get(kind)
        if kind in use and (part is None or part.n == 0):
            what = f" for species {species!r}" if kind == "velocity" else ""
            raise ObservationError(f"{d / readable[kind].table.file}: no usable rows{what}")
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
