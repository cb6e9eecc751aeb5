"""The drum frame from trajectories: centre, sense and speed of rotation, repose angle, fill.

Lab positions (n, 3) are reduced to the transverse plane (X horizontal, Z up) by naming the
lab axis along the drum axis and the vertical lab axis. Everything else is measured:
- a first centre, the sense and ω from a robust (RANSAC, then Tukey-biweight) fit of rigid
  rotation v = Ω ẑ × (r - c) to the velocities, the active layer being the outliers;
- the centre, refined by fitting a circle of radius R - d/2 through the outermost locations
  (tracers touch the wall), d being each location's tracer diameter; where it is unknown, it is
  inferred per group of tracers from the gap between the wall and their outermost locations.
  Location noise carries the outermost locations outwards, which moves that circle; on a
  noisy record the centre is instead the one the bed next to the wall turns about
  (:func:`rotation_centre`), which noise leaves alone (:data:`CENTRE_METHODS`);
- ω and the sense as the time-weighted median angular velocity about that centre of the
  locations in a band along the wall (2 tracer diameters or 0.05 R, whichever is wider);
- the repose angle ξ from the direction, seen from the centre, of the time-weighted centroid of
  all locations (it lies on the normal of the free surface through the centre);
- h (hence the fill) as the distance from the centre along that normal at which the
  chord-normalised occupancy of locations falls to half its bulk value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..geometry import DrumGeometry
from .trajectories import Trajectories, TrajectoryError, local_polynomial_velocity

__all__ = [
    "OMEGA_BANDS",
    "WholeBand",
    "MiddleBand",
    "CENTRE_METHODS",
    "AutoCentre",
    "WallCentre",
    "RotationCentre",
    "rotation_centre",
    "surface_repose_angle",
    "species_bed_weights",
    "DrumFrame",
    "plane_indices",
    "fit_rigid_rotation",
    "wall_centre",
    "wall_circle",
    "estimate_frame",
]

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class WholeBand:
    """ω from the whole band along the wall."""

    def select(self, band, dX, dZ, r, down):
        return band


@dataclass(frozen=True)
class MiddleBand:
    """ω from the band's middle, within ``half_angle_deg`` of the bed's centroid direction.
    Towards the chord ends the band meets the flowing layer and the creep under it: their
    slower points are a shoulder beside the band's peak of angular velocities, and once
    location noise blurs the peak into it the whole band's median falls (at 1 mm of noise,
    by 0.6-2.7 % on the DEM beds with ω from each track's angle; the middle's by 0.4-1.5 %)."""

    half_angle_deg: float = 45.0
    min_locations: int = 20

    def select(self, band, dX, dZ, r, down):
        middle = band & (
            dX * down[0] + dZ * down[1] > math.cos(math.radians(self.half_angle_deg)) * r
        )
        return middle if middle.sum() >= self.min_locations else band


#: Where along the wall ω is measured ([drum] omega_band).
OMEGA_BANDS = {"whole": WholeBand, "middle": MiddleBand}


@dataclass(frozen=True)
class WallCentre:
    """The centre of the wall circle through the outermost locations (:func:`wall_circle`):
    on noise-free records it is right to 0.01 mm, but location noise moves it (by about 2σ
    towards the bed with the diameters known, and by 1-4 mm away from it without)."""

    def use_wall(self, noise: float, radius: float) -> bool:
        return True


@dataclass(frozen=True)
class RotationCentre:
    """The centre the bed next to the wall turns about (:func:`rotation_centre`), from
    velocities, which location noise does not bias (within 0.1 mm at 0-2 mm of noise on a
    simulated bed; 0.4-0.5 mm off on the DEM beds, whose wall layer is not quite rigid)."""

    def use_wall(self, noise: float, radius: float) -> bool:
        return False


@dataclass(frozen=True)
class AutoCentre:
    """The wall's centre while the location noise is below ``max_noise_fraction`` R, the
    rotation's above: there the wall's error (about 2σ with diameters, more without) passes
    the rotation centre's (0.007-0.008 R on the DEM beds)."""

    max_noise_fraction: float = 0.002

    def limit(self, radius: float) -> float:
        """The noise (m) above which the rotation's centre is taken."""
        return self.max_noise_fraction * radius

    def use_wall(self, noise: float, radius: float) -> bool:
        return not noise > self.limit(radius)


#: How the drum centre is found when it is not given ([drum] centre_method).
CENTRE_METHODS = {"auto": AutoCentre, "wall": WallCentre, "rotation": RotationCentre}


def plane_indices(axis: str, vertical: str = "z"):
    """(axial, X, Z) lab indices for a drum axis and a vertical (up) lab axis."""
    if axis not in AXES or vertical not in AXES or axis == vertical:
        raise ValueError(f"axis = {axis!r}, vertical = {vertical!r}: need two different of x, y, z")
    a, v = AXES[axis], AXES[vertical]
    h = ({0, 1, 2} - {a, v}).pop()
    return a, h, v


