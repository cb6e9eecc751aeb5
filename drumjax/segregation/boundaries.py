"""Boundary conditions at the free surface y = 0 for the percolation-diffusion flux of Eq. 1.

The wall carries no flux in every case: the passive region has D = v_p = 0, so nothing but
advection along the wall streamline reaches it (see docs/segregation.md).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .schemes import fitted_flux

__all__ = ["AbstractBoundary", "ZeroFlux", "Dirichlet", "BOUNDARIES"]


class AbstractBoundary(eqx.Module):
    """Surface flux into the bed (m²/s per column) and whether lost fines are returned."""

    name: eqx.AbstractClassVar[str]
    #: True when the condition removes fines, which are then returned uniformly over the bed
    #: so that the inventory C_f0 × area holds; that adds a dense rank-one Jacobian term.
    returns_lost_fines: eqx.AbstractClassVar[bool]

    def surface_flux(self, c_top, d_top, h_top, ell_inv, dx):
        """Flux into the bed through each column's surface face, shape (nx,)."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        return {"kind": self.name}


class ZeroFlux(AbstractBoundary):
    """No fines cross the free surface (default)."""

    name: ClassVar[str] = "zero_flux"
    returns_lost_fines: ClassVar[bool] = False

    def surface_flux(self, c_top, d_top, h_top, ell_inv, dx):
        return jnp.zeros_like(c_top)


class Dirichlet(AbstractBoundary):
    """The paper's Eq. 9, C = 0 at y = 0: the fitted flux between the boundary value and the
    first cell, over the distance h to its centre, with that cell's D (Eq. 9 is a real sink
    only where D(0) > 0, i.e. for Eq. 10b; see docs/segregation.md)."""

    name: ClassVar[str] = "dirichlet"
    returns_lost_fines: ClassVar[bool] = True

    def surface_flux(self, c_top, d_top, h_top, ell_inv, dx):
        return fitted_flux(0.0, c_top, d_top, h_top, ell_inv * h_top) * dx


#: Configuration names of the boundary conditions.
BOUNDARIES = {cls.name: cls for cls in (ZeroFlux, Dirichlet)}
