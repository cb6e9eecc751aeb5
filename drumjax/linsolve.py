"""A lineax solver for column-ordered block-banded operators with one dense bordered last row.

The segregation Jacobian on an (nx, ny) grid couples cell (i, j) only to cells
(i + di, j + dj) with |di| <= px, |dj| <= py, except its last row, which holds the fines-mass
constraint. The solver reads the band with (2px+1)(2py+1) coloured matrix-vector products
(fewer, by a cross colouring, when the stencil is a cross) and the dense row with one
transposed product, so it never forms an N x N matrix.

Grouping px neighbouring columns into one block makes the band exactly block-tridiagonal,
with dense (px·ny × px·ny) blocks, and block Thomas factors it in O(nx px² ny³): for the
κ = 1/3 stencil (px = 2) that is 4× the flops of a single-column factor, and it is the exact
inverse, so Newton needs no inner iterations. (The earlier design lumped the |di| = 2
couplings onto single-column blocks and used that factor to precondition GMRES: about 20
Krylov iterations per Newton step, each a scan over the columns; the direct block solve is
several times faster on every grid measured.) The bordered row is handled by Sherman-Morrison
around a copy whose last row is a unit row, and the transposed solve reuses the same factor.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import lineax as lx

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


def _superblocks(band, shape, px, py, cross=False):
    """Blocks (lower, diag, upper) of the exact block-tridiagonal form of the band, px
    neighbouring columns to a block of m = px·ny cells, so couplings |di| <= px reach only the
    next block. ``diag`` is dense (nb, m, m). For a cross stencil the off-diagonal blocks couple
    a cell only to cells of its own row j, and are stored compactly as (nb, ny, px, px); else
    they are dense. When px does not divide nx, identity columns are put in front (the
    bordered last cell stays last)."""
    nx, ny = shape
    pad = (-nx) % px
    nb = (nx + pad) // px
    # couple[di][i] = M[(i, :), (i + di, :)], each (ny, ny): the band's diagonals in j laid out
    # by dense products with shifted identities, no scatter.
    couple = sum(
        band[:, b, :, :, None] * jnp.eye(ny, k=b - py, dtype=band.dtype) for b in range(2 * py + 1)
    )
    if pad:
        front = jnp.zeros((2 * px + 1, pad, ny, ny), band.dtype)
        front = front.at[px].set(jnp.eye(ny, dtype=band.dtype))
        couple = jnp.concatenate([front, couple], axis=1)
        band = jnp.concatenate([jnp.zeros(band.shape[:2] + (pad, ny), band.dtype), band], axis=2)
    couple = couple.reshape(2 * px + 1, nb, px, ny, ny)
    zero = jnp.zeros((nb, ny, ny), band.dtype)

    def dense(k):
        rows = []
        for a in range(px):
            cols = []
            for a2 in range(px):
                di = px * k + a2 - a
                cols.append(couple[di + px, :, a] if abs(di) <= px else zero)
            rows.append(jnp.concatenate(cols, axis=2))
        return jnp.concatenate(rows, axis=1)

    if not cross:
        return dense(-1), dense(0), dense(1)
    on_row = band[:, py].reshape(2 * px + 1, nb, px, ny)  # dj = 0 entries

    def compact(k):
        out = jnp.zeros((nb, ny, px, px), band.dtype)
        for a in range(px):
            for a2 in range(px):
                di = px * k + a2 - a
                if abs(di) <= px:
                    out = out.at[:, :, a, a2].set(on_row[di + px, :, a])
        return out

    return compact(-1), dense(0), compact(1)


def _mul(A, X):
    """A @ X for an off-diagonal block A, dense (m, m) or compact (ny, px, px)."""
    if A.ndim == 2:
        return A @ X
    ny, px = A.shape[0], A.shape[1]
    Xr = X.reshape((px, ny) + X.shape[1:])
    extra = (1,) * (X.ndim - 1)
    # px² scaled rows, not a batched 2 x 2 product: XLA handles the former far better.
    rows = [sum(A[:, a, b].reshape((ny,) + extra) * Xr[b] for b in range(px)) for a in range(px)]
    return jnp.concatenate(rows, axis=0)


def _rmul(X, A):
    """X @ A for an off-diagonal block A, dense or compact; X is (r, m)."""
    if A.ndim == 2:
        return X @ A
    ny, px = A.shape[0], A.shape[1]
    Xr = X.reshape(X.shape[0], px, ny)
    cols = [sum(Xr[:, a] * A[:, a, b] for a in range(px)) for b in range(px)]
    return jnp.concatenate(cols, axis=1)


def _transpose(A):
    return A.T if A.ndim == 2 else jnp.swapaxes(A, 1, 2)


def _pad(v, shape, px):
    """Flat vector of ``shape`` cells in the padded block order of :func:`_superblocks`."""
    nx, ny = shape
    pad = (-nx) % px
    return jnp.concatenate([jnp.zeros(pad * ny, v.dtype), v.reshape(-1)]) if pad else v.reshape(-1)


def _thomas_factor(lower, diag, upper):
    """Block Thomas: explicit inverses of the Schur complements, Dinv_i = (D_i - A_i G_{i-1})⁻¹,
    and G_i = Dinv_i U_i. Explicit inverses make each later solve two mat-vecs per block."""

    def step(prev_G, blk):
        A, D, U = blk
        S = D - _mul(A, prev_G)
        Dinv = jsl.lu_solve(jsl.lu_factor(S), jnp.eye(S.shape[0], dtype=S.dtype))
        G = _rmul(Dinv, U)
        return G, (Dinv, G)

    m = diag.shape[-1]
    _, (Dinvs, Gs) = jax.lax.scan(step, jnp.zeros((m, m), diag.dtype), (lower, diag, upper))
    return Dinvs, Gs


def _thomas_solve(lower, Dinvs, Gs, b):
    """x = A⁻¹ b for the factored block-tridiagonal A = L Ũ (L: S_i and A_i; Ũ: I and G_i)."""

    def fwd(prev_y, blk):
        A, Dinv, rhs = blk
        y = Dinv @ (rhs - _mul(A, prev_y))
        return y, y

    m = b.shape[1]
    _, ys = jax.lax.scan(fwd, jnp.zeros(m, b.dtype), (lower, Dinvs, b), unroll=4)

    def bwd(next_x, blk):
        y, G = blk
        x = y - G @ next_x
        return x, x

    _, xs = jax.lax.scan(bwd, jnp.zeros(m, b.dtype), (ys, Gs), reverse=True, unroll=4)
    return xs


def _thomas_solve_transposed(lower, Dinvs, Gs, b):
    """x = A⁻ᵀ b from the same factors: Ũᵀ z = b forward, then Lᵀ x = z backward."""

    def fwd(G_prev_z, blk):
        G, rhs = blk
        z = rhs - G_prev_z
        return G.T @ z, z

    m = b.shape[1]
    _, zs = jax.lax.scan(fwd, jnp.zeros(m, b.dtype), (Gs, b), unroll=4)
    lower_next = jnp.concatenate([lower[1:], jnp.zeros_like(lower[:1])])

    def bwd(next_x, blk):
        A_next, Dinv, z = blk
        x = Dinv.T @ (z - _mul(_transpose(A_next), next_x))
        return x, x

    _, xs = jax.lax.scan(
        bwd, jnp.zeros(m, b.dtype), (lower_next, Dinvs, zs), reverse=True, unroll=4
    )
    return xs


def gmres(matvec, precond, b, x0, rtol, atol, *, restart, max_restarts):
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
    w: jax.Array  # B⁻¹ e_N
    wt: jax.Array  # B⁻ᵀ q
    q: jax.Array  # bordered row minus e_N
    transposed: bool = eqx.field(static=True)


def _factor(lower, diag, upper, last_row):
    """Factor A = B + e_N qᵀ: B is the band with its last row replaced by the unit row e_N
    (block-tridiagonal and regular), q the bordered row minus e_N (Sherman-Morrison)."""
    nb, m, _ = diag.shape
    diag = diag.at[-1, -1, :].set(0.0).at[-1, -1, -1].set(1.0)
    # The last cell's couplings to the block before: its row of the compact (ny, px, px)
    # form is (j = ny - 1, a = px - 1).
    lower = lower.at[-1, -1, :].set(0.0) if lower.ndim == 3 else lower.at[-1, -1, -1].set(0.0)
    e_N = jnp.zeros(nb * m, diag.dtype).at[-1].set(1.0)
    q = last_row - e_N
    Dinvs, Gs = _thomas_factor(lower, diag, upper)
    w = _thomas_solve(lower, Dinvs, Gs, e_N.reshape(nb, m)).reshape(-1)
    wt = _thomas_solve_transposed(lower, Dinvs, Gs, q.reshape(nb, m)).reshape(-1)
    return _Factor(lower, Dinvs, Gs, w, wt, q, False)


def _apply_factor(f: _Factor, v):
    nb, m = f.Dinvs.shape[:2]
    if f.transposed:
        z = _thomas_solve_transposed(f.lower, f.Dinvs, f.Gs, v.reshape(nb, m)).reshape(-1)
        return z - f.wt * z[-1] / (1.0 + f.wt[-1])
    z = _thomas_solve(f.lower, f.Dinvs, f.Gs, v.reshape(nb, m)).reshape(-1)
    return z - f.w * jnp.dot(f.q, z) / (1.0 + jnp.dot(f.q, f.w))


class _State(eqx.Module):
    factor: _Factor
    operator: Any


class BorderedBlockBanded(lx.AbstractLinearSolver):
    """Direct solver for (nx, ny)-shaped block-banded operators (half-widths px, py) with a
    dense last row: block Thomas on blocks of px columns, Sherman-Morrison for the row. With
    ``krylov`` the factor preconditions GMRES on the exact operator, for operators that carry
    further, non-banded terms. The transpose reuses the factor."""

    shape: tuple = eqx.field(static=True)
    px: int = eqx.field(static=True, default=1)
    py: int = eqx.field(static=True, default=1)
    rtol: float = eqx.field(static=True, default=1e-12)
    atol: float = eqx.field(static=True, default=1e-30)
    restart: int = eqx.field(static=True, default=20)
    max_restarts: int = eqx.field(static=True, default=10)
    krylov: bool = eqx.field(static=True, default=False)
    #: A factor that breaks down, or a non-finite right-hand side, gives zero and success
    #: instead of the ``singular`` result (for tangents at points the caller reports failed).
    zero_on_breakdown: bool = eqx.field(static=True, default=False)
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
        blocks = _superblocks(band, self.shape, self.px, self.py, self.cross)
        e = jnp.zeros((nx, ny)).at[-1, -1].set(1.0)
        last_row = _pad(operator.transpose().mv(e), self.shape, self.px)
        return _State(_factor(*blocks, last_row), operator if self.krylov else None)

    def _direct(self, f: _Factor, b):
        nx, ny = self.shape
        return _apply_factor(f, _pad(b, self.shape, self.px))[-nx * ny :]

    def compute(self, state: _State, vector, options):
        nx, ny = self.shape
        b = vector.reshape(-1)
        # A zero right-hand side has the exact answer zero, whatever the operator: the implicit
        # JVP of a solve with no tangent passes one, possibly at a failed, non-finite root.
        zero_b = ~jnp.any(b != 0)
        if state.operator is None:
            x = self._direct(state.factor, b)
            # A factor that breaks down (a singular Schur block at a bad trial point) is a
            # failed solve with a finite answer, so that Newton stops at a finite iterate
            # instead of carrying inf into the implicit gradient.
            finite_b = jnp.all(jnp.isfinite(b))
            broke = ~jnp.all(jnp.isfinite(x)) & (finite_b | self.zero_on_breakdown)
            x = jnp.where(zero_b | broke, 0.0, x)
            failed = broke & ~zero_b & (not self.zero_on_breakdown)
            result = lx.RESULTS.where(failed, lx.RESULTS.singular, lx.RESULTS.successful)
            return x.reshape(nx, ny), result, {}
        op = state.operator
        x, rn, nmv, ok = gmres(
            lambda v: op.mv(v.reshape(nx, ny)).reshape(-1),
            lambda v: self._direct(state.factor, v),
            b,
            jnp.zeros_like(b),
            self.rtol,
            self.atol,
            restart=self.restart,
            max_restarts=self.max_restarts,
        )
        # A non-finite right-hand side (optimistix evaluates some branches on placeholder
        # values) gives a non-finite answer, as a direct solve would: that is not a GMRES failure.
        ok = ok | ~jnp.all(jnp.isfinite(b)) | zero_b
        bad = False
        if self.zero_on_breakdown:
            # The factor of a singular operator breaks down: its preconditioned residual is
            # non-finite, and GMRES cannot converge either.
            bad = ~jnp.all(jnp.isfinite(x)) | ~jnp.all(jnp.isfinite(self._direct(state.factor, b)))
            ok = ok | bad
        x = jnp.where(zero_b | bad, 0.0, x)
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return x.reshape(nx, ny), result, {"matvecs": nmv, "residual_norm": rn}

    def transpose(self, state: _State, options):
        f = dataclasses.replace(state.factor, transposed=not state.factor.transposed)
        op = None if state.operator is None else state.operator.transpose()
        return _State(f, op), options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True