@dataclass(frozen=True)
class DrumFrame:
    """Measured drum frame: radius (m), centre (X, Z) (m), ω (rad/s), sense (+1 ccw, -1 cw,
    seen with X right and Z up), repose angle ξ (rad), fill and the lab axis indices."""

    radius: float
    centre: tuple
    omega: float
    sense: int
    repose_angle: float
    fill: float
    axial: int
    ix: int
    iz: int
    #: (group, diameter (m)) inferred from the wall gap where no diameter was given; NaN
    #: where the group's tracers do not reach the wall often enough to say.
    inferred_diameters: tuple = ()
    #: Robust scale (m) of the outermost locations' distances about the wall circle, bins
    #: that stop short of the wall left out: how well the record pins the centre (a
    #: segregated record of fines alone seldom touches the wall, and pins it poorly).
    wall_scale: float = math.nan
    #: How the centre was found: "given", "wall" or "rotation".
    centre_method: str = "given"
    #: Location noise (m) the centre method was chosen by (NaN: not measured).
    location_noise: float = math.nan

    @property
    def geometry(self) -> DrumGeometry:
        return DrumGeometry(self.radius, self.fill)

    def basis(self):
        """Lab (X, Z) unit vectors e_x (down the surface) and e_y (into the bed)."""
        c, s = math.cos(self.repose_angle), math.sin(self.repose_angle)
        return np.array([-self.sense * c, -s]), np.array([self.sense * s, -c])

    def plane(self, pos):
        """(X - Xc, Z - Zc) of lab positions (n, 3), m."""
        return pos[:, self.ix] - self.centre[0], pos[:, self.iz] - self.centre[1]

    def to_bed(self, pos):
        """Bed-frame x (along the surface from its upper end), y (depth) and axial z (m)."""
        X, Z = self.plane(pos)
        ex, ey = self.basis()
        g = self.geometry
        L, h = float(g.half_chord), float(g.h)
        return L + X * ex[0] + Z * ex[1], -h + X * ey[0] + Z * ey[1], pos[:, self.axial]

    def velocity_to_bed(self, vel):
        """Bed-frame (u, v) and axial velocity of lab velocities (n, 3), m/s."""
        ex, ey = self.basis()
        vX, vZ = vel[:, self.ix], vel[:, self.iz]
        return vX * ex[0] + vZ * ex[1], vX * ey[0] + vZ * ey[1], vel[:, self.axial]

    def rigid_u(self, y):
        """Bed-frame x-velocity of rigid rotation, -ω(h + y) (m/s)."""
        return -self.omega * (float(self.geometry.h) + np.asarray(y))


def _solve_rigid(X, Z, vX, vZ, w, centre):
    if centre is None:
        # vX = -Ω Z + a, vZ = Ω X + b, linear in (Ω, a, b); c = (-b/Ω, a/Ω).
        n = X.size
        A = np.zeros((2 * n, 3))
        A[:n, 0], A[:n, 1] = -Z, 1.0
        A[n:, 0], A[n:, 2] = X, 1.0
        sw = np.sqrt(np.concatenate([w, w]))
        sol, *_ = np.linalg.lstsq(A * sw[:, None], np.concatenate([vX, vZ]) * sw, rcond=None)
        Om, a, b = sol
        if Om == 0:
            return 0.0, (0.0, 0.0)
        return float(Om), (float(-b / Om), float(a / Om))
    dX, dZ = X - centre[0], Z - centre[1]
    Om = np.sum(w * (-dZ * vX + dX * vZ)) / max(np.sum(w * (dX**2 + dZ**2)), 1e-300)
    return float(Om), tuple(centre)


def _rigid_residual(X, Z, vX, vZ, Om, c):
    return np.hypot(vX + Om * (Z - c[1]), vZ - Om * (X - c[0]))


#: Locations the Tukey refinement of the rigid fit uses at most (a random subset beyond).
MAX_REFINE = 400_000


