"""Reading and validating PEPT-style trajectories, and differentiating them.

Inside drumjax a trajectory set is a :class:`Trajectories` of flat NumPy arrays in SI units
(s, m), sorted by tracer and then by time. Units are converted here, at the I/O boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, show
from ..errors import rows as n_rows

__all__ = [
    "TrajectoryError",
    "Trajectories",
    "read_trajectories",
    "segments",
    "time_weights",
    "local_polynomial_velocity",
]

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
TIME_UNITS = {"s": 1.0, "ms": 1e-3}
DEFAULT_COLUMNS = {"t": "t", "x": "x", "y": "y", "z": "z"}
OPTIONAL_COLUMNS = ("id", "diameter", "error")


class TrajectoryError(InputError):
    """A trajectory file is unreadable or invalid; the message names the file, row and column."""


@dataclass(frozen=True)
class Trajectories:
    """Tracer locations: t (s), pos (n, 3) lab frame (m), tracer id, diameter (m, NaN if
    unknown) and location error (m, NaN if unknown); sorted by (tracer, t)."""

    t: np.ndarray
    pos: np.ndarray
    tracer: np.ndarray
    diameter: np.ndarray
    error: np.ndarray
    sources: tuple = field(default=())

    def __len__(self):
        return self.t.shape[0]

    @property
    def tracer_ids(self):
        return np.unique(self.tracer)

    def select(self, mask) -> Trajectories:
        m = np.asarray(mask, bool)
        return Trajectories(
            self.t[m], self.pos[m], self.tracer[m], self.diameter[m], self.error[m], self.sources
        )

    def after(self, t_start: float) -> Trajectories:
        return self.select(self.t >= t_start)


def _first_line(path: Path) -> str:
    with open(path, "rb") as fh:
        for raw in fh:
            line = raw.decode("utf-8", errors="replace").strip()
            if line:
                return line
    return ""


def _read_table(path: Path):
    """A trajectory table as a DataFrame: CSV (comma), whitespace-separated text with a header
    row, pept's text layout (whitespace, header in a ``# t x y z ...`` comment), Parquet or
    HDF5 (the last two need the ``parquet`` and ``hdf5`` extras)."""
    import pandas as pd

    suffix = path.suffix.lower()
    if path.is_dir():
        raise TrajectoryError(f"{path}: is a folder, expected a trajectory file")
    try:
        if suffix in (".parquet", ".pq"):
            try:
                return pd.read_parquet(path)
            except ImportError:
                raise TrajectoryError(
                    f"{path}: reading Parquet needs pyarrow: pip install 'drumjax[parquet]'"
                ) from None
        if suffix in (".h5", ".hdf5", ".hdf"):
            try:
                return pd.read_hdf(path)
            except ImportError:
                raise TrajectoryError(
                    f"{path}: reading HDF5 needs PyTables: pip install 'drumjax[hdf5]'"
                ) from None
        first = _first_line(path)
        if first.startswith("#"):
            # pept's PointData.to_csv: "# t x y z error label", then whitespace-separated rows.
            names = first.lstrip("#").replace(",", " ").split()
            sep = "," if "," in first else r"\s+"
            return pd.read_csv(path, sep=sep, comment="#", header=None, names=names)
        if "," in first:
            return pd.read_csv(path, comment="#", skipinitialspace=True)
        return pd.read_csv(path, sep=r"\s+", comment="#")
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        from ..errors import read_text

        try:
            read_text(path, "trajectory file")
        except InputError as exc:
            raise TrajectoryError(str(exc)) from None
        raise
    except (ValueError, OSError) as exc:
        if isinstance(exc, TrajectoryError):
            raise
        raise TrajectoryError(f"{path}: cannot read as a table: {exc}") from None


def _validate_frame(df, path, columns, t_scale, l_scale, default_id):
    import pandas as pd

    for key in ("t", "x", "y", "z"):
        name = columns[key]
        if name not in df.columns:
            raise TrajectoryError(
                f"{path}: missing column {name!r} (for {key}); columns are {list(df.columns)}"
            )
    out = {}
    wanted = {k: columns[k] for k in ("t", "x", "y", "z")}
    for k in OPTIONAL_COLUMNS:
        if columns.get(k):
            if columns[k] not in df.columns:
                raise TrajectoryError(
                    f"{path}: missing column {columns[k]!r} (for {k}); "
                    f"columns are {list(df.columns)}"
                )
            wanted[k] = columns[k]
    for key, name in wanted.items():
        col = df[name]
        vals = np.asarray(pd.to_numeric(col, errors="coerce"), dtype=float)
        bad = ~np.isfinite(vals)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise TrajectoryError(
                f"{path}: row {row + 2} (line {row + 2} counting the header), column {name!r}: "
                f"value {show(col.iloc[row])} is not a finite number "
                f"({n_rows(int(bad.sum()))} like this)"
            )
        out[key] = vals
    n = len(df)
    ids = out["id"].astype(np.int64) if "id" in out else np.full(n, default_id, np.int64)
    t = out["t"] * t_scale
    pos = np.stack([out["x"], out["y"], out["z"]], axis=1) * l_scale
    diam = out["diameter"] * l_scale if "diameter" in out else np.full(n, np.nan)
    err = out["error"] * l_scale if "error" in out else np.full(n, np.nan)
    # Time must increase strictly within each tracer, in file order.
    for tid in np.unique(ids):
        rows = np.flatnonzero(ids == tid)
        dt = np.diff(t[rows])
        if np.any(dt < 0):
            k = int(np.flatnonzero(dt < 0)[0])
            raise TrajectoryError(
                f"{path}: row {rows[k + 1] + 2}, column {columns['t']!r}: time "
                f"{df[columns['t']].iloc[rows[k + 1]]} is earlier than the previous row of "
                f"tracer {tid}; sort the file by time"
            )
        if np.any(dt == 0):
            k = int(np.flatnonzero(dt == 0)[0])
            raise TrajectoryError(
                f"{path}: row {rows[k + 1] + 2}, column {columns['t']!r}: duplicate time "
                f"{df[columns['t']].iloc[rows[k + 1]]} for tracer {tid}"
            )
    return t, pos, ids, diam, err


def read_trajectories(
    paths,
    columns: dict | None = None,
    time_unit: str = "s",
    length_unit: str = "m",
) -> Trajectories:
    """Read one or more CSV/Parquet trajectory files into SI :class:`Trajectories`.

    ``columns`` maps t, x, y, z (required) and id, diameter, error (optional) to column names.
    A file without an id column is one tracer, numbered by its position in ``paths``.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    cols = dict(DEFAULT_COLUMNS)
    cols.update(columns or {})
    if time_unit not in TIME_UNITS:
        raise TrajectoryError(f"time_unit = {time_unit!r}: must be one of {list(TIME_UNITS)}")
    if length_unit not in LENGTH_UNITS:
        raise TrajectoryError(f"length_unit = {length_unit!r}: must be one of {list(LENGTH_UNITS)}")
    parts = []
    for k, p in enumerate(paths):
        path = Path(p)
        df = _read_table(path)
        if len(df) == 0:
            raise TrajectoryError(f"{path}: no rows")
        parts.append(
            _validate_frame(df, path, cols, TIME_UNITS[time_unit], LENGTH_UNITS[length_unit], k)
        )
    t, pos, ids, diam, err = (np.concatenate([p[i] for p in parts]) for i in range(5))
    if len(parts) > 1:
        # The same id in two files would merge two tracers into one path.
        seen = {}
        for k, p in enumerate(parts):
            for tid in np.unique(p[2]):
                if tid in seen:
                    raise TrajectoryError(
                        f"{paths[k]}: tracer id {tid} also appears in {paths[seen[tid]]}"
                    )
                seen[tid] = k
    order = np.lexsort((t, ids))
    return Trajectories(
        t[order], pos[order], ids[order], diam[order], err[order], tuple(map(str, paths))
    )


