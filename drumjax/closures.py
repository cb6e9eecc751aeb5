"""Closures for Eq. 1: percolation velocity v_p (Eq. 7-7b, 8c) and diffusivity D_y (Eq. 8-8e).

Sign convention. The paper writes v_p = v_p0 d_pl (du/dy). In the active layer u decreases with
depth (du/dy < 0), yet fines percolate *into* the bed (+y). Every closure here therefore takes
the shear-rate magnitude γ̇ = |∂u/∂y| and returns v_p >= 0, pointing into the bed. The flux of
fines is v_p C (1 - C).

Both closures carry a dimensionless prefactor (``prefactor``) so that they can be fitted.
SI units throughout (m, s, kg).
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = [
    "E_MIN",
    "PackingConstants",
    "Material",
    "number_ratio",
    "savage_lun_vp0",
    "solids_fraction",
    "average_diameter",
    "mean_free_path",
    "fluctuation_length",
    "ding_diffusion_coefficient",
    "SavageLunPercolation",
    "SchlickPercolation",
    "Closure",
    "Percolation",
    "Diffusion",
    "PERCOLATIONS",
    "DIFFUSIONS",
    "DingDiffusion",
    "FanDiffusion",
]

#: Minimum void-diameter ratio E_m = 2/√3 - 1 ≈ 0.1547: the critical size ratio for spontaneous
#: percolation (Savage & Lun 1988; Bridgwater et al. 1985).
E_MIN = 2.0 / math.sqrt(3.0) - 1.0


#: The default M/N: Eq. 8c gives ν_s = 0.6 for a monodisperse bed (see PackingConstants).
M_OVER_N = (1.0 / 0.9 - 1.0) / 0.16


class PackingConstants(eqx.Module):
    """Savage-Lun packing constants (dimensionless).

    We could not find Savage & Lun's (1988) own values. The defaults are chosen so that a
    monodisperse bed has the solids fraction of Eq. 8c equal to 0.6 (random loose packing of
    glass beads): with σ = 1, Eq. 8c gives ν_s = 2 / (3 k_LT (1 + (M/N) Ē² / k_AV)), so
    k_LT = 1, k_AV = 1, Ē = 0.4 and M/N = (1/0.9 - 1)/0.16 = 0.6944.
    """

    m_over_n: jax.Array = eqx.field(converter=jnp.asarray, default=M_OVER_N)
    k_av: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)
    k_lt: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)
    e_bar: jax.Array = eqx.field(converter=jnp.asarray, default=0.4)


class Material(eqx.Module):
    """A binary mixture of small (fines) and large spheres of one material density.

    Attributes (SI): d_small, d_large (m); fines_fraction C_f0 (volume fraction of small
    particles in the solids); particle_density ρ_p (kg/m³); restitution e_p; friction μ_p
    (kinetic, particle-particle); drag_coefficient C_D and fluid_density ρ_f (kg/m³) of the
    interstitial fluid (air by default); packing constants.
    """

    d_small: jax.Array = eqx.field(converter=jnp.asarray)
    d_large: jax.Array = eqx.field(converter=jnp.asarray)
    fines_fraction: jax.Array = eqx.field(converter=jnp.asarray)
    particle_density: jax.Array = eqx.field(converter=jnp.asarray, default=2900.0)
    restitution: jax.Array = eqx.field(converter=jnp.asarray, default=0.9)
    friction: jax.Array = eqx.field(converter=jnp.asarray, default=0.15)
    drag_coefficient: jax.Array = eqx.field(converter=jnp.asarray, default=0.44)
    fluid_density: jax.Array = eqx.field(converter=jnp.asarray, default=1.2)
    packing: PackingConstants = eqx.field(default_factory=PackingConstants)

    @property
    def size_ratio(self):
        """σ = d_ps / d_pl."""
        return self.d_small / self.d_large

    @property
    def number_ratio(self):
        """η, number of small per large particle at the bed-mean composition C_f0."""
        return number_ratio(self.fines_fraction, self.size_ratio)

    @property
    def solids_fraction(self):
        """ν_s of the mixture (Eq. 8c)."""
        return solids_fraction(self.size_ratio, self.number_ratio, self.packing)

    @property
    def bulk_density(self):
        """Bulk density ρ = ν_s ρ_p (kg/m³), the ρ of Eq. 13-20."""
        return self.solids_fraction * self.particle_density

    @property
    def average_diameter(self):
        """d_av (m, Eq. 8b)."""
        return average_diameter(self.d_large, self.size_ratio, self.number_ratio)


def number_ratio(c, sigma):
    """Number ratio η of small to large particles for small-particle volume fraction c."""
    c = jnp.asarray(c)
    return c / (sigma**3 * (1.0 - c))


def _void_term(E, e_bar):
    return (E + e_bar - E_MIN + 1.0) * jnp.exp(-(E - E_MIN) / (e_bar - E_MIN))


def savage_lun_vp0(sigma, eta, packing: PackingConstants | None = None):
    """Dimensionless percolation coefficient v_p0 (Eq. 7a, with ΔE from Eq. 7b).

    E_b is clamped at E_m: a small particle that is below the critical size ratio finds every
    void large enough, so its capture probability stops growing.
    """
    p = PackingConstants() if packing is None else packing
    E_a = (1.0 + eta) / (1.0 + eta * sigma)
    E_b = jnp.maximum((1.0 + eta) * sigma / (1.0 + eta * sigma), E_MIN)
    dE = _void_term(E_b, p.e_bar) - _void_term(E_a, p.e_bar)
    geom = (1.0 + eta) * (1.0 + eta * sigma**2) / (1.0 + eta * sigma) ** 2
    num = 4.0 * p.k_lt**2 * p.m_over_n * (1.0 + eta * sigma)
    den = jnp.pi * (1.0 + eta) * (1.0 + eta * sigma**3) * (geom + p.e_bar**2 / p.k_av * p.m_over_n)
    return num / den * dE


def solids_fraction(sigma, eta, packing: PackingConstants | None = None):
    """Solids volume fraction ν_s of the mixture (Eq. 8c)."""
    p = PackingConstants() if packing is None else packing
    ratio = (1.0 + eta * sigma) ** 2 / ((1.0 + eta) * (1.0 + eta * sigma**2))
    num = 2.0 * (1.0 + eta) * (1.0 + eta * sigma**3)
    den = (
        3.0
        * p.k_lt
        * (1.0 + p.m_over_n * p.e_bar**2 / p.k_av * ratio)
        * (1.0 + eta * sigma**2)
        * (1.0 + eta * sigma)
    )
    return num / den


def average_diameter(d_large, sigma, eta):
    """Number-averaged diameter d_av = d_pl (1 + ησ)/(1 + η) (m, Eq. 8b)."""
    return d_large * (1.0 + eta * sigma) / (1.0 + eta)


def mean_free_path(nu_s, d_av):
    """Mean free path λ ≈ s = ((π/(3 ν_s))^(1/3) - 1) d_av (m, Eq. 8a, as printed)."""
    return ((jnp.pi / (3.0 * nu_s)) ** (1.0 / 3.0) - 1.0) * d_av


def fluctuation_length(d_av, s, restitution, friction, drag_coefficient, fluid_density, *, rho_p):
    """Shen-Ackermann length l_p (m, Eq. 8e) with v' = l_p |du/dy| (Eq. 8d)."""
    e, mu = restitution, friction
    num = (1.0 + e) * (0.05 + 0.08 * mu) * d_av**2 * (1.0 + s / d_av)
    den = (
        1.5 * drag_coefficient * fluid_density / ((d_av / s) * rho_p)
        + (1.0 - e**2) / 8.0
        + mu * (1.0 + e) / (2.0 * jnp.pi)
        - mu**2 * (1.0 + e) ** 2 / 8.0
    )
    return jnp.sqrt(num / den)


