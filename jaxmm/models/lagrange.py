"""Generic Lagrangian machinery, reduced to auxiliary velocities.

A mechanism (see :class:`Mechanism`) describes its bodies as point masses with
world positions ``p_k(q)`` plus rotational energies written with angular-rate
rows ``w_r = A_r(q) . qdot``:

    T(q, qdot) = 1/2 sum_k m_k |J_k(q) qdot|^2 + 1/2 sum_r I_r (A_r(q) qdot)^2
    U(q)       = g sum_k m_k p_k,z(q)

so ``Q(q) = sum_k m_k J_k^T J_k + sum_r I_r A_r^T A_r`` follows from first
derivatives of the body kinematics only. The Coriolis matrix comes from the
derivative of ``Q`` (Christoffel symbols of the first kind), and the reduction
of docs/model.md section 4 / paper (7), (10) gives

    Q* = G^T Q G,  C* = G^T (Q Gdot + C G),  D* = G^T dU/dq,  B* = G^T B,
    dQ*/dt,        C_K = 1/2 (dQ*/dt - C* - C*^T)          (paper (11)).
"""

from __future__ import annotations

from typing import Protocol

import jax
import jax.numpy as jnp

from .._pytree import frozen
from ..choices import CORIOLIS_FACTORIZATIONS


class Mechanism(Protocol):
    """What the reduction needs to know about a mechanism.

    ``n`` generalized coordinates, ``m`` auxiliary velocities, ``k`` inputs.
    """

    n_q: int
    n_zeta: int

    def masses(self, params) -> jax.Array:  # (n_points,)
        ...

    def positions(self, q, params) -> jax.Array:  # (n_points, 3), world frame
        ...

    def rotations(self, q, params) -> tuple[jax.Array, jax.Array]:
        """(inertias (n_rot,), rows (n_rot, n_q)): rotational energy 1/2 I (row.qdot)^2."""
        ...

    def G(self, q, params) -> jax.Array:  # (n_q, n_zeta): qdot = G zeta
        ...

    def B(self, q, params) -> jax.Array:  # (n_q, n_tau): generalized force B tau
        ...


def inertia_matrix(mech: Mechanism, q, params) -> jax.Array:
    """Q(q), shape (n_q, n_q), symmetric positive (semi)definite."""
    m = mech.masses(params)
    J = jax.jacfwd(mech.positions)(q, params)  # (k, 3, n)
    inertias, rows = mech.rotations(q, params)
    return jnp.einsum("k,kai,kaj->ij", m, J, J) + jnp.einsum("r,ri,rj->ij", inertias, rows, rows)


def kinetic_energy(mech: Mechanism, q, qdot, params) -> jax.Array:
    """T = 1/2 qdot^T Q(q) qdot."""
    return 0.5 * qdot @ inertia_matrix(mech, q, params) @ qdot


def potential_energy(mech: Mechanism, q, params) -> jax.Array:
    """U = g sum m_k z_k, measured from world z = 0."""
    return params.g * jnp.sum(mech.masses(params) * mech.positions(q, params)[:, 2])


def coriolis_matrix(dQ: jax.Array, qdot: jax.Array, factorization: str) -> jax.Array:
    """A Coriolis matrix C(q, qdot) with C qdot the Euler-Lagrange Coriolis vector.

    Args:
      dQ: (n, n, n) with ``dQ[a, b, c] = dQ_ab / dq_c``.
      qdot: (n,) generalized velocity.
      factorization: ``"christoffel"``: C_kj = sum_i Gamma_ijk qdot_i (then
        dQ/dt - 2C is skew-symmetric); ``"alternative"``:
        C = dQ/dt - 1/2 (d(Q qdot)/dq)^T (same C qdot, different skew part).
    """
    Qdot = jnp.einsum("abc,c->ab", dQ, qdot)
    if factorization == "christoffel":
        # Gamma_ijk = 1/2 (dQ_kj/dq_i + dQ_ki/dq_j - dQ_ij/dq_k)
        return 0.5 * (Qdot + jnp.einsum("kic,i->kc", dQ, qdot) - jnp.einsum("icj,i->jc", dQ, qdot))
    if factorization == "alternative":
        return Qdot - 0.5 * jnp.einsum("abc,b->ca", dQ, qdot)
    raise ValueError(f"unknown Coriolis factorization {factorization!r}; expected one of {CORIOLIS_FACTORIZATIONS}")


