"""From PEPT lines of response (LoRs) to tracer locations: the Birmingham method (NumPy).

A LoR is stored as (t, x1, y1, z1, x2, y2, z2) in s and m. The Birmingham method cuts the
LoRs, in time order, into samples of N with an overlap; in each sample it finds the point of
least summed squared distance to the lines, then repeatedly discards the furthest lines and
refits until a fraction f_opt remains. The location is that point; its time the mean time of
the kept lines; its error the rms distance of the kept lines to it. A batch of samples is
located at once (arrays of samples × lines), with a fixed trimming schedule: after step k of
K, the closest N·f_opt^(k/K) lines are kept, found by a partial sort of each sample's squared
distances.

Several tracers in one field of view: locate, remove the lines passing within
``removal_radius`` of the point, locate again, as many times as there are tracers; then link the
points into trajectories by nearest-neighbour continuity in space and time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .files import LoRError, read_adac, read_lors, write_pept_points

__all__ = [
    "write_pept_points",
    "run_locate",
    "LocateSettings",
    "LoRError",
    "read_adac",
    "read_lors",
    "birmingham",
    "locate_tracers",
    "link_trajectories",
    "fit_circle",
    "DEFAULT_SAMPLE_SIZE",
    "DEFAULT_FOPT",
]

#: Birmingham defaults: 250 LoRs per sample; keep half of them. The ADAC header of the shared
#: 42 rpm file states 250 events per slice (with f_opt = 0.05 for its own locator).
DEFAULT_SAMPLE_SIZE = 250
DEFAULT_FOPT = 0.5
#: Smallest eigenvalue of the mean (I - n nᵀ) of a sample's kept lines below which the lines are
#: taken as parallel (an rms angle to their mean direction under about 0.06°): no location.
MIN_LINE_SPREAD = 1e-6


class _Sample:
    """Per-line terms of a batch of samples (S, N), formed once. The point of least weighted
    squared distance solves Σ w (I - n nᵀ) p = Σ w (a - (a·n) n); its sums over lines, and
    each line's p·a and p·n, are batched matrix products."""

    def __init__(self, comps, valid):
        """``comps``: the seven LoR columns as contiguous (7, S, N) arrays, so that the
        element-wise work runs at memory speed."""
        if not valid.all():
            comps = np.where(valid, comps, np.array([0.0, 0, 0, 0, 0, 0, 1.0])[:, None, None])
        t, ax, ay, az, bx, by, bz = comps
        dx, dy, dz = bx - ax, by - ay, bz - az
        inv = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
        nx, ny, nz = dx * inv, dy * inv, dz * inv
        an = ax * nx + ay * ny + az * nz
        # Sums of these columns over the kept lines give A, b, the line count and the time.
        cols = (nx * nx, nx * ny, nx * nz, ny * ny, ny * nz, nz * nz)
        ma = (ax - an * nx, ay - an * ny, az - an * nz)
        # Columns as rows (S, 11, N), so that each is contiguous.
        self.F = np.stack([*cols, *ma, np.ones_like(an), t], axis=1)
        self.G = np.stack([ax, ay, az, nx, ny, nz], axis=1)
        self.an = an
        self.aa = ax * ax + ay * ay + az * az

    def sums(self, w):
        return np.matmul(self.F, w[:, :, None])[..., 0]

    @staticmethod
    def normal_matrix(s):
        """Σ w n nᵀ (S, 3, 3) from the sums."""
        return s[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)

    def point(self, w):
        s = self.sums(w)
        A = s[:, 9, None, None] * np.eye(3) - self.normal_matrix(s)
        # A relative ridge keeps (nearly) parallel lines solvable; they are rejected after.
        ridge = 1e-12 * np.maximum(np.trace(A, axis1=1, axis2=2), 1e-300)
        A = A + ridge[:, None, None] * np.eye(3)
        return np.linalg.solve(A, s[:, 6:9, None])[..., 0], s

    def distance2(self, p):
        """Squared distance (m²) of every line to its sample's point p (S, 3)."""
        P = np.zeros((p.shape[0], 2, 6))
        P[:, 0, :3] = p
        P[:, 1, 3:] = p
        proj = np.matmul(P, self.G)
        pa, pn = proj[:, 0], proj[:, 1]
        # Round-off can make a line through p come out a hair negative.
        return np.einsum("si,si->s", p, p)[:, None] - 2.0 * pa + self.aa - (pn - self.an) ** 2


