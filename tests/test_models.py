"""The two mechanisms and their reduced dynamics against independent references (MODEL.md sections 1-4, 8).

The references are written here from MODEL.md's body descriptions, not from
``jaxmm.models``: the kinetic energy T(q, qdot) and potential U(q) of each
mechanism are typed directly (platform translation + yaw, then every arm body
with its stated centre and rotational energy, through the base frame of
MODEL.md section 1) and differentiated with autodiff. ``jaxmm`` builds Q from
point-mass Jacobians and angular-rate rows instead, so agreement is a real check.
"""

from __future__ import annotations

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
HYP = settings(max_examples=25, deadline=None, derandomize=True)


# --------------------------------------------------------------------------------------------------
# Independent references, typed from MODEL.md
# --------------------------------------------------------------------------------------------------
def _to_world(q_m, P, p_b):
    """MODEL.md section 1: base-frame point (x_b, y_b, z_b) -> world."""
    x, y, th = q_m[0], q_m[1], q_m[2]
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + (P.d + p_b[0]) * c - p_b[1] * s, y + (P.d + p_b[0]) * s + p_b[1] * c, P.h + p_b[2]])


def _rtr_centres(q, P):
    """World mass centres of RTR links 1, 2, 3 (MODEL.md section 2), (3, 3)."""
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
    """World mass centres (mid-link) of pendulum rods 1, 2, 3 (MODEL.md section 3), (3, 3); and phi (3,)."""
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
    return jax.hessian(REF[system.name]["T"], argnums=1)(q, jnp.zeros_like(q), P)


def _el_coriolis(system, q, qd, P):
    """Euler-Lagrange Coriolis vector (d2T/dqdot dq) qdot - dT/dq of the independent T."""
    T = REF[system.name]["T"]
    dT_dqd = jax.grad(T, argnums=1)
    mixed = jax.jacfwd(dT_dqd, argnums=0)(q, qd, P)
    return mixed @ qd - jax.grad(T, argnums=0)(q, qd, P)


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
    return dict(Qs=G.T @ Q @ G, Cs_zeta=Cs_zeta, Ds=Ds, Bs=Bs, dQs=dQs)


# --------------------------------------------------------------------------------------------------
# Random states
# --------------------------------------------------------------------------------------------------
def _random_q(system, rng, n):
    """Random configurations: wide angles; th2 of the RTR arm is a height in [0, 1] m."""
    q = rng.uniform(-np.pi, np.pi, size=(n, len(system.q_names)))
    q[:, :2] = rng.uniform(-3.0, 3.0, size=(n, 2))
    if system.name == "nhh":
        q[:, 4] = rng.uniform(0.0, 1.0, size=n)
    return q


def _random_states(system, seed, n):
    rng = np.random.default_rng(seed)
    q = _random_q(system, rng, n)
    zeta = rng.uniform(-1.5, 1.5, size=(n, len(system.zeta_names)))
    c = rng.uniform(-0.5, 0.5, size=(n, len(system.ctrl_names)))
    tau = rng.uniform(-5.0, 5.0, size=(n, system.mechanism.n_tau))
    return jnp.asarray(q), jnp.asarray(zeta), jnp.asarray(c), jnp.asarray(tau)


def _vec(n, lo, hi):
    return hnp.arrays(np.float64, n, elements=st.floats(lo, hi, allow_nan=False, allow_infinity=False))


@functools.cache
def _jit_coriolis_pair(system, factorization):
    """Jitted (C qdot from jaxmm, EL vector from the reference, Q from jaxmm, Q from the reference)."""
    mech, P = system.mechanism, system.Params()

    def f(q, qd):
        dQ = jax.jacfwd(lambda q_: lagrange.inertia_matrix(mech, q_, P))(q)
        C = lagrange.coriolis_matrix(dQ, qd, factorization)
        return C @ qd, _el_coriolis(system, q, qd, P), lagrange.inertia_matrix(mech, q, P), _ref_Q(system, q, P)

    return jax.jit(f)


# --------------------------------------------------------------------------------------------------
# 1. MODEL.md section 8 numbers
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


