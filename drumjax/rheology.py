"""The flowing layer's rheology: the surface velocity u_s(x) that a shear-rate law and Eq. 5's
mass balance give together, from dimensionless constants that carry to any drum and bead size.

The layer shears from u_s at the free surface to the bed's -W = -ω(h+δ) at y = δ (Eq. 9a-9c),
so its mean shear rate is γ̄ = (u_s + W)/δ. In the inertial number of the μ(I) rheology (Jop,
Forterre & Pouliquen 2006), I = γ̇ d / √(P/ρ_s) with the lithostatic P = ρ_s φ g cosξ δ at
the base, a layer at a given I shears at γ̇ ∝ √(g cosξ δ)/d. The law here is

    γ̄ √(d / (g cosξ)) = c (δ/d)^β,

with c and β dimensionless: β = 1/2 is that μ(I) scaling (I constant along the layer), β = 0
a constant shear rate c √(g cosξ/d). With a μ(I) friction law (:class:`FrictionLaw`) the law
is anchored at mid-chord, γ̄ = I(ξ) √(g cosξ δ_L)/d (δ/δ_L)^β with δ_L = δ(L) and I(ξ) the
inertial number at which μ(I) = tan ξ: Eq. 6 at mid-chord, where the layer neither
accelerates nor turns, balances gravity by basal friction, so the measured ξ sets the shear
rate there, and β how it varies along the chord.

In the groups u/√(gd), δ/d and q/(d√(gd)) the law reads
u_s/√(gd) = c √cosξ (δ/d)^{β+1} - W/√(gd), so two drums in Froude similarity, (R, d, ω) and
(λR, λd, ω/√λ), have the same dimensionless layer. With Eq. 5's δ(u_s) (Eq. 10c) it is a
scalar root in δ at each x, solved by bracketed Newton. d is the mixture's volume-weighted
mean diameter (:func:`mixture_diameter`). SI units throughout.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .geometry import G_DEFAULT

__all__ = [
    "LayerRheology",
    "FrictionLaw",
    "ReposeAngleLaw",
    "mixture_diameter",
    "rotation_number",
    "I_ZERO",
]

#: I_0 of the μ(I) law, Jop, Forterre & Pouliquen (2006)'s value for glass beads: only the
#: ratio I_0/(μ_2 - μ_s) is identified by the layer's shear rate, so I_0 is held.
I_ZERO = 0.279


class FrictionLaw(eqx.Module):
    """μ(I) = μ_s + (μ_2 - μ_s)/(1 + I_0/I) (Jop, Forterre & Pouliquen 2006): the friction
    coefficient of the flowing layer at inertial number I. ``static`` μ_s and ``dynamic`` μ_2
    are tangents of friction angles (-)."""

    static: jax.Array
    dynamic: jax.Array
    i_zero: jax.Array

    def __init__(self, static, dynamic, i_zero=I_ZERO):
        self.static = jnp.asarray(static, dtype=float)
        self.dynamic = jnp.asarray(dynamic, dtype=float)
        self.i_zero = jnp.asarray(i_zero, dtype=float)

    def mu(self, inertial_number):
        """μ(I) (-)."""
        return self.static + (self.dynamic - self.static) / (1.0 + self.i_zero / inertial_number)

    def inertial_number(self, slope):
        """I at which μ(I) = tan ξ (-): Eq. 6 at mid-chord, where the layer neither accelerates
        nor turns (δ' = 0, x = L), balances gravity g sinξ δ by the basal friction μ g cosξ δ.
        Zero or below where tan ξ <= μ_s (no flow), infinite where tan ξ >= μ_2."""
        t = jnp.tan(slope)
        return self.i_zero * (t - self.static) / (self.dynamic - t)


def mixture_diameter(d_small, d_large, fines_fraction):
    """Volume-weighted mean diameter d = C_f d_s + (1 - C_f) d_L (m) of a binary mixture, the
    d of the layer's shear-rate law (as in Tripathi & Khakhar 2011's μ(I) for mixtures)."""
    return fines_fraction * d_small + (1.0 - fines_fraction) * d_large


def rotation_number(omega, diameter, gravity=G_DEFAULT):
    """ω √(d/g) (-): the drum's rotation rate in the grains' time √(d/g), the same for two drums
    in Froude similarity, (R, d, ω) and (λR, λd, ω/√λ)."""
    return omega * jnp.sqrt(diameter / gravity)


class ReposeAngleLaw(eqx.Module):
    """ξ where it is not measured: the mid-chord layer's inertial number as a power of the
    rotation number, I = exp(``log_coefficient``) (ω√(d/g))^``exponent``, and ξ = atan μ(I)
    (Eq. 6 at mid-chord, with the μ(I) ``friction`` law)."""

    friction: FrictionLaw
    log_coefficient: jax.Array
    exponent: jax.Array

    @classmethod
    def fit(cls, friction: FrictionLaw, rotation_numbers, slopes):
        """The law through conditions of measured ξ (rad) at ``rotation_numbers``: least squares
        in ln I against ln ω√(d/g), each I = I(ξ) (:meth:`FrictionLaw.inertial_number`)."""
        x = jnp.log(jnp.asarray(rotation_numbers, dtype=float))
        y = jnp.log(friction.inertial_number(jnp.asarray(slopes, dtype=float)))
        design = jnp.stack([jnp.ones_like(x), x], axis=1)
        coef = jnp.linalg.solve(design.T @ design, design.T @ y)
        return cls(friction, coef[0], coef[1])

    def inertial_number(self, rotation_number):
        """I of the mid-chord layer's base at ω√(d/g) (-)."""
        return jnp.exp(self.log_coefficient + self.exponent * jnp.log(rotation_number))

    def slope(self, rotation_number):
        """The dynamic repose angle ξ = atan μ(I) (rad) at ω√(d/g)."""
        return jnp.arctan(self.friction.mu(self.inertial_number(rotation_number)))