#: Each trimming step keeps at least this fraction of the lines still in use. For f_opt = 0.5
#: that is four steps, which locate the benchmark's static tracer more closely than the eight
#: of a fixed schedule (median error 0.225 against 0.248 mm) in half the time; a small f_opt
#: (several tracers) gets more, gentler steps, so that the point is not dragged between them.
KEEP_PER_STEP = 0.84


def trim_steps(fopt: float) -> int:
    """Number of trimming steps for ``fopt``: no step keeps less than :data:`KEEP_PER_STEP`."""
    return max(1, math.ceil(math.log(fopt) / math.log(KEEP_PER_STEP) - 1e-9)) if fopt < 1 else 1


def _locate_batch(comps, valid, fopt, n_iter=None):
    """Birmingham method on samples, their LoR columns ``comps`` (7, S, N), with validity masks
    (S, N): rows of (t, x, y, z, error, n_kept); after step k of ``n_iter``, the closest
    N_valid·f_opt^(k/n_iter) lines of each sample are kept."""
    n_iter = trim_steps(fopt) if n_iter is None else n_iter
    smp = _Sample(comps, valid)
    all_valid = bool(valid.all())
    n_valid = valid.sum(1)
    w = valid.astype(float)
    p, _ = smp.point(w)
    for k in range(1, n_iter + 1):
        keep = np.maximum(np.floor(n_valid * fopt ** (k / n_iter)), 3).astype(np.int64)
        d2 = smp.distance2(p)
        if not all_valid:
            d2 = np.where(valid, d2, np.inf)
        # The keep-th smallest squared distance is the cut (a sort of a few hundred values is
        # as fast as a partial sort here).
        cut = np.take_along_axis(np.sort(d2, axis=1), keep[:, None] - 1, axis=1)
        w = (d2 <= cut).astype(float)
        p, s = smp.point(w)
    sw = s[:, 9]
    err = np.sqrt(np.maximum(np.einsum("sn,sn->s", w, smp.distance2(p)), 0.0) / sw)
    t = s[:, 10] / sw
    # Lines (nearly) all parallel leave the point free along them: no location at all.
    M = np.eye(3) - smp.normal_matrix(s) / sw[:, None, None]
    bad = np.linalg.eigvalsh(M)[:, 0] <= MIN_LINE_SPREAD
    p[bad], err[bad] = np.nan, np.nan
    return np.column_stack([t, p, err, sw])


def _distances(p, comps):
    """Distance (m) of every line of each sample (columns (7, S, N)) to that sample's point p
    (S, 3)."""
    a = np.moveaxis(comps[1:4], 0, -1)
    d = np.moveaxis(comps[4:7], 0, -1) - a
    n = d / np.linalg.norm(d, axis=-1, keepdims=True)
    # A sample without a location comes as p = inf: its distances are NaN, by intent.
    with np.errstate(invalid="ignore"):
        r = p[:, None, :] - a
        return np.linalg.norm(r - np.sum(r * n, -1, keepdims=True) * n, axis=-1)


def _windows(n, size, overlap):
    if overlap >= size:
        raise LoRError(f"--overlap {overlap!r}: must be smaller than --sample-size {size!r}")
    step = size - overlap
    starts = np.arange(0, max(n - size, 0) + 1, step)
    return starts[:, None] + np.arange(size)[None, :]


#: LoRs held in memory per batch of samples (about 170 bytes each with the per-line terms).
MAX_BATCH_LORS = 4_000_000


