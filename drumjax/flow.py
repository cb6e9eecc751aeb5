"""Bulk flow: thin active layer (Eq. 10/10a, 10b/10c) over a rigidly rotating passive region.

The flow is built on a stream function ψ(x, y) with u = ∂ψ/∂y and v = -∂ψ/∂x:
ψ = ∫₀^y u dy' in the active layer and ψ = ω (R² - r²)/2 in the passive region. ψ vanishes on
the free surface and on the wall and is continuous at y = δ because δ satisfies Eq. 5, so any
flux computed as a difference of ψ is exactly divergence-free. SI units throughout.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .geometry import G_DEFAULT, DrumGeometry
from .profiles import Profile, as_profile

__all__ = ["FlowModel", "FlowError", "make_flow", "check_flow"]


class FlowError(InputError):
    """Raised when a flow specification is physically invalid."""


def _safe(d):
    return jnp.where(d > 0, d, 1.0)


class FlowModel(eqx.Module):
    """Active-layer flow in a rolling drum.

    Attributes:
        geometry: the drum and fill.
        omega: drum angular speed ω (rad/s), a magnitude; the bed frame fixes the sense.
        Lambda: Λ(s) = α/δ, the relative flow-reversal depth, as a profile of s = x/(2L).
        surface_velocity: u_s(s) (m/s) for Eq. 10b/10c, or None for the low-speed Eq. 10/10a.
        surface_floor: when True, u_s is raised smoothly to at least the zero-surface-shear
            value of Eq. 10 (:meth:`zero_shear_surface_velocity`), so the velocity maximum
            stays at the surface; when False, :func:`check_flow` rejects a u_s below it.
    """

    geometry: DrumGeometry
    omega: jax.Array
    Lambda: Profile
    surface_velocity: Profile | None = None
    surface_floor: bool = eqx.field(static=True, default=False)

    @property
    def low_speed(self) -> bool:
        """True for the du/dy = 0 surface condition (Eq. 10, 10a)."""
        return self.surface_velocity is None

    def s(self, x):
        """Normalised chord position x/(2L)."""
        return jnp.asarray(x, dtype=float) / (2.0 * self.geometry.half_chord)

    def Lambda_at(self, x):
        """Λ(x) = α/δ (dimensionless)."""
        return self.Lambda(self.s(x))

    def surface_velocity_at(self, x):
        """Surface velocity u_s(x) (m/s); for the low-speed profile, the value Eq. 10 implies."""
        if self.low_speed:
            b0, _, _ = self._coefficients(x, self.delta(x))
            return b0
        return self._us(x)

    def given_surface_velocity_at(self, x):
        """u_s(x) (m/s) as the profile gives it, before any floor; None for the low-speed flow."""
        return None if self.low_speed else self.surface_velocity(self.s(x))

    def zero_shear_surface_velocity(self, x):
        """u_0(x) = Λ²ω(h+δ₁₀)/(1-Λ²) (m/s), δ₁₀ from Eq. 10a: the surface velocity at which
        Eq. 10b has zero surface shear. Below it the velocity maximum leaves the surface."""
        x = jnp.asarray(x, dtype=float)
        lam = self.Lambda_at(x)
        d0 = self._delta_low_speed(x, lam)
        return lam**2 * self.omega * (self.geometry.h + d0) / (1.0 - lam**2)

    def _us(self, x):
        us = self.surface_velocity(self.s(x))
        if not self.surface_floor:
            return us
        u0 = self.zero_shear_surface_velocity(x)
        # A C¹ max: exactly u_s where u_s ≥ 1.05 u_0, exactly u_0 below 0.95 u_0, a quadratic
        # blend between. A hard max would put a kink into δ(x) and a jump into v.
        w = 0.05 * u0
        t = us - u0
        blend = (t + w) ** 2 / (4.0 * w)
        return u0 + jnp.where(t >= w, t, jnp.where(t <= -w, 0.0, blend))

    def _chord(self, x):
        L = self.geometry.half_chord
        return jnp.clip(2.0 * L * x - x**2, 0.0, None)

    # Both δ's are the positive root of a δ² + b δ - c = 0, written as 2c/(b + sqrt(b² + 4ac))
    # to avoid cancellation near the chord ends where δ → 0.
    def _delta_low_speed(self, x, lam):
        a = 3.0 * lam**2 + 1.0
        b = 4.0 * self.geometry.h
        c = 3.0 * (1.0 - lam**2) * self._chord(x)
        return 2.0 * c / (b + jnp.sqrt(b**2 + 4.0 * a * c))

    def delta(self, x):
        """Active-layer depth δ(x) (m): Eq. 10a (low speed) or Eq. 10c (with u_s)."""
        x = jnp.asarray(x, dtype=float)
        lam = self.Lambda_at(x)
        if self.low_speed:
            return self._delta_low_speed(x, lam)
        h, w = self.geometry.h, self.omega
        us = self._us(x)
        a = w / (1.0 - lam)
        b = (3.0 * lam - 1.0) / lam * us + (4.0 - 3.0 * lam) / (1.0 - lam) * w * h
        c = 3.0 * w * self._chord(x)
        return 2.0 * c / (b + jnp.sqrt(b**2 + 4.0 * a * c))

    def delta_slope(self, x):
        """dδ/dx (dimensionless), by autodiff of :meth:`delta`."""
        x = jnp.asarray(x, dtype=float)
        return jnp.vectorize(jax.grad(lambda a: self.delta(a)))(x)

    def alpha(self, x):
        """Flow-reversal depth α(x) = Λ δ (m), where u = 0 (Eq. 9b)."""
        return self.Lambda_at(x) * self.delta(x)

    def _coefficients(self, x, d):
        """(b0, b1, b2) with u = b0 + b1 (y/δ) + b2 (y/δ)² in the active layer (m/s)."""
        lam = self.Lambda_at(x)
        W = self.omega * (self.geometry.h + d)
        if self.low_speed:
            b0 = W * lam**2 / (1.0 - lam**2)
            return b0, jnp.zeros_like(b0), -W / (1.0 - lam**2)
        us = self._us(x)
        b1 = -((1.0 + lam) / lam * us - lam / (1.0 - lam) * W)
        b2 = us / lam - W / (1.0 - lam)
        return us, b1, b2

    def u(self, x, y):
        """x-wise velocity u(x, y) (m/s): Eq. 10/10b in the active layer, -ω(y + h) below."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        d = self.delta(x)
        b0, b1, b2 = self._coefficients(x, d)
        eta = y / _safe(d)
        active = b0 + b1 * eta + b2 * eta**2
        rigid = -self.omega * (y + self.geometry.h)
        return jnp.where(y < d, active, rigid)

    def psi(self, x, y):
        """Stream function ψ(x, y) (m²/s): zero on the surface and the wall."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        g = self.geometry
        d = self.delta(x)
        b0, b1, b2 = self._coefficients(x, d)
        eta = y / _safe(d)
        active = d * eta * (b0 + b1 * eta / 2.0 + b2 * eta**2 / 3.0)
        passive = 0.5 * self.omega * (g.radius**2 - g.radius_at(x, y) ** 2)
        return jnp.where(y < d, active, passive)

    def v(self, x, y):
        """y-wise velocity v = -∂ψ/∂x (m/s), from continuity (Eq. 2) by autodiff."""
        dpsi = jnp.vectorize(jax.grad(lambda a, b: self.psi(a, b), argnums=0))
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        return -dpsi(x, y)

    def velocity(self, x, y):
        """(u, v) (m/s) at bed-frame points."""
        return self.u(x, y), self.v(x, y)

    def shear_rate(self, x, y):
        """Shear-rate magnitude |∂u/∂y| (1/s); zero in the rigid passive region."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        d = self.delta(x)
        _, b1, b2 = self._coefficients(x, d)
        sd = _safe(d)
        rate = jnp.abs(b1 + 2.0 * b2 * y / sd) / sd
        return jnp.where(y < d, rate, 0.0)

    def active_flux(self, x):
        """Volume flux down the slope in the active layer, ∫₀^δ u dy = ψ(x, δ) (m²/s, Eq. 5)."""
        d = self.delta(x)
        b0, b1, b2 = self._coefficients(x, d)
        return d * (b0 + b1 / 2.0 + b2 / 3.0)

    def momentum_flux(self, x):
        """∫₀^δ u² dy (m³/s²), the left-hand side of Eq. 6 before d/dx."""
        d = self.delta(x)
        b0, b1, b2 = self._coefficients(x, d)
        return d * (b0**2 + b0 * b1 + (b1**2 + 2 * b0 * b2) / 3.0 + b1 * b2 / 2.0 + b2**2 / 5.0)

    def momentum_residual(self, x, repose_angle, friction_angle, g=G_DEFAULT):
        """Residual of Eq. 6 (m²/s²): d/dx∫u²dy - ω²(h+δ)[(h+δ)δ' - (L-x)] - g cosξ(tanξ-tanβ)δ.

        Zero where the given Λ(x), u_s(x) satisfy the x-momentum balance for repose angle ξ and
        internal friction angle β (both rad).
        """
        x = jnp.asarray(x, dtype=float)
        geo = self.geometry
        dI = jnp.vectorize(jax.grad(lambda a: self.momentum_flux(a)))(x)
        d = self.delta(x)
        dd = self.delta_slope(x)
        hd = geo.h + d
        inertia = self.omega**2 * hd * (hd * dd - (geo.half_chord - x))
        gravity = g * jnp.cos(repose_angle) * (jnp.tan(repose_angle) - jnp.tan(friction_angle))
        return dI - inertia - gravity * d


