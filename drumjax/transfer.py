"""Laws that carry a calibration to a drum condition it was not fitted on.

The surface velocity at mid-chord, u_m, is written as a power law of the volume flux that the
rigidly turning passive region returns across the mid-chord, q = ω L² / 2 (m²/s; by Eq. 5 it
equals the active layer's flux there). q carries the drum speed, radius and fill in one
kinematic variable, so a law fitted across conditions predicts u_m at a new one. The shape
along the chord is the paper's Fig. 9 curve. The closure prefactors k_D and k_p may follow
power laws in the rotational Froude number Fr = ω²R/g (:func:`froude_factor`). SI units
throughout.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .geometry import DrumGeometry, froude_number
from .profiles import PaperSurfaceVelocity

__all__ = ["SurfaceVelocityLaw", "Q_REF_M2_S", "FILL_REF", "FROUDE_REF", "froude_factor"]

#: Reference flux of the law (m²/s): a 0.1 m drum at about 10 rpm and a quarter fill.
Q_REF_M2_S = 1.0e-3
#: Reference fill fraction of the law's optional fill factor.
FILL_REF = 0.25
#: Reference Froude number of the prefactor laws (a 0.1 m drum at about 13 rpm).
FROUDE_REF = 0.01


def froude_factor(geometry: DrumGeometry, omega, exponent):
    """(Fr / Fr_ref)^a with Fr = ω²R/g (-): the factor by which a closure prefactor fitted as
    k (Fr/Fr_ref)^a changes with the drum speed and radius."""
    return (froude_number(omega, geometry.radius) / FROUDE_REF) ** exponent


class SurfaceVelocityLaw(eqx.Module):
    """u_m = u_ref (q / q_ref)^b (f / f_ref)^c with q = ω L²/2 (m/s): u_ref (m/s) is u_m at
    q = q_ref and f = f_ref, b the flux exponent and c an extra fill exponent (often 0)."""

    u_ref: jax.Array
    exponent: jax.Array
    fill_exponent: jax.Array

    def __init__(self, u_ref, exponent, fill_exponent=0.0):
        self.u_ref = jnp.asarray(u_ref, dtype=float)
        self.exponent = jnp.asarray(exponent, dtype=float)
        self.fill_exponent = jnp.asarray(fill_exponent, dtype=float)

    @staticmethod
    def flux(geometry: DrumGeometry, omega):
        """q = ω L² / 2 (m²/s), the passive region's return flux across the mid-chord."""
        return 0.5 * omega * geometry.half_chord**2

    def u_m(self, geometry: DrumGeometry, omega):
        """Mid-chord surface velocity u_m (m/s) at this geometry and ω (rad/s)."""
        q = self.flux(geometry, omega)
        return (
            self.u_ref
            * (q / Q_REF_M2_S) ** self.exponent
            * (geometry.fill / FILL_REF) ** self.fill_exponent
        )

    def surface_velocity(self, geometry: DrumGeometry, omega) -> PaperSurfaceVelocity:
        """u_s(x): u_m from the law times the Fig. 9 shape."""
        return PaperSurfaceVelocity(self.u_m(geometry, omega))