def _chunk(chunk, sample_size):
    return max(1, min(chunk, MAX_BATCH_LORS // sample_size))


def _sample_batches(lors, sample_size, overlap, chunk):
    """Batches of samples: (LoR indices (S, N), their seven columns as contiguous (7, S, N)
    arrays), at most ``chunk`` samples (and :data:`MAX_BATCH_LORS` LoRs) at a time."""
    idx = _windows(lors.shape[0], sample_size, overlap)
    chunk = _chunk(chunk, sample_size)
    cols = np.ascontiguousarray(lors.T)
    for a in range(0, idx.shape[0], chunk):
        sl = idx[a : a + chunk]
        yield sl, np.take(cols, sl, axis=1)


def default_fopt(n_tracers: int) -> float:
    """f_opt for ``n_tracers`` per sample: 0.5 for one, 0.6/n for several (see
    :func:`locate_tracers`)."""
    return DEFAULT_FOPT if n_tracers == 1 else 0.6 / n_tracers


def check_locate_options(n_lors, n_tracers, sample_size, overlap, fopt, removal_radius=0.0):
    """Raise :class:`LoRError` naming the option when the locator cannot run with these."""
    for name, v in (("--tracers", n_tracers), ("--sample-size", sample_size)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise LoRError(f"{name} {v!r}: must be a whole number")
    if n_tracers < 1:
        raise LoRError(f"--tracers {n_tracers!r}: must be 1 or more")
    if sample_size < 4:
        raise LoRError(f"--sample-size {sample_size!r}: need at least 4 LoRs")
    if sample_size < 4 * n_tracers:
        raise LoRError(
            f"--sample-size {sample_size!r}: need at least 4 LoRs per tracer "
            f"(--tracers {n_tracers!r})"
        )
    if not overlap >= 0:
        raise LoRError(f"--overlap {overlap!r}: must be 0 or more")
    if overlap >= sample_size:
        raise LoRError(f"--overlap {overlap!r}: must be smaller than --sample-size {sample_size!r}")
    if not 0 < fopt <= 1:
        raise LoRError(f"--fopt {fopt!r}: must lie in (0, 1]")
    if not removal_radius >= 0:
        raise LoRError(f"--removal-radius-mm {1e3 * removal_radius!r}: must be 0 or more")
    if n_lors < sample_size:
        raise LoRError(f"only {n_lors} LoRs, fewer than one sample (--sample-size {sample_size!r})")


def birmingham(
    lors, sample_size=DEFAULT_SAMPLE_SIZE, overlap=0, fopt=DEFAULT_FOPT, valid=None, chunk=256
) -> np.ndarray:
    """Locate one tracer per sample of ``sample_size`` LoRs (``overlap`` shared with the next).
    Returns (n_samples, 6): t (s), x, y, z (m), error (m), kept lines."""
    lors = np.asarray(lors, float)
    check_locate_options(lors.shape[0], 1, sample_size, overlap, fopt)
    ok = np.ones(lors.shape[0], bool) if valid is None else np.asarray(valid, bool)
    out = [
        _locate_batch(cols, ok[sl], float(fopt))
        for sl, cols in _sample_batches(lors, sample_size, overlap, chunk)
    ]
    return np.concatenate(out) if out else np.zeros((0, 6))


def locate_tracers(
    lors,
    *,
    n_tracers=1,
    sample_size=DEFAULT_SAMPLE_SIZE,
    overlap=0,
    fopt=None,
    removal_radius=0.01,
    chunk=256,
) -> np.ndarray:
    """Iterative locate-and-remove for ``n_tracers`` tracers per sample. Returns
    (n_samples * n_tracers, 7): t, x, y, z, error, kept lines, pass index (0 = strongest).

    ``fopt`` defaults to 0.5 for one tracer and 0.6/n_tracers for several: each tracer owns
    only its share of a sample's lines, and keeping more than that share drags the point
    between tracers (on the shared two-tracer file, f_opt = 0.5 fails and 0.3 works)."""
    lors = np.asarray(lors, float)
    if fopt is None:
        fopt = default_fopt(n_tracers)
    check_locate_options(lors.shape[0], n_tracers, sample_size, overlap, fopt, removal_radius)
    res = []
    for sl, L in _sample_batches(lors, sample_size, overlap, chunk):
        valid = np.ones(sl.shape, bool)
        for k in range(n_tracers):
            loc = _locate_batch(L, valid, float(fopt))
            res.append(np.concatenate([loc, np.full((sl.shape[0], 1), k)], 1))
            # A sample without a location (NaN) removes no lines.
            d = _distances(np.nan_to_num(loc[:, 1:4], nan=np.inf), L)
            valid = valid & ~(d <= removal_radius)
    out = np.concatenate(res) if res else np.zeros((0, 7))
    return out[np.argsort(out[:, 0], kind="stable")]


def link_trajectories(points, max_speed, max_gap, max_error=np.inf):
    """Link located points (t, x, y, z, error, ...) into trajectories: each point joins the
    track whose last point is nearest, if reachable at ``max_speed`` (m/s) and not older than
    ``max_gap`` (s); otherwise it starts a track. Returns a tracer id per point (-1: rejected
    for an error above ``max_error``)."""
    ids = np.full(points.shape[0], -1)
    tracks = []  # [last_t, last_pos, id]
    for i in np.argsort(points[:, 0], kind="stable"):
        t, p, err = points[i, 0], points[i, 1:4], points[i, 4]
        if not err <= max_error:
            continue
        best, best_d = None, np.inf
        for tr in tracks:
            dt = t - tr[0]
            if dt > max_gap or dt < 0:
                continue
            d = np.linalg.norm(p - tr[1])
            if d <= max_speed * max(dt, 1e-6) + 3 * err and d < best_d:
                best, best_d = tr, d
        if best is None:
            tracks.append([t, p, len(tracks)])
            ids[i] = tracks[-1][2]
        else:
            best[0], best[1] = t, p
            ids[i] = best[2]
    return ids


@dataclass(frozen=True)
class Circle:
    """A circle fitted to 3-D points: centre (m), radius (m), unit normal, angular speed
    (rad/s, signed about the normal) and the rms radial residual (m)."""

    centre: np.ndarray
    radius: float
    normal: np.ndarray
    omega: float
    rms: float


def fit_circle(t, pos) -> Circle:
    """Least-squares circle through points (n, 3) in their best plane, and the angular speed
    from a line fit of the unwrapped angle against ``t``."""
    c0 = pos.mean(0)
    _, _, vt = np.linalg.svd(pos - c0)
    e1, e2, nrm = vt[0], vt[1], vt[2]
    u, v = (pos - c0) @ e1, (pos - c0) @ e2
    # Kasa fit: u² + v² = 2 a u + 2 b v + c, linear in (a, b, c).
    A = np.stack([2 * u, 2 * v, np.ones_like(u)], 1)
    (a, b, c), *_ = np.linalg.lstsq(A, u**2 + v**2, rcond=None)
    r = float(np.sqrt(c + a * a + b * b))
    centre = c0 + a * e1 + b * e2
    ang = np.unwrap(np.arctan2(v - b, u - a))
    omega = float(np.polyfit(t, ang, 1)[0])
    rms = float(np.sqrt(np.mean((np.hypot(u - a, v - b) - r) ** 2)))
    return Circle(centre, r, nrm, omega, rms)


#: Every file ``locate`` writes.
LOCATE_FILES = ("trajectories.csv", "summary.json", "trajectories_pept.csv")


@dataclass(frozen=True)
class LocateSettings:
    """What ``drumjax locate`` is asked to do: the LoR file's ``fmt`` ("adac" or "3d"), the
    ADAC screen ``separation`` (mm, None: from the header), the 3-D file's ``time_unit`` and
    ``length_unit``; ``n_tracers`` located per sample of ``sample_size`` LoRs (``overlap``
    shared by successive samples, ``fopt`` kept, None: :func:`default_fopt`), LoRs within
    ``removal_radius`` (m) of a located tracer removed before the next; linking by
    ``max_speed`` (m/s) and ``max_gap`` (s), locations with an error above
    ``max_error_factor`` times the median dropped, tracks shorter than ``min_points`` too."""

    fmt: str = "adac"
    separation: float | None = None
    time_unit: str = "ms"
    length_unit: str = "mm"
    n_tracers: int = 1
    sample_size: int = DEFAULT_SAMPLE_SIZE
    overlap: int = 0
    fopt: float | None = None
    removal_radius: float = 0.01
    max_speed: float = 2.0
    max_gap: float = 0.1
    max_error_factor: float = 2.0
    min_points: int = 10

    @property
    def kept_fraction(self) -> float:
        """fopt, or the default for the tracer count."""
        return default_fopt(self.n_tracers) if self.fopt is None else self.fopt

    def check(self) -> None:
        """Raise :class:`LoRError` naming the option that is out of range."""
        self._check_sampling(self.sample_size)
        for name, v in (
            ("--max-speed", self.max_speed),
            ("--max-gap", self.max_gap),
            ("--max-error-factor", self.max_error_factor),
        ):
            if not (np.isfinite(v) and v > 0.0):
                raise LoRError(f"{name} {v!r}: must be a positive number")
        if not (isinstance(self.min_points, int) and self.min_points >= 1):
            raise LoRError(f"--min-points {self.min_points!r}: must be a whole number >= 1")
        if self.fmt not in ("adac", "3d"):
            raise LoRError(f"--format {self.fmt!r}: must be 'adac' or '3d'")

    def _check_sampling(self, n_lors) -> None:
        check_locate_options(
            n_lors,
            self.n_tracers,
            self.sample_size,
            self.overlap,
            self.kept_fraction,
            self.removal_radius,
        )

    def read(self, lors_path) -> np.ndarray:
        """The LoRs of ``lors_path`` (s, m), checked against the sampling."""
        if self.fmt == "adac":
            lors = read_adac(lors_path, self.separation)
        else:
            lors = read_lors(lors_path, self.time_unit, self.length_unit)
        try:
            self._check_sampling(lors.shape[0])
        except LoRError as exc:
            raise LoRError(f"{lors_path}: {exc}") from None
        return lors


def _tracks(pts, ids, min_points):
    """Trajectories (s, m) of the linked locations ``pts`` (t, x, y, z, error) with track
    ``ids``, numbered by size from 0, tracks shorter than ``min_points`` dropped; and a summary
    per track. Returns (DataFrame, {id: summary}, kept mask)."""
    import pandas as pd

    keep = ids >= 0
    uniq, counts = np.unique(ids[keep], return_counts=True)
    order = [u for _, u in sorted(zip(counts, uniq, strict=True), reverse=True)]
    sizes = dict(zip(uniq, counts, strict=True))
    new = {u: k for k, u in enumerate([u for u in order if sizes[u] >= min_points])}
    tid = np.array([new.get(i, -1) for i in ids])
    m = tid >= 0
    traj = pd.DataFrame(
        {
            "t_s": pts[m, 0],
            "x_m": pts[m, 1],
            "y_m": pts[m, 2],
            "z_m": pts[m, 3],
            "error_m": pts[m, 4],
            "tracer_id": tid[m],
        }
    ).sort_values(["tracer_id", "t_s"], kind="stable")
    tracks = {
        str(k): {
            "points": len(g),
            "t_start_s": float(g.t_s.min()),
            "t_end_s": float(g.t_s.max()),
            "median_error_m": float(g.error_m.median()),
        }
        for k, g in traj.groupby("tracer_id")
    }
    return traj, tracks, m


def run_locate(lors_path, settings: LocateSettings | None = None, progress=print):
    """Read a LoR file, locate its tracers and link them into trajectories, as ``settings``
    say: what ``drumjax locate`` computes. Returns (trajectories DataFrame in s and m,
    summary dict)."""
    from ..provenance import provenance

    st = LocateSettings() if settings is None else settings
    st.check()
    lors = st.read(lors_path)
    if progress:
        progress(f"locating {st.n_tracers} tracer(s) in {lors.shape[0]} LoRs ...")
    fopt = st.kept_fraction
    pts = locate_tracers(
        lors,
        n_tracers=st.n_tracers,
        sample_size=st.sample_size,
        overlap=st.overlap,
        fopt=fopt,
        removal_radius=st.removal_radius,
    )
    found = np.all(np.isfinite(pts[:, 1:5]), axis=1)
    warnings_ = []
    if not found.all():
        warnings_.append(
            f"{int((~found).sum())} of {found.size} samples had (nearly) parallel lines of "
            "response, which fix no point along them: no location for those samples"
        )
    pts = pts[found]
    if pts.shape[0] == 0:
        raise LoRError(
            f"{lors_path}: no sample could be located (all lines of response nearly parallel)"
        )
    med = float(np.median(pts[:, 4]))
    max_err = st.max_error_factor * med
    if progress:
        progress(f"linking {pts.shape[0]} locations into trajectories ...")
    ids = link_trajectories(pts, st.max_speed, st.max_gap, max_err)
    traj, tracks, kept = _tracks(pts, ids, st.min_points)
    if not tracks:
        warnings_.append(
            f"no trajectory has --min-points {st.min_points} points; trajectories.csv is empty"
        )
    summary = {
        "lors": int(lors.shape[0]),
        "duration_s": float(lors[-1, 0] - lors[0, 0]),
        "sample_size": st.sample_size,
        "overlap": st.overlap,
        "fopt": float(fopt),
        "tracers_per_sample": st.n_tracers,
        "located": int(pts.shape[0]),
        "kept": int(kept.sum()),
        "median_error_m": med,
        "max_error_m": max_err,
        "trajectories": tracks,
        "warnings": warnings_,
        "provenance": provenance(None, {"lors": lors_path}),
    }
    return traj, summary