def ding_diffusion_coefficient(material: Material):
    """K (m²) such that D_y = K |du/dy|: K = ½ λ l_p (Eq. 8, 8a, 8b, 8d, 8e)."""
    d_av = material.average_diameter
    s = mean_free_path(material.solids_fraction, d_av)
    lp = fluctuation_length(
        d_av,
        s,
        material.restitution,
        material.friction,
        material.drag_coefficient,
        material.fluid_density,
        rho_p=material.particle_density,
    )
    return 0.5 * s * lp


class Closure(eqx.Module):
    """A shear-driven closure q = c γ̇: ``coefficient()`` is c, scaled by the dimensionless
    ``prefactor``, of the ``material``."""

    name: ClassVar[str]
    material: eqx.AbstractVar[Material]
    prefactor: eqx.AbstractVar[jax.Array]

    @abc.abstractmethod
    def coefficient(self):
        """q / γ̇ (SI)."""

    def __call__(self, shear_rate):
        return self.coefficient() * shear_rate


class Percolation(Closure):
    """A percolation closure v_p = c γ̇ (m/s), c in m, k_p the prefactor (Eq. 7). Subclasses are
    registered in :data:`PERCOLATIONS`."""


class Diffusion(Closure):
    """A diffusion closure D = K γ̇ (m²/s), K in m², k_D the prefactor (Eq. 8). Subclasses are
    registered in :data:`DIFFUSIONS`."""


