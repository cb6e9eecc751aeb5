"""A direct lineax solver for block-banded matrices with one dense bordered (last) row.

The segregation Jacobian on a column-ordered (nx, ny) grid couples cell (i, j) only to cells
(i + di, j + dj) with |di| <= px, |dj| <= py, except its last row, which holds the fines-mass
constraint. The solver reads the band with (2px+1)(2py+1) coloured matrix-vector products and
the dense row with one transposed product, so it never forms an N x N matrix. Columns are
grouped px at a time into super-blocks, which makes the band block-tridiagonal; block Thomas
then costs O(nx ny³ px²). The bordered row is handled by Sherman-Morrison around a copy of the
matrix whose last row is replaced by a unit row.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import lineax as lx

__all__ = ["BorderedBlockBanded", "probe_band"]


def probe_band(mv, shape, px, py, dtype=float):
    """Band entries band[di+px, dj+py, i, j] = M[(i,j), (i+di, j+dj)] of a linear map ``mv``
    on arrays of ``shape`` = (nx, ny)."""
    nx, ny = shape
    mx, my = 2 * px + 1, 2 * py + 1
    ii = jnp.arange(nx)[:, None]
    jj = jnp.arange(ny)[None, :]
    seeds = jnp.stack(
        [((ii % mx == cx) & (jj % my == cy)).astype(dtype) for cx in range(mx) for cy in range(my)]
    )
    outs = jax.vmap(mv)(seeds).reshape(mx, my, nx, ny)
    rows = []
    for di in range(-px, px + 1):
        cols = []
        for dj in range(-py, py + 1):
            cx = (ii + di) % mx
            cy = (jj + dj) % my
            val = outs[cx, cy, ii, jj]
            ok = (ii + di >= 0) & (ii + di < nx) & (jj + dj >= 0) & (jj + dj < ny)
            cols.append(jnp.where(ok, val, 0.0))
        rows.append(jnp.stack(cols))
    return jnp.stack(rows)


def _blocks_from_band(band, nx, ny, px, py):
    """Dense (ny x ny) blocks blocks[i, di+px] = M[(i, :), (i+di, :)]."""
    j = jnp.arange(ny)
    blocks = jnp.zeros((nx, 2 * px + 1, ny, ny), band.dtype)
    for a in range(2 * px + 1):
        for b in range(2 * py + 1):
            dj = b - py
            col = j + dj
            ok = (col >= 0) & (col < ny)
            blocks = blocks.at[:, a, j, jnp.clip(col, 0, ny - 1)].add(
                jnp.where(ok[None, :], band[a, b], 0.0)
            )
    return blocks


def _supertridiagonal(blocks, nx, ny, px):
    """Group px columns per super-block: returns (lower, diag, upper), each (nb, m, m)."""
    g = max(px, 1)
    nb = -(-nx // g)
    pad = nb * g - nx
    m = g * ny
    full = jnp.zeros((nb, 3, m, m), blocks.dtype)
    for i in range(nx):
        for a in range(2 * px + 1):
            k = i + a - px
            if k < 0 or k >= nx:
                continue
            I, K = i // g, k // g
            rel = K - I + 1
            full = full.at[
                I, rel, (i % g) * ny : (i % g + 1) * ny, (k % g) * ny : (k % g + 1) * ny
            ].set(blocks[i, a])
    if pad:
        # Padding unknowns get identity rows so the grouped system stays square and regular.
        eye = jnp.eye(ny, dtype=blocks.dtype)
        for p in range(pad):
            r = (nx + p) % g
            full = full.at[nb - 1, 1, r * ny : (r + 1) * ny, r * ny : (r + 1) * ny].set(eye)
    return full[:, 0], full[:, 1], full[:, 2], pad


def _thomas_factor(lower, diag, upper):
    def step(carry, blk):
        prev_G = carry
        A, D, U = blk
        Dp = D - A @ prev_G
        lu = jsl.lu_factor(Dp)
        G = jsl.lu_solve(lu, U)
        return G, (lu, G)

    nb, m, _ = diag.shape
    _, (lus, Gs) = jax.lax.scan(step, jnp.zeros((m, m), diag.dtype), (lower, diag, upper))
    return lus, Gs


def _thomas_solve(lower, lus, Gs, b):
    def fwd(prev_y, blk):
        A, lu, rhs = blk
        y = jsl.lu_solve(lu, rhs - A @ prev_y)
        return y, y

    m = b.shape[1]
    _, ys = jax.lax.scan(fwd, jnp.zeros(m, b.dtype), (lower, lus, b))

    def bwd(next_x, blk):
        y, G = blk
        x = y - G @ next_x
        return x, x

    _, xs = jax.lax.scan(bwd, jnp.zeros(m, b.dtype), (ys, Gs), reverse=True)
    return xs


class _Factor(eqx.Module):
    lower: jax.Array
    lus: tuple
    Gs: jax.Array
    w: jax.Array  # B^{-1} e_N (or B^{-T} q for the transpose)
    q: jax.Array  # bordered row minus e_N
    transposed: bool = eqx.field(static=True)


class BorderedBlockBanded(lx.AbstractLinearSolver):
    """Direct solver for (nx, ny)-shaped block-banded operators with a dense last row."""

    shape: tuple = eqx.field(static=True)
    px: int = eqx.field(static=True, default=1)
    py: int = eqx.field(static=True, default=1)

    def _pack(self, v):
        nx, ny = self.shape
        g = max(self.px, 1)
        nb = -(-nx // g)
        flat = jnp.concatenate([v.reshape(-1), jnp.zeros(nb * g * ny - nx * ny, v.dtype)])
        return flat.reshape(nb, g * ny)

    def _unpack(self, s):
        nx, ny = self.shape
        return s.reshape(-1)[: nx * ny].reshape(nx, ny)

    def _factor(self, band_blocks, last_row, transposed):
        nx, ny = self.shape
        N = nx * ny
        blocks = band_blocks
        # Replace the last row by the unit row e_N: B is then banded and regular.
        blocks = blocks.at[nx - 1, :, ny - 1, :].set(0.0)
        blocks = blocks.at[nx - 1, self.px, ny - 1, ny - 1].set(1.0)
        e_N = jnp.zeros(N, blocks.dtype).at[-1].set(1.0)
        q = last_row.reshape(-1) - e_N
        if transposed:
            blocks = _transpose_blocks(blocks, nx, self.px)
        lower, diag, upper, _ = _supertridiagonal(blocks, nx, ny, self.px)
        lus, Gs = _thomas_factor(lower, diag, upper)
        rhs = q if transposed else e_N
        w = self._unpack(_thomas_solve(lower, lus, Gs, self._pack(rhs.reshape(nx, ny)))).reshape(-1)
        return _Factor(lower, lus, Gs, w, q, transposed)

    def init(self, operator, options: dict[str, Any]):
        nx, ny = self.shape
        if operator.in_structure().shape != (nx, ny):
            raise ValueError(
                f"operator acts on {operator.in_structure().shape}, expected {(nx, ny)}"
            )
        band = probe_band(operator.mv, (nx, ny), self.px, self.py)
        blocks = _blocks_from_band(band, nx, ny, self.px, self.py)
        e = jnp.zeros((nx, ny)).at[-1, -1].set(1.0)
        last_row = operator.transpose().mv(e)
        return (blocks, last_row, self._factor(blocks, last_row, False))

    def compute(self, state, vector, options):
        _, _, f = state
        nx, ny = self.shape
        z = self._unpack(_thomas_solve(f.lower, f.lus, f.Gs, self._pack(vector))).reshape(-1)
        if f.transposed:
            x = z - f.w * z[-1] / (1.0 + f.w[-1])
        else:
            x = z - f.w * jnp.dot(f.q, z) / (1.0 + jnp.dot(f.q, f.w))
        return x.reshape(nx, ny), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        blocks, last_row, f = state
        return (blocks, last_row, self._factor(blocks, last_row, not f.transposed)), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


def _transpose_blocks(blocks, nx, px):
    """Blocks of M^T: (M^T)[i, i+d] = M[i+d, i]^T."""
    out = jnp.zeros_like(blocks)
    for i in range(nx):
        for a in range(2 * px + 1):
            d = a - px
            k = i + d
            if 0 <= k < nx:
                out = out.at[i, a].set(blocks[k, 2 * px - a].T)
    return out