def fit_rigid_rotation(
    X, Z, vX, vZ, *, weights=None, centre=None, rel_tol=0.15, n_trials=400, seed=0
):
    """Robust fit of v = Ω ẑ × (r - c): returns (Ω (rad/s, + ccw), centre (Xc, Zc), inlier
    weights). With ``centre`` given, only Ω is fitted.

    The active layer can hold a third of the locations, too many for a plain M-estimator, so
    the fit is RANSAC: rigid motions through random pairs of locations, scored by the time
    in locations whose velocity lies within ``rel_tol`` of the rigid one; the best is refined
    by Tukey-biweight reweighting with the scale of its inliers.
    """
    X, Z, vX, vZ = (np.asarray(a, float) for a in (X, Z, vX, vZ))
    w0 = np.ones_like(X) if weights is None else np.asarray(weights, float)
    rng = np.random.default_rng(seed)
    sub = rng.choice(X.size, size=min(X.size, 20000), replace=False)
    floor = 0.05 * np.median(np.hypot(vX, vZ))

    def score(Om, c, idx):
        r = _rigid_residual(X[idx], Z[idx], vX[idx], vZ[idx], Om, c)
        lim = rel_tol * np.maximum(abs(Om) * np.hypot(X[idx] - c[0], Z[idx] - c[1]), floor)
        return np.sum(w0[idx] * (r < lim))

    best, best_score = None, -1.0
    for _ in range(n_trials):
        k = rng.choice(X.size, size=2 if centre is None else 1, replace=False)
        Om, c = _solve_rigid(X[k], Z[k], vX[k], vZ[k], np.ones(k.size), centre)
        if not np.isfinite(Om) or Om == 0 or max(abs(c[0]), abs(c[1])) > 1e6:
            continue
        sc = score(Om, c, sub)
        if sc > best_score:
            best, best_score = (Om, c), sc
    if best is None:
        raise TrajectoryError("rigid-rotation fit failed: no usable pair of locations")
    Om, c = best
    full = (X, Z, vX, vZ, w0)
    if X.size > MAX_REFINE:
        # Three parameters need no more locations than this; an hour at 1 kHz has 3.6e6.
        keep = rng.choice(X.size, size=MAX_REFINE, replace=False)
        X, Z, vX, vZ, w0 = X[keep], Z[keep], vX[keep], vZ[keep], w0[keep]
    r = _rigid_residual(X, Z, vX, vZ, Om, c)
    lim = rel_tol * np.maximum(abs(Om) * np.hypot(X - c[0], Z - c[1]), floor)
    inl = r < lim
    scale = 1.4826 * np.median(r[inl]) + 1e-12
    w = w0 * inl
    for _ in range(20):
        Om, c = _solve_rigid(X, Z, vX, vZ, w, centre)
        u = _rigid_residual(X, Z, vX, vZ, Om, c) / (4.685 * scale)
        w = w0 * np.where(u < 1, (1 - u**2) ** 2, 0.0)
    X, Z, vX, vZ, w0 = full
    u = _rigid_residual(X, Z, vX, vZ, Om, c) / (4.685 * scale)
    w = w0 * np.where(u < 1, (1 - u**2) ** 2, 0.0)
    return float(Om), (float(c[0]), float(c[1])), w


def _rotation_gn(X, Z, vX, vZ, w, c, *, radius, n_iter=10):
    """Weighted Gauss-Newton for v = ω(ρ) ẑ × (r - c), ω = a0 + a1 (ρ/R - 1), ρ = |r - c|:
    returns (c, (a0, a1))."""
    c = np.asarray(c, float)
    a = None
    sw = np.sqrt(np.concatenate([w, w]))
    for _ in range(n_iter):
        dX, dZ = X - c[0], Z - c[1]
        rho = np.hypot(dX, dZ)
        s = rho / radius - 1.0
        if a is None:
            a = np.array([_weighted_median((dX * vZ - dZ * vX) / rho**2, w), 0.0])
        om = a[0] + a[1] * s
        # dω/dc = a1/R dρ/dc = -a1 (r - c) / (R ρ)
        gx, gz = -a[1] * dX / (radius * rho), -a[1] * dZ / (radius * rho)
        ex, ez = vX + om * dZ, vZ - om * dX
        jac = np.vstack(
            [
                np.column_stack([gx * dZ, gz * dZ - om, dZ, s * dZ]),
                np.column_stack([om - gx * dX, -gz * dX, -dX, -s * dX]),
            ]
        )
        step, *_ = np.linalg.lstsq(jac * sw[:, None], -np.concatenate([ex, ez]) * sw, rcond=None)
        c, a = c + step[:2], a + step[2:]
        if np.hypot(*step[:2]) < 1e-9 * radius:
            break
    return c, a


