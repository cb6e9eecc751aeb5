"""How the model is observed in the data's bins (SI): its values at the bin centres, or its
averages over each row's bin, as `drumjax analyse` averages tracer locations there.

A PEPT bin average is a time average over the tracer centres that visit the bin. In a steady
flow of uniform packing the time a species spends in an area is proportional to its volume
there, so a velocity bin holds the area average of u over the part of the bin that the
species' centres can reach, and a concentration bin holds ∫C dA / (∫C dA + ∫(1 − C) dA)
over the bin (docs/paper_notes.md, §15). A centre stays d/2 inside the drum's wall. The
analysis' free surface is the line where the centres' own occupancy halves, so at the
surface the centres already start at y = 0 of the measured frame."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "PointValues",
    "BinAverages",
    "accessible_depth",
    "DEFAULT_SAMPLING",
    "SAMPLINGS",
    "make_sampling",
]


def accessible_depth(geometry, x, diameter):
    """Deepest reach (m) of a particle centre of ``diameter`` below the surface at x: the wall
    circle shrunk by d/2, 0 where it no longer reaches the surface."""
    L, h = geometry.half_chord, geometry.h
    r = geometry.radius - 0.5 * diameter
    inside = jnp.clip(r**2 - (x - L) ** 2, h**2, None)
    return jnp.sqrt(inside) - h


def _gauss(n):
    z, w = np.polynomial.legendre.leggauss(n)
    return jnp.asarray(z), jnp.asarray(w)


def _nodes(lo, hi, n):
    """Gauss–Legendre nodes and weights on [lo, hi] (broadcast; trailing axis n)."""
    z, w = _gauss(n)
    half = 0.5 * (hi - lo)[..., None]
    return 0.5 * (hi + lo)[..., None] + half * z, half * w


def is_unturned(offset) -> bool:
    """Whether a repose-angle offset is the static zero of an unturned frame (not traced)."""
    return isinstance(offset, int | float) and offset == 0.0


def _point_velocity(flow, geometry, x, y, offset):
    """u at bed-frame points of the analysis, seen in the model's frame turned by ``offset``
    (rad) about the mid-chord surface point and projected back on the analysis' x."""
    x, y = jnp.broadcast_arrays(jnp.asarray(x, float), jnp.asarray(y, float))
    L = geometry.half_chord
    c, s = jnp.cos(offset), jnp.sin(offset)
    dx = x - L
    xm, ym = L + c * dx - s * y, s * dx + c * y
    u, v = flow.velocity(xm, ym)
    return c * u + s * v


class PointValues(eqx.Module):
    """The model at each row's bin centre: u(x, y), u_s(x), C(x/2L, y/H_w)."""

    label = "point values at the bin centres"

    def velocity(self, model, x, y, bins, offset=0.0):
        """u (m/s) at the rows' (x, y)."""
        return _point_velocity(model.flow, model.geometry, x, y, offset)

    def surface(self, model, x, bins, offset=0.0):
        """u_s(x) (m/s) at the rows' x."""
        return model.flow.surface_velocity_at(x)

    def concentration(self, sol, model, cells, bins):
        """C at the rows' (x/2L, y/H_w) cell centres."""
        from ..segregation import column_profiles

        su, eu, iu, ie = cells
        return column_profiles(sol, model, jnp.asarray(su), jnp.asarray(eu))[iu, ie]

    def reads(self, bins):
        return False