def test_section8_nhnh_arm_frenet_at_paper_pose():
    S = jaxmm.NHNH
    x0, task, gains = S.paper_state(), S.paper_task(), S.paper_gains()
    u_r, xi_m, K_l, _ = frenet_arm_control(x0[3:7], S.Params(), task.arm_path, gains.Lambda)
    np.testing.assert_allclose(xi_m, [-0.0600561, 0.0894792], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(K_l, [[1.0062571, 0.0796800], [-3.1032647, 0.1623637]], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(K_l), 2), 3.2649191, rtol=0, atol=PRINTED)
    # u_r = -K_l^-1 Lambda xi_m (29), checked with numpy's solver; 1e-12: one 2x2 solve in float64.
    np.testing.assert_allclose(
        u_r, -np.linalg.solve(np.asarray(K_l), np.diag([2.0, 2.0]) @ np.asarray(xi_m)), rtol=1e-12, atol=1e-14
    )


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_section8_reduced_model(system, factorization):
    ref = SECTION8[system.name]
    P = system.Params()
    q, zeta = jnp.array(ref["q"]), jnp.array(ref["zeta"])
    red = system.reduced(q, zeta, P, factorization)
    np.testing.assert_allclose(red.Qs, ref["Qs"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(red.Ds, ref["Ds"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(red.Cs @ zeta, ref["Cs_zeta"], rtol=0, atol=PRINTED)
    x = jnp.concatenate([q, zeta, jnp.zeros(len(system.ctrl_names))])
    np.testing.assert_allclose(system.energy(x, P), ref["E"], rtol=0, atol=PRINTED)
    # The independent reference reproduces the same printed numbers (so the spec, the reference and
    # the code agree three ways).
    mine = _ref_reduced(system, q, zeta, P)
    np.testing.assert_allclose(mine["Qs"], ref["Qs"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(mine["Cs_zeta"], ref["Cs_zeta"], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(mine["Ds"], ref["Ds"], rtol=0, atol=PRINTED)
    G = REF[system.name]["G"](q, P)
    E_ref = 0.5 * (G @ zeta) @ _ref_Q(system, q, P) @ (G @ zeta) + REF[system.name]["U"](q, P)
    np.testing.assert_allclose(E_ref, ref["E"], rtol=0, atol=PRINTED)


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_section8_factorizations_differ_in_C_not_in_C_zeta(system):
    ref = SECTION8[system.name]
    P = system.Params()
    q, zeta = jnp.array(ref["q"]), jnp.array(ref["zeta"])
    ch = system.reduced(q, zeta, P, "christoffel")
    alt = system.reduced(q, zeta, P, "alternative")
    # Same Coriolis vector: both are exact factorizations; 1e-12 is float64 rounding on O(1) entries.
    np.testing.assert_allclose(ch.Cs @ zeta, alt.Cs @ zeta, rtol=0, atol=1e-12)
    # ... but different matrices: entries differ by O(0.1) at this state (far above rounding).
    assert np.max(np.abs(np.asarray(ch.Cs - alt.Cs))) > 1e-2


# --------------------------------------------------------------------------------------------------
# 2. C qdot = Euler-Lagrange Coriolis vector; Q = hessian of the independent T
# --------------------------------------------------------------------------------------------------
# Both sides are exact derivatives evaluated in float64 (different formulas, same function):
# they can differ only by rounding, ~1e-16 times O(100) operations on O(10) magnitudes.
EXACT = 1e-11


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_coriolis_vector_matches_euler_lagrange(system, factorization):
    f = _jit_coriolis_pair(system, factorization)
    n = len(system.q_names)

    @HYP
    @given(q=_vec(n, -np.pi, np.pi), qd=_vec(n, -2.0, 2.0))
    def check(q, qd):
        Cq, h, Q, Q_ref = f(jnp.asarray(q), jnp.asarray(qd))
        scale = 1.0 + np.max(np.abs(np.asarray(h)))
        np.testing.assert_allclose(Cq, h, rtol=0, atol=EXACT * scale)
        np.testing.assert_allclose(Q, Q_ref, rtol=0, atol=EXACT)

    check()


def _wrong_C(dQ, qd):
    """Negative control: C = (1/2) dQ/dt (a classic mistake)."""
    return 0.5 * jnp.einsum("abc,c->ab", dQ, qd)


def _checks_for(system, C_fn, q, zeta, tau, P):
    """The three checks of MODEL.md section 4 for a candidate Coriolis matrix ``C_fn(dQ, qdot)``.

    Returns residuals (skew, energy, euler_lagrange), each normalised so that a pass is ~1e-14:
    - skew: dQ*/dt - 2 C* (no C_K correction) must be skew-symmetric;
    - energy: along zetadot = Q*^-1 (B* tau - C* zeta - D*), dE/dt - zeta^T B* tau must vanish
      (E from jaxmm's energy, differentiated with jvp);
    - euler_lagrange: C qdot against the independent EL Coriolis vector.
    """
    mech = system.mechanism
    G = mech.G(q, P)
    qd = G @ zeta
    Q_fn = lambda q_: lagrange.inertia_matrix(mech, q_, P)
    Q, dQ = Q_fn(q), jax.jacfwd(Q_fn)(q)
    C = C_fn(dQ, qd)
    Gdot = jax.jvp(lambda q_: mech.G(q_, P), (q,), (qd,))[1]
    Cs = G.T @ (Q @ Gdot + C @ G)
    Qs = G.T @ Q @ G
    dQs = jax.jvp(lambda q_: mech.G(q_, P).T @ Q_fn(q_) @ mech.G(q_, P), (q,), (qd,))[1]
    A = dQs - 2.0 * Cs
    skew = jnp.max(jnp.abs(A + A.T)) / (1.0 + jnp.max(jnp.abs(dQs)))

    Bs = G.T @ mech.B(q, P)
    Ds = G.T @ jax.grad(lambda q_: lagrange.potential_energy(mech, q_, P))(q)
    zd = jnp.linalg.solve(Qs, Bs @ tau - Cs @ zeta - Ds)
    c = jnp.zeros(len(system.ctrl_names))
    x = jnp.concatenate([q, zeta, c])
    xdot = jnp.concatenate([qd, zd, c])
    dE = jax.jvp(lambda x_: system.energy(x_, P), (x,), (xdot,))[1]
    power = zeta @ Bs @ tau
    energy = jnp.abs(dE - power) / (1.0 + jnp.abs(power) + jnp.abs(zeta @ Ds) + jnp.abs(zeta @ Cs @ zeta))

    h = _el_coriolis(system, q, qd, P)
    el = jnp.max(jnp.abs(C @ qd - h)) / (1.0 + jnp.max(jnp.abs(h)))
    return skew, energy, el


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_negative_control_half_Qdot_passes_skew_and_energy_but_fails_euler_lagrange(system):
    P = system.Params()
    q, zeta, _, tau = _random_states(system, seed=11, n=16)
    good = lambda dQ, qd: lagrange.coriolis_matrix(dQ, qd, "christoffel")
    run = lambda C_fn: jax.jit(jax.vmap(lambda q_, z_, t_: _checks_for(system, C_fn, q_, z_, t_, P)))(q, zeta, tau)
    skew_w, energy_w, el_w = map(np.asarray, run(_wrong_C))
    skew_g, energy_g, el_g = map(np.asarray, run(good))
    # The correct C passes all three at rounding level (1e-11 leaves room for Q*^-1 conditioning).
    assert skew_g.max() < EXACT and energy_g.max() < EXACT and el_g.max() < EXACT
    # C = 1/2 dQ/dt passes the two structural checks just as well ...
    assert skew_w.max() < EXACT and energy_w.max() < EXACT
    # ... but its Coriolis vector is wrong by O(1) relative at every random state (>> 1e-11).
    assert el_w.min() > 1e-3


# --------------------------------------------------------------------------------------------------
# Reduced model against the independent reference at random states
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_reduced_model_matches_independent_reference(system, factorization):
    P = system.Params()
    q, zeta, c, tau = _random_states(system, seed=3, n=32)

    def one(q_, z_, c_, t_):
        red = system.reduced(q_, z_, P, factorization)
        mine = _ref_reduced(system, q_, z_, P)
        x = jnp.concatenate([q_, z_, c_])
        xdot = system.plant_rhs(x, t_, P, factorization)
        # Independent acceleration: Q* zetadot + C* zeta + D* = B* tau with the reference's terms.
        zd_ref = jnp.linalg.solve(mine["Qs"], mine["Bs"] @ t_ - mine["Cs_zeta"] - mine["Ds"])
        qd_ref = REF[system.name]["G"](q_, P) @ z_
        xdot_ref = jnp.concatenate([qd_ref, zd_ref, jnp.zeros_like(c_)])
        return red, mine, xdot, xdot_ref

    red, mine, xdot, xdot_ref = jax.jit(jax.vmap(one))(q, zeta, c, tau)
    # Exact derivatives both sides, O(10) magnitudes: agreement to rounding (see EXACT).
    np.testing.assert_allclose(red.Qs, mine["Qs"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(red.Ds, mine["Ds"], rtol=0, atol=EXACT * 10)
    np.testing.assert_allclose(red.Bs, mine["Bs"], rtol=0, atol=EXACT)
    np.testing.assert_allclose(jnp.einsum("kij,kj->ki", red.Cs, zeta), mine["Cs_zeta"], rtol=0, atol=EXACT * 10)
    np.testing.assert_allclose(red.G, jax.vmap(lambda q_: REF[system.name]["G"](q_, P))(q), rtol=0, atol=1e-15)
    # The acceleration involves Q*^-1 (condition number up to ~1e4 for (nh,h)): 1e-8 absolute on O(100) values.
    np.testing.assert_allclose(xdot, xdot_ref, rtol=1e-9, atol=1e-8)


# --------------------------------------------------------------------------------------------------
# 3. Energy: conserved with tau = 0 (RK4), dE/dt = zeta^T B* tau with torques
# --------------------------------------------------------------------------------------------------
ENERGY_START = {"nhnh": [0.5, 0.8, 0.4, -0.3], "nhh": [0.5, 0.8, 0.4, -0.3, 0.7]}


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
def test_energy_conserved_without_torque_rk4(system):
    P = system.Params()
    x0 = system.paper_state()
    nq, nz = len(system.q_names), len(system.zeta_names)
    x0 = x0.at[nq : nq + nz].set(jnp.array(ENERGY_START[system.name]))
    tau = jnp.zeros(system.mechanism.n_tau)
    dt, n_steps = 1e-3, 5000
    f = lambda x: (system.plant_rhs(x, tau, P), None)

    @jax.jit
    def run(x):
        def step(x_, _):
            x_new, _ = jaxmm.rk4_step(f, x_, dt)
            return x_new, system.energy(x_new, P)

        return jax.lax.scan(step, x, None, length=n_steps)

    xT, E = run(x0)
    E0 = float(system.energy(x0, P))
    drift = np.max(np.abs(np.asarray(E) - E0)) / abs(E0)
    # RK4 at dt = 1e-3 has a local error ~dt^5 |x^(5)|; over 5000 steps the energy error of this smooth
    # motion stays ~1e-9 relative; 1e-6 is the spec's bound. A wrong sign or factor anywhere in
    # Q*, C*, D* gives O(1e-2) or larger drift.
    assert drift < 1e-6, drift
    # Not vacuous: the mechanism really moved and traded energy between T and U.
    assert np.max(np.abs(np.asarray(xT - x0)[:nq])) > 0.5
    T0 = float(system.energy(x0, P) - lagrange.potential_energy(system.mechanism, x0[:nq], P))
    TT = float(system.energy(xT, P) - lagrange.potential_energy(system.mechanism, xT[:nq], P))
    assert abs(TT - T0) > 0.1 * T0


@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_power_balance_with_torques(system, factorization):
    P = system.Params()
    q, zeta, c, tau = _random_states(system, seed=5, n=64)

    def one(q_, z_, c_, t_):
        x = jnp.concatenate([q_, z_, c_])
        xdot = system.plant_rhs(x, t_, P, factorization)
        dE = jax.jvp(lambda x__: system.energy(x__, P), (x,), (xdot,))[1]
        red = system.reduced(q_, z_, P, factorization)
        power = z_ @ red.Bs @ t_
        scale = jnp.abs(power) + jnp.abs(z_ @ red.Ds) + jnp.abs(z_ @ red.Cs @ z_) + z_ @ red.Qs @ z_
        return dE, power, scale

    dE, power, scale = map(np.asarray, jax.jit(jax.vmap(one))(q, zeta, c, tau))
    # dE/dt is a sum of O(10-100) terms that cancel to zeta^T B* tau; rounding in the solve for zetadot
    # (Q* condition up to ~1e4) bounds the residual at ~1e-12 of the terms' size: 1e-10 relative.
    assert np.all(np.abs(dE - power) <= 1e-10 * scale), np.max(np.abs(dE - power) / scale)


# --------------------------------------------------------------------------------------------------
# 4. Skew symmetry, C_K, dQ*/dt
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("system", SYSTEMS, ids=lambda s: s.name)
@pytest.mark.parametrize("factorization", FACTORIZATIONS)
def test_skew_symmetry_and_correction_matrix(system, factorization):
    P = system.Params()
    q, zeta, _, _ = _random_states(system, seed=7, n=64)

    def one(q_, z_):
        red = system.reduced(q_, z_, P, factorization)
        return red, _ref_reduced(system, q_, z_, P)["dQs"]

    red, dQs_ref = jax.jit(jax.vmap(one))(q, zeta)
    dQs, Cs, CK = map(np.asarray, (red.dQs, red.Cs, red.CK))
    size = 1.0 + np.max(np.abs(dQs))
    # dQ*/dt against the jvp of the independent Q*(q) = G^T Q G along qdot = G zeta: rounding only.
    np.testing.assert_allclose(dQs, dQs_ref, rtol=0, atol=EXACT)
    A = dQs - 2.0 * (Cs + CK)
    # Skew-symmetric to rounding (entries O(1-10), float64): 1e-12 relative to the largest entry.
    assert np.max(np.abs(A + np.swapaxes(A, 1, 2))) < 1e-12 * size
    # C_K is (1/2)(dQ*/dt - C* - C*^T), recomputed here from the returned pieces.
    np.testing.assert_allclose(CK, 0.5 * (dQs - Cs - np.swapaxes(Cs, 1, 2)), rtol=0, atol=1e-13 * size)
    ck = np.max(np.abs(CK), axis=(1, 2))
    if factorization == "christoffel":
        # Christoffel C makes dQ*/dt - 2 C* skew on its own: C_K vanishes up to rounding.
        assert ck.max() < 1e-12 * size
    else:
        # The alternative factorization needs a correction of O(0.1-1) at generic states (zeta ~ 1).
        assert ck.min() > 1e-3


# --------------------------------------------------------------------------------------------------
# 5. Closed-form K_l of paper section 6.1
# --------------------------------------------------------------------------------------------------
def _closed_form_arm(q_r, P, center=(1.0, 0.6), radius=0.25):
    """(xi_m, K_l) of the pendulum tip against the paper's clockwise circle, in numpy (paper 6.1).

    With the typos fixed: phi_i = sum_{j<=i} theta_j inside cos/sin; theta_rm is the circle's
    tangent angle at the projection (clockwise: polar angle - pi/2); c = -1/R = -4; l_m is the
    signed Frenet distance (left normal of a clockwise circle points outwards: l_m = |p - O| - R).
    """
    th = np.asarray(q_r[:3], dtype=float)
    L = np.array([P.l1, P.l2, P.l3])
    phi = np.cumsum(th)
    p = np.array([np.sum(L * np.cos(phi)), np.sum(L * np.sin(phi))])
    d = p - np.asarray(center)
    alpha = np.arctan2(d[1], d[0])
    th_rm = alpha - np.pi / 2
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


def test_closed_form_K_l_matches_autodiff_near_paper_pose():
    S = jaxmm.NHNH
    P, task, gains = S.Params(), S.paper_task(), S.paper_gains()
    f = jax.jit(lambda q_r: frenet_arm_control(q_r, P, task.arm_path, gains.Lambda)[1:3])
    q0 = np.asarray(S.paper_state()[3:7])

    @HYP
    @given(dq=_vec(4, -0.4, 0.4), psi=st.floats(-3.0, 3.0))
    def check(dq, psi):
        q_r = q0 + dq
        q_r[3] = psi
        xi, K = f(jnp.asarray(q_r))
        xi_ref, K_ref = _closed_form_arm(q_r, P)
        # Same exact quantity by two routes (autodiff through the projection vs the paper's formulas),
        # O(1) entries: float64 rounding, 1e-12.
        np.testing.assert_allclose(xi, xi_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(K, K_ref, rtol=0, atol=1e-12)

    check()

    # The reference itself reproduces MODEL.md section 8 (guards against a reference with the same typo).
    xi_ref, K_ref = _closed_form_arm(q0, P)
    np.testing.assert_allclose(K_ref, [[1.0062571, 0.0796800], [-3.1032647, 0.1623637]], rtol=0, atol=PRINTED)
    np.testing.assert_allclose(xi_ref, [-0.0600561, 0.0894792], rtol=0, atol=PRINTED)