def rotation_centre(
    X,
    Z,
    vX,
    vZ,
    w,
    c0,
    *,
    radius,
    bed_weight=None,
    band_fraction=0.1,
    arc_fraction=0.45,
    min_locations=100,
    n_iter=10,
):
    """Centre (m) the bed next to the wall turns about: a least-squares fit of
    v = ω(ρ) ẑ × (r - c), ω linear in ρ (the bed creeps inwards), to the locations within
    ``band_fraction`` R of the wall and, about the bed's centroid direction, within
    ``arc_fraction`` of the angle over which the bed touches the wall; re-selected as the
    centre moves, from a band of 0.25 R down to ``band_fraction`` R so that a start a few mm
    off still finds the wall. The middle of the arc keeps the flowing layer and the creep
    under it out, which reach the wall towards the chord ends (with 45° instead, the 18 %
    fill DEM bed put the centre 1.4 mm off); velocities of a symmetric window do not depend
    on the noise of the location they belong to, so noise adds scatter, not bias. Returns
    (centre, ω at the wall (rad/s)), or None with fewer than ``min_locations``."""
    X, Z, vX, vZ, w = (np.asarray(a, float) for a in (X, Z, vX, vZ, w))
    bw = w if bed_weight is None else np.asarray(bed_weight, float)
    ok = np.isfinite(vX) & np.isfinite(vZ) & (w > 0)
    c = np.asarray(c0, float)
    a = (math.nan, 0.0)
    for k in range(n_iter):
        band = max(band_fraction, 0.25 * 0.6**k)
        dX, dZ = X - c[0], Z - c[1]
        down = np.array([np.sum(bw * dX), np.sum(bw * dZ)])
        down /= np.hypot(*down)
        r = np.hypot(dX, dZ)
        near = ok & (r > (1.0 - band) * radius)
        if near.sum() < min_locations:
            return None
        ang = np.arccos(np.clip((dX * down[0] + dZ * down[1]) / r, -1.0, 1.0))
        # The arc over which the bed touches the wall, from the band's own angles.
        order = np.argsort(ang[near])
        cw = np.cumsum(w[near][order])
        arc = ang[near][order][np.searchsorted(cw, 0.98 * cw[-1])]
        m = near & (ang < arc_fraction * arc)
        if m.sum() < min_locations:
            return None
        c_new, a = _rotation_gn(X[m], Z[m], vX[m], vZ[m], w[m], c, radius=radius)
        moved = float(np.hypot(*(c_new - c)))
        c = c_new
        if moved < 1e-6 * radius and band == band_fraction:
            break
    return (float(c[0]), float(c[1])), float(abs(a[0]))


def _weighted_median(v, w):
    order = np.argsort(v)
    cw = np.cumsum(w[order])
    return float(v[order][np.searchsorted(cw, 0.5 * cw[-1])])


def estimate_frame(
    pos,
    vel,
    time_weight,
    radius,
    *,
    axis="y",
    vertical="z",
    centre=None,
    n_bins=200,
    tracer_diameter=0.0,
    bed_weight=None,
    diameter_groups=None,
    omega_band=None,
    centre_method=None,
    location_noise=math.nan,
    tracks=None,
) -> DrumFrame:
    """Measure the drum frame from lab positions (n, 3), velocities (n, 3, NaN allowed) and
    per-location time weights (s). ``radius`` (m) is given; ``centre`` optionally.
    ``tracer_diameter`` (m): one value, or one per location with NaN where unknown; unknown
    diameters are inferred from the wall gap per ``diameter_groups`` label (one group by
    default) and returned in ``inferred_diameters``. ``bed_weight`` (per location, default
    ``time_weight``) weights the locations for the bed geometry (repose angle and fill), so
    that they sample the bed's volume: see :func:`species_bed_weights`. ``omega_band`` (an
    :data:`OMEGA_BANDS` object, default :class:`WholeBand`) says where along the wall ω is
    measured; ``centre_method`` (a :data:`CENTRE_METHODS` object, default
    :class:`AutoCentre`) how the centre is found when not given, by the ``location_noise``
    (m) of :func:`~drumjax.pept.trajectories.location_noise`. ``tracks`` (times (s) and
    gap-free segment labels per location) lets a record noisier than
    :class:`AutoCentre`'s limit take ω from the angle's rate along each track
    (:func:`wall_angular_rate`)."""
    axial, ix, iz = plane_indices(axis, vertical)
    pl = _plane(pos, vel, time_weight, ix, iz)
    bw = time_weight if bed_weight is None else np.asarray(bed_weight, float)
    c, how = _centre(
        pl, bw, radius=radius, centre=centre, method=centre_method, noise=location_noise
    )
    X, Z = pl.X, pl.Z
    c, d_loc, inferred = _centre_and_diameters(
        X, Z, radius, c, tracer_diameter, diameter_groups, fit_centre=how == "wall"
    )
    # The bed's centroid direction from the centre: where the band's middle is, and ξ's start.
    n_down = np.array([np.sum(bw * (X - c[0])), np.sum(bw * (Z - c[1]))])
    n_down /= np.hypot(*n_down)
    # A noisy record's ω from each track's angle, but only about a centre that noise does not
    # move: about the wall's, which a noisy record puts millimetres off, the angle turns
    # unevenly.
    noisy = how != "wall" and location_noise > AutoCentre().limit(radius)
    band = _WallBand(d_loc, radius, n_down, omega_band)
    Om = _signed_omega(pl, c, band, tracks if noisy else None)
    sense = 1 if Om > 0 else -1
    xi, fill = _bed_geometry(X - c[0], Z - c[1], bw, n_down, sense, radius, n_bins)
    scale = _wall_scale(X, Z, c, radius - 0.5 * d_loc, radius)
    return DrumFrame(
        radius, c, abs(Om), sense, xi, fill, axial, ix, iz, inferred, scale, how, location_noise
    )


class _Plane(NamedTuple):
    """The locations in the drum's cross-section: positions X, Z (m), velocities vx, vz
    (m/s), where both velocities are known (``ok``), and the time weights w (s)."""

    X: np.ndarray
    Z: np.ndarray
    vx: np.ndarray
    vz: np.ndarray
    ok: np.ndarray
    w: np.ndarray


