"""The mapped bed grid of the segregation solve: columns along the chord, rows aligned with the
surface, the interface y = δ(x) and the wall, with rows clustered toward the interface.

Each column holds ``n_active`` cells between the surface and δ(x) and ``n_passive`` between
δ(x) and the wall H_w(x); the interface is a grid line. Row positions inside each region follow
a smooth map t -> η of the logical coordinate t in [0, 1] (:class:`Uniform`,
:class:`InterfaceClustering`), so the same map is refined as the cell counts grow; with
:class:`StreamlineClustering` (the default) the passive rows follow the rigid-body circles.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..model import DrumModel

__all__ = [
    "BedGrid",
    "Uniform",
    "InterfaceClustering",
    "build_grid",
    "layer_length",
    "clustering_parameter",
]


class BedGrid(NamedTuple):
    """Vertices (xv: (nx+1,), yv: (nx+1, ny+1)), ψ at vertices, cell centres and areas (SI),
    and the flow's layer (``FlowModel.layer``) at the columns' centres, where it was read with
    the vertices' (None: read it when needed)."""

    xv: jax.Array
    yv: jax.Array
    psi: jax.Array
    xc: jax.Array
    yc: jax.Array
    area: jax.Array
    n_active: int
    centre_layer: tuple | None = None


def layer_length(model: DrumModel):
    """ℓ = D / v_p (m), the thickness of the fines layer that percolation piles against the
    interface; both closures scale with γ̇, so ℓ is the ratio of their coefficients."""
    return model.diffusion.coefficient() / model.percolation.coefficient()


def clustering_parameter(length_ratio):
    """β of the tanh map for a region of depth h holding a layer of length ℓ: β = ½ ln(1 + h/ℓ)
    (``length_ratio`` = h/ℓ). Closed form and smooth, so the grid differentiates with the
    closures; the interface cell is then r = 2β / sinh 2β times a uniform one."""
    return 0.5 * jnp.log1p(jnp.maximum(length_ratio, 0.0))


def _mapped_rows(model, xv, d, Hw, tp, d_mid=None):
    """Passive rows at fractions ``tp`` of the depth between δ(x) and H_w(x) (m)."""
    return d[:, None] + (Hw - d)[:, None] * tp[None, :]


class Uniform(eqx.Module):
    """Equal cells across each region."""

    def passive_rows(self, model, xv, d, Hw, tp, d_mid=None):
        return _mapped_rows(model, xv, d, Hw, tp)

    def maps(self, model: DrumModel, d_mid=None):
        """(active map, passive map): functions t -> η in [0, 1], both the identity here."""
        return (lambda t: t), (lambda t: t)

    def to_dict(self) -> dict:
        return {"kind": "uniform"}


class InterfaceClustering(eqx.Module):
    """Rows clustered toward y = δ(x) from both sides by tanh maps of strength
    β = ½ ln(1 + ``factor`` h/ℓ), with ℓ = D/v_p the fines layer length and h the mid-chord depth
    of the region (δ for the active layer, H_w - δ below it). β = 0 is the uniform grid.

    The map is fixed by the model's closures and flow, not by the cell count, so refining the
    grid refines one smooth map and the observed order of convergence is meaningful.
    """

    factor: float = eqx.field(static=True, default=2.0)

    def strengths(self, model: DrumModel, d_mid=None):
        """(β_active, β_passive) of the two tanh maps; ``d_mid`` δ(L) (m), if already read."""
        L = model.geometry.half_chord
        d = model.flow.delta(L) if d_mid is None else d_mid
        hp = model.geometry.bed_depth(L) - d
        ell = layer_length(model)
        return (
            clustering_parameter(self.factor * d / ell),
            clustering_parameter(self.factor * hp / ell),
        )

    def passive_rows(self, model, xv, d, Hw, tp, d_mid=None):
        return _mapped_rows(model, xv, d, Hw, tp)

    def maps(self, model: DrumModel, d_mid=None):
        ba, bp = self.strengths(model, d_mid)
        ba, bp = jnp.maximum(ba, 1e-6), jnp.maximum(bp, 1e-6)

        def active(t):  # fine at t = 1 (the interface)
            return jnp.tanh(ba * t) / jnp.tanh(ba)

        def passive(t):  # fine at t = 0 (the interface)
            return 1.0 - jnp.tanh(bp * (1.0 - t)) / jnp.tanh(bp)

        return active, passive

    def to_dict(self) -> dict:
        return {"kind": "interface", "factor": self.factor}


