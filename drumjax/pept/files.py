"""Readers and writers at the I/O boundary: trajectory tables (drumjax CSV, whitespace text,
pept's PointData text, Parquet, HDF5), LoR files (Birmingham ADAC, generic 3-D) and pept's
point layout. Units are converted to SI here."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError, read_text, show
from ..errors import rows as n_rows
from .trajectories import Trajectories, TrajectoryError

__all__ = [
    "LENGTH_UNITS",
    "TIME_UNITS",
    "LoRError",
    "read_trajectories",
    "read_adac",
    "read_lors",
    "write_pept_points",
]

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}
TIME_UNITS = {"s": 1.0, "ms": 1e-3}
DEFAULT_COLUMNS = {"t": "t", "x": "x", "y": "y", "z": "z"}
OPTIONAL_COLUMNS = ("id", "diameter", "error")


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
    if "diameter" in out and np.any(diam <= 0):
        row = int(np.flatnonzero(diam <= 0)[0])
        raise TrajectoryError(
            f"{path}: row {row + 2}, column {columns['diameter']!r}: diameter "
            f"{show(df[columns['diameter']].iloc[row])} is not positive "
            f"({n_rows(int(np.sum(diam <= 0)))} like this): tracer diameters must be > 0"
        )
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
        if path.is_file() and path.stat().st_size == 0:
            raise TrajectoryError(f"{path}: the file is empty (0 bytes)")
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


class LoRError(InputError):
    """A LoR file is unreadable or invalid; the message names the file, line and column."""


def _parse_rows(path: Path, lines, start, ncol, names):
    rows = []
    last = max((k for k, ln in enumerate(lines) if ln.strip()), default=-1) + 1
    for k, line in enumerate(lines[start:], start=start + 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < ncol and k == last:
            # A camera file cut off mid-row: drop the fragment, but say so.
            warnings.warn(
                f"{path}: line {k}: incomplete last row {line.strip()!r} skipped (truncated file?)",
                stacklevel=3,
            )
            continue
        if len(parts) != ncol:
            raise LoRError(
                f"{path}: line {k}: expected {ncol} columns ({' '.join(names)}), "
                f"found {len(parts)}: {line.strip()!r}"
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            bad = next(i for i, p in enumerate(parts) if not _is_float(p))
            raise LoRError(
                f"{path}: line {k}, column {names[bad]!r}: value {parts[bad]!r} is not a number"
            ) from None
        if not all(np.isfinite(vals)):
            bad = int(np.flatnonzero(~np.isfinite(vals))[0])
            raise LoRError(
                f"{path}: line {k}, column {names[bad]!r}: value {parts[bad]!r} is not finite"
            )
        rows.append(vals)
    if not rows:
        raise LoRError(f"{path}: no rows of {ncol} numbers ({' '.join(names)}) found")
    return np.asarray(rows)


def _is_float(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def _first_data_line(lines, ncol):
    # The header is text; the first all-numeric line starts the data, whatever its width, so
    # that a file with the wrong column count is reported as such.
    for k, line in enumerate(lines):
        parts = line.split()
        if parts and all(_is_float(p) for p in parts):
            return k
    return len(lines)


def _read_lines(path: Path) -> list[str]:
    try:
        text = read_text(path, "LoR file")
    except InputError as exc:
        raise LoRError(str(exc)) from None
    if not text.strip():
        raise LoRError(f"{path}: the file is empty")
    return text.splitlines()


def read_adac(path, separation=None) -> np.ndarray:
    """Read a Birmingham ADAC parallel-screen file (text header, then ``t x1 y1 x2 y2`` in ms
    and mm). The screen separation (mm) is ``separation`` or the header's ``Separation=``.
    Returns LoRs (n, 7): t (s), x1, y1, 0, x2, y2, separation (m), sorted by time."""
    path = Path(path)
    lines = _read_lines(path)
    start = _first_data_line(lines, 5)
    header = "\n".join(lines[:start])
    m = re.search(r"Separation\s*=\s*([0-9.eE+-]+)", header)
    if separation is None:
        if m is None:
            raise LoRError(f"{path}: no 'Separation=' line in the header; give the separation")
        separation = float(m.group(1))
    if not separation > 0:
        raise LoRError(f"{path}: separation = {separation}: must be positive (mm)")
    d = _parse_rows(path, lines, start, 5, ("t", "x1", "y1", "x2", "y2"))
    out = np.empty((d.shape[0], 7))
    out[:, 0] = d[:, 0] * 1e-3
    out[:, 1], out[:, 2], out[:, 3] = d[:, 1] * 1e-3, d[:, 2] * 1e-3, 0.0
    out[:, 4], out[:, 5], out[:, 6] = d[:, 3] * 1e-3, d[:, 4] * 1e-3, separation * 1e-3
    return _sorted(out)


def read_lors(path, time_unit="ms", length_unit="mm") -> np.ndarray:
    """Read a generic 3-D LoR table ``t x1 y1 z1 x2 y2 z2`` (whitespace or comma separated,
    optional text header). Returns LoRs (n, 7) in s and m, sorted by time."""
    path = Path(path)
    ts = {"s": 1.0, "ms": 1e-3}[time_unit]
    ls = {"m": 1.0, "mm": 1e-3}[length_unit]
    lines = [ln.replace(",", " ") for ln in _read_lines(path)]
    start = _first_data_line(lines, 7)
    d = _parse_rows(path, lines, start, 7, ("t", "x1", "y1", "z1", "x2", "y2", "z2"))
    d[:, 0] *= ts
    d[:, 1:] *= ls
    # A line of response needs two distinct ends; a zero-length one has no direction.
    point = np.all(d[:, 1:4] == d[:, 4:7], axis=1)
    if point.all():
        raise LoRError(
            f"{path}: every one of the {d.shape[0]} LoRs has both ends at the same point, so "
            "none has a direction: are x2 y2 z2 copies of x1 y1 z1?"
        )
    if point.any():
        k = int(np.flatnonzero(point)[0]) + start + 1
        warnings.warn(
            f"{path}: {int(point.sum())} LoRs with both ends at the same point (the first on "
            f"line {k}) skipped",
            stacklevel=2,
        )
        d = d[~point]
    return _sorted(d)


def _sorted(lors):
    # Camera files are time-ordered; a few reorders are sorted, not rejected.
    if np.any(np.diff(lors[:, 0]) < 0):
        return lors[np.argsort(lors[:, 0], kind="stable")]
    return lors


def write_pept_points(traj, path) -> None:
    """Write trajectories (a DataFrame in s and m) in pept's PointData text layout: a
    ``# t x y z error label`` header, then space-separated rows in ms and mm."""
    cols = np.column_stack(
        [
            1e3 * traj["t_s"].to_numpy(),
            1e3 * traj["x_m"].to_numpy(),
            1e3 * traj["y_m"].to_numpy(),
            1e3 * traj["z_m"].to_numpy(),
            1e3 * traj["error_m"].to_numpy(),
            traj["tracer_id"].to_numpy(),
        ]
    )
    np.savetxt(path, cols, fmt=["%.6f"] * 5 + ["%d"], header="t x y z error label")