def _plane(pos, vel, time_weight, ix, iz) -> _Plane:
    """The cross-section's locations of ``pos`` and ``vel`` (n, 3); refused with fewer than
    50 velocities."""
    ok = np.isfinite(vel[:, ix]) & np.isfinite(vel[:, iz])
    if ok.sum() < 50:
        raise TrajectoryError(
            f"only {int(ok.sum())} locations have velocities; need at least 50 (are the "
            "trajectories long enough for [analysis] velocity_window, and [data] max_gap_s "
            "longer than the time step?)"
        )
    return _Plane(pos[:, ix], pos[:, iz], vel[:, ix], vel[:, iz], ok, time_weight)


def _signed_omega(pl: _Plane, c, band, tracks):
    """Signed ω (rad/s) about ``c``: the wall ``band``'s rigid rotation, or with ``tracks`` (a
    noisy record's times and segments) each track's angle's rate there."""
    ok = pl.ok
    where = {"radius": band.radius, "n_down": band.n_down, "omega_band": band.omega_band}
    Om = _wall_omega(
        pl.X[ok], pl.Z[ok], pl.vx[ok], pl.vz[ok], pl.w[ok], c, d_loc=band.d_loc[ok], **where
    )
    if tracks is None:
        return Om
    return wall_angular_rate(
        pl.X, pl.Z, *tracks, pl.w, c, d_loc=band.d_loc, omega0=abs(Om), **where
    )


def _bed_geometry(dX, dZ, bw, n_down, sense, radius, n_bins):
    """(ξ (rad), fill) of the bed whose locations lie at ``dX, dZ`` (m) from the centre,
    weighted by ``bw``, with ``n_down`` its centroid's direction."""
    xi = math.atan2(sense * n_down[0], -n_down[1])
    # The centroid direction assumes a flat surface; the real one is S-shaped, which tilts the
    # centroid (by 1-2.5° on the shared DEM runs). Flatten the bed's upper edge instead.
    xi = surface_repose_angle(dX, dZ, xi, sense, radius)
    normal = np.array([sense * math.sin(xi), -math.cos(xi)])
    # Distance p of each location from the centre along the surface normal (into the bed).
    return xi, _fill_of(dX * normal[0] + dZ * normal[1], bw, radius, n_bins)


def _centre(pl: _Plane, bw, *, radius, centre, method, noise):
    """The drum centre (m) and how it was found: ``centre`` as given; else the rigid fit's,
    refined to the wall's circle by the caller ("wall"), or, for a record noisier than
    ``method`` allows, the centre the bed next to the wall turns about ("rotation")."""
    if centre is not None:
        # ω is measured along the wall; with the centre given, nothing else needs the
        # (costly, robust) rigid fit.
        return tuple(centre), "given"
    X, Z, vx, vz, ok, w = pl
    _, c, _ = fit_rigid_rotation(X[ok], Z[ok], vx[ok], vz[ok], weights=w[ok])
    if not (method or AutoCentre()).use_wall(noise, radius):
        found = rotation_centre(X, Z, vx, vz, w, c, radius=radius, bed_weight=bw)
        if found is not None:
            return found[0], "rotation"
    return c, "wall"


class _WallBand(NamedTuple):
    """Where along the wall ω is read: each location's tracer diameter ``d_loc`` (m), the
    radius (m), the bed's centroid direction ``n_down`` and the :data:`OMEGA_BANDS` choice."""

    d_loc: np.ndarray
    radius: float
    n_down: np.ndarray
    omega_band: object


def _band_median(rate, r, dX, dZ, w, wall: _WallBand, too_few):
    """The weighted median of ``rate`` (rad/s) over its finite locations in the band along
    the wall (distance ``r`` from the centre within two tracer diameters or 0.05 R of it),
    where ``wall.omega_band`` says; a :class:`TrajectoryError` of ``too_few(count, band
    width)`` with fewer than 20 there."""
    band_w = np.maximum(2.0 * wall.d_loc, 0.05 * wall.radius)
    band = np.isfinite(rate) & (r > wall.radius - band_w)
    if band.sum() < 20:
        raise TrajectoryError(too_few(int(band.sum()), float(np.max(band_w))))
    band = (wall.omega_band or WholeBand()).select(band, dX, dZ, r, wall.n_down)
    return _weighted_median(rate[band], w[band])


def _wall_omega(X, Z, vx, vz, w, c, *, d_loc, radius, n_down, omega_band):
    """Signed ω (rad/s): the weighted median angular velocity about ``c`` of the locations in
    the band along the wall (:func:`_band_median`). The wall drives that band: deeper in, a
    real bed creeps (the DEM's inner passive region turns about 10 % slower than the drum)."""
    dX, dZ = X - c[0], Z - c[1]
    r = np.hypot(dX, dZ)
    with np.errstate(invalid="ignore", divide="ignore"):
        om = (dX * vz - dZ * vx) / r**2

    def too_few(n, width):
        return (
            f"only {n} locations lie within {width:.3g} m of the wall of radius {radius!r} m, "
            "so ω cannot be measured: check [drum] radius_m and [data] length_unit"
        )

    wall = _WallBand(d_loc, radius, n_down, omega_band)
    return _band_median(om, r, dX, dZ, w, wall, too_few)


