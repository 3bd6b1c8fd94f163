"""Small dense linear algebra in plain jnp operations: solves, Cholesky, closed-form singular values and
determinants.

XLA's SVD and symmetric eigensolvers are iterative loops; inside an RK4 scan
they dominate the cost of the diagnostics. For the 2x2 K_l and the 3x3 J the
eigenvalues of M^T M have closed forms, and so do their signed determinants
(cofactor expansion: no pivoting, traceable by the closed-form generator).

:func:`solve`, :func:`cholesky` and :func:`solve_triangular` replace
``jnp.linalg.solve``, ``jnp.linalg.cholesky`` and
``jax.scipy.linalg.solve_triangular`` for the 2x2-6x6 matrices of the
reference right-hand side. Those are LAPACK custom calls on XLA:CPU, and
jaxlib's LAPACK kernels split a batch of matrices over XLA's intra-op thread
pool (``ParallelBatchMap``, once batch * n^3 >= 2e5: batch 4096 at n = 4) and
then block, from inside a pool thread, until the pieces are done. With every
pool thread in such a call at once (two independent solves of one execution,
or of two host devices, on a 2-thread pool), nothing is left to run the
pieces and the execution never completes. These versions are unrolled over
the (static) matrix size, so XLA fuses them like any other elementwise code;
they run the same algorithms (LU with partial pivoting, the first largest
pivot as LAPACK's idamax; Cholesky of the symmetrised input; substitution),
so results agree with the LAPACK ones to rounding.

:mod:`jaxmm.fastpath` derives the fast path's closed form from the jaxpr of the
same right-hand side and solves there in closed form where it sees JAX's own
primitives (``lu`` / ``custom_linear_solve``, ``cholesky``,
``triangular_solve``): it traces inside :func:`lapack_primitives`, under which
these functions are exactly ``jnp.linalg.solve``, ``jnp.linalg.cholesky`` and
``jax.scipy.linalg.solve_triangular``, so the closed form (and its disk-cache
key) is what it was before.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp

_LAPACK = contextvars.ContextVar("jaxmm_linalg_lapack_primitives", default=False)


@contextlib.contextmanager
def lapack_primitives():
    """Within this context, :func:`solve`, :func:`cholesky` and :func:`solve_triangular` trace as JAX's own."""
    token = _LAPACK.set(True)
    try:
        yield
    finally:
        _LAPACK.reset(token)


def _check_square(A, name):
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, got shape {A.shape}")


def _forward(L, B, unit_diagonal=False):
    """Solve L X = B, L lower triangular (n, n), B (n, k); rows as a Python list."""
    n = L.shape[0]
    X = []
    for i in range(n):
        r = B[i]
        for k in range(i):
            r = r - L[i, k] * X[k]
        X.append(r if unit_diagonal else r / L[i, i])
    return X


def _backward(U, B):
    """Solve U X = B, U upper triangular (n, n), B (n, k); rows as a Python list."""
    n = U.shape[0]
    X = [None] * n
    for i in reversed(range(n)):
        r = B[i]
        for k in reversed(range(i + 1, n)):  # the order of LAPACK's column-oriented trsm
            r = r - U[i, k] * X[k]
        X[i] = r / U[i, i]
    return X


def solve(A, b):
    """x with A x = b: A (n, n), b (n,) or (n, k); LU with partial pivoting (as ``jnp.linalg.solve``).

    A singular A gives non-finite entries (inf or nan), as LAPACK's solve does.
    """
    if _LAPACK.get():
        return jnp.linalg.solve(A, b)
    A, b = jnp.asarray(A), jnp.asarray(b)
    _check_square(A, "solve")
    n = A.shape[0]
    vec = b.ndim == 1
    B = b[:, None] if vec else b
    if B.shape[0] != n:
        raise ValueError(f"solve: b has shape {b.shape}; expected ({n},) or ({n}, k)")
    dtype = jnp.result_type(A, B)
    M = jnp.concatenate([A.astype(dtype), B.astype(dtype)], axis=1)  # [A | B], rows permuted and reduced in place
    rows = jnp.arange(n)
    for k in range(n - 1):
        p = k + jnp.argmax(jnp.abs(M[k:, k]))  # the first largest |pivot|, as idamax
        row_k, row_p = M[k], M[p]
        M = jnp.where((rows == k)[:, None], row_p, jnp.where((rows == p)[:, None], row_k, M))
        f = M[k + 1 :, k] / M[k, k]
        M = M.at[k + 1 :, k + 1 :].add(-f[:, None] * M[k, k + 1 :])
        M = M.at[k + 1 :, k].set(0.0)
    X = jnp.stack(_backward(M[:, :n], M[:, n:]))
    return X[:, 0] if vec else X


