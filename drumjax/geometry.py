"""Drum cross-section geometry: chord, bed depth, loading (Eq. 16), Froude number, frames.

Bed frame (the paper's Fig. 1/2): x runs along the flat free surface from the upper end of the
chord (x = 0) down to the lower end (x = 2L); y is the depth into the bed, normal to the surface.
The drum centre sits at (x, y) = (L, -h). All lengths in metres, angles in radians.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = [
    "DrumGeometry",
    "central_angle_from_fill",
    "froude_number",
    "rpm_to_omega",
    "bed_to_lab",
    "lab_to_bed",
    "bed_basis",
]

G_DEFAULT = 9.81


def _newton_theta(th, target):
    return th - (th - jnp.sin(th) - target) / (1.0 - jnp.cos(th))


@jax.custom_jvp
def _central_angle(fill):
    fill = jnp.asarray(fill, dtype=float)
    target = 2.0 * jnp.pi * fill
    # Start from the inverted small-angle series of θ - sin θ = θ³/6 - θ⁵/120: within 4e-4
    # (relative) of the root for every f < 0.5, so four Newton steps reach round-off (measured
    # ≤ 6e-16 for 0.01 ≤ f < 0.5), where 60 from θ = π were run before. Unrolled, as a fixed
    # count needs no loop (it did not change a fit's compile time measurably).
    s = jnp.cbrt(6.0 * target)
    th = s * (1.0 + s**2 / 60.0)
    for _ in range(4):
        th = _newton_theta(th, target)
    return th


@_central_angle.defjvp
def _central_angle_jvp(primals, tangents):
    (fill,), (dfill,) = primals, tangents
    th = _central_angle(fill)
    return th, 2.0 * jnp.pi * dfill / (1.0 - jnp.cos(th))


@jax.jit
def central_angle_from_fill(fill):
    """Central angle θ (rad) subtended by the bed surface chord for volumetric fill f < 0.5.

    Solves (θ - sin θ) / (2π) = f by Newton's method; the derivative is implicit.
    """
    return _central_angle(fill)


def rpm_to_omega(rpm):
    """Angular speed ω (rad/s) from revolutions per minute."""
    return jnp.asarray(rpm, dtype=float) * (2.0 * jnp.pi / 60.0)


def froude_number(omega, radius, g=G_DEFAULT):
    """Rotational Froude number Fr = ω² R / g (dimensionless)."""
    return omega**2 * radius / g


class DrumGeometry(eqx.Module):
    """A drum of radius R (m) holding a volumetric fill f (fraction of the cross-section, < 0.5)."""

    radius: jax.Array
    fill: jax.Array

    def __init__(self, radius, fill):
        self.radius = jnp.asarray(radius, dtype=float)
        self.fill = jnp.asarray(fill, dtype=float)

    @classmethod
    def from_h(cls, radius, h):
        """Geometry from R and the centre-to-surface distance h (m)."""
        radius = jnp.asarray(radius, dtype=float)
        theta = 2.0 * jnp.arccos(jnp.asarray(h, dtype=float) / radius)
        return cls(radius, (theta - jnp.sin(theta)) / (2.0 * jnp.pi))

    @property
    def central_angle(self):
        """Central angle θ (rad) subtended by the surface chord."""
        return central_angle_from_fill(self.fill)

    @property
    def half_chord(self):
        """Half-chord length L = R sin(θ/2) (m)."""
        return self.radius * jnp.sin(0.5 * self.central_angle)

    @property
    def h(self):
        """Shortest distance from the drum centre to the bed surface, h = R cos(θ/2) (m)."""
        return self.radius * jnp.cos(0.5 * self.central_angle)

    @property
    def bed_area(self):
        """Bed cross-section area R² arcsin(L/R) - L h = M_L/ρ (m², Eq. 16)."""
        L, h, R = self.half_chord, self.h, self.radius
        return R**2 * jnp.arcsin(L / R) - L * h

    def loading(self, bulk_density):
        """Drum loading per unit length M_L = ρ [R² arcsin(L/R) - L h] (kg/m, Eq. 16)."""
        return bulk_density * self.bed_area

    def bed_depth(self, x):
        """Bed depth H_w(x) = sqrt(R² - (x - L)²) - h from surface to wall, normal to it (m)."""
        x = jnp.asarray(x, dtype=float)
        L = self.half_chord
        # Clip so that x exactly at a chord end gives 0 and not NaN from round-off.
        inside = jnp.clip(self.radius**2 - (x - L) ** 2, self.h**2, None)
        return jnp.sqrt(inside) - self.h

    def radius_at(self, x, y):
        """Distance r (m) of bed-frame point (x, y) from the drum centre."""
        return jnp.sqrt((x - self.half_chord) ** 2 + (y + self.h) ** 2)

    def froude(self, omega, g=G_DEFAULT):
        """Fr = ω² R / g for this drum."""
        return froude_number(omega, self.radius, g)


def bed_basis(repose_angle, sense=1):
    """Lab-frame unit vectors (e_x, e_y) of the bed frame; each is an array [X, Z].

    The lab transverse plane has X horizontal and Z up. ``sense`` is +1 for counter-clockwise
    rotation seen with X to the right and Z up (the bed rises on the +X side), -1 for clockwise.
    e_x points down the free surface, which is inclined at the dynamic repose angle ξ (rad);
    e_y points into the bed.
    """
    c, s = jnp.cos(repose_angle), jnp.sin(repose_angle)
    e_x = jnp.stack([-sense * c, -s])
    e_y = jnp.stack([sense * s, -c])
    return e_x, e_y


def bed_to_lab(x, y, geometry: DrumGeometry, repose_angle, centre=(0.0, 0.0), sense=1):
    """Map bed-frame (x, y) (m) to lab-frame (X, Z) (m) for a drum centred at ``centre``."""
    e_x, e_y = bed_basis(repose_angle, sense)
    dx = jnp.asarray(x) - geometry.half_chord
    dy = jnp.asarray(y) + geometry.h
    X = centre[0] + dx * e_x[0] + dy * e_y[0]
    Z = centre[1] + dx * e_x[1] + dy * e_y[1]
    return X, Z


def lab_to_bed(X, Z, geometry: DrumGeometry, repose_angle, centre=(0.0, 0.0), sense=1):
    """Map lab-frame (X, Z) (m) to bed-frame (x, y) (m); inverse of :func:`bed_to_lab`."""
    e_x, e_y = bed_basis(repose_angle, sense)
    pX = jnp.asarray(X) - centre[0]
    pZ = jnp.asarray(Z) - centre[1]
    x = geometry.half_chord + pX * e_x[0] + pZ * e_x[1]
    y = -geometry.h + pX * e_y[0] + pZ * e_y[1]
    return x, y
