"""Face values for the advective fluxes of Eq. 1, as small modules chosen by object.

Every scheme gives the upwinded value of C at the interior faces along one grid direction.
The κ = 1/3 schemes are third order on a uniform grid; the first and last faces of a line and
the faces next to the interface fall back to the upwind cell (first order), where no second
upwind cell exists in the same region.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

__all__ = [
    "AbstractScheme",
    "Upwind",
    "Kappa",
    "Limited",
    "Hybrid",
    "SCHEMES",
    "kappa13",
    "kappa13_limited",
    "fitted_flux",
    "bernoulli",
]

LIMITER_EPS = 1e-8


def kappa13(c_up, c_upup, c_down):
    """Unlimited κ = 1/3 upwind-biased face value (third order on a uniform grid)."""
    return c_up + (c_up - c_upup) / 6.0 + (c_down - c_up) / 3.0


def kappa13_limited(c_up, c_upup, c_down):
    """κ = 1/3 face value with a smooth van Albada switch s = (2ab + ε)/(a² + b² + ε), a and b
    the upwind and downwind differences: s = 1 (the unlimited value) where the data are smooth,
    s -> 0 (first order) at extrema, so no new over- or undershoots."""
    a = c_up - c_upup
    b = c_down - c_up
    sw = (2.0 * a * b + LIMITER_EPS) / (a * a + b * b + LIMITER_EPS)
    sw = 0.5 * (sw + jnp.sqrt(sw * sw + LIMITER_EPS))
    k = 1.0 / 3.0
    return c_up + 0.25 * sw * ((1.0 - k * sw) * a + (1.0 + k * sw) * b)


def bernoulli(z):
    """B(z) = z / (eᶻ - 1), with its series near 0."""
    small = jnp.abs(z) < 1e-6
    zs = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0 - 0.5 * z + z**2 / 12.0, zs / jnp.expm1(zs))


def fitted_flux(c_upper, c_lower, d_face, dy, pe):
    """Exponentially fitted percolation-diffusion flux into the bed (m/s) across a face:
    (D/Δy)[B(-Pe) C_u (1 - C_l) - B(Pe) C_l (1 - C_u)], zero on the logistic profile."""
    return (
        d_face
        / dy
        * (bernoulli(-pe) * c_upper * (1 - c_lower) - bernoulli(pe) * c_lower * (1 - c_upper))
    )


class AbstractScheme(eqx.Module):
    """Upwinded face values; ``halfwidth`` is the stencil reach along a line (cells)."""

    halfwidth: eqx.AbstractClassVar[int]
    name: eqx.AbstractClassVar[str]

    def face(self, c_up, c_upup, c_down, limited):
        """Face value from the upwind, second-upwind and downwind cells; ``limited`` marks the
        faces where a limiter is wanted (used by :class:`Hybrid`)."""
        raise NotImplementedError

    def face_values(self, c, flux, axis, same_region=None, limit_mask=None):
        """Upwinded values at the interior faces along ``axis`` (faces between k-1 and k).
        ``same_region`` (lo_ok, hi_ok) marks faces whose second upwind cell lies in the same
        region; elsewhere the face is first order."""
        cm = jnp.moveaxis(c, axis, 0)
        n = cm.shape[0]
        left, right = cm[:-1], cm[1:]
        fm = jnp.moveaxis(flux, axis, 0)
        if self.halfwidth == 1:
            return jnp.moveaxis(jnp.where(fm > 0, left, right), 0, axis)
        shape = (-1,) + (1,) * (cm.ndim - 1)
        pad_lo = jnp.concatenate([cm[:1], cm[:-2]], axis=0)  # cell k-2 (edge: k-1)
        pad_hi = jnp.concatenate([cm[2:], cm[-1:]], axis=0)  # cell k+1 (edge: k)
        lim = False if limit_mask is None else limit_mask
        fl = self.face(left, pad_lo, right, lim)
        fr = self.face(right, pad_hi, left, lim)
        k = jnp.arange(1, n)
        # At the first/last face there is no second upwind cell: first order there.
        fl = jnp.where((k == 1).reshape(shape), left, fl)
        fr = jnp.where((k == n - 1).reshape(shape), right, fr)
        if same_region is not None:
            lo_ok, hi_ok = (m.reshape(shape) for m in same_region)
            fl = jnp.where(lo_ok, fl, left)
            fr = jnp.where(hi_ok, fr, right)
        return jnp.moveaxis(jnp.where(fm > 0, fl, fr), 0, axis)

    def to_dict(self) -> dict:
        return {"kind": self.name}


class Upwind(AbstractScheme):
    """First-order upwind: the paper's Eq. 11 in conservative form (very diffusive)."""

    halfwidth: ClassVar[int] = 1
    name: ClassVar[str] = "upwind"

    def face(self, c_up, c_upup, c_down, limited):
        return c_up


class Kappa(AbstractScheme):
    """Unlimited κ = 1/3 everywhere (default: the most accurate and fastest on the streamline
    grid; undershoots slightly on coarse grids)."""

    halfwidth: ClassVar[int] = 2
    name: ClassVar[str] = "kappa"

    def face(self, c_up, c_upup, c_down, limited):
        return kappa13(c_up, c_upup, c_down)


class Limited(AbstractScheme):
    """κ = 1/3 with the smooth van Albada limiter everywhere (bounded, most diffusive)."""

    halfwidth: ClassVar[int] = 2
    name: ClassVar[str] = "limited"

    def face(self, c_up, c_upup, c_down, limited):
        return kappa13_limited(c_up, c_upup, c_down)


class Hybrid(AbstractScheme):
    """κ = 1/3, limited in the passive region only. There nothing diffuses, so the
    jump in C that the interface sends round the closed streamlines needs the limiter; in the
    active layer diffusion keeps C smooth and the unlimited value is kept."""

    halfwidth: ClassVar[int] = 2
    name: ClassVar[str] = "hybrid"

    def face(self, c_up, c_upup, c_down, limited):
        return jnp.where(
            limited, kappa13_limited(c_up, c_upup, c_down), kappa13(c_up, c_upup, c_down)
        )


#: Configuration names of the schemes (the I/O boundary maps names to objects here only).
SCHEMES = {cls.name: cls for cls in (Hybrid, Kappa, Limited, Upwind)}
