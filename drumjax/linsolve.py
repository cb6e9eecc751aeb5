"""A lineax solver for column-ordered block-banded operators with one dense bordered last row.

The segregation Jacobian on an (nx, ny) grid couples cell (i, j) only to cells
(i + di, j + dj) with |di| <= px, |dj| <= py, except its last row, which holds the fines-mass
constraint. The solver reads the band with (2px+1)(2py+1) coloured matrix-vector products
(fewer, by a cross colouring, when the stencil is a cross) and the dense row with one
transposed product, so it never forms an N x N matrix.

The |di| <= 1 part of the band is block-tridiagonal with dense (ny x ny) blocks and is
factored by block Thomas in O(nx ny³); the bordered row is handled by Sherman-Morrison around
a copy whose last row is a unit row. For px = 1 (the first-order upwind stencil) that factor
*is* the inverse. For px = 2 (the κ = 1/3 stencil) the |di| = 2 couplings are lumped onto the
|di| = 1 blocks on the same side, and that factor preconditions a right-preconditioned
restarted GMRES on the exact operator: defect correction, made exact by the
Krylov outer loop. (Simply dropping the |di| = 2 couplings gives a useless preconditioner:
the spectral radius of I - P⁻¹A is about 45 on the paper's case, against 0.66 lumped and 0.87
for the first-order upwind Jacobian.)
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import lineax as lx
import numpy as np

__all__ = ["BorderedBlockBanded", "probe_band", "cross_colouring", "gmres"]


def cross_colouring(px, py):
    """(m, k): colour (i + k j) mod m separates every pair of cells that share a row of a
    cross-shaped stencil (|di| <= px on a row line, |dj| <= py on a column line): m probes,
    independent of the grid size (10 for px = py = 2, 5 for px = py = 1)."""
    arms = [(a, 0) for a in range(-px, px + 1)] + [(0, b) for b in range(-py, py + 1) if b]
    diffs = {(p[0] - q[0], p[1] - q[1]) for p in arms for q in arms} - {(0, 0)}
    for m in range(1, (2 * px + 1) * (2 * py + 1) + 1):
        for k in range(m):
            if all((dx + k * dy) % m for dx, dy in diffs):
                return m, k
    raise AssertionError("unreachable: the box colouring always works")


def probe_band(mv, shape, px, py, dtype=float, cross=False):
    """Band entries band[di+px, dj+py, i, j] = M[(i,j), (i+di, j+dj)] of a linear map ``mv``
    on arrays of ``shape`` = (nx, ny). With ``cross`` the map may couple (i, j) only to cells on
    its own row and column lines, which needs fewer probes (:func:`cross_colouring`)."""
    nx, ny = shape
    mx, my = 2 * px + 1, 2 * py + 1
    ii = jnp.arange(nx)[:, None]
    jj = jnp.arange(ny)[None, :]
    di = jnp.arange(-px, px + 1)[:, None, None, None]
    dj = jnp.arange(-py, py + 1)[None, :, None, None]
    ok = (ii + di >= 0) & (ii + di < nx) & (jj + dj >= 0) & (jj + dj < ny)
    if cross:
        m, k = cross_colouring(px, py)
        colour = (ii + k * jj) % m
        seeds = jnp.stack([(colour == q).astype(dtype) for q in range(m)])
        outs = jax.vmap(mv)(seeds)
        val = outs[(ii + di + k * (jj + dj)) % m, ii, jj]
        ok = ok & ((di == 0) | (dj == 0))
        return jnp.where(ok, val, 0.0)
    seeds = jnp.stack(
        [((ii % mx == cx) & (jj % my == cy)).astype(dtype) for cx in range(mx) for cy in range(my)]
    )
    outs = jax.vmap(mv)(seeds).reshape(mx, my, nx, ny)
    val = outs[(ii + di) % mx, (jj + dj) % my, ii, jj]
    return jnp.where(ok, val, 0.0)


def _tridiagonal_blocks(band, ny, px, py):
    """Dense blocks (lower, diag, upper), each (nx, ny, ny), of the block-tridiagonal
    approximation: M[(i,:), (i+d,:)] for d = -1, 0, 1, with the couplings to columns i +- 2..px
    lumped onto the neighbouring column on the same side (same row sums)."""
    j = jnp.arange(ny)
    side = np.sign(np.arange(-px, px + 1))
    lumped = [jnp.sum(band[side == d], axis=0) if d else band[px] for d in (-1, 0, 1)]
    out = []
    for part in lumped:
        blk = jnp.zeros(band.shape[2:] + (ny,), band.dtype)
        for b in range(2 * py + 1):
            col = j + b - py
            ok = (col >= 0) & (col < ny)
            blk = blk.at[:, j, jnp.clip(col, 0, ny - 1)].add(jnp.where(ok[None, :], part[b], 0))
        out.append(blk)
    return tuple(out)


def _thomas_factor(lower, diag, upper):
    """Block Thomas: explicit inverses of the Schur complements, Dinv_i = (D_i - A_i G_{i-1})⁻¹,
    and G_i = Dinv_i U_i. Explicit inverses make each later solve two mat-vecs per column."""

    def step(prev_G, blk):
        A, D, U = blk
        S = D - A @ prev_G
        Dinv = jsl.lu_solve(jsl.lu_factor(S), jnp.eye(S.shape[0], dtype=S.dtype))
        G = Dinv @ U
        return G, (Dinv, G)

    m = diag.shape[-1]
    _, (Dinvs, Gs) = jax.lax.scan(step, jnp.zeros((m, m), diag.dtype), (lower, diag, upper))
    return Dinvs, Gs


def _thomas_solve(lower, Dinvs, Gs, b):
    def fwd(prev_y, blk):
        A, Dinv, rhs = blk
        y = Dinv @ (rhs - A @ prev_y)
        return y, y

    m = b.shape[1]
    _, ys = jax.lax.scan(fwd, jnp.zeros(m, b.dtype), (lower, Dinvs, b), unroll=8)

    def bwd(next_x, blk):
        y, G = blk
        x = y - G @ next_x
        return x, x

    _, xs = jax.lax.scan(bwd, jnp.zeros(m, b.dtype), (ys, Gs), reverse=True, unroll=8)
    return xs


def gmres(matvec, precond, b, x0, rtol, atol, restart, max_restarts):
    """Right-preconditioned restarted GMRES(m) for ``matvec(x) = b`` on flat arrays.

    Each cycle stops as soon as its Givens estimate of the residual meets atol + rtol |b|;
    the true residual is checked between cycles. Returns (x, residual_norm, matvecs,
    converged).
    """
    n = b.shape[0]
    m = min(restart, n)
    tol = atol + rtol * jnp.linalg.norm(b)

    def cycle(x, r, beta):
        V = jnp.zeros((m + 1, n), b.dtype).at[0].set(r / jnp.where(beta > 0, beta, 1.0))
        R = jnp.zeros((m + 1, m), b.dtype)
        cs = jnp.zeros(m, b.dtype)
        sn = jnp.zeros(m, b.dtype)
        g = jnp.zeros(m + 1, b.dtype).at[0].set(beta)

        def cond(carry):
            k, _, _, _, _, g = carry
            return (k < m) & (jnp.abs(g[k]) > tol)

        def body(carry):
            k, V, R, cs, sn, g = carry
            w = matvec(precond(V[k]))
            mask = (jnp.arange(m + 1) <= k).astype(b.dtype)
            # Classical Gram-Schmidt twice: as stable as modified GS, and vectorised.
            h1 = (V @ w) * mask
            w = w - h1 @ V
            h2 = (V @ w) * mask
            w = w - h2 @ V
            hn = jnp.linalg.norm(w)
            V = V.at[k + 1].set(w / jnp.where(hn > 0, hn, 1.0))
            h = (h1 + h2).at[k + 1].set(hn)

            def rot(i, h):
                a, c = h[i], h[i + 1]
                return h.at[i].set(cs[i] * a + sn[i] * c).at[i + 1].set(-sn[i] * a + cs[i] * c)

            h = jax.lax.fori_loop(0, k, rot, h)
            den = jnp.hypot(h[k], h[k + 1])
            den = jnp.where(den > 0, den, 1.0)
            c_k, s_k = h[k] / den, h[k + 1] / den
            h = h.at[k].set(den).at[k + 1].set(0.0)
            g = g.at[k + 1].set(-s_k * g[k]).at[k].set(c_k * g[k])
            return k + 1, V, R.at[:, k].set(h), cs.at[k].set(c_k), sn.at[k].set(s_k), g

        k, V, R, _, _, g = jax.lax.while_loop(cond, body, (0, V, R, cs, sn, g))
        # Back substitution on the leading k x k triangle; unused rows are made identity.
        used = jnp.arange(m) < k
        Rk = jnp.where(used[:, None] & used[None, :], R[:m], jnp.eye(m, dtype=b.dtype))
        y = jsl.solve_triangular(Rk, jnp.where(used, g[:m], 0.0), lower=False)
        return x + precond(y @ V[:m]), k

    def cond(carry):
        _, _, rn, _, j = carry
        return (rn > tol) & (j < max_restarts)

    def body(carry):
        x, r, rn, nmv, j = carry
        x, k = cycle(x, r, rn)
        r = b - matvec(x)
        return x, r, jnp.linalg.norm(r), nmv + k + 1, j + 1

    r0 = b - matvec(x0)
    x, _, rn, nmv, _ = jax.lax.while_loop(cond, body, (x0, r0, jnp.linalg.norm(r0), 1, 0))
    return x, rn, nmv, rn <= tol


class _Factor(eqx.Module):
    lower: jax.Array
    Dinvs: jax.Array
    Gs: jax.Array
    w: jax.Array  # B^{-1} e_N (or B^{-T} q for the transpose)
    q: jax.Array  # bordered row minus e_N
    transposed: bool = eqx.field(static=True)


def _factor(lower, diag, upper, last_row, transposed):
    nx, ny, _ = diag.shape
    N = nx * ny
    # Replace the last row by the unit row e_N: B is then block-tridiagonal and regular.
    diag = diag.at[-1, -1, :].set(0.0).at[-1, -1, -1].set(1.0)
    lower = lower.at[-1, -1, :].set(0.0)
    e_N = jnp.zeros(N, diag.dtype).at[-1].set(1.0)
    q = last_row.reshape(-1) - e_N
    if transposed:
        zero = jnp.zeros_like(diag[:1])
        lower, diag, upper = (
            jnp.concatenate([zero, jnp.swapaxes(upper[:-1], 1, 2)]),
            jnp.swapaxes(diag, 1, 2),
            jnp.concatenate([jnp.swapaxes(lower[1:], 1, 2), zero]),
        )
    Dinvs, Gs = _thomas_factor(lower, diag, upper)
    rhs = q if transposed else e_N
    w = _thomas_solve(lower, Dinvs, Gs, rhs.reshape(nx, ny)).reshape(-1)
    return _Factor(lower, Dinvs, Gs, w, q, transposed)


def _apply_factor(f: _Factor, v):
    nx = f.lower.shape[0]
    z = _thomas_solve(f.lower, f.Dinvs, f.Gs, v.reshape(nx, -1)).reshape(-1)
    if f.transposed:
        return z - f.w * z[-1] / (1.0 + f.w[-1])
    return z - f.w * jnp.dot(f.q, z) / (1.0 + jnp.dot(f.q, f.w))


class _State(eqx.Module):
    blocks: tuple
    last_row: jax.Array
    factor: _Factor
    operator: Any


class BorderedBlockBanded(lx.AbstractLinearSolver):
    """Solver for (nx, ny)-shaped block-banded operators (half-widths px, py) with a dense
    last row: direct block Thomas for px = 1, block-Thomas-preconditioned GMRES for px > 1 or
    with ``krylov`` (for operators that carry further, non-banded terms)."""

    shape: tuple = eqx.field(static=True)
    px: int = eqx.field(static=True, default=1)
    py: int = eqx.field(static=True, default=1)
    rtol: float = eqx.field(static=True, default=1e-12)
    atol: float = eqx.field(static=True, default=1e-30)
    restart: int = eqx.field(static=True, default=20)
    max_restarts: int = eqx.field(static=True, default=10)
    krylov: bool = eqx.field(static=True, default=False)
    #: The operator couples each cell only along its own row and column lines (a cross): its
    #: band is read with fewer probes. The bordered last row is read separately either way.
    cross: bool = eqx.field(static=True, default=False)

    def init(self, operator, options: dict[str, Any]):
        nx, ny = self.shape
        if operator.in_structure().shape != (nx, ny):
            raise ValueError(
                f"operator acts on {operator.in_structure().shape}, expected {(nx, ny)}"
            )
        band = probe_band(operator.mv, (nx, ny), self.px, self.py, cross=self.cross)
        blocks = _tridiagonal_blocks(band, ny, self.px, self.py)
        e = jnp.zeros((nx, ny)).at[-1, -1].set(1.0)
        last_row = operator.transpose().mv(e)
        f = _factor(*blocks, last_row, False)
        # px = 1 without ``krylov``: the factor is the exact inverse, no GMRES needed.
        return _State(blocks, last_row, f, operator if (self.px > 1 or self.krylov) else None)

    def compute(self, state: _State, vector, options):
        nx, ny = self.shape
        b = vector.reshape(-1)
        if state.operator is None:
            return _apply_factor(state.factor, b).reshape(nx, ny), lx.RESULTS.successful, {}
        op = state.operator
        x, rn, nmv, ok = gmres(
            lambda v: op.mv(v.reshape(nx, ny)).reshape(-1),
            lambda v: _apply_factor(state.factor, v),
            b,
            jnp.zeros_like(b),
            self.rtol,
            self.atol,
            self.restart,
            self.max_restarts,
        )
        # A non-finite right-hand side (optimistix evaluates some branches on placeholder
        # values) gives a non-finite answer, as a direct solve would: that is not a GMRES failure.
        # A zero right-hand side has the exact answer zero, whatever the operator (the implicit
        # JVP of a stop-gradient solve passes one, possibly at a failed, non-finite root).
        zero_b = ~jnp.any(b != 0)
        ok = ok | ~jnp.all(jnp.isfinite(b)) | zero_b
        x = jnp.where(zero_b, 0.0, x)
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return x.reshape(nx, ny), result, {"matvecs": nmv, "residual_norm": rn}

    def transpose(self, state: _State, options):
        f = _factor(*state.blocks, state.last_row, not state.factor.transposed)
        op = None if state.operator is None else state.operator.transpose()
        return _State(state.blocks, state.last_row, f, op), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True
