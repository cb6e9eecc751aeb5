"""Bulk flow: thin active layer (Eq. 10/10a, 10b/10c) over a rigidly rotating passive region,
optionally with a creeping layer under the interface (:class:`PassiveCreep`).

The flow is built on a stream function ψ(x, y) with u = ∂ψ/∂y and v = -∂ψ/∂x:
ψ = ∫₀^y u dy' in the active layer and ψ = ω (R² - r²)/2 - ∫_y^{H_w} u_c dy' in the passive
region (u_c the creep, zero without one). ψ vanishes on the free surface and on the wall and is
continuous at y = δ because δ satisfies Eq. 5, so any flux computed as a difference of ψ is
exactly divergence-free. SI units throughout.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .geometry import G_DEFAULT, DrumGeometry
from .profiles import Profile, as_profile
from .rheology import LayerRheology

__all__ = [
    "DELTA_THRESHOLD",
    "FlowModel",
    "FlowError",
    "PassiveCreep",
    "make_flow",
    "check_flow",
    "check_rheology",
    "split_layer",
]

#: `drumjax analyse`'s default departure threshold for δ (a fraction of the rigid speed).
DELTA_THRESHOLD = 0.1


def split_layer(layer, sizes):
    """A layer read at concatenated positions (any pytree of arrays whose first axis runs over
    them) split back into one per block of ``sizes`` positions: a tuple."""
    out, start = [], 0
    for n in sizes:
        out.append(jax.tree.map(lambda a, i=start, j=start + n: a[i:j], layer))
        start += n
    return tuple(out)


class FlowError(InputError):
    """Raised when a flow specification is physically invalid."""


def _safe(d):
    return jnp.where(d > 0, d, 1.0)


def _phi(b):
    """1 - e^{-b}(1 + b), by its series where the closed form cancels (b < 0.01)."""
    small = b < 1e-2
    bs = jnp.where(small, b, 0.0)
    series = bs**2 * (0.5 - bs / 3.0 + bs**2 / 8.0 - bs**3 / 30.0)
    bl = jnp.where(small, 1.0, b)
    return jnp.where(small, series, -jnp.expm1(-bl) - bl * jnp.exp(-bl))


class PassiveCreep(eqx.Module):
    """A creeping layer under the interface: the passive region lags the rigid rotation by
    u_c = ε ω(h+δ) g(t), t = (y-δ)/(H_w-δ), with g = (e^{-t/λ} - e^{-1/λ})/(1 - e^{-1/λ}): the
    lag is ε ω(h+δ) at y = δ, decays over λ(H_w - δ) and vanishes on the wall. ``slip`` ε (-)
    is the interface's lag as a fraction of its rigid speed. The decay is either
    ``depth_fraction`` λ (-), a fraction of the passive depth, or ``decay_length`` ℓ (m), a
    length (then λ = ℓ/(H_w - δ) varies along the chord; in bead diameters it carries to
    another drum). ε = 0 is the paper's rigid passive region.
    """

    slip: jax.Array
    depth_fraction: jax.Array | None = None
    decay_length: jax.Array | None = None

    def __init__(self, slip, depth_fraction=None, decay_length=None):
        if (depth_fraction is None) == (decay_length is None):
            raise ValueError("PassiveCreep takes one of depth_fraction and decay_length")
        self.slip = jnp.asarray(slip, dtype=float)
        self.depth_fraction = None if depth_fraction is None else jnp.asarray(depth_fraction, float)
        self.decay_length = None if decay_length is None else jnp.asarray(decay_length, float)

    @property
    def fixed_fraction(self) -> bool:
        """True where λ is one number: Eq. 5 with the creep is then a quadratic in δ."""
        return self.decay_length is None

    def fraction(self, span):
        """λ (-) of a passive depth ``span`` = H_w - δ (m)."""
        if self.fixed_fraction:
            return self.depth_fraction
        return self.decay_length / jnp.where(span > 0, span, 1.0)

    def flux_factor(self):
        """k = ∫₀¹ g dt = λ[1 - e^{-1/λ}(1 + 1/λ)]/(1 - e^{-1/λ}) (-) of a fixed λ: the creep
        carries ε ω(h+δ) k (H_w - δ) of the return flux, so Eq. 5 stays a quadratic in δ."""
        lam = self.depth_fraction
        return lam * _phi(1.0 / lam) / -jnp.expm1(-1.0 / lam)

    def return_flux(self, span):
        """K = ∫_δ^{H_w} g dy (m) over a passive depth ``span``: the creep carries ε ω(h+δ) K of
        the return flux. With a decay length, ℓ φ(s/ℓ)/(1 - e^{-s/ℓ}), s/2 as s → 0."""
        if self.fixed_fraction:
            return self.flux_factor() * span
        ell = self.decay_length
        b = jnp.maximum(span, 0.0) / ell
        sb = jnp.where(b > 0, b, 1.0)
        return jnp.where(b > 0, ell * _phi(sb) / -jnp.expm1(-sb), 0.0)

    def shape(self, y, d, Hw):
        """(g, ∫_y^{H_w} g dy' (m), -dg/dy (1/m)) for δ <= y <= H_w."""
        span = jnp.maximum(Hw - d, 0.0)
        lam = self.fraction(span)
        safe = jnp.where(span > 0, span, 1.0)
        t = jnp.clip((y - d) / safe, 0.0, 1.0)
        a, b = t / lam, (1.0 - t) / lam
        den = -jnp.expm1(-1.0 / lam)
        g = -jnp.exp(-a) * jnp.expm1(-b) / den
        integral = span * lam * jnp.exp(-a) * _phi(b) / den
        slope = jnp.where(span > 0, jnp.exp(-a) / (lam * safe * den), 0.0)
        return g, integral, slope


class FlowModel(eqx.Module):
    """Active-layer flow in a rolling drum.

    Attributes:
        geometry: the drum and fill.
        omega: drum angular speed ω (rad/s), a magnitude; the bed frame fixes the sense.
        Lambda: Λ(s) = α/δ, the relative flow-reversal depth, as a profile of s = x/(2L).
        surface_velocity: u_s(s) (m/s) for Eq. 10b/10c, a :class:`~drumjax.rheology.LayerRheology`
            that gives u_s(x) from the layer's shear rate, or None for the low-speed Eq. 10/10a.
        surface_floor: when True, u_s is raised smoothly to at least the zero-surface-shear
            value of Eq. 10 (:meth:`zero_shear_surface_velocity`), so the velocity maximum
            stays at the surface; when False, :func:`check_flow` rejects a u_s below it.
        creep: a :class:`PassiveCreep` under the interface, or None for the rigid passive
            region of the paper.
    """

    geometry: DrumGeometry
    omega: jax.Array
    Lambda: Profile
    surface_velocity: Profile | LayerRheology | None = None
    surface_floor: bool = eqx.field(static=True, default=False)
    creep: PassiveCreep | None = None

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

    def surface_velocity_at(self, x, layer=None):
        """Surface velocity u_s(x) (m/s); for the low-speed profile, the value Eq. 10 implies.
        ``layer``: :meth:`layer` at x, where the caller read it with other quantities."""
        if self.low_speed:
            _, (b0, _, _) = self.layer(x) if layer is None else layer
            return b0
        return self._us(x, self.Lambda_at(x))

    def given_surface_velocity_at(self, x):
        """u_s(x) (m/s) as the profile gives it, before any floor; None for the low-speed flow."""
        if self.low_speed:
            return None
        x = jnp.asarray(x, dtype=float)
        return self.surface_velocity.chord_value(self, x, self.Lambda_at(x))

    def zero_shear_surface_velocity(self, x):
        """u_0(x) = Λ² W(h+δ₁₀)/(1-Λ²) (m/s), δ₁₀ from Eq. 10a and W the interface speed
        (:meth:`interface_speed`): the surface velocity at which Eq. 10b has zero surface
        shear. Below it the velocity maximum leaves the surface."""
        x = jnp.asarray(x, dtype=float)
        return self._zero_shear(x, self.Lambda_at(x))

    def _zero_shear(self, x, lam):
        return self._zero_flow(x, lam)[1]

    def _zero_flow(self, x, lam):
        """(δ₁₀ (m), u_0 (m/s)): Eq. 10a's depth and the zero-shear surface velocity at it."""
        d0 = self._delta_root(x, lam, None)
        return d0, lam**2 * self.interface_speed(x, d0) / (1.0 - lam**2)

    def interface_speed(self, x, d):
        """Speed W (m/s) of the bed at the interface y = d, moving up the slope: ω(h+d), less
        the creep's lag ε ω(h+d) where there is one."""
        W = self.omega * (self.geometry.h + d)
        return W if self.creep is None else (1.0 - self.creep.slip) * W

    def _us(self, x, lam):
        """u_s(x) (m/s) after the floor, given Λ(x)."""
        return self.surface_velocity.surface_and_depth(self, x, lam)[0]

    def _floored(self, x, lam, us, u0=None):
        """``us`` (m/s) raised to the zero-shear value ``u0`` (default :meth:`_zero_shear`)
        where the flow has a surface floor."""
        if not self.surface_floor:
            return us
        u0 = self._zero_shear(x, lam) if u0 is None else u0
        # A C¹ max: exactly u_s where u_s ≥ 1.05 u_0, exactly u_0 below 0.95 u_0, a quadratic
        # blend between. A hard max would put a kink into δ(x) and a jump into v.
        w = 0.05 * u0
        t = us - u0
        blend = (t + w) ** 2 / (4.0 * w)
        return u0 + jnp.where(t >= w, t, jnp.where(t <= -w, 0.0, blend))

    def _chord(self, x):
        L = self.geometry.half_chord
        return jnp.clip(2.0 * L * x - x**2, 0.0, None)

    def _eq5(self, x, lam, us):
        """(a, b, c) of Eq. 5 times 6/ω without the creep's share, aδ² + bδ - c = 0, for the
        low-speed profile (``us`` None) or Eq. 10b with ``us`` (m/s)."""
        h, w = self.geometry.h, self.omega
        ks = 1.0 if self.creep is None else 1.0 - self.creep.slip
        # The interface speed is (1 - ε) ω(h+δ) (paper_notes.md §13).
        if us is None:
            q = 2.0 * ks * (3.0 * lam**2 - 1.0) / (1.0 - lam**2)
            a, b = q + 3.0, (q + 6.0) * h
        else:
            q = ks * (3.0 * lam - 2.0) / (1.0 - lam)
            a, b = q + 3.0, (3.0 * lam - 1.0) / lam * us / w + (q + 6.0) * h
        return a, b, 3.0 * self._chord(x)

    def _eq5_excess(self, x, lam, us, d):
        """Eq. 5's residual times 6/ω (m²) at a layer depth ``d`` (m): aδ² + bδ - c plus the
        creep's share of the return flux, 6ε(h+δ)K(H_w-δ); increasing in δ at its root."""
        a, b, c = self._eq5(x, lam, us)
        f = a * d**2 + b * d - c
        if self.creep is None:
            return f
        span = self.geometry.bed_depth(x) - d
        return f + 6.0 * self.creep.slip * (self.geometry.h + d) * self.creep.return_flux(span)

    def _delta_root(self, x, lam, us):
        """δ(x) (m) of Eq. 5 for the low-speed profile (``us`` None) or Eq. 10b with ``us``."""
        h = self.geometry.h
        a, b, c = self._eq5(x, lam, us)
        if self.creep is None:
            return _quadratic_root(a, b, c)
        Hw = self.geometry.bed_depth(x)
        e6 = 6.0 * self.creep.slip
        if self.creep.fixed_fraction:
            # The creep returns ε ω(h+δ) k (H_w-δ), quadratic in δ: Eq. 5 keeps its form.
            ek = e6 * self.creep.flux_factor()
            return _quadratic_root(a - ek, b + ek * (Hw - h), c - ek * h * Hw)
        return self._creep_length_root(a, b, c, h, Hw, e6)

    def _creep_length_root(self, a, b, c, h, Hw, e6, *, passes: int = 6):
        """δ (m) of Eq. 5 with a creep of fixed decay length, F(δ) = aδ² + bδ - c +
        6ε(h+δ)K(H_w-δ) = 0: K frozen at the last δ leaves a quadratic, whose root is iterated,
        then one Newton step from the gradient-stopped iterate gives the implicit derivative."""
        creep = self.creep

        def excess(d):
            return a * d**2 + b * d - c + e6 * (h + d) * creep.return_flux(Hw - d)

        # The passes see constants only; one traced loop body keeps the program small where
        # δ is read many times (the bands' forward-mode program traces each reading).
        a0, b0, c0, h0, hw0, e0, fixed = jax.lax.stop_gradient((a, b, c, h, Hw, e6, creep))

        def frozen(_, d):
            K = fixed.return_flux(hw0 - d)
            return _quadratic_root(a0, b0 + e0 * K, c0 - e0 * h0 * K)

        d0 = jnp.broadcast_arrays(_quadratic_root(a0, b0, c0), hw0)[0]
        d = jax.lax.fori_loop(0, passes, frozen, d0)
        f, df = jax.jvp(excess, (d,), (jnp.ones_like(d),))
        return d - f / jnp.where(df > 0, df, 1.0)

    def delta(self, x):
        """Active-layer depth δ(x) (m): Eq. 10a (low speed) or Eq. 10c (with u_s); with a creep,
        the root of Eq. 5 with the creep's share of the return flux."""
        x = jnp.asarray(x, dtype=float)
        return self.layer(x)[0]

    def delta_slope(self, x):
        """dδ/dx (dimensionless), by autodiff of :meth:`delta`."""
        return self.delta_and_slope(x)[1]

    def delta_and_slope(self, x):
        """(δ (m), dδ/dx) at x from one reading of the layer: δ is pointwise in x, so one
        forward derivative with unit tangents is the slope at every point."""
        x = jnp.asarray(x, dtype=float)
        return jax.jvp(self.delta, (x,), (jnp.ones_like(x),))

    def alpha(self, x, layer=None):
        """Flow-reversal depth α(x) = Λ δ (m), where u = 0 (Eq. 9b); ``layer``: :meth:`layer`
        at x, where already read."""
        d = self.delta(x) if layer is None else layer[0]
        return self.Lambda_at(x) * d

    def departure_depth(
        self, x, threshold=DELTA_THRESHOLD, n_scan: int = 64, n_bisect: int = 52, layer=None
    ):
        """δ as the analysis reads it from u(y) (m): the deepest y where |u - u_r| exceeds
        ``threshold`` |u_r|, u_r = -ω(h+y) the rigid rotation. Shallower than δ(x) for a rigid
        passive region, deeper where a creep's lag exceeds the threshold (paper_notes.md §14).
        ``layer``: :meth:`layer` at x, where the caller read it with other positions."""
        x = jnp.asarray(x, dtype=float)
        if layer is None:
            return _departure_depths(self, x, threshold, n_scan, n_bisect)
        d, (b0, b1, b2) = jax.tree.map(lambda a: jnp.broadcast_to(a, x.shape), layer)
        return _departure_depths(self, x, threshold, n_scan, n_bisect, (d, b0, b1, b2))

    def _departure(self, x, threshold, n_scan, n_bisect, prof=None):
        g = self.geometry
        Hw = g.bed_depth(x)
        prof = self.layer(x) if prof is None else prof

        def excess(y):
            ur = self.omega * (g.h + y)
            return jnp.abs(self._u(x, y, prof) + ur) - threshold * jnp.abs(ur)

        # Bracket the deepest sign change on a scan, bisect it, then one Newton step from the
        # (gradient-stopped) root: its value is the root's and its derivative the implicit one.
        ys = jax.lax.stop_gradient(Hw) * jnp.linspace(0.0, 1.0, n_scan + 1)
        f = jax.lax.stop_gradient(excess(ys))
        k = jnp.max(jnp.where(f[:-1] > 0, jnp.arange(n_scan), 0))
        lo, hi = ys[k], ys[k + 1]

        def bisect(_, b):
            lo, hi = b
            mid = 0.5 * (lo + hi)
            up = jax.lax.stop_gradient(excess(mid)) > 0
            return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

        lo, hi = jax.lax.fori_loop(0, n_bisect, bisect, (lo, hi))
        y0 = jax.lax.stop_gradient(0.5 * (lo + hi))
        r, slope = jax.jvp(excess, (y0,), (jnp.ones_like(y0),))
        # No bed at the chord ends: no layer either. Where H_w is round-off, so is the
        # bracket, and the Newton step can leave the bed: held to [0, H_w].
        y = jnp.clip(y0 - r / jnp.where(slope < 0, slope, -1.0), 0.0, Hw)
        return jnp.where(Hw > 0, y, 0.0)

    def layer(self, x):
        """(δ, (b0, b1, b2)) at x: the layer depth (m) and u = b0 + b1 (y/δ) + b2 (y/δ)² in the
        active layer (m/s, Eq. 10/10b), with Λ and u_s read once. Every velocity, flux and
        shear of the layer derives from them; reading them again per quantity multiplied the
        compiled program."""
        lam = self.Lambda_at(x)
        if self.low_speed:
            us, d = None, self._delta_root(x, lam, None)
        else:
            us, d = self.surface_velocity.surface_and_depth(self, x, lam)
        W = self.interface_speed(x, d)
        if self.low_speed:
            b0 = W * lam**2 / (1.0 - lam**2)
            return d, (b0, jnp.zeros_like(b0), -W / (1.0 - lam**2))
        b1 = -((1.0 + lam) / lam * us - lam / (1.0 - lam) * W)
        b2 = us / lam - W / (1.0 - lam)
        return d, (us, b1, b2)

    def layers(self, *positions):
        """The layer (δ, (b0, b1, b2)) of :meth:`layer` at each of several 1-D arrays of chord
        positions (m), read once at them all: a tuple, one layer per array."""
        xs = [jnp.atleast_1d(jnp.asarray(p, float)) for p in positions]
        return split_layer(self.layer(jnp.concatenate(xs)), [x.shape[0] for x in xs])

    def u(self, x, y):
        """x-wise velocity u(x, y) (m/s): Eq. 10/10b in the active layer, -ω(y + h) below."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        return self._u(x, y, self.layer(x))

    def _u(self, x, y, prof):
        d, (b0, b1, b2) = prof
        eta = y / _safe(d)
        active = b0 + b1 * eta + b2 * eta**2
        rigid = -self.omega * (y + self.geometry.h)
        if self.creep is not None:
            g, _, _ = self.creep.shape(y, d, self.geometry.bed_depth(x))
            rigid = rigid + self.creep.slip * self.omega * (self.geometry.h + d) * g
        return jnp.where(y < d, active, rigid)

    def psi(self, x, y):
        """Stream function ψ(x, y) (m²/s): zero on the surface and the wall."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        return self._psi(x, y, self.layer(x))

    def _psi(self, x, y, prof):
        g = self.geometry
        d, (b0, b1, b2) = prof
        eta = y / _safe(d)
        active = d * eta * (b0 + b1 * eta / 2.0 + b2 * eta**2 / 3.0)
        passive = 0.5 * self.omega * (g.radius**2 - g.radius_at(x, y) ** 2)
        if self.creep is not None:
            _, integral, _ = self.creep.shape(y, d, g.bed_depth(x))
            passive = passive - self.creep.slip * self.omega * (g.h + d) * integral
        return jnp.where(y < d, active, passive)

    def _columns(self, x, y, layer):
        """(x, y, the layer) broadcast to the points y[..., m] below each x, the layer
        (:meth:`layer` at x; computed when None) read once per x."""
        x, y = jnp.asarray(x, float), jnp.asarray(y, float)
        shape = jnp.broadcast_shapes(x.shape + (1,), y.shape)
        prof = self.layer(x) if layer is None else layer
        cols = jax.tree.map(lambda a: jnp.broadcast_to(a[..., None], shape), prof)
        return jnp.broadcast_to(x[..., None], shape), jnp.broadcast_to(y, shape), cols

    def column_psi(self, x, y, layer=None):
        """ψ(x_i, y_ij) (m²/s) on columns: ``x`` of shape (n,), ``y`` (n, m), with the layer
        coefficients at x (:meth:`layer`; computed when not given) read once per column."""
        return self._psi(*self._columns(x, y, layer))

    def v(self, x, y):
        """y-wise velocity v = -∂ψ/∂x (m/s), from continuity (Eq. 2) by autodiff."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        # ψ is pointwise in x, so one forward derivative with unit tangents is ∂ψ/∂x at every
        # point (a per-point gradient would vectorise, and compile, once per axis).
        _, dpsi = jax.jvp(lambda a: self.psi(a, y), (x,), (jnp.ones_like(x),))
        return -dpsi

    def velocity(self, x, y):
        """(u, v) (m/s) at bed-frame points."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        # One pass over the profiles, with their x-derivative, gives u and ∂ψ/∂x together.
        prof, dprof = jax.jvp(self.layer, (x,), (jnp.ones_like(x),))
        return self._uv(x, y, prof, dprof)

    def _uv(self, x, y, prof, dprof):
        # (u, v) at points from the layer and its x-derivative already broadcast to them.
        _, dpsi = jax.jvp(lambda a, p: self._psi(a, y, p), (x, prof), (jnp.ones_like(x), dprof))
        return self._u(x, y, prof), -dpsi

    def column_velocity(self, x, y, layer=None):
        """(u, v) (m/s) at points y[..., m] below each x (as :meth:`column_u`), from the layer and
        its x-derivative read once per x (``layer``: that pair, where the caller read it with
        other positions); v = -∂ψ/∂x by continuity (Eq. 2)."""
        x = jnp.asarray(x, float)
        prof, slope = jax.jvp(self.layer, (x,), (jnp.ones_like(x),)) if layer is None else layer
        X, Y, P = self._columns(x, y, prof)
        return self._uv(X, Y, P, self._columns(x, y, slope)[2])

    def column_u(self, x, y, layer=None):
        """u (m/s) at points y[..., m] below each x (``y``'s shape is x's with a trailing axis,
        or broadcasts to it), with the layer (``layer``, :meth:`layer` at x, computed when not
        given) read once per x: :meth:`u` at the broadcast points, at a fraction of its cost
        where many depths share an x (the layer's rheology root is solved once per x)."""
        return self._u(*self._columns(x, y, layer))

    def shear_rate(self, x, y):
        """Shear-rate magnitude |∂u/∂y| (1/s); below δ, that of the creep (zero when rigid)."""
        x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
        return self._shear_rate(x, y, self.layer(x))

    def column_shear_rate(self, x, y, layer=None):
        """:meth:`shear_rate` at points y[..., m] below each x (as :meth:`column_u`), with the
        layer (``layer``, :meth:`layer` at x, computed when not given) read once per x."""
        return self._shear_rate(*self._columns(x, y, layer))

    def layer_shear_rate(self, x, eta, layer=None):
        """|∂u/∂y| of the active layer's profile (Eq. 10/10b) at η = y/δ below each x (1/s),
        η = 1 included: the layer's own shear, where :meth:`shear_rate` at y = δ is the
        creep's. ``layer``: :meth:`layer` at x, where already read."""
        d, (_, b1, b2) = self.layer(x) if layer is None else layer
        sd = _safe(d)
        return jnp.abs(b1 + 2.0 * b2 * eta) / sd

    def _shear_rate(self, x, y, prof):
        d = prof[0]
        rate = self.layer_shear_rate(x, y / _safe(d), prof)
        below = jnp.zeros_like(rate)
        if self.creep is not None:
            _, _, slope = self.creep.shape(y, d, self.geometry.bed_depth(x))
            below = self.creep.slip * self.omega * (self.geometry.h + d) * slope
        return jnp.where(y < d, rate, below)

    def active_flux(self, x, layer=None):
        """Volume flux down the slope in the active layer, ∫₀^δ u dy = ψ(x, δ) (m²/s, Eq. 5);
        ``layer``: :meth:`layer` at x, where already read."""
        d, (b0, b1, b2) = self.layer(x) if layer is None else layer
        return d * (b0 + b1 / 2.0 + b2 / 3.0)

    def momentum_flux(self, x, layer=None):
        """∫₀^δ u² dy (m³/s²), the left-hand side of Eq. 6 before d/dx; ``layer``: :meth:`layer`
        at x, where already read."""
        d, (b0, b1, b2) = self.layer(x) if layer is None else layer
        return d * (b0**2 + b0 * b1 + (b1**2 + 2 * b0 * b2) / 3.0 + b1 * b2 / 2.0 + b2**2 / 5.0)

    def momentum_residual(self, x, repose_angle, friction_angle, g=G_DEFAULT):
        """Residual of Eq. 6 (m²/s²): d/dx∫u²dy - ω²(h+δ)[(h+δ)δ' - (L-x)] - g cosξ(tanξ-tanβ)δ.

        Zero where the given Λ(x), u_s(x) satisfy the x-momentum balance for repose angle ξ and
        internal friction angle β (both rad).
        """
        x = jnp.asarray(x, dtype=float)
        geo = self.geometry

        def depth_and_flux(a):
            prof = self.layer(a)
            return prof[0], self.momentum_flux(a, layer=prof)

        # Both are pointwise in x: one forward derivative with unit tangents gives their slopes
        # from one reading of the layer.
        (d, _), (dd, dI) = jax.jvp(depth_and_flux, (x,), (jnp.ones_like(x),))
        hd = geo.h + d
        inertia = self.omega**2 * hd * (hd * dd - (geo.half_chord - x))
        gravity = g * jnp.cos(repose_angle) * (jnp.tan(repose_angle) - jnp.tan(friction_angle))
        return dI - inertia - gravity * d


def _quadratic_root(a, b, c):
    """The root in [0, H_w] of a δ² + b δ - c = 0 (Eq. 5), written 2c/(b + sqrt(b² + 4ac)) to
    avoid cancellation near the chord ends where δ → 0."""
    return 2.0 * c / (b + jnp.sqrt(b**2 + 4.0 * a * c))


def make_flow(
    geometry: DrumGeometry, omega, Lambda, surface_velocity=None, surface_floor=False, creep=None
) -> FlowModel:
    """Build a :class:`FlowModel`, turning numbers, (knots, values) pairs and callables into
    profiles. Λ and u_s are functions of s = x/(2L); ``creep`` is a :class:`PassiveCreep`, a
    (slip, depth fraction) pair, or None."""
    us = surface_velocity
    if us is not None and not isinstance(us, LayerRheology):
        us = as_profile(us)
    if creep is not None and not isinstance(creep, PassiveCreep):
        slip, frac = creep
        creep = PassiveCreep(jnp.asarray(slip, dtype=float), jnp.asarray(frac, dtype=float))
    return FlowModel(
        geometry,
        jnp.asarray(omega, dtype=float),
        as_profile(Lambda),
        us,
        bool(surface_floor),
        creep,
    )


@eqx.filter_jit
def _departure_depths(flow, x, threshold, n_scan, n_bisect, layer=None):
    # Compiled: the scan and bisection are hundreds of small operations per point, which an
    # eager call (predict's tables, the report) would dispatch one by one; under an outer
    # transformation it is inlined.
    if layer is None:
        return jnp.vectorize(lambda a: flow._departure(a, threshold, n_scan, n_bisect))(x)

    def one(a, d, b0, b1, b2):
        return flow._departure(a, threshold, n_scan, n_bisect, (d, (b0, b1, b2)))

    return jnp.vectorize(one)(x, *layer)


def check_rheology(flow: FlowModel) -> None:
    """Raise :class:`FlowError` if the flow's layer rheology has a shear exponent β <= -1, or no
    positive, finite shear coefficient (with a μ(I) law: the drum's ξ outside the law's
    friction angles). Eager."""
    law = flow.surface_velocity
    if not isinstance(law, LayerRheology):
        return
    beta = float(law.exponent)
    if not beta > -1.0:
        raise FlowError(
            f"the layer rheology's shear exponent beta = {beta:.4g} must exceed -1: at "
            "beta <= -1 the shear-rate law makes a thinner layer move faster, and Eq. 5 then "
            "has a root delta -> 0 with u_s -> infinity at the chord ends"
        )
    c = float(law.coefficient)
    if not (c > 0.0 and math.isfinite(c)):
        raise FlowError(
            f"the layer rheology's shear coefficient c = {c:.4g} must be positive and "
            f"finite (with a mu(I) law c = I(xi): the repose angle xi = "
            f"{math.degrees(float(law.slope)):.3f} deg must lie between the law's static "
            "and dynamic friction angles)"
        )


@eqx.filter_jit
def _check_fields(flow: FlowModel, s):
    """What :func:`check_flow` tests at x/2L = ``s``, in one compiled call: dispatched op by op,
    the flow's evaluations took 0.5-1.8 s per config read."""
    x = s * 2.0 * flow.geometry.half_chord
    out = {
        "Lambda": flow.Lambda(s),
        "delta": flow.delta(x),
        "bed_depth": flow.geometry.bed_depth(x),
    }
    if not flow.low_speed:
        out["given"] = flow.given_surface_velocity_at(x)
        out["floored"] = flow.surface_velocity_at(x)
        if not flow.surface_floor:
            out["zero_shear"] = flow.zero_shear_surface_velocity(x)
    return out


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
    if flow.creep is not None:
        slip = float(flow.creep.slip)
        if not 0.0 <= slip < 1.0:
            raise FlowError(f"creep slip must lie in [0, 1) (a fraction of ω(h+δ)), got {slip}")
        if flow.creep.fixed_fraction:
            frac = float(flow.creep.depth_fraction)
            if not frac > 0.0:
                raise FlowError(f"creep depth fraction must be positive, got {frac}")
        else:
            ell = float(flow.creep.decay_length)
            if not ell > 0.0:
                raise FlowError(f"creep decay length must be positive (m), got {ell}")
    s = np.linspace(0.0, 1.0, n)
    fields = {k: np.asarray(v) for k, v in _check_fields(flow, jnp.asarray(s)).items()}
    lam = fields["Lambda"]
    bad = ~((lam > 0.0) & (lam < 1.0))
    if bad.any():
        i = int(np.argmax(bad))
        raise FlowError(f"Lambda must lie in (0, 1) everywhere; Lambda(x/2L={s[i]:.3f}) = {lam[i]}")
    check_rheology(flow)
    if not flow.low_speed:
        us = fields["given"]
        # A floor lifts a law's negative u_s at the chord ends; what the flow uses must be >= 0.
        floored = fields["floored"]
        bad = ~(floored >= 0.0)
        if bad.any():
            i = int(np.argmax(bad))
            raise FlowError(
                f"surface velocity must be >= 0; u_s(x/2L={s[i]:.3f}) = {floored[i]} m/s"
            )
        if not flow.surface_floor:
            # The chord ends themselves are excluded: there δ → 0 and the profile has no depth.
            inner = (s > 0.0) & (s < 1.0)
            u0 = fields["zero_shear"]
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
    d, Hw = fields["delta"], fields["bed_depth"]
    bad = ~np.isfinite(d) | (d > Hw * (1.0 + 1e-9) + 1e-15)
    if bad.any():
        i = int(np.argmax(bad))
        raise FlowError(
            f"active layer deeper than the bed: delta = {d[i]:.4g} m > H_w = {Hw[i]:.4g} m at "
            f"x/2L = {s[i]:.3f} (Lambda = {lam[i]:.3f}; the low-speed profile needs "
            "Lambda > 1/sqrt(3) near the chord ends)"
        )