def christoffel_from_bodies(mech: Mechanism, q, qdot, params):
    """(Q, C, dQ/dt) with C the Christoffel Coriolis matrix, from first derivatives of the bodies only.

    Point masses: with J_k = dp_k/dq and H_k its derivative, Gamma_ijk =
    sum m J_k . H_ij, so C = sum_k m_k J_k^T Jdot_k. Rotational terms
    1/2 I (a . qdot)^2, whose rows a(q) need not be gradients (angular rates are
    not integrable), contribute, with w = a . qdot, adot = (da/dq) qdot,
    Da[k, j] = da_k/dq_j and P = Da^T qdot,

        C_kj += I/2 (adot_k a_j + a_k adot_j + w (Da[k, j] - Da[j, k]) + a_k P_j - P_k a_j),

    which is Gamma_ijk qdot_i written out. Then dQ/dt = C + C^T. This avoids
    differentiating Q itself (forward over forward mode), the dominant cost of
    the right-hand side; :func:`coriolis_matrix` from dQ/dq is the reference.
    """
    m = mech.masses(params)
    jac = lambda q_: jax.jacfwd(mech.positions)(q_, params)  # noqa: E731
    J, Jdot = jax.jvp(jac, (q,), (qdot,))  # (k, 3, n) each
    rows = lambda q_: mech.rotations(q_, params)[1]  # noqa: E731
    inertias, a = mech.rotations(q, params)
    Da = jax.jacfwd(rows)(q)  # (r, n, n): Da[r, k, j] = d a_rk / d q_j
    adot = Da @ qdot  # (r, n)
    w = a @ qdot  # (r,)
    P = jnp.einsum("rij,i->rj", Da, qdot)  # (r, n)
    Q = jnp.einsum("k,kai,kaj->ij", m, J, J) + jnp.einsum("r,ri,rj->ij", inertias, a, a)
    C_rot = 0.5 * (
        jnp.einsum("r,rk,rj->kj", inertias, adot, a)
        + jnp.einsum("r,rk,rj->kj", inertias, a, adot)
        + jnp.einsum("r,r,rkj->kj", inertias, w, Da - jnp.swapaxes(Da, 1, 2))
        + jnp.einsum("r,rk,rj->kj", inertias, a, P)
        - jnp.einsum("r,rk,rj->kj", inertias, P, a)
    )
    C = jnp.einsum("k,kai,kaj->ij", m, J, Jdot) + C_rot
    return Q, C, C + C.T


@frozen
class Reduced:
    """Dynamics in auxiliary velocities: Q* zetadot + C* zeta + D* = B* tau.

    Shapes: ``Qs``, ``Cs``, ``dQs``, ``CK``: (m, m); ``Ds``: (m,); ``Bs``: (m, n_tau);
    ``G``: (n, m).
    """

    G: jax.Array
    Qs: jax.Array
    Cs: jax.Array
    Ds: jax.Array
    Bs: jax.Array
    dQs: jax.Array
    CK: jax.Array


def reduce(mech: Mechanism, q, zeta, params, factorization: str = "christoffel") -> Reduced:
    """The reduced model of docs/model.md section 4 at (q, zeta)."""
    G = mech.G(q, params)
    qdot = G @ zeta
    if factorization == "christoffel":
        Q, C, Qdot = christoffel_from_bodies(mech, q, qdot, params)
    else:
        Q_fn = lambda q_: inertia_matrix(mech, q_, params)  # noqa: E731
        Q, dQ = Q_fn(q), jax.jacfwd(Q_fn)(q)
        C = coriolis_matrix(dQ, qdot, factorization)
        Qdot = jnp.einsum("abc,c->ab", dQ, qdot)
    Gdot = jax.jvp(lambda q_: mech.G(q_, params), (q,), (qdot,))[1]
    Qs = G.T @ Q @ G
    Cs = G.T @ (Q @ Gdot + C @ G)
    Ds = G.T @ jax.grad(potential_energy, argnums=1)(mech, q, params)
    Bs = G.T @ mech.B(q, params)
    QGdot = G.T @ Q @ Gdot
    dQs = QGdot.T + G.T @ Qdot @ G + QGdot
    CK = 0.5 * (dQs - Cs - Cs.T)
    return Reduced(G=G, Qs=Qs, Cs=Cs, Ds=Ds, Bs=Bs, dQs=dQs, CK=CK)
