"""A correlated model discrepancy: per observation kind, the misfit of neighbouring rows along
a profile (velocity and concentration: down each station's depth profile; surface velocity
and δ: along the chord) is AR(1)-correlated.

For the rows of one block (one profile), e = model − data has covariance
C = diag(σ²) + τ_k² R(ρ_k), R_ij = ρ_k^|i − j| (i, j the rows' ranks along the profile), so
−2 ln L = Σ_blocks [eᵀ C⁻¹ e + ln det C] + const. With C = L Lᵀ (a dense Cholesky per block,
blocks padded to one size: O(n m²) for n rows in blocks of at most m), least squares on the
whitened residuals w = L⁻¹ e and on one signed ρ_i = ±√(2 ln(L_ii/σ_i)) per row is maximum
likelihood, as for the independent discrepancy (ρ_k = 0 gives it back exactly). The
effective sample size of a kind is Σ_blocks 1ᵀ P⁻¹ 1, P the correlation matrix of C: the
number of independent rows that pin down a common offset as well as these rows do.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .kinds import KINDS
from .objective import FitArgs, Problem, residuals

__all__ = [
    "Blocks",
    "CorrelatedArgs",
    "profile_blocks",
    "residuals_with_correlated_discrepancy",
    "residuals_with_block_discrepancy",
    "block_covariances",
    "effective_sample_size",
    "lag1_autocorrelation",
    "unwhiten",
    "correlation_of",
    "RHO_START",
]


class Blocks(eqx.Module):
    """The profiles of a problem's data rows: ``index`` (blocks × m) their row numbers in
    residual order, padded with ``n_rows`` (the number of data rows) where a block is shorter
    than m; ``kind`` the index in :data:`KINDS` of each block's kind."""

    index: jax.Array
    kind: jax.Array
    n_rows: int = eqx.field(static=True, default=0)

    @property
    def valid(self):
        """Which entries of ``index`` are rows, not padding."""
        return self.index < self.n_rows


def profile_blocks(problem: Problem) -> Blocks:
    """The blocks of ``problem``'s rows along which each kind's discrepancy is correlated
    (``correlated_along`` of the kind): one per condition and kind for "chord", ordered by x;
    one per condition, kind and station x/2L for "depth", ordered by depth."""
    groups, start = [], 0
    for c in problem.conditions:
        cols = c.obs.row_columns(c.base.geometry)
        kinds = cols["kind"]
        for k in dict.fromkeys(kinds):
            rows = np.flatnonzero(kinds == k)
            if KINDS[k].correlated_along == "depth":
                station = np.round(cols["x_over_2L"][rows], 6)
                depth = cols["y_m"][rows]
                for s in np.unique(station):
                    mine = rows[station == s]
                    groups.append((k, start + mine[np.argsort(depth[station == s], kind="stable")]))
            else:
                groups.append((k, start + rows[np.argsort(cols["x_m"][rows], kind="stable")]))
        start += kinds.size
    m = max((g.size for _, g in groups), default=1)
    index = np.full((len(groups), m), start, dtype=np.int32)
    for b, (_, g) in enumerate(groups):
        index[b, : g.size] = g
    kind = np.asarray([KINDS.index(k) for k, _ in groups], dtype=np.int32)
    return Blocks(jnp.asarray(index), jnp.asarray(kind), start)


class CorrelatedArgs(FitArgs):
    """:class:`FitArgs` with the blocks of the correlated discrepancy and the rows' σ."""

    blocks: Blocks
    sigma: jax.Array

    @classmethod
    def of_fit(cls, args: FitArgs) -> CorrelatedArgs:
        problem = args.problem
        fields = {f: getattr(args, f) for f in FitArgs.__dataclass_fields__}
        return cls(
            **fields, blocks=profile_blocks(problem), sigma=jnp.asarray(problem.sigmas(), float)
        )


def _block_matrices(sigma_pad, tau_b, rho_b, blocks: Blocks):
    """C = diag(σ²) + τ² R(ρ) of every block (padding rows: 1 on the diagonal)."""
    idx, valid = blocks.index, blocks.valid
    m = idx.shape[1]
    S = sigma_pad[idx]
    # ρ^k by products, so that its derivative is exact at ρ = 0 too.
    powers = jnp.cumprod(
        jnp.concatenate(
            [jnp.ones((idx.shape[0], 1)), jnp.broadcast_to(rho_b[:, None], (idx.shape[0], m - 1))],
            axis=1,
        ),
        axis=1,
    )
    lag = np.abs(np.subtract.outer(np.arange(m), np.arange(m)))
    R = powers[:, lag]
    both = (valid[:, :, None] & valid[:, None, :]).astype(float)
    C = (tau_b**2)[:, None, None] * R * both + jax.vmap(jnp.diag)(S**2)
    return C, S