def cholesky(A):
    """Lower-triangular L with L L^T = (A + A^T) / 2 (as ``jnp.linalg.cholesky``: nan unless positive definite)."""
    if _LAPACK.get():
        return jnp.linalg.cholesky(A)
    A = jnp.asarray(A)
    _check_square(A, "cholesky")
    n = A.shape[0]
    S = 0.5 * (A + A.T)
    L = [[None] * n for _ in range(n)]
    pivots = []
    for j in range(n):
        d2 = S[j, j]
        for k in range(j):
            d2 = d2 - L[j][k] * L[j][k]
        pivots.append(d2)
        d = jnp.sqrt(d2)
        L[j][j] = d
        for i in range(j + 1, n):
            r = S[i, j]
            for k in range(j):
                r = r - L[i][k] * L[j][k]
            L[i][j] = r / d
    zero = jnp.zeros((), A.dtype)
    out = jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(n)]) for i in range(n)])
    ok = jnp.all(jnp.stack(pivots) > 0)  # LAPACK's potrf stops at a pivot <= 0 (or nan); JAX then returns nan
    return jnp.where(ok | (jnp.arange(n)[:, None] < jnp.arange(n)), out, jnp.nan)  # upper triangle stays 0


def solve_triangular(T, b, *, lower=True, unit_diagonal=False):
    """x with T x = b for triangular T (n, n), b (n,) or (n, k) (as ``jax.scipy.linalg.solve_triangular``)."""
    if _LAPACK.get():
        return jax.scipy.linalg.solve_triangular(T, b, lower=lower, unit_diagonal=unit_diagonal)
    T, b = jnp.asarray(T), jnp.asarray(b)
    _check_square(T, "solve_triangular")
    vec = b.ndim == 1
    B = b[:, None] if vec else b
    if B.shape[0] != T.shape[0]:
        raise ValueError(f"solve_triangular: b has shape {b.shape}; expected ({T.shape[0]},) or ({T.shape[0]}, k)")
    if lower:
        X = jnp.stack(_forward(T, B, unit_diagonal))
    else:
        if unit_diagonal:
            T = T.at[jnp.diag_indices(T.shape[0])].set(1.0)
        X = jnp.stack(_backward(T, B))
    return X[:, 0] if vec else X


def _sym2_eigs(A):
    m = 0.5 * (A[0, 0] + A[1, 1])
    r = jnp.sqrt(0.25 * (A[0, 0] - A[1, 1]) ** 2 + A[0, 1] ** 2)
    return m - r, m + r


def _sym3_eigs(A):
    # Trigonometric solution of the characteristic cubic (Smith 1961).
    m = jnp.trace(A) / 3.0
    B = A - m * jnp.eye(3, dtype=A.dtype)
    p = jnp.sqrt(jnp.sum(B**2) / 6.0)
    safe_p = jnp.where(p > 0, p, 1.0)
    detB = jnp.linalg.det(B / safe_p)
    phi = jnp.arccos(jnp.clip(0.5 * detB, -1.0, 1.0)) / 3.0
    hi = m + 2.0 * p * jnp.cos(phi)
    lo = m + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    return lo, hi


def extreme_singular_values(M, first_column_orthogonal: bool = False):
    """(sigma_min, sigma_max) of a square 2x2 or 3x3 matrix.

    ``first_column_orthogonal``: the caller knows (from the matrix's structure, not its values) that a 3x3 M's
    first column is orthogonal to the other two. M^T M is then block-diagonal, its eigenvalues |m_1|^2 and
    those of the other columns' 2x2 Gram matrix, and no cubic is solved: the general case's arccos and two
    cosines cost about 7 % of a batch's (nh,h) kinematic RK4 step in the C kernel (BENCHMARKS.md, session 9),
    and it rounds less (the blocks' values within 2e-15 of sigma_max^2, the cubic's 5e-12). The off-diagonal
    entries of the first row are then not read, so a wrong claim gives wrong values: claim it only where a test
    checks it.
    """
    A = M.T @ M
    if M.shape == (2, 2):
        lo, hi = _sym2_eigs(A)
    elif first_column_orthogonal:
        lo2, hi2 = _sym2_eigs(A[1:, 1:])
        lo, hi = jnp.minimum(A[0, 0], lo2), jnp.maximum(A[0, 0], hi2)
    else:
        lo, hi = _sym3_eigs(A)
    return jnp.sqrt(jnp.maximum(lo, 0.0)), jnp.sqrt(jnp.maximum(hi, 0.0))


def det(M):
    """The determinant of a 2x2 or 3x3 matrix, in closed form (its sign tells a singular pass between steps)."""
    if M.shape == (2, 2):
        return M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    if M.shape != (3, 3):
        raise ValueError(f"det: expected a 2x2 or 3x3 matrix, got shape {M.shape}")
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))  # fmt: skip