class SavageLunPercolation(Percolation):
    """v_p = k_p v_p0 d_pl γ̇ (m/s, Eq. 7), evaluated at the bed-mean number ratio."""

    name: ClassVar[str] = "savage_lun"
    material: Material
    prefactor: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)

    def coefficient(self):
        """v_p / γ̇ (m)."""
        m = self.material
        return self.prefactor * savage_lun_vp0(m.size_ratio, m.number_ratio, m.packing) * m.d_large


class SchlickPercolation(Percolation):
    """v_p = k_p 0.26 d_s ln(d_l/d_s) γ̇ (m/s; Schlick et al. 2015).

    Schlick's velocity of the small species is S γ̇ (1 - c); the (1 - c) is the one already in
    the flux v_p C (1 - C) of Eq. 1, so it is not repeated here.
    """

    name: ClassVar[str] = "schlick"
    material: Material
    prefactor: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)
    constant: float = eqx.field(static=True, default=0.26)

    def coefficient(self):
        m = self.material
        return self.prefactor * self.constant * m.d_small * jnp.log(m.d_large / m.d_small)


class DingDiffusion(Diffusion):
    """D_y = k_D ½ λ l_p γ̇ (m²/s, Eq. 8-8e)."""

    name: ClassVar[str] = "ding"
    material: Material
    prefactor: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)

    def coefficient(self):
        return self.prefactor * ding_diffusion_coefficient(self.material)


class FanDiffusion(Diffusion):
    """D = k_D 0.042 γ̇ d̄² (m²/s; Fan et al. 2014), d̄ the volume-weighted mean diameter
    C_f0 d_s + (1 - C_f0) d_l."""

    name: ClassVar[str] = "fan"
    material: Material
    prefactor: jax.Array = eqx.field(converter=jnp.asarray, default=1.0)
    constant: float = eqx.field(static=True, default=0.042)

    def coefficient(self):
        m = self.material
        d_bar = m.fines_fraction * m.d_small + (1.0 - m.fines_fraction) * m.d_large
        return self.prefactor * self.constant * d_bar**2


#: The percolation closures by their config name ([closures] percolation).
PERCOLATIONS = {c.name: c for c in (SavageLunPercolation, SchlickPercolation)}
#: The diffusion closures by their config name ([closures] diffusion).
DIFFUSIONS = {c.name: c for c in (DingDiffusion, FanDiffusion)}