class BinAverages(eqx.Module):
    """The model averaged over each row's bin with ``n`` Gauss points per direction (a velocity
    depth bin is split at y = δ, where u has a kink); with ``exclusion``, over the reach of
    each species' centres only, d/2 inside the wall. Rows of a table that gives no bins get
    point values."""

    n: int = eqx.field(static=True, default=8)
    exclusion: bool = eqx.field(static=True, default=False)

    @property
    def label(self):
        edge = ", centres d/2 inside the wall" if self.exclusion else ""
        return f"bin averages ({self.n} Gauss points a side{edge})"

    def reads(self, bins):
        return bool(bins)

    def _diameters(self, model):
        m = model.material
        zero = jnp.zeros(())
        if not self.exclusion:
            return (zero, zero)
        return (m.d_small, m.d_large)

    def layer_positions(self, bins):
        """The chord positions (m) at which :meth:`depth_average` reads the flow's layer in an
        unturned frame: the bins' Gauss columns, then their centres."""
        x_lo, x_hi = (jnp.asarray(b) for b in bins[:2])
        xq, _ = _nodes(x_lo, x_hi, self.n)
        return jnp.concatenate([xq.ravel(), 0.5 * (x_lo + x_hi)])

    def _columns(self, model, bins, offset, layer=None):
        """The bins' Gauss columns: x nodes and weights (rows, n), the bin centres (x, y), δ at
        the nodes, and the layer read at the nodes and centres (None where the frame is
        turned, so that u is evaluated point by point). ``layer``: the flow's layer at
        :meth:`layer_positions`, where the caller read it with other positions."""
        flow = model.flow
        x_lo, x_hi, y_lo, y_hi = (jnp.asarray(b) for b in bins[:4])
        xq, wx = _nodes(x_lo, x_hi, self.n)  # (rows, n)
        xc, yc = 0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)
        if not is_unturned(offset):
            return xq, wx, xc, yc, flow.delta(xq), None
        # Unturned, every depth of a Gauss column shares its x: the layer (the rheology's
        # root in δ, where there is one) is read once per column and once per bin centre,
        # not once per point.
        both = flow.layer(self.layer_positions(bins)) if layer is None else layer
        at_q = jax.tree.map(lambda a: a[: xq.size].reshape(xq.shape), both)
        at_c = jax.tree.map(lambda a: a[xq.size :], both)
        return xq, wx, xc, yc, at_q[0], (at_q, at_c)

    @staticmethod
    def _u(model, xq, yq, xc, yc, offset, *, layers):
        """u (m/s) at the depths yq (…, rows, n_x, n_y) of the Gauss columns xq, and at the
        bin centres; from the columns' layers where :meth:`_columns` read them."""
        flow = model.flow
        if layers is not None:
            at_q, at_c = layers
            return flow.column_u(xq, yq, at_q), flow.column_u(xc, yc[:, None], at_c)[:, 0]
        xx = jnp.broadcast_to(xq[..., None], yq.shape)
        u = _point_velocity(
            flow,
            model.geometry,
            jnp.concatenate([xx.ravel(), xc]),
            jnp.concatenate([yq.ravel(), yc]),
            offset,
        )
        return u[: xx.size].reshape(yq.shape), u[xx.size :]

    @staticmethod
    def _mixed(total, weight, point, f_small):
        """Each species' average total/weight (the bin-centre value where it has no weight),
        mixed by the small tracers' time fraction."""
        ok = weight > 0
        mean = jnp.where(ok, total / jnp.where(ok, weight, 1.0), point)
        return f_small * mean[0] + (1.0 - f_small) * mean[1]

    def depth_average(self, model, bins, offset, noise=None, layer=None):
        """Area average of u (m/s) over each bin (x_lo, x_hi, y_lo, y_hi, small time fraction),
        species by species over their centres' reach, mixed by the measured time fraction.
        With a location ``noise`` (m, one sd; None: none), over the locations whose noisy
        depth falls in the bin (:meth:`blurred_average`). ``layer``: the flow's layer at
        :meth:`layer_positions`, if already read."""
        if noise is not None:
            return self.blurred_average(model, bins, offset, noise, layer)
        y_lo, y_hi, f_small = (jnp.asarray(b) for b in bins[2:])
        xq, wx, xc, yc, kink, layers = self._columns(model, bins, offset, layer)
        d = jnp.stack(self._diameters(model))[:, None, None]  # (species, 1, 1)
        lo = jnp.broadcast_to(y_lo[:, None], (2, *xq.shape))
        hi = jnp.maximum(jnp.minimum(y_hi[:, None], accessible_depth(model.geometry, xq, d)), lo)
        mid = jnp.clip(kink, lo, hi)
        # (part above δ and below, species, rows, n_x, n_y): one batch of u evaluations.
        a, b = jnp.stack([lo, mid]), jnp.stack([mid, hi])
        yq, wy = _nodes(a, b, self.n)
        u, point = self._u(model, xq, yq, xc, yc, offset, layers=layers)
        total = jnp.sum(wx * jnp.sum(wy * u, -1), (0, -1))  # (species, rows)
        return self._mixed(total, jnp.sum(wx * (b - a), (0, -1)), point, f_small)

    def blurred_average(self, model, bins, offset, noise, layer=None):
        """The bin average of u (m/s) a record with Gaussian location noise of sd ``noise``
        (m) measures: a location at true depth y' lands in the bin [y_lo, y_hi] with chance
        p(y') = Φ((y_hi − y')/σ) − Φ((y_lo − y')/σ), so the bin holds ∫ u p dA / ∫ p dA over
        the centres' reach, whose true depths start at the free surface (y' = 0). Noise
        spreads the bin by about 4σ each way: near the surface it brings slower locations in
        from below, and a top layer reads slow (by 1 % mid-chord and up to 9 % at the chord
        ends at 1 mm of noise on a simulated bed). The noise along x is left out: the bins
        there are 10-20 times wider than it."""
        y_lo, y_hi, f_small = (jnp.asarray(b) for b in bins[2:])
        sigma = jnp.maximum(jnp.asarray(noise, float), 1e-9)
        xq, wx, xc, yc, kink, layers = self._columns(model, bins, offset, layer)
        d = jnp.stack(self._diameters(model))[:, None, None]  # (species, 1, 1)
        reach = jnp.maximum(accessible_depth(model.geometry, xq, d), 0.0)
        shape = (2, *xq.shape)
        top = jnp.clip(jnp.broadcast_to(y_lo[:, None] - 4.0 * sigma, shape), 0.0, reach)
        bottom = jnp.clip(jnp.broadcast_to(y_hi[:, None] + 4.0 * sigma, shape), top, reach)
        # Break the true depths where p's shoulders start and where u has its kink.
        cuts = jnp.sort(
            jnp.stack(
                [
                    top,
                    jnp.clip(y_lo[:, None], top, bottom),
                    jnp.clip(kink, top, bottom),
                    jnp.clip(y_hi[:, None], top, bottom),
                    bottom,
                ]
            ),
            axis=0,
        )
        yq, wy = _nodes(cuts[:-1], cuts[1:], self.n)  # (4, species, rows, n_x, n_y)
        ylo, yhi = y_lo[:, None, None], y_hi[:, None, None]
        p = jax.scipy.stats.norm.cdf((yhi - yq) / sigma) - jax.scipy.stats.norm.cdf(
            (ylo - yq) / sigma
        )
        u, point = self._u(model, xq, yq, xc, yc, offset, layers=layers)
        total = jnp.sum(wx * jnp.sum(wy * p * u, -1), (0, -1))  # (species, rows)
        weight = jnp.sum(wx * jnp.sum(wy * p, -1), (0, -1))
        return self._mixed(total, weight, point, f_small)

    def velocity(self, model, x, y, bins, offset=0.0):
        if not bins:
            return PointValues().velocity(model, x, y, bins, offset)
        return self.depth_average(model, bins, offset)

    def surface(self, model, x, bins, offset=0.0):
        if not bins:
            return PointValues().surface(model, x, bins, offset)
        return self.depth_average(model, bins, offset)

    def concentration(self, sol, model, cells, bins):
        """C_f0 O_s / (C_f0 O_s + (1 − C_f0) O_L) of each bin (s_lo, s_hi, η_lo, η_hi), O the
        model occupancy of each species' centres: in a column the centres of diameter d fill
        y ∈ [0, H_d(x)] in the order the particles fill [0, H_w], so a bin of centres is a
        stretched bin of the model's η (docs/paper_notes.md, §15)."""
        from ..segregation import column_values

        if not bins:
            return PointValues().concentration(sol, model, cells, bins)
        geo = model.geometry
        two_l = 2.0 * geo.half_chord
        s_lo, s_hi, e_lo, e_hi = (jnp.asarray(b) for b in bins)
        sq, ws = _nodes(s_lo, s_hi, self.n)
        xq = two_l * sq
        H = geo.bed_depth(xq)
        occupancy = []
        for d, species in zip(self._diameters(model), (1.0, 0.0), strict=True):
            span = accessible_depth(geo, xq, d) / H
            good = span > 1e-9
            span = jnp.where(good, span, 1.0)
            m_lo = jnp.where(good, jnp.clip(e_lo[:, None] / span, 0.0, 1.0), 0.0)
            m_hi = jnp.where(good, jnp.clip(e_hi[:, None] / span, 0.0, 1.0), 0.0)
            eq, we = _nodes(m_lo, m_hi, self.n)
            c = column_values(sol, model, jnp.broadcast_to(sq[..., None], eq.shape), eq)
            c = species * c + (1.0 - species) * (1.0 - c)
            occupancy.append(jnp.sum(ws * H * jnp.sum(we * c, -1), -1))
        g = sol.grid
        total_s = jnp.sum(g.area * sol.concentration)
        total_l = jnp.sum(g.area) - total_s
        cf0 = model.material.fines_fraction
        fs = cf0 * occupancy[0] / total_s
        fl = (1.0 - cf0) * occupancy[1] / total_l
        ok = fs + fl > 0
        point = PointValues().concentration(sol, model, cells, bins)
        return jnp.where(ok, fs / jnp.where(ok, fs + fl, 1.0), point)


#: What a fit uses unless told otherwise.
DEFAULT_SAMPLING = BinAverages()

#: How the model is sampled in the data's bins, by config name ([fit] sampling).
SAMPLINGS = {"bins": BinAverages, "points": PointValues}


def make_sampling(name: str, points: int = 8, exclusion: bool = False):
    """The sampling named ``name``, with ``points`` Gauss points a side and the wall
    ``exclusion`` where it averages over bins."""
    cls = SAMPLINGS[name]
    return cls(points, exclusion) if cls is BinAverages else cls()