#: The window of :func:`wall_angular_rate`, a fraction of a revolution.
RATE_WINDOW_REVOLUTIONS = 0.05


def wall_angular_rate(X, Z, t, seg, w, c, *, d_loc, radius, n_down, omega_band, omega0):
    """Signed ω (rad/s) of a noisy record: the weighted median, over the wall band, of each
    location's dθ/dt about ``c``, the slope of a straight line through the unwrapped angle
    over :data:`RATE_WINDOW_REVOLUTIONS` of a revolution (at ``omega0``) of its gap-free
    segment ``seg``, with the band chosen by the distance from ``c`` averaged over the same
    window. A rigid rotation's angle is a straight line at any window, where a velocity's
    line through positions bends with the circle, so the window can be long enough to
    average location noise away: noise in the velocities spreads the band's angular
    velocities into the slower shoulder beside its peak, and lowers their median."""
    dX, dZ = X - c[0], Z - c[1]
    n = dX.size
    dt = float(np.median(np.diff(t))) if n > 1 else math.nan
    steps = RATE_WINDOW_REVOLUTIONS * 2.0 * math.pi / omega0 / dt if dt > 0 else 0.0
    window = max(5, int(round(steps)) | 1) if math.isfinite(steps) else 5
    theta = np.unwrap(np.arctan2(dZ, dX))
    lines = Trajectories(t, np.column_stack([theta, np.zeros(n), np.zeros(n)]), seg, None, None)
    rate = local_polynomial_velocity(lines, window, math.inf, 1)[:, 0]
    r = np.convolve(np.hypot(dX, dZ), np.ones(window) / window, mode="same")

    def too_few(n, _width):
        return (
            f"only {n} locations near the wall have tracks of {window} locations or more, "
            "so ω cannot be measured from the angle's rate"
        )

    wall = _WallBand(d_loc, radius, n_down, omega_band)
    return _band_median(rate, r, dX, dZ, w, wall, too_few)


def _centre_and_diameters(X, Z, radius, c, diameter, groups, *, fit_centre):
    """The wall-fitted centre (the given ``c`` kept unless ``fit_centre``), each location's
    diameter (given, else inferred, else 0) and the inferred (group, d) pairs."""
    given = np.broadcast_to(np.asarray(diameter, float), X.shape)
    groups = np.zeros(X.shape, int) if groups is None else np.asarray(groups)
    d_loc = np.where(np.isfinite(given), given, 0.0)
    if not fit_centre and np.isfinite(given).all():
        return c, d_loc, ()
    # The wall pins the centre better than the (slightly slipping) rigid region does.
    c_wall, found = wall_circle(X, Z, radius, given, c, groups=groups, fit_centre=fit_centre)
    for g, dg in found.items():
        d_loc = np.where(~np.isfinite(given) & (groups == g), np.nan_to_num(dg), d_loc)
    return (c_wall if fit_centre else c), d_loc, tuple(found.items())


def _fill_of(p, weight, radius, n_bins) -> float:
    """The fill from the distances p (m) of the locations from the centre along the surface
    normal: where the chord-normalised density of locations falls to half its bulk value."""
    edges = np.linspace(-radius, radius, n_bins + 1)
    hist, _ = np.histogram(p, bins=edges, weights=weight)
    mid = 0.5 * (edges[1:] + edges[:-1])
    chord = 2.0 * np.sqrt(np.clip(radius**2 - mid**2, 0.0, None))
    dens = np.where(chord > 0, hist / np.maximum(chord, 1e-300), 0.0)
    bulk = np.median(dens[dens > 0.2 * dens.max()])
    k = int(np.flatnonzero(dens >= 0.5 * bulk)[0])
    if k == 0:
        h = float(edges[0])
    else:
        # Linear interpolation of the half-bulk crossing between bins k-1 and k.
        f0, f1 = dens[k - 1], dens[k]
        h = float(mid[k - 1] + (0.5 * bulk - f0) / (f1 - f0) * (mid[k] - mid[k - 1]))
    return float(DrumGeometry.from_h(radius, min(max(h, -radius), radius)).fill)