#: The start of each kind's correlation ρ_k.
RHO_START = 0.3


def correlation_of(a):
    """ρ = tanh² a in [0, 1): misfit of neighbouring rows along a profile is not
    anti-correlated, and ρ = 0 is a finite optimum (a = 0), where ln ρ would walk off."""
    return jnp.tanh(a) ** 2


def _cholesky(C):
    """Lower Cholesky factors of a batch of small SPD matrices (blocks × m × m), column by
    column in a loop of plain array operations. XLA's CPU LAPACK calls (batched potrf, trsm)
    inside the Levenberg–Marquardt step wedged its thread pool on the main job (the step
    never returned, at 0 % CPU); these loops of m steps have no custom calls."""
    m = C.shape[-1]
    rows = jnp.arange(m)

    def column(j, L):
        v = C[:, :, j] - jnp.einsum("bik,bk->bi", L, L[:, j, :])
        d = jnp.sqrt(v[:, j])
        col = jnp.where(rows[None, :] >= j, v / d[:, None], 0.0)
        return L.at[:, :, j].set(col)

    return jax.lax.fori_loop(0, m, column, jnp.zeros_like(C))


def _forward_substitution(L, E):
    """w with L w = E for each block (L lower triangular, blocks × m × m; E blocks × m)."""

    def row(i, w):
        return w.at[:, i].set((E[:, i] - jnp.einsum("bk,bk->b", L[:, i, :], w)) / L[:, i, i])

    return jax.lax.fori_loop(0, E.shape[1], row, jnp.zeros_like(E))


def _signed(theta_aug, args, p, n_kinds, correlated):
    idx = jnp.asarray([KINDS.index(k) for k in args.problem.kinds()])
    unit = args.tau_scale[idx] * args.tau_free[idx]
    tau = jnp.zeros(len(KINDS)).at[idx].set(jnp.sinh(theta_aug[p : p + n_kinds]) * unit)
    rho = jnp.zeros(len(KINDS))
    if correlated:
        rho = rho.at[idx].set(correlation_of(theta_aug[p + n_kinds : p + 2 * n_kinds]))
    return tau, rho


def residuals_with_correlated_discrepancy(theta_aug, args: CorrelatedArgs, correlated=True):
    """The joint maximum-likelihood residuals of θ, the discrepancies and their correlations:
    ``theta_aug`` = [θ, t_k, a_k for each kind of ``problem.kinds()``], τ_k = s_k |sinh t_k|
    (signed by t_k), ρ_k = tanh² a_k (without ``correlated``, no a_k and ρ = 0). Returns the
    whitened data residuals (in row order), the priors, then one signed ρ_i per datum; their
    sum of squares is −2 ln L + const."""
    problem = args.problem
    p = len(problem.par.free)
    n_kinds = len(problem.kinds())
    tau, rho = _signed(theta_aug, args, p, n_kinds, correlated)
    r0 = residuals(theta_aug[:p], eqx.tree_at(lambda a: a.tau, args, jnp.zeros(len(KINDS))))
    n = problem.n_data
    sigma = args.sigma
    e = r0[:n] * sigma
    fitted = jnp.concatenate(
        [jnp.full(c.obs.count(), c.weight != 0.0) for c in problem.conditions]
    ).astype(float)
    b = args.blocks
    pad = lambda v, fill: jnp.concatenate([v, jnp.full((1,), fill)])  # noqa: E731
    tau_b, rho_b = tau[b.kind], rho[b.kind]
    C, S = _block_matrices(pad(sigma, 1.0), tau_b, rho_b, b)
    L = _cholesky(C)
    E = pad(e, 0.0)[b.index]
    w = _forward_substitution(L, E)
    diag = jnp.diagonal(L, axis1=1, axis2=2)
    # q = 2 ln(L_ii/σ_i) ≥ 0 is τ²/σ_i² + O(τ⁴); ρ_i = τ √(q/τ²), smooth through τ = 0.
    q = jnp.log1p((diag**2 - S**2) / S**2)
    ts = jnp.broadcast_to(tau_b[:, None], q.shape)
    small = ts**2 < 1e-30
    g = jnp.where(small, 1.0 / S**2, q / jnp.where(small, 1.0, ts**2))
    # Padding rows have g = 0, where √g has no derivative: they take 1, then count for nothing.
    keep = b.valid & (g > 0.0)
    rho_i = ts * jnp.sqrt(jnp.where(keep, g, 1.0)) * keep * pad(fitted, 0.0)[b.index]
    rows = lambda v: jnp.zeros(n + 1).at[b.index].set(v)[:n]  # noqa: E731
    return jnp.concatenate([rows(w), r0[n:], rows(rho_i)])