def make_flow(
    geometry: DrumGeometry, omega, Lambda, surface_velocity=None, surface_floor=False
) -> FlowModel:
    """Build a :class:`FlowModel`, turning numbers, (knots, values) pairs and callables into
    profiles. Λ and u_s are functions of s = x/(2L)."""
    us = None if surface_velocity is None else as_profile(surface_velocity)
    return FlowModel(
        geometry, jnp.asarray(omega, dtype=float), as_profile(Lambda), us, bool(surface_floor)
    )


def check_flow(flow: FlowModel, n: int = 2001) -> None:
    """Raise :class:`FlowError` if Λ leaves (0, 1), u_s < 0, the velocity maximum leaves the
    surface (u_s below the zero-shear value of Eq. 10 without a floor), or δ > H_w anywhere.

    Eager only (needs concrete values); call it once on user input, outside ``jit``.
    """
    geo = flow.geometry
    fill = float(geo.fill)
    if not 0.0 < fill < 0.5:
        raise FlowError(f"fill must lie in (0, 0.5) for the rolling-bed geometry, got {fill}")
    if not float(flow.omega) > 0.0:
        raise FlowError(f"omega must be positive (rad/s), got {float(flow.omega)}")
    s = np.linspace(0.0, 1.0, n)
    x = s * 2.0 * float(geo.half_chord)
    lam = np.asarray(flow.Lambda(jnp.asarray(s)))
    bad = ~((lam > 0.0) & (lam < 1.0))
    if bad.any():
        i = int(np.argmax(bad))
        raise FlowError(f"Lambda must lie in (0, 1) everywhere; Lambda(x/2L={s[i]:.3f}) = {lam[i]}")
    if not flow.low_speed:
        us = np.asarray(flow.surface_velocity(jnp.asarray(s)))
        bad = ~(us >= 0.0)
        if bad.any():
            i = int(np.argmax(bad))
            raise FlowError(f"surface velocity must be >= 0; u_s(x/2L={s[i]:.3f}) = {us[i]} m/s")
        if not flow.surface_floor:
            # The chord ends themselves are excluded: there δ → 0 and the profile has no depth.
            inner = (s > 0.0) & (s < 1.0)
            u0 = np.asarray(flow.zero_shear_surface_velocity(jnp.asarray(x)))
            bad = inner & (us < u0 * (1.0 - 1e-9))
            if bad.any():
                i, j = int(np.argmax(bad)), int(len(bad) - 1 - np.argmax(bad[::-1]))
                raise FlowError(
                    "the velocity maximum leaves the free surface (Eq. 10b with du/dy > 0 at "
                    f"y = 0) on {bad.mean():.0%} of the chord, first at x/2L = {s[i]:.4f} "
                    f"(u_s = {us[i]:.4g} m/s < {u0[i]:.4g} m/s = Lambda^2 omega (h + delta) / "
                    f"(1 - Lambda^2)), last at x/2L = {s[j]:.4f}; raise u_s there, or set [flow] "
                    "surface_floor = true to lift it to that floor"
                )
    d = np.asarray(flow.delta(jnp.asarray(x)))
    Hw = np.asarray(geo.bed_depth(jnp.asarray(x)))
    bad = ~np.isfinite(d) | (d > Hw * (1.0 + 1e-9) + 1e-15)
    if bad.any():
        i = int(np.argmax(bad))
        raise FlowError(
            f"active layer deeper than the bed: delta = {d[i]:.4g} m > H_w = {Hw[i]:.4g} m at "
            f"x/2L = {s[i]:.3f} (Lambda = {lam[i]:.3f}; the low-speed profile needs "
            "Lambda > 1/sqrt(3) near the chord ends)"
        )