class LayerRheology(eqx.Module):
    """u_s(x) from the layer's mean shear rate (u_s + W)/δ = c √(g cosξ/d) (δ/d)^β and Eq. 5.

    Attributes: ``coefficient`` c (-), ``exponent`` β (-), ``diameter`` d (m), ``slope`` the
    repose angle ξ (rad), ``gravity`` g (m/s²); ``iterations`` of the root in δ (static).
    :meth:`with_friction` takes c from a μ(I) law at the drum's ξ instead of a constant.
    """

    coefficient: jax.Array
    exponent: jax.Array
    diameter: jax.Array
    slope: jax.Array
    gravity: jax.Array
    iterations: int = eqx.field(static=True, default=40)
    anchored: bool = eqx.field(static=True, default=False)

    def __init__(
        self,
        coefficient,
        exponent,
        diameter,
        slope,
        gravity=G_DEFAULT,
        *,
        iterations=40,
        anchored=False,
    ):
        self.coefficient = jnp.asarray(coefficient, dtype=float)
        self.exponent = jnp.asarray(exponent, dtype=float)
        self.diameter = jnp.asarray(diameter, dtype=float)
        self.slope = jnp.asarray(slope, dtype=float)
        self.gravity = jnp.asarray(gravity, dtype=float)
        self.iterations = int(iterations)
        self.anchored = bool(anchored)

    @classmethod
    def with_friction(cls, friction: FrictionLaw, exponent, diameter, slope, gravity=G_DEFAULT):
        """The law anchored at mid-chord with I(ξ), the inertial number at which μ(I) = tan ξ:
        γ̄ = I √(g cosξ δ_L)/d (δ/δ_L)^β, δ_L = δ(L), so that the layer's base at mid-chord has
        exactly that I (Eq. 6 there) and β shapes the shear rate along the chord."""
        return cls(
            friction.inertial_number(slope), exponent, diameter, slope, gravity, anchored=True
        )

    def local(self, flow):
        """The unanchored law that this one is in ``flow``: for an anchored law, c (δ_L/d)^{1/2-β}
        with δ_L the mid-chord depth of the law γ̄ = c √(g cosξ δ)/d (β = 1/2 there)."""
        if not self.anchored:
            return self
        L = flow.geometry.half_chord
        mid = LayerRheology(self.coefficient, 0.5, self.diameter, self.slope, self.gravity)
        d_mid = mid.depth(flow, L, flow.Lambda_at(L))
        c = self.coefficient * (d_mid / self.diameter) ** (0.5 - self.exponent)
        return LayerRheology(
            c, self.exponent, self.diameter, self.slope, self.gravity, iterations=self.iterations
        )

    def shear_rate(self, delta):
        """Mean shear rate γ̄ = c √(g cosξ/d) (δ/d)^β across a layer of depth δ (1/s)."""
        d = self.diameter
        ratio = jnp.maximum(delta, 1e-300) / d
        return (
            self.coefficient
            * jnp.sqrt(self.gravity * jnp.cos(self.slope) / d)
            * ratio**self.exponent
        )

    def inertial_number(self, delta, shear_rate):
        """I = γ̇ d / √(g cosξ δ) (-), the inertial number at the layer's base with P/ρ_s φ."""
        return (
            shear_rate
            * self.diameter
            / jnp.sqrt(self.gravity * jnp.cos(self.slope) * jnp.maximum(delta, 1e-300))
        )

    def _given(self, flow, x, delta):
        """u_s = γ̄ δ - W (m/s) of a layer of depth δ at x, before the floor."""
        return self.shear_rate(delta) * delta - flow.interface_speed(x, delta)

    def _excess(self, flow, x, lam, delta, u0):
        """G(δ) (m²): Eq. 5's residual times 6/ω with u_s = floor(γ̄(δ) δ - W(δ)), the floor at
        ``u0`` (m/s); zero where Eq. 5 and the law agree."""
        us = flow._floored(x, lam, self._given(flow, x, delta), u0)
        return flow._eq5_excess(x, lam, us, delta)

    def chord_value(self, flow, x, lam):
        """u_s(x) (m/s) before the flow's surface floor: γ̄ δ - W at the δ that solves Eq. 5 with
        the floored u_s, so that the flow's δ(x) is this law's."""
        law = self.local(flow)
        return law._given(flow, x, law.depth(flow, x, lam))

    def surface_and_depth(self, flow, x, lam):
        """(u_s (m/s) after the flow's floor, δ (m)) at x: the law's root δ and its u_s, read
        once, where solving Eq. 10c again with that u_s would give the same δ."""
        law = self.local(flow)
        zero = flow._zero_flow(x, lam)
        d = law.depth(flow, x, lam, zero)
        return flow._floored(x, lam, law._given(flow, x, d), zero[1]), d

    def depth(self, flow, x, lam, zero=None):
        """δ(x) (m) at which Eq. 5 and the shear-rate law agree: the root in [0, H_w] of
        G(δ) = Eq. 5's residual at u_s = floor(γ̄(δ) δ - W(δ)), increasing in δ for β > -1 and
        Λ > 1/3 (u_s then grows with δ, and Eq. 5's flux with u_s). ``zero``: Eq. 10a's depth
        (m), the start, and the floor's zero-shear u_s (m/s), ``flow._zero_flow``, if known."""
        if self.anchored:
            return self.local(flow).depth(flow, x, lam, zero)
        x = jnp.asarray(x, dtype=float)
        lam = jnp.broadcast_to(lam, x.shape)
        d0, u0 = flow._zero_flow(x, lam) if zero is None else zero

        # The iterations see constants only, so no derivative is traced through them; G is
        # Eq. 5 itself, not δ less Eq. 5's root, so no root is nested in the iteration.
        law, fl, xs, ls, us0, d0 = jax.lax.stop_gradient((self, flow, x, lam, u0, d0))
        hw = fl.geometry.bed_depth(xs)
        lo, hi = jnp.zeros_like(hw), hw

        def frozen(d):
            return law._excess(fl, xs, ls, d, us0)

        def step(_, state):
            d, lo, hi = state
            f, df = jax.jvp(frozen, (d,), (jnp.ones_like(d),))
            lo = jnp.where(f < 0, d, lo)
            hi = jnp.where(f >= 0, d, hi)
            newton = d - f / jnp.where(df > 0, df, 1.0)
            inside = (df > 0) & (newton > lo) & (newton < hi)
            return jnp.where(inside, newton, 0.5 * (lo + hi)), lo, hi

        d, _, _ = jax.lax.fori_loop(0, self.iterations, step, (jnp.clip(d0, lo, hi), lo, hi))
        # One Newton step from the gradient-stopped root: the root's value, the implicit
        # function's derivative.
        f, df = jax.jvp(lambda a: self._excess(flow, x, lam, a, u0), (d,), (jnp.ones_like(d),))
        return jnp.where(hw > 0, d - f / jnp.where(df > 0, df, 1.0), 0.0)