def segments(tr: Trajectories, max_gap: float) -> np.ndarray:
    """Segment label per location: a new segment starts at each new tracer and after each
    time step longer than ``max_gap`` (s)."""
    new = np.ones(len(tr), bool)
    new[1:] = (tr.tracer[1:] != tr.tracer[:-1]) | (np.diff(tr.t) > max_gap)
    return np.cumsum(new) - 1


def time_weights(tr: Trajectories, max_gap: float) -> np.ndarray:
    """Time (s) represented by each location: half of each neighbouring step, not counting steps
    across gaps longer than ``max_gap`` or between tracers."""
    dt = np.diff(tr.t)
    ok = (tr.tracer[1:] == tr.tracer[:-1]) & (dt <= max_gap) & (dt > 0)
    half = np.where(ok, 0.5 * dt, 0.0)
    w = np.zeros(len(tr))
    w[:-1] += half
    w[1:] += half
    return w


def local_polynomial_velocity(
    tr: Trajectories, window: int = 7, max_gap: float = 0.05, degree: int = 2
) -> np.ndarray:
    """Velocity (n, 3) in m/s: the slope at each location of a least-squares polynomial of
    ``degree`` (1 or 2) in time over ``window`` (odd) consecutive locations centred on it,
    within one gap-free segment; NaN within window//2 of a segment end."""
    if window < 3 or window % 2 == 0:
        raise InputError(f"window = {window}: must be an odd integer >= 3")
    if degree not in (1, 2):
        raise InputError(f"degree = {degree}: must be 1 or 2")
    if window < degree + 2:
        raise InputError(f"window = {window} is too short for degree {degree}")
    n = len(tr)
    k = window // 2
    seg = segments(tr, max_gap)
    vel = np.full((n, 3), np.nan)
    if n < window:
        return vel
    # Windows entirely inside one segment, centred on location i = start + k.
    starts = np.arange(n - window + 1)
    same = seg[starts] == seg[starts + window - 1]
    chunk = 1 << 18
    offs = np.arange(window)
    for a in range(0, starts.size, chunk):
        s = starts[a : a + chunk][same[a : a + chunk]]
        if s.size == 0:
            continue
        idx = s[:, None] + offs[None, :]
        c = s + k
        tau = tr.t[idx] - tr.t[c][:, None]
        # Centring and scaling tau keeps the normal equations well conditioned.
        sc = np.max(np.abs(tau), axis=1, keepdims=True)
        tau = tau / sc
        X = tr.pos[idx] - tr.pos[c][:, None, :]
        if degree == 1:
            s0, s1, s2 = window, tau.sum(1), (tau**2).sum(1)
            b0 = X.sum(1)
            b1 = (tau[:, :, None] * X).sum(1)
            det = s0 * s2 - s1 * s1
            slope = (s0 * b1 - s1[:, None] * b0) / det[:, None]
        else:
            m = [np.full(s.size, float(window))] + [(tau**p).sum(1) for p in range(1, 5)]
            b = [(tau[:, :, None] ** p * X).sum(1) for p in range(3)]
            A = np.stack(
                [
                    np.stack([m[0], m[1], m[2]], -1),
                    np.stack([m[1], m[2], m[3]], -1),
                    np.stack([m[2], m[3], m[4]], -1),
                ],
                -2,
            )
            B = np.stack(b, axis=1)  # (s, 3 coeffs, 3 dims)
            coef = np.linalg.solve(A, B)
            slope = coef[:, 1, :]
        vel[c] = slope / sc
    return vel