def residuals_with_block_discrepancy(theta_aug, args: CorrelatedArgs):
    """:func:`residuals_with_correlated_discrepancy` with ρ = 0 held: the independent
    discrepancy's residuals, through the block algebra."""
    return residuals_with_correlated_discrepancy(theta_aug, args, correlated=False)


def block_covariances(problem: Problem, tau: dict, rho: dict):
    """(blocks, C per block as numpy arrays) at the fitted τ and ρ per kind."""
    b = profile_blocks(problem)
    t = jnp.asarray([tau.get(k, 0.0) for k in KINDS])
    r = jnp.asarray([rho.get(k, 0.0) for k in KINDS])
    sigma = jnp.concatenate([jnp.asarray(problem.sigmas(), float), jnp.ones(1)])
    C, _ = _block_matrices(sigma, t[b.kind], r[b.kind], b)
    return b, np.asarray(C)


def unwhiten(problem: Problem, w, tau: dict, rho: dict):
    """The per-row residuals e/σ_tot (σ_tot² = σ² + τ_k²) of whitened data residuals ``w``
    (e = L w per block)."""
    b, C = block_covariances(problem, tau, rho)
    idx = np.asarray(b.index)
    n = problem.n_data
    e = np.zeros(n + 1)
    wp = np.concatenate([np.asarray(w, float)[:n], [0.0]])
    for k in range(idx.shape[0]):
        e[idx[k]] = np.linalg.cholesky(C[k]) @ wp[idx[k]]
    t = np.asarray([tau.get(k, 0.0) for k in problem.row_kinds()])
    return e[:n] / np.sqrt(problem.sigmas() ** 2 + t**2)


def effective_sample_size(problem: Problem, tau: dict, rho: dict) -> dict:
    """Per kind, (rows, effective rows): Σ_blocks 1ᵀ P⁻¹ 1 with P the correlation matrix of
    the block's total error covariance (fitted rows only)."""
    b, C = block_covariances(problem, tau, rho)
    idx, valid = np.asarray(b.index), np.asarray(b.valid)
    fitted = np.concatenate([problem.row_fitted(), [False]])
    out = {}
    for k in range(idx.shape[0]):
        keep = valid[k] & fitted[idx[k]]
        if not keep.any():
            continue
        Ck = C[k][np.ix_(keep, keep)]
        d = np.sqrt(np.diag(Ck))
        P = Ck / np.outer(d, d)
        one = np.ones(keep.sum())
        name = KINDS.names()[int(b.kind[k])]
        n, ne = out.get(name, (0, 0.0))
        out[name] = (n + int(keep.sum()), ne + float(one @ np.linalg.solve(P, one)))
    return out


def lag1_autocorrelation(problem: Problem, z) -> dict:
    """Per kind, the lag-1 autocorrelation of standardised residuals ``z`` (one per data row)
    between neighbours of the correlation blocks, fitted rows only."""
    b = profile_blocks(problem)
    idx, valid = np.asarray(b.index), np.asarray(b.valid)
    fitted = np.concatenate([problem.row_fitted(), [False]])
    zp = np.concatenate([np.asarray(z, float)[: problem.n_data], [0.0]])
    pairs = {}
    for k in range(idx.shape[0]):
        keep = idx[k][valid[k] & fitted[idx[k]]]
        if keep.size < 2:
            continue
        name = KINDS.names()[int(b.kind[k])]
        a, c = zp[keep[:-1]], zp[keep[1:]]
        s = pairs.setdefault(name, [0.0, 0.0])
        s[0] += float(np.sum(a * c))
        s[1] += float(0.5 * np.sum(a**2 + c**2))
    return {k: v[0] / v[1] for k, v in pairs.items() if v[1] > 0}
