"""Closed-form extreme singular values and determinants of small matrices.

XLA's SVD and symmetric eigensolvers are iterative loops; inside an RK4 scan
they dominate the cost of the diagnostics. For the 2x2 K_l and the 3x3 J the
eigenvalues of M^T M have closed forms, and so do their signed determinants
(cofactor expansion: no pivoting, traceable by the closed-form generator).
"""

from __future__ import annotations

import jax.numpy as jnp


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


def extreme_singular_values(M):
    """(sigma_min, sigma_max) of a square 2x2 or 3x3 matrix."""
    A = M.T @ M
    lo, hi = _sym2_eigs(A) if M.shape == (2, 2) else _sym3_eigs(A)
    return jnp.sqrt(jnp.maximum(lo, 0.0)), jnp.sqrt(jnp.maximum(hi, 0.0))


def det(M):
    """The determinant of a 2x2 or 3x3 matrix, in closed form (its sign tells a singular pass between steps)."""
    if M.shape == (2, 2):
        return M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    if M.shape != (3, 3):
        raise ValueError(f"det: expected a 2x2 or 3x3 matrix, got shape {M.shape}")
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))  # fmt: skip