def build_grid(
    model: DrumModel, nx: int, n_active: int, n_passive: int, stretching=None
) -> BedGrid:
    """Interface-aligned mapped grid over the bed cross-section, with ψ at its vertices (SI)."""
    stretching = Uniform() if stretching is None else stretching
    flow, geo = model.flow, model.geometry
    L = geo.half_chord
    xv = jnp.linspace(0.0, 2.0 * L, nx + 1)
    xc = 0.5 * (xv[1:] + xv[:-1])
    # One read of the layer (each read copies the rheology's roots into the program) at the
    # vertices, the columns' centres (for the closures) and mid-chord (for the maps).
    prof, centre, mid = flow.layers(xv, xc, L)
    d_mid = mid[0][0]
    d = prof[0]
    Hw = geo.bed_depth(xv)
    fa, fp = stretching.maps(model, d_mid)
    ta = fa(jnp.linspace(0.0, 1.0, n_active + 1)).at[0].set(0.0).at[-1].set(1.0)
    tp = fp(jnp.linspace(0.0, 1.0, n_passive + 1)).at[0].set(0.0).at[-1].set(1.0)[1:]
    ya = d[:, None] * ta[None, :]
    yp = stretching.passive_rows(model, xv, d, Hw, tp, d_mid)
    yv = jnp.concatenate([ya, yp], axis=1)
    psi = flow.column_psi(xv, yv, prof)
    # The surface and the wall are streamlines: make ψ = 0 there exactly, not to round-off.
    psi = psi.at[:, 0].set(0.0).at[:, -1].set(0.0).at[0, :].set(0.0).at[-1, :].set(0.0)
    yc = 0.25 * (yv[1:, 1:] + yv[1:, :-1] + yv[:-1, 1:] + yv[:-1, :-1])
    dx = (xv[1:] - xv[:-1])[:, None]
    # Shoelace area of the quadrilateral (x_i, x_{i+1}) x (y lines j, j+1): a trapezoid in x.
    area = 0.5 * dx * ((yv[:-1, 1:] - yv[:-1, :-1]) + (yv[1:, 1:] - yv[1:, :-1]))
    xcb = jnp.broadcast_to(xc[:, None], yc.shape)
    return BedGrid(xv, yv, psi, xcb, yc, area, n_active, centre)


class StreamlineClustering(InterfaceClustering):
    """:class:`InterfaceClustering` whose passive rows follow the rigid-body streamlines, the
    circles about the drum axis, wherever they lie below the interface; where a circle has
    risen into the active layer its row runs in a thin band under y = δ(x). Fines then cross
    passive rows only where they are deposited, and the closed streamlines carry C round
    without cross-stream numerical diffusion."""

    factor: float = eqx.field(static=True, default=1.0)
    band: float = eqx.field(static=True, default=0.1)
    smoothing: float = eqx.field(static=True, default=0.02)

    def passive_rows(self, model, xv, d, Hw, tp, d_mid=None):
        geo = model.geometry
        L, h = geo.half_chord, geo.h
        # Radius of each row's circle: through its mapped depth at mid-chord.
        dL = model.flow.delta(L) if d_mid is None else d_mid
        r = h + dL + (geo.bed_depth(L) - dL) * tp
        depth = jnp.sqrt(jnp.clip(r[None, :] ** 2 - (xv[:, None] - L) ** 2, h**2, None)) - h
        span = Hw - d
        safe = jnp.where(span > 0, span, 1.0)
        g = (depth - d[:, None]) / safe[:, None]
        floor = self.band * tp[None, :]
        w = self.smoothing * self.band
        f = 0.5 * (g + floor + jnp.sqrt((g - floor) ** 2 + w * w))
        f = jnp.minimum(f, 1.0).at[:, -1].set(1.0)
        return d[:, None] + span[:, None] * f

    def to_dict(self) -> dict:
        return {"kind": "streamline", "factor": self.factor, "band": self.band}