def _edge_slope(dX, dZ, xi, sense, radius, q, *, span, n_bins):
    n = np.array([sense * math.sin(xi), -math.cos(xi)])  # into the bed
    t = np.array([n[1], -n[0]])
    p = dX * n[0] + dZ * n[1]
    u = dX * t[0] + dZ * t[1]
    h = float(np.quantile(p, 1.0 - 0.999))
    half = math.sqrt(max(radius**2 - h**2, 1e-12))
    edges = np.linspace(-span * half, span * half, n_bins + 1)
    k = np.digitize(u, edges) - 1
    uc, top = [], []
    for b in range(n_bins):
        m = k == b
        if m.sum() >= 50:
            uc.append(0.5 * (edges[b] + edges[b + 1]))
            top.append(np.quantile(p[m], 1.0 - q))
    if len(uc) < 4:
        return np.nan
    return float(np.polyfit(uc, top, 1)[0])


def surface_repose_angle(dX, dZ, xi0, sense, radius, *, q=0.98, span=0.7, n_bins=20):
    """Dynamic repose angle ξ (rad) of the middle of the free surface: the angle at which the
    bed's upper edge (the ``1 - q`` quantile of the depth of locations, per bin along the
    surface over the middle ``span`` of the chord) has no slope. Locations (dX, dZ) are from
    the centre; ``xi0`` is the start. Returns ``xi0`` when too few bins are filled."""
    xi, d = xi0, 1e-3
    for _ in range(12):
        b = _edge_slope(dX, dZ, xi, sense, radius, q, span=span, n_bins=n_bins)
        b2 = _edge_slope(dX, dZ, xi + d, sense, radius, q, span=span, n_bins=n_bins)
        if not (np.isfinite(b) and np.isfinite(b2)) or b2 == b:
            return xi0
        step = -b * d / (b2 - b)
        xi += float(np.clip(step, -0.1, 0.1))
        if abs(step) < 1e-5:
            break
    return xi if abs(xi - xi0) < 0.3 else xi0


def species_bed_weights(time_weight, masks: dict, fines_fraction: float):
    """Per-location weights under which the tracers sample the bed by volume: each species'
    tracking time is scaled to its volume fraction (C_f0 for the small, 1 − C_f0 for the
    large). Equal tracer counts of segregated species otherwise over-sample the fines' core."""
    w = np.asarray(time_weight, float)
    out = np.zeros_like(w)
    share = {"small": fines_fraction, "large": 1.0 - fines_fraction}
    for name, m in masks.items():
        total = w[m].sum()
        if total > 0:
            out[m] = w[m] * share[name] / total
    return out


def _angular_bins(X, Z, c, n_bins):
    """(distance from ``c`` (m), angular bin of n_bins) of each location; in place where it
    can be, since an hour's record holds millions."""
    dX, dZ = X - c[0], Z - c[1]
    ang = np.arctan2(dZ, dX)
    ang += np.pi
    ang /= 2 * np.pi
    ang *= n_bins
    k = np.clip(ang.astype(np.int32), 0, n_bins - 1)
    del ang
    return np.hypot(dX, dZ, out=dX), k


def _wall_points(X, Z, c, groups, n_bins, q, *, min_count):
    """Per tracer group (None: one group) and angular bin about ``c``, the location at the
    ``q`` quantile of the distance from ``c``: (location indices, their distances); bins far
    from the wall (the free surface side) are left out by the caller."""
    r, key = _angular_bins(X, Z, c, n_bins)
    n_groups = 1
    if groups is not None:
        labels, inverse = np.unique(groups, return_inverse=True)
        n_groups = labels.size
        key = inverse.reshape(-1) * n_bins + key
    # One stable sort, not a pass over every location per bin: each (group, bin) block keeps
    # its locations in record order.
    order = np.argsort(key, kind="stable")
    ends = np.cumsum(np.bincount(key, minlength=n_groups * n_bins))
    idx = []
    for lo, hi in zip(np.concatenate([[0], ends[:-1]]), ends, strict=True):
        if hi - lo < min_count:
            continue
        m = order[lo:hi]
        rq = np.quantile(r[m], q)
        idx.append(m[np.argmin(np.abs(r[m] - rq))])
    return np.asarray(idx, int), r


def _envelope(res, groups, floor):
    """Which points lie on their group's outer envelope: within max(3σ, ``floor``) of the
    group's 90th-percentile residual, σ the robust scale of its upper half. Bins where a group
    stops short of the wall (the fines' core) fall well inside and are left out."""
    keep = np.zeros(res.size, bool)
    for g in np.unique(groups):
        m = groups == g
        r = res[m]
        top = r[r >= np.median(r)]
        sigma = 1.4826 * float(np.median(np.abs(top - np.median(top))))
        keep[m] = r > np.percentile(r, 90) - max(3.0 * sigma, floor)
    return keep


