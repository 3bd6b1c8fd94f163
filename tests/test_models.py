"""The two mechanisms and their reduced dynamics against independent references (docs/model.md sections 1-4, 8).

The references are written here from docs/model.md's body descriptions, not from
``jaxmm.models``: the kinetic energy T(q, qdot) and potential U(q) of each
mechanism are typed directly (platform translation + yaw, then every arm body
with its stated centre and rotational energy, through the base frame of
docs/model.md section 1) and differentiated with autodiff. ``jaxmm`` builds Q from
point-mass Jacobians and angular-rate rows instead, so agreement is a real check.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import jaxmm
from jaxmm.controllers import frenet_arm_control
from jaxmm.models import lagrange

SYSTEMS = [jaxmm.NHH, jaxmm.NHNH]
FACTORIZATIONS = ["christoffel", "alternative"]


# --------------------------------------------------------------------------------------------------
# Independent references, typed from docs/model.md
# --------------------------------------------------------------------------------------------------
def _to_world(q_m, P, p_b):
    """docs/model.md section 1: base-frame point (x_b, y_b, z_b) -> world."""
    x, y, th = q_m[0], q_m[1], q_m[2]
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + (P.d + p_b[0]) * c - p_b[1] * s, y + (P.d + p_b[0]) * s + p_b[1] * c, P.h + p_b[2]])


def _rtr_centres(q, P):
    """World mass centres of RTR links 1, 2, 3 (docs/model.md section 2), (3, 3)."""
    th1, th2, th3 = q[3], q[4], q[5]
    c1, s1 = jnp.cos(th1), jnp.sin(th1)
    zero = 0.0 * th1
    link1 = jnp.stack([zero, zero, zero])
    link2 = jnp.stack([0.5 * P.l2 * c1, 0.5 * P.l2 * s1, th2])
    reach = P.l2 + 0.5 * P.l3 * jnp.cos(th3)
    link3 = jnp.stack([reach * c1, reach * s1, th2 + 0.5 * P.l3 * jnp.sin(th3)])
    return jnp.stack([_to_world(q[:3], P, b) for b in (link1, link2, link3)])


def _rtr_T(q, qd, P):
    v = jax.jvp(lambda q_: _rtr_centres(q_, P), (q,), (qd,))[1]
    yaw = qd[2] + qd[3]  # thetadot + th1dot
    T = 0.5 * P.m_p * (qd[0] ** 2 + qd[1] ** 2) + 0.5 * P.I_p * qd[2] ** 2
    T += 0.5 * (P.m1 * v[0] @ v[0] + P.m2 * v[1] @ v[1] + P.m3 * v[2] @ v[2])
    T += 0.5 * P.I1 * yaw**2
    T += 0.5 * (P.m2 * P.l2**2 / 12.0) * yaw**2
    T += 0.5 * (P.m3 * P.l3**2 / 12.0) * (yaw**2 * jnp.cos(q[5]) ** 2 + qd[5] ** 2)
    return T


def _rtr_U(q, P):
    z = _rtr_centres(q, P)[:, 2]
    return P.g * (P.m1 * z[0] + P.m2 * z[1] + P.m3 * z[2])


def _pend_centres(q, P):
    """World mass centres (mid-link) of pendulum rods 1, 2, 3 (docs/model.md section 3), (3, 3); and phi (3,)."""
    phi = jnp.stack([q[3], q[3] + q[4], q[3] + q[4] + q[5]])
    lengths = (P.l1, P.l2, P.l3)
    joint_x, joint_z = 0.0 * q[3], 0.0 * q[3]
    centres = []
    for i in range(3):
        cx = joint_x + 0.5 * lengths[i] * jnp.cos(phi[i])
        cz = joint_z + 0.5 * lengths[i] * jnp.sin(phi[i])
        centres.append(_to_world(q[:3], P, jnp.stack([cx, 0.0 * cx, cz])))
        joint_x = joint_x + lengths[i] * jnp.cos(phi[i])
        joint_z = joint_z + lengths[i] * jnp.sin(phi[i])
    return jnp.stack(centres), phi


def _pend_T(q, qd, P):
    v = jax.jvp(lambda q_: _pend_centres(q_, P)[0], (q,), (qd,))[1]
    phi = _pend_centres(q, P)[1]
    phid = jnp.stack([qd[3], qd[3] + qd[4], qd[3] + qd[4] + qd[5]])
    T = 0.5 * P.m_p * (qd[0] ** 2 + qd[1] ** 2) + 0.5 * P.I_p * qd[2] ** 2
    for i, (m, L) in enumerate(((P.m1, P.l1), (P.m2, P.l2), (P.m3, P.l3))):
        T += 0.5 * m * v[i] @ v[i]
        T += 0.5 * (m * L**2 / 12.0) * (qd[2] ** 2 * jnp.cos(phi[i]) ** 2 + phid[i] ** 2)
    T += 0.5 * P.I_w * qd[6] ** 2
    return T


def _pend_U(q, P):
    z = _pend_centres(q, P)[0][:, 2]
    return P.g * (P.m1 * z[0] + P.m2 * z[1] + P.m3 * z[2])


def _G1(th):
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])


def _B1(th, P):
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.array([[c, c], [s, s], [P.b, -P.b]]) / P.r


def _rtr_G(q, P):
    return jax.scipy.linalg.block_diag(_G1(q[2]), jnp.eye(3))


def _pend_G(q, P):
    G2 = jnp.array([[1.0, 0.0], [0.0, P.a2 * jnp.sin(q[3])], [0.0, P.a3 * jnp.sin(q[4]) * jnp.cos(q[3])], [0.0, 1.0]])
    return jax.scipy.linalg.block_diag(_G1(q[2]), G2)


def _rtr_B(q, P):
    return jax.scipy.linalg.block_diag(_B1(q[2], P), jnp.eye(3))


def _pend_B(q, P):
    B22 = jnp.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    return jax.scipy.linalg.block_diag(_B1(q[2], P), B22)


REF = {
    "nhh": dict(T=_rtr_T, U=_rtr_U, G=_rtr_G, B=_rtr_B),
    "nhnh": dict(T=_pend_T, U=_pend_U, G=_pend_G, B=_pend_B),
}


def _ref_Q(system, q, P):
    """Q(q) = d2T/dqdot2 of the independent T (T is quadratic in qdot, so any qdot works)."""
    T = REF[system.name]["T"]
    return jax.jacfwd(jax.jacfwd(T, argnums=1), argnums=1)(q, jnp.zeros_like(q), P)


def _el_coriolis(system, q, qd, P):
    """Euler-Lagrange Coriolis vector (d2T/dqdot dq) qdot - dT/dq of the independent T."""
    T = REF[system.name]["T"]
    mixed = jax.jacfwd(jax.jacfwd(T, argnums=1), argnums=0)(q, qd, P)  # [a, b] = d2T / dqdot_a dq_b
    return mixed @ qd - jax.jacfwd(T, argnums=0)(q, qd, P)


def _ref_C(system, q, qd, P, factorization):
    """Coriolis matrices from docs/model.md section 4, built from the independent Q(q).

    Christoffel: C_kj = 1/2 sum_i (dQ_kj/dq_i + dQ_ki/dq_j - dQ_ij/dq_k) qdot_i.
    Alternative: C = dQ/dt - 1/2 (d(Q qdot)/dq)^T.
    """
    Q_fn = lambda q_: _ref_Q(system, q_, P)
    if factorization == "christoffel":
        dQ = jax.jacfwd(Q_fn)(q)  # dQ[a, b, c] = dQ_ab / dq_c
        return 0.5 * (
            jnp.einsum("kji,i->kj", dQ, qd) + jnp.einsum("kij,i->kj", dQ, qd) - jnp.einsum("ijk,i->kj", dQ, qd)
        )
    Qdot = jax.jvp(Q_fn, (q,), (qd,))[1]
    dQqd = jax.jacfwd(lambda q_: Q_fn(q_) @ qd)(q)
    return Qdot - 0.5 * dQqd.T


def _ref_reduced(system, q, zeta, P):
    """Independent reduced model: (Q*, C* zeta, D*, B*, dQ*/dt) from the typed T, U, G, B."""
    ref = REF[system.name]
    G = ref["G"](q, P)
    qd = G @ zeta
    Q = _ref_Q(system, q, P)
    Gdot = jax.jvp(lambda q_: ref["G"](q_, P), (q,), (qd,))[1]
    Cs_zeta = G.T @ (Q @ (Gdot @ zeta) + _el_coriolis(system, q, qd, P))
    Ds = G.T @ jax.grad(ref["U"])(q, P)
    Bs = G.T @ ref["B"](q, P)
    Qs_fn = lambda q_: ref["G"](q_, P).T @ _ref_Q(system, q_, P) @ ref["G"](q_, P)
    dQs = jax.jvp(Qs_fn, (q,), (qd,))[1]
    Cs = {f: G.T @ (Q @ Gdot + _ref_C(system, q, qd, P, f) @ G) for f in FACTORIZATIONS}
    return dict(Qs=G.T @ Q @ G, Cs_zeta=Cs_zeta, Ds=Ds, Bs=Bs, dQs=dQs, Cs=Cs)


# --------------------------------------------------------------------------------------------------
# Random states and one jitted evaluation of everything per system
# --------------------------------------------------------------------------------------------------
N = 32  # every evaluation is a vmapped batch of N states: one compilation per system


def _random_states(system, seed):
    """(q, qdot, zeta, c, tau), each (N, .): wide angles, th2 of the RTR arm a height in [0, 1] m.

    ``qdot`` is a free generalized velocity (for the unconstrained Euler-Lagrange check); the
    reduced checks use qdot = G(q) zeta.
    """
    rng = np.random.default_rng(seed)
    n_q = len(system.q_names)
    q = rng.uniform(-np.pi, np.pi, size=(N, n_q))
    q[:, :2] = rng.uniform(-3.0, 3.0, size=(N, 2))
    if system.name == "nhh":
        q[:, 4] = rng.uniform(0.0, 1.0, size=N)
    qd = rng.uniform(-2.0, 2.0, size=(N, n_q))
    zeta = rng.uniform(-1.5, 1.5, size=(N, len(system.zeta_names)))
    c = rng.uniform(-0.5, 0.5, size=(N, len(system.ctrl_names)))
    tau = rng.uniform(-5.0, 5.0, size=(N, system.mechanism.n_tau))
    return tuple(jnp.asarray(a) for a in (q, qd, zeta, c, tau))


def _wrong_C(dQ, qd):
    """Negative control: C = (1/2) dQ/dt (a classic mistake)."""
    return 0.5 * jnp.einsum("abc,c->ab", dQ, qd)


def _structural_checks(system, C_fns, q, zeta, tau, P):
    """docs/model.md section 4's three checks for candidate Coriolis matrix functions ``C(dQ, qdot)``.

    Returns (len(C_fns), 3) residuals (skew, energy, euler_lagrange), each normalised so that a
    pass is at rounding level:
    - skew: dQ*/dt - 2 C* (no C_K correction) must be skew-symmetric;
    - energy: along zetadot = Q*^-1 (B* tau - C* zeta - D*), dE/dt - zeta^T B* tau must vanish
      (E = jaxmm's energy, differentiated with jvp);
    - euler_lagrange: C qdot against the independent EL Coriolis vector.
    Q, G, B, U come from jaxmm here: only C varies.
    """
    mech = system.mechanism
    G = mech.G(q, P)
    qd = G @ zeta
    Q_fn = lambda q_: lagrange.inertia_matrix(mech, q_, P)
    Q, dQ = Q_fn(q), jax.jacfwd(Q_fn)(q)
    Gdot = jax.jvp(lambda q_: mech.G(q_, P), (q,), (qd,))[1]
    Qs = G.T @ Q @ G
    dQs = jax.jvp(lambda q_: mech.G(q_, P).T @ Q_fn(q_) @ mech.G(q_, P), (q,), (qd,))[1]
    Bs = G.T @ mech.B(q, P)
    Ds = G.T @ jax.grad(lambda q_: lagrange.potential_energy(mech, q_, P))(q)
    c = jnp.zeros(len(system.ctrl_names))
    x = jnp.concatenate([q, zeta, c])
    power = zeta @ Bs @ tau
    h = _el_coriolis(system, q, qd, P)
    E_lin = jax.linearize(lambda x_: system.energy(x_, P), x)[1]
    rows = []
    for C in C_fns:
        Cm = C(dQ, qd)
        Cs = G.T @ (Q @ Gdot + Cm @ G)
        A = dQs - 2.0 * Cs
        skew = jnp.max(jnp.abs(A + A.T)) / (1.0 + jnp.max(jnp.abs(dQs)))
        zd = jnp.linalg.solve(Qs, Bs @ tau - Cs @ zeta - Ds)
        dE = E_lin(jnp.concatenate([qd, zd, c]))
        energy = jnp.abs(dE - power) / (1.0 + jnp.abs(power) + jnp.abs(zeta @ Ds) + jnp.abs(zeta @ Cs @ zeta))
        el = jnp.max(jnp.abs(Cm @ qd - h)) / (1.0 + jnp.max(jnp.abs(h)))
        rows.append(jnp.stack([skew, energy, el]))
    return jnp.stack(rows)


@functools.cache
def _bundle(system):
    """jit(vmap) of every quantity the tests compare, at a batch of N states.

    Returns a dict: the independent reference's quantities, and under each factorization name
    jaxmm's quantities with that Coriolis matrix (one compilation per system).
    """
    mech, P = system.mechanism, system.Params()
    ref = REF[system.name]

    def one(q, qd, zeta, c, tau):
        out = {}
        # reference: Euler-Lagrange vector and Q of the independent T, reduced model, energy, and the
        # acceleration from Q* zetadot + C* zeta + D* = B* tau
        out["qd"] = qd
        out["el"] = _el_coriolis(system, q, qd, P)
        out["Q_ref"] = _ref_Q(system, q, P)
        out["C_ref"] = {f: _ref_C(system, q, qd, P, f) for f in FACTORIZATIONS}
        out["Qdot_ref"] = jax.jvp(lambda q_: _ref_Q(system, q_, P), (q,), (qd,))[1]
        mine = _ref_reduced(system, q, zeta, P)
        G = ref["G"](q, P)
        zd_ref = jnp.linalg.solve(mine["Qs"], mine["Bs"] @ tau - mine["Cs_zeta"] - mine["Ds"])
        out["ref"] = mine
        out["G_ref"] = G
        out["xdot_ref"] = jnp.concatenate([G @ zeta, zd_ref, jnp.zeros_like(c)])
        out["E_ref"] = 0.5 * zeta @ mine["Qs"] @ zeta + ref["U"](q, P)
        # jaxmm
        out["Q"] = lagrange.inertia_matrix(mech, q, P)
        dQ = jax.jacfwd(lambda q_: lagrange.inertia_matrix(mech, q_, P))(q)
        x = jnp.concatenate([q, zeta, c])
        out["E"] = system.energy(x, P)
        E_lin = jax.linearize(lambda x_: system.energy(x_, P), x)[1]
        out["bodies"] = lagrange.christoffel_from_bodies(mech, q, qd, P)  # (Q, C, dQ/dt) at the free qdot
        for f in FACTORIZATIONS:
            o = out[f] = {}
            # full-coordinate Coriolis vector at a free qdot
            o["C"] = lagrange.coriolis_matrix(dQ, qd, f)
            o["Cqd"] = o["C"] @ qd
            # reduced model, open-loop plant, rate of the energy along the plant
            red = system.reduced(q, zeta, P, f)
            xdot = system.plant_rhs(x, tau, P, f)
            o["red"], o["Cs_zeta"], o["xdot"] = red, red.Cs @ zeta, xdot
            o["dE"] = E_lin(xdot)
            o["power"] = zeta @ red.Bs @ tau
            o["power_scale"] = (
                jnp.abs(o["power"]) + jnp.abs(zeta @ red.Ds) + jnp.abs(zeta @ red.Cs @ zeta) + zeta @ red.Qs @ zeta
            )
        # structural checks for both factorizations and for the negative control C = 1/2 dQ/dt
        cands = [functools.partial(lambda dQ_, qd_, f_: lagrange.coriolis_matrix(dQ_, qd_, f_), f_=f)
                 for f in FACTORIZATIONS]  # fmt: skip
        checks = _structural_checks(system, (*cands, _wrong_C), q, zeta, tau, P)
        for i, f in enumerate(FACTORIZATIONS):
            out[f]["checks"] = checks[i]
        out["checks_wrong"] = checks[-1]
        return out

    return jax.jit(jax.vmap(one))


def _select(out, factorization):
    """The shared entries plus those of ``factorization``."""
    sel = {k: v for k, v in out.items() if k not in FACTORIZATIONS}
    sel.update(out[factorization])
    return sel


@functools.cache
def _evaluate_seed(system, seed):
    return jax.tree.map(np.asarray, _bundle(system)(*_random_states(system, seed)))


def _evaluate(system, factorization, seed):
    return _select(_evaluate_seed(system, seed), factorization)


def _evaluate_at(system, factorization, q, zeta):
    """The bundle at one state (tiled to the batch size so that nothing recompiles); tau = 0, c = 0."""
    tile = lambda a: jnp.tile(jnp.asarray(a, dtype=float), (N, 1))
    args = (tile(q), tile(np.zeros(len(q))), tile(zeta), jnp.zeros((N, len(system.ctrl_names))),
            jnp.zeros((N, system.mechanism.n_tau)))  # fmt: skip
    return _select(jax.tree.map(lambda a: np.asarray(a)[0], _bundle(system)(*args)), factorization)


def _vec(n, lo, hi):
    return hnp.arrays(np.float64, n, elements=st.floats(lo, hi, allow_nan=False, allow_infinity=False))


@functools.cache
def _arm():
    S = jaxmm.NHNH
    P, task, gains = S.Params(), S.paper_task(), S.paper_gains()
    return jax.jit(lambda q_r: frenet_arm_control(q_r, P, task.arm_path, gains.Lambda))


# --------------------------------------------------------------------------------------------------
# 1. docs/model.md section 8 numbers
# --------------------------------------------------------------------------------------------------
# The spec prints 6-7 decimals; agreement to 1e-6 absolute is agreement on every printed digit
# (rounding to 6 decimals is off by at most 5e-7).
PRINTED = 1e-6

SECTION8 = {
    "nhnh": dict(
        q=[0.0, 2.0, 0.75 * np.pi, 0.0, 0.5 * np.pi, -0.5 * np.pi + 0.1, 0.0],
        zeta=[0.5, 0.8, 0.4, -0.3],
        Qs=[
            [12.2, 0, -0.607987, -0.001597],
            [0, 1.696481, 0, 0],
            [-0.607987, 0, 1.055834, 0.015017],
            [-0.001597, 0, 0.015017, 0.050853],
        ],
        Ds=[0, 0, 10.787079, 0.156176],
        E=14.4704186,
        Cs_zeta=[-1.150450, 0.265803, 0.342943, -0.000734],
    ),
    "nhh": dict(
        q=[0.0, 2.0, 0.75 * np.pi, 0.0, 0.6732, -np.pi / 3],
        zeta=[0.5, 0.8, 0.4, -0.3, 0.7],
        Qs=[
            [13.5, 0, 0, 0, 0.043301],
            [0, 0.871667, 0.166667, 0, 0],
            [0, 0.166667, 0.101667, 0, 0],
            [0, 0, 0, 1.5, 0.025],
            [0.043301, 0, 0, 0.025, 0.006667],
        ],
        Ds=[0, 0, 0, 14.715, 0.24525],
        E=21.8887913,
        Cs_zeta=[-0.928250, 0.451223, 0.156674, 0.021218, -0.028406],
    ),
}
K_L_PAPER = [[1.0062571, 0.0796800], [-3.1032647, 0.1623637]]
XI_M_PAPER = [-0.0600561, 0.0894792]


def test_section8_nhnh_arm_frenet_at_paper_pose():
    S = jaxmm.NHNH
    u_r, xi_m, K_l, _ = _arm()(S.paper_state()[3:7])
    np.testing.assert_allclose(xi_m, XI_M_PAPER, rtol=0, atol=PRINTED)
    np.testing.assert_allclose(K_l, K_L_PAPER, rtol=0, atol=PRINTED)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(K_l), 2), 3.2649191, rtol=0, atol=PRINTED)
    # u_r = -K_l^-1 Lambda xi_m (29) with Lambda = diag(2, 2), by numpy's solver; 1e-12: one 2x2 solve.
    u_ref = -np.linalg.solve(np.asarray(K_l), np.diag([2.0, 2.0]) @ np.asarray(xi_m))
    np.testing.assert_allclose(u_r, u_ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_section8_reduced_model(system, factorization):
    num = SECTION8[system.name]
    out = _evaluate_at(system, factorization, num["q"], num["zeta"])
    np.testing.assert_allclose(out["red"].Qs, num["Qs"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["red"].Ds, num["Ds"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["Cs_zeta"], num["Cs_zeta"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["E"], num["E"], rtol=0, atol=PRINTED)
    # The independent reference reproduces the same printed numbers: spec, reference and code agree.
    np.testing.assert_allclose(out["ref"]["Qs"], num["Qs"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["ref"]["Cs_zeta"], num["Cs_zeta"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["ref"]["Ds"], num["Ds"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(out["E_ref"], num["E"], rtol=0, atol=PRINTED)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_section8_factorizations_differ_in_C_not_in_C_zeta(system):
    num = SECTION8[system.name]
    ch = _evaluate_at(system, "christoffel", num["q"], num["zeta"])
    alt = _evaluate_at(system, "alternative", num["q"], num["zeta"])
    # Same Coriolis vector: both are exact factorizations; 1e-12 is float64 rounding on O(1) entries.
    np.testing.assert_allclose(ch["Cs_zeta"], alt["Cs_zeta"], rtol=0, atol=1e-12)
    # ... but different matrices: entries differ by O(0.1) at this state, far above rounding.
    assert np.max(np.abs(ch["red"].Cs - alt["red"].Cs)) > 1e-2


# --------------------------------------------------------------------------------------------------
# 2. C qdot = Euler-Lagrange Coriolis vector; Q = hessian of the independent T; negative control
# --------------------------------------------------------------------------------------------------
# Both sides are exact derivatives evaluated in float64 (different formulas, same function):
# they can differ only by rounding, ~1e-16 times O(100) operations on O(10) magnitudes.
EXACT = 1e-11


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
@pytest.mark.parametrize("seed", [0, 1])
def test_coriolis_vector_matches_euler_lagrange(system, factorization, seed):
    out = _evaluate(system, factorization, seed)
    scale = 1.0 + np.max(np.abs(out["el"]), axis=1, keepdims=True)
    assert np.all(np.abs(out["Cqd"] - out["el"]) <= EXACT * scale), np.max(np.abs(out["Cqd"] - out["el"]) / scale)
    np.testing.assert_allclose(out["Q"], out["Q_ref"], rtol=0, atol=EXACT)
    # Not vacuous: the Coriolis vector is O(1) at these states.
    assert np.median(np.max(np.abs(out["el"]), axis=1)) > 0.1


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_coriolis_matrices_match_reference_formulas(system, factorization):
    # The whole matrix, not only C qdot: docs/model.md section 4's formulas applied to the independent Q.
    out = _evaluate(system, factorization, seed=2)
    # Exact derivatives on both sides, O(1-10) entries: rounding only (see EXACT).
    np.testing.assert_allclose(out["C"], out["C_ref"][factorization], rtol=0, atol=EXACT)
    # Reduced C* = G^T (Q Gdot + C G); reduce() builds the Christoffel C its own way (from the bodies).
    np.testing.assert_allclose(out["red"].Cs, out["ref"]["Cs"][factorization], rtol=0, atol=EXACT)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_christoffel_from_bodies_matches_reference(system):
    out = _evaluate(system, "christoffel", seed=4)
    Q, C, Qdot = out["bodies"]
    # Same exact quantities by different formulas: rounding only (see EXACT).
    np.testing.assert_allclose(Q, out["Q_ref"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(C, out["C_ref"]["christoffel"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(Qdot, out["Qdot_ref"], rtol=0, atol=EXACT)
    scale = 1.0 + np.max(np.abs(out["el"]), axis=1, keepdims=True)
    Cqd = np.einsum("kij,kj->ki", C, out["qd"])
    assert np.all(np.abs(Cqd - out["el"]) <= EXACT * scale)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_negative_control_half_Qdot_passes_skew_and_energy_but_fails_euler_lagrange(system, factorization):
    out = _evaluate(system, factorization, seed=11)
    skew, energy, el = out["checks"].T
    skew_w, energy_w, el_w = out["checks_wrong"].T
    # The real C passes energy and Euler-Lagrange at rounding level (EXACT leaves room for Q*^-1
    # conditioning); the bare skew check holds for Christoffel only (the alternative needs C_K).
    assert skew.max() < EXACT if factorization == "christoffel" else skew.min() > 1e-3
    assert energy.max() < EXACT and el.max() < EXACT
    # C = 1/2 dQ/dt passes both structural checks just as well ...
    assert skew_w.max() < EXACT and energy_w.max() < EXACT
    # ... but its Coriolis vector is off by 2-50 % at every random state (measured), far above EXACT.
    assert el_w.min() > 1e-3


# --------------------------------------------------------------------------------------------------
# Reduced model and open-loop plant against the independent reference at random states
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_reduced_model_matches_independent_reference(system, factorization):
    out = _evaluate(system, factorization, seed=3)
    red, mine = out["red"], out["ref"]
    # Exact derivatives on both sides, O(1-10) magnitudes: agreement to rounding (see EXACT).
    np.testing.assert_allclose(red.Qs, mine["Qs"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(red.Ds, mine["Ds"], rtol=0, atol=EXACT * 10)
    np.testing.assert_allclose(red.Bs, mine["Bs"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(out["Cs_zeta"], mine["Cs_zeta"], rtol=0, atol=EXACT * 10)
    np.testing.assert_allclose(red.G, out["G_ref"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(out["E"], out["E_ref"], rtol=1e-13, atol=1e-12)
    # The acceleration goes through Q*^-1 (condition number up to ~1e4 for (nh,h)): 1e-8 absolute on
    # O(1-100) values still separates rounding from any modelling error.
    np.testing.assert_allclose(out["xdot"], out["xdot_ref"], rtol=1e-9, atol=1e-8)


# --------------------------------------------------------------------------------------------------
# 3. Energy: conserved with tau = 0 (RK4), dE/dt = zeta^T B* tau with torques
# --------------------------------------------------------------------------------------------------
ENERGY_START = {"nhnh": [0.5, 0.8, 0.4, -0.3], "nhh": [0.5, 0.8, 0.4, -0.3, 0.7]}


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_energy_conserved_without_torque_rk4(system):
    P = system.Params()
    nq, nz = len(system.q_names), len(system.zeta_names)
    x0 = system.paper_state().at[nq : nq + nz].set(jnp.array(ENERGY_START[system.name]))
    tau = jnp.zeros(system.mechanism.n_tau)
    dt, n_steps = 1e-3, 5000
    f = lambda x: (system.plant_rhs(x, tau, P), None)
    potential = lambda x: lagrange.potential_energy(system.mechanism, x[:nq], P)

    @jax.jit
    def run(x):
        def step(x_, _):
            x_new, _ = jaxmm.rk4_step(f, x_, dt)
            return x_new, (system.energy(x_new, P), potential(x_new))

        return jax.lax.scan(step, x, None, length=n_steps)

    xT, (E, U) = run(x0)
    E, U = np.asarray(E), np.asarray(U)
    E0 = float(system.energy(x0, P))
    drift = np.max(np.abs(E - E0)) / abs(E0)
    # RK4 at dt = 1e-3: local error ~dt^5 |x^(5)|, so the energy of this smooth motion drifts by <= 1e-11
    # relative over 5000 steps; 1e-6 is the spec's bound. A wrong sign or factor anywhere in Q*, C*, D*
    # drifts by O(1e-2) or more.
    assert drift < 1e-6, drift
    # Not vacuous: the mechanism really moved and traded energy between T and U.
    assert np.max(np.abs(np.asarray(xT - x0)[:nq])) > 0.5
    assert np.ptp(U) > 0.1 * (E0 - float(potential(x0)))


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_power_balance_with_torques(system, factorization):
    out = _evaluate(system, factorization, seed=5)
    res = np.abs(out["dE"] - out["power"])
    # dE/dt is a sum of O(1-100) terms that cancel to zeta^T B* tau; rounding (amplified by the solve
    # for zetadot, Q* condition up to ~1e4) keeps the residual ~1e-13 of the terms' size: 1e-10 relative.
    assert np.all(res <= 1e-10 * out["power_scale"]), np.max(res / out["power_scale"])
    # Not vacuous: the torques do O(1) work.
    assert np.median(np.abs(out["power"])) > 0.1


# --------------------------------------------------------------------------------------------------
# 4. Skew symmetry, C_K, dQ*/dt
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_skew_symmetry_and_correction_matrix(system, factorization):
    out = _evaluate(system, factorization, seed=7)
    red = out["red"]
    dQs, Cs, CK = red.dQs, red.Cs, red.CK
    size = 1.0 + np.max(np.abs(dQs))
    # dQ*/dt against the jvp of the independent Q*(q) = G^T Q G along qdot = G zeta: rounding only.
    np.testing.assert_allclose(dQs, out["ref"]["dQs"], rtol=0, atol=EXACT)
    A = dQs - 2.0 * (Cs + CK)
    # Skew-symmetric to rounding (entries O(1-10), float64): 1e-12 relative to the largest entry.
    assert np.max(np.abs(A + np.swapaxes(A, 1, 2))) < 1e-12 * size
    # C_K is (1/2)(dQ*/dt - C* - C*^T), recomputed here from the returned pieces (same rounding bound).
    np.testing.assert_allclose(CK, 0.5 * (dQs - Cs - np.swapaxes(Cs, 1, 2)), rtol=0, atol=1e-12 * size)
    ck = np.max(np.abs(CK), axis=(1, 2))
    if factorization == "christoffel":
        # Christoffel C makes dQ*/dt - 2 C* skew by itself: C_K vanishes up to rounding.
        assert ck.max() < 1e-12 * size
    else:
        # The alternative factorization needs a correction of O(0.1-1) at generic states (|zeta| ~ 1).
        assert ck.min() > 1e-3


# --------------------------------------------------------------------------------------------------
# 5. Closed-form K_l of paper section 6.1
# --------------------------------------------------------------------------------------------------
def _closed_form_arm(q_r, P, center=(1.0, 0.6), radius=0.25):
    """(xi_m, K_l) of the pendulum tip against the paper's clockwise circle, in numpy (paper 6.1).

    With the paper's index typos fixed: phi_i = sum_{j<=i} theta_j inside cos/sin; theta_rm is the
    circle's tangent angle at the projection (clockwise: polar angle - pi/2); c = -1/R = -4; l_m is
    the signed Frenet distance (the left normal of a clockwise circle points outwards: l_m = |p - O| - R).
    """
    th = np.asarray(q_r[:3], dtype=float)
    L = np.array([P.l1, P.l2, P.l3])
    phi = np.cumsum(th)
    p = np.array([np.sum(L * np.cos(phi)), np.sum(L * np.sin(phi))])
    d = p - np.asarray(center)
    th_rm = np.arctan2(d[1], d[0]) - np.pi / 2
    l_m = np.hypot(d[0], d[1]) - radius
    c = -1.0 / radius
    th_err = np.angle(np.exp(1j * (phi[2] - th_rm)))
    A = [sum(L[i] * np.cos(th_rm - phi[i]) for i in range(k, 3)) for k in range(3)]
    Bk = [1.0 - c / (1.0 - c * l_m) * sum(L[i] * np.sin(th_rm - phi[i]) for i in range(k, 3)) for k in range(3)]
    s1, c1, s2 = np.sin(th[0]), np.cos(th[0]), np.sin(th[1])
    K = np.array(
        [
            [A[0], P.a2 * s1 * A[1] + P.a3 * s2 * c1 * A[2]],  # K_l11, K_l12
            [Bk[0], P.a2 * s1 * Bk[1] + P.a3 * s2 * c1 * Bk[2]],  # K_l21, K_l22
        ]
    )
    return np.array([l_m, th_err]), K


def test_closed_form_reference_reproduces_section8():
    # Guards the reference against sharing a typo with the code: it alone must give docs/model.md's numbers.
    xi_ref, K_ref = _closed_form_arm(np.asarray(jaxmm.NHNH.paper_state()[3:7]), jaxmm.NHNH.Params())
    np.testing.assert_allclose(K_ref, K_L_PAPER, rtol=0, atol=PRINTED)
    np.testing.assert_allclose(xi_ref, XI_M_PAPER, rtol=0, atol=PRINTED)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(dq=_vec(3, -0.4, 0.4), psi=st.floats(-3.0, 3.0))
def test_closed_form_K_l_matches_autodiff_near_paper_pose(dq, psi):
    q_r = np.asarray(jaxmm.NHNH.paper_state()[3:7]).copy()
    q_r[:3] += dq
    q_r[3] = psi
    _, xi, K, fr = _arm()(jnp.asarray(q_r))
    xi_ref, K_ref = _closed_form_arm(q_r, jaxmm.NHNH.Params())
    # Same exact quantity by two routes (autodiff through the projection vs the paper's formulas), O(1)
    # entries: float64 rounding, 1e-12.
    np.testing.assert_allclose(xi, xi_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(K, K_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fr.c, -4.0, rtol=0, atol=1e-12)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(q_r=_vec(3, -3.0, 3.0), l2=st.floats(0.05, 1.0), l3=st.floats(0.05, 1.0))
def test_rtr_jacobian_first_column_orthogonal_and_its_conditioning(q_r, l2, l3):
    """The (nh,h) loop computes rcond(J) and ||J|| from J^T J's two blocks (th1's column orthogonal to the
    others: jaxmm.systems.nhh): the structure holds at any pose and arm, and the values equal an SVD's."""
    from jaxmm.systems.base import conditioning

    P = dataclasses.replace(jaxmm.NHH.Params(), l2=l2, l3=l3)
    J = np.asarray(jax.jacfwd(jaxmm.NHH.mechanism.end_effector)(jnp.asarray(q_r), P))
    scale = float(np.sum(J**2))
    assert abs(J[:, 0] @ J[:, 1]) <= 1e-15 * scale and abs(J[:, 0] @ J[:, 2]) <= 1e-15 * scale
    s = np.linalg.svd(J, compute_uv=False)
    # Tolerances on the eigenvalues of J^T J (sigma^2), relative to the largest: the blocks' formulas round like
    # any quadratic's (measured <= 2e-15 on 2000 random poses); the general cubic's arccos loses more (5e-12).
    for claim, tol in ((True, 1e-14), (False, 1e-11)):
        rcond, norm = (float(v) for v in conditioning(jnp.asarray(J), first_column_orthogonal=claim))
        assert abs(norm**2 - s[0] ** 2) <= tol * s[0] ** 2
        assert abs((rcond * norm) ** 2 - s[-1] ** 2) <= tol * s[0] ** 2


def test_rtr_jacobian_at_the_paper_pose_matches_the_model_reference():
    """docs/model.md section 1: at the paper pose the eigenvalues of J J^T are 0.0297, 0.16 (= R^2, th1's block)
    and 1.0103; rcond(J) and ||J|| follow from them."""
    from jaxmm.systems.base import conditioning

    q_r = jnp.asarray(jaxmm.NHH.paper_state()[3:6])
    P = jaxmm.NHH.Params()
    J = jax.jacfwd(jaxmm.NHH.mechanism.end_effector)(q_r, P)
    np.testing.assert_allclose(np.linalg.eigvalsh(np.asarray(J @ J.T)), [0.0297, 0.16, 1.0103], atol=5e-5)
    R = P.l2 + P.l3 * np.cos(float(q_r[2]))
    assert float((J.T @ J)[0, 0]) == pytest.approx(R**2, rel=1e-15) and R**2 == pytest.approx(0.16, abs=1e-12)
    rcond, norm = conditioning(J, first_column_orthogonal=True)
    assert float(norm) == pytest.approx(np.sqrt(1.0103), abs=3e-5)
    assert float(rcond) == pytest.approx(np.sqrt(0.0297 / 1.0103), abs=1e-4)
