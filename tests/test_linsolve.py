"""The bordered block-banded lineax solver against dense linear algebra."""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from drumjax.linsolve import BorderedBlockBanded, gmres, probe_band


def banded_operator(nx, ny, px, py, seed=0, cross=False):
    """A random (nx*ny)² matrix with the solver's structure: band (a cross with ``cross``)
    plus a dense last row."""
    rng = np.random.default_rng(seed)
    N = nx * ny
    idx = np.arange(N).reshape(nx, ny)
    M = np.zeros((N, N))
    for i in range(nx):
        for j in range(ny):
            for di in range(-px, px + 1):
                for dj in range(-py, py + 1):
                    k, m = i + di, j + dj
                    if cross and di and dj:
                        continue
                    if 0 <= k < nx and 0 <= m < ny:
                        # Strongest coupling to the nearest column, as in an upwind stencil.
                        scale = 1.0 if abs(di) <= 1 else 0.15
                        M[idx[i, j], idx[k, m]] = scale * rng.normal()
    M += np.diag(4.0 + rng.random(N))
    M[-1] = rng.random(N) + 0.5
    return M


@eqx.filter_jit
def _solve_dense(M, b, solver, throw=True):
    """lineax solve of the dense matrix ``M`` seen as a map on (nx, ny) arrays, compiled once
    per solver and shape (eager dispatch of the factor's scans is slow)."""
    shape = b.shape
    fop = lx.FunctionLinearOperator(
        lambda v: (M @ v.reshape(-1)).reshape(shape), jax.ShapeDtypeStruct(shape, M.dtype)
    )
    return lx.linear_solve(fop, b, solver, throw=throw)


@pytest.mark.parametrize("px,cross", [(1, False), (2, False), (1, True), (2, True), (3, True)])
@pytest.mark.parametrize("nx", [9, 10])
def test_solve_and_transpose_match_dense(px, cross, nx):
    """Exact on blocks of px columns, also when px does not divide nx (padded columns)."""
    ny = 5
    M = banded_operator(nx, ny, px, px, cross=cross)
    op = lx.MatrixLinearOperator(jnp.asarray(M))
    fop = lx.FunctionLinearOperator(
        lambda v: (op.mv(v.reshape(-1))).reshape(nx, ny), jax.ShapeDtypeStruct((nx, ny), float)
    )
    b = jnp.asarray(np.random.default_rng(1).normal(size=(nx, ny)))
    solver = BorderedBlockBanded((nx, ny), px=px, py=px, cross=cross)

    @eqx.filter_jit
    def both(fop, b):
        # One compiled program: op-by-op dispatch of the factor's scans is what costs here.
        x = lx.linear_solve(fop, b, solver).value
        tstate, _ = solver.transpose(solver.init(fop, {}), {})
        xt, result, _ = solver.compute(tstate, b, {})
        return x, xt, result

    x, xt, result = both(fop, b)
    np.testing.assert_allclose(np.asarray(x).ravel(), np.linalg.solve(M, b.ravel()), rtol=1e-9)
    assert result == lx.RESULTS.successful
    np.testing.assert_allclose(np.asarray(xt).ravel(), np.linalg.solve(M.T, b.ravel()), rtol=1e-9)


def test_probe_band_reads_entries():
    nx, ny = 7, 4
    M = banded_operator(nx, ny, 2, 1, seed=3)
    M[-1] = 0.0
    M[-1, -1] = 1.0
    band = np.asarray(
        probe_band(lambda v: (jnp.asarray(M) @ v.ravel()).reshape(nx, ny), (nx, ny), 2, 1)
    )
    idx = np.arange(nx * ny).reshape(nx, ny)
    for i, j, di, dj in [(3, 1, -2, 1), (0, 0, 1, 0), (6, 3, -1, -1), (2, 2, 2, 0)]:
        assert band[di + 2, dj + 1, i, j] == M[idx[i, j], idx[i + di, j + dj]]


def test_gmres_reports_nonconvergence():
    A = jnp.asarray(np.random.default_rng(0).normal(size=(40, 40)))
    b = jnp.ones(40)
    x, rn, nmv, ok = gmres(
        lambda v: A @ v, lambda v: v, b, jnp.zeros(40), 1e-12, 0.0, restart=3, max_restarts=2
    )
    assert not bool(ok) and float(rn) > 1e-6
    x, rn, nmv, ok = gmres(
        lambda v: A @ v, lambda v: v, b, jnp.zeros(40), 1e-12, 0.0, restart=40, max_restarts=3
    )
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(A @ x), np.ones(40), atol=1e-9)


@pytest.mark.parametrize("krylov", [False, True])
def test_zero_right_hand_side_gives_zero_even_for_a_failed_operator(krylov):
    """The implicit JVP of a solve with no tangent passes b = 0, possibly with the Jacobian of a
    failed, non-finite root: the answer is exactly zero, not NaN."""
    nx, ny = 6, 4
    M = banded_operator(nx, ny, 2, 2, cross=True)
    M[3, 3] = np.nan
    solver = BorderedBlockBanded((nx, ny), px=2, py=2, cross=True, krylov=krylov)
    x = _solve_dense(jnp.asarray(M), jnp.zeros((nx, ny)), solver).value
    assert np.all(np.asarray(x) == 0.0)


@pytest.mark.parametrize("krylov", [False, True])
def test_breakdown_is_an_error_unless_asked_to_give_zero(krylov):
    """A singular operator (a decoupled cell with no coupling at all, as where every closure
    vanishes) or a non-finite right-hand side: by default the solve fails; the adjoint's
    solver (``zero_on_breakdown``) returns zero, for tangents at roots already reported
    failed."""
    nx, ny = 6, 4
    M = banded_operator(nx, ny, 2, 2, cross=True)
    M[5, :] = 0.0
    M[:, 5] = 0.0
    b = jnp.ones((nx, ny))
    kw = dict(px=2, py=2, cross=True, krylov=krylov)
    plain = _solve_dense(jnp.asarray(M), b, BorderedBlockBanded((nx, ny), **kw), throw=False)
    assert plain.result != lx.RESULTS.successful
    safe = BorderedBlockBanded((nx, ny), zero_on_breakdown=True, **kw)
    x = _solve_dense(jnp.asarray(M), b, safe).value
    assert np.all(np.asarray(x) == 0.0)
    x = _solve_dense(jnp.asarray(M), b.at[0, 0].set(jnp.nan), safe).value
    assert np.all(np.asarray(x) == 0.0)
    # A regular operator is solved exactly as without the option.
    M2 = jnp.asarray(banded_operator(nx, ny, 2, 2, cross=True))
    a = _solve_dense(M2, b, safe).value
    ref = _solve_dense(M2, b, BorderedBlockBanded((nx, ny), **kw)).value
    np.testing.assert_allclose(np.asarray(a), np.asarray(ref), rtol=1e-12, atol=1e-14)