def _circle_gn(px, pz, c, wr, fit_radius, *, groups=None, n_iter=10):
    """Gauss-Newton for a circle through points (px, pz) at radii ``wr`` about ``c``: the
    centre, and with ``fit_radius`` one common radius too, over the points on their group's
    outer envelope (:func:`_envelope`, re-selected as the fit moves). Returns (centre, radius
    or None, robust scale of the kept residuals)."""
    c, r = np.asarray(c, float), float(np.mean(wr)) if fit_radius else None
    groups = np.zeros(px.size, int) if groups is None else np.asarray(groups)
    floor = 1e-3 * float(np.mean(wr))
    use = np.ones(px.size, bool)
    for _ in range(n_iter):
        dist = np.hypot(px - c[0], pz - c[1])
        res = dist - (r if fit_radius else wr)
        use = _envelope(res, groups, floor)
        if use.sum() < 3 + int(fit_radius):
            break
        cols = [-(px - c[0]) / dist, -(pz - c[1]) / dist]
        if fit_radius:
            cols.append(-np.ones(px.size))
        step, *_ = np.linalg.lstsq(np.stack(cols, 1)[use], -res[use], rcond=None)
        c = c + step[:2]
        if fit_radius:
            r += step[2]
        if np.hypot(*step[:2]) < 1e-9 * floor:
            break
    res = np.hypot(px - c[0], pz - c[1]) - (r if fit_radius else wr)
    scale = 1.4826 * float(np.median(np.abs(res[use] - np.median(res[use]))))
    return c, r, scale


def _wall_scale(X, Z, c, wall_radius, radius, *, n_bins=48, q=0.995):
    """Robust scale (m) of the outermost locations' distances from their wall radii about
    ``c``, one-sided: bins well inside the wall (tracers that stop short of it) are dropped."""
    idx, r = _wall_points(X, Z, c, None, n_bins, q, min_count=20)
    idx = idx[r[idx] > 0.85 * radius]
    if idx.size < 5:
        return math.inf
    res = r[idx] - np.broadcast_to(wall_radius, np.shape(X))[idx]
    use = np.ones(idx.size, bool)
    for _ in range(10):
        scale = 1.4826 * float(np.median(np.abs(res[use] - np.median(res[use]))))
        new = res > np.median(res[use]) - max(3.0 * scale, 1e-4 * radius)
        if new.sum() < 5 or np.array_equal(new, use):
            break
        use = new
    return max(scale, float(abs(np.median(res[use]))))


def wall_circle(X, Z, radius, diameter, c0, *, groups=None, fit_centre=True, n_bins=48, q=0.995):
    """Centre (m) of the drum wall through the outermost locations, and the tracer diameter of
    each group (m): a tracer's centre stays d/2 inside the wall of radius ``radius``.
    ``diameter``: one value or one per location, NaN where unknown (per ``groups``, default
    one group). Per angular bin and group, the location at the ``q`` quantile of the distance;
    bins away from the wall are dropped. The centre comes from the groups of known diameter;
    with none known, from the group whose outermost locations lie closest to one circle (its
    radius fitted too). Each unknown group's wall radius is then the 90th percentile of its
    bins' distances, so that bins where it stops short of the wall (the fines' core) do not
    count. Returns (centre, {group: d}), d NaN where a group reaches the wall in fewer than 4
    bins or the gap exceeds 0.15 R. Location noise carries the outermost locations further
    out, so noisy data give too small a d."""
    c = np.asarray(c0, float)
    d = np.broadcast_to(np.asarray(diameter, float), np.shape(X))
    groups = np.zeros(np.shape(X), int) if groups is None else np.asarray(groups)
    unknown = sorted(set(np.unique(groups[~np.isfinite(d)]).tolist()))
    for _ in range(3 if fit_centre else 1):
        idx, r = _wall_points(X, Z, c, groups, n_bins, q, min_count=50 if fit_centre else 20)
        idx = idx[r[idx] > 0.85 * radius]
        gi = groups[idx]
        if not fit_centre or idx.size < 5:
            break
        known = np.isfinite(d[idx])
        if known.sum() >= 5:
            c, _, _ = _circle_gn(
                X[idx][known], Z[idx][known], c, radius - 0.5 * d[idx][known], False
            )
            continue
        best = None
        for g in unknown:
            m = gi == g
            if m.sum() < 5:
                continue
            cg, _, scale = _circle_gn(X[idx][m], Z[idx][m], c, np.full(m.sum(), radius), True)
            if best is None or scale < best[1]:
                best = (cg, scale)
        if best is None:
            break
        c = best[0]
    idx, r = _wall_points(X, Z, c, groups, n_bins, q, min_count=20)
    idx = idx[r[idx] > 0.85 * radius]
    out = {}
    for g in unknown:
        rg = r[idx[groups[idx] == g]]
        dg = 2.0 * (radius - float(np.percentile(rg, 90))) if rg.size >= 4 else math.nan
        out[g] = math.nan if not math.isfinite(dg) or dg > 0.15 * radius else max(dg, 0.0)
    return (float(c[0]), float(c[1])), out


def wall_centre(X, Z, wall_radius, c0, *, n_bins=48, q=0.995, n_iter=5):
    """Centre (m) of the circle of radius ``wall_radius`` (R minus a tracer radius) through the
    outermost locations: see :func:`wall_circle`, with the diameter known."""
    c, _ = wall_circle(X, Z, wall_radius, 0.0, c0, n_bins=n_bins, q=q)
    return c
