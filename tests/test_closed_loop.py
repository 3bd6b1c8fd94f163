"""Closed-loop checks: rollouts against scipy, RK4 order, and the controllers' identities.

References are independent of the code under test: scipy's DOP853 at tight
tolerances for the trajectories, ``scipy.linalg.expm`` for the arm's linear
error dynamics, and Frenet coordinates and Lyapunov functions written out
here from docs/model.md (straight line y = sqrt2/2, circles) rather than taken
from ``jaxmm.paths``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import cumulative_simpson, solve_ivp

import jaxmm
from jaxmm import outcomes
from jaxmm.paths import Circle

SYSTEMS = ("nhnh", "nhh")
DT = 1e-3


# --- independent references (docs/model.md sections 3 and 5) -------------------------------------
def wrap(a):
    """Wrap to (-pi, pi] (written out here, not jaxmm.paths.wrap_angle)."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


def platform_frenet(path, x):
    """(l, theta~) of the platform against the paper's line y = sqrt2/2 (towards +x) or a Circle.

    Circle: l = (p - P(s)) . n with the left normal n; counter-clockwise n points to
    the centre (l = R - d), clockwise away from it (l = d - R).
    """
    p, theta = x[:2], x[2]
    if isinstance(path, Circle):
        d = p - path.center
        dist = jnp.sqrt(d @ d)
        a = jnp.arctan2(d[1], d[0])
        if path.clockwise:
            return dist - path.radius, wrap(theta - (a - jnp.pi / 2))
        return path.radius - dist, wrap(theta - (a + jnp.pi / 2))
    return p[1] - jnp.sqrt(2.0) / 2, wrap(theta)


def V1_ref(path, x, gains):
    """Samson's Lyapunov function (19): V1 = k2 l^2 / 2 + theta~^2 / 2."""
    l, th = platform_frenet(path, x)
    return 0.5 * gains.k2 * l**2 + 0.5 * th**2


def pendulum_xi(q_r):
    """xi_m = (l_m, th~_m) of the 3-pendulum tip against the clockwise arm circle.

    Tip (25): x = sum l_i cos phi_i, z = sum l_i sin phi_i, th_m = phi_3; the circle has
    centre (1, 0.6), radius 0.25, clockwise, so l_m = d - 0.25 and the tangent angle is
    atan2(dz, dx) - pi/2 (docs/model.md section 3).
    """
    params = jaxmm.NHNH.Params()
    phi = np.cumsum(q_r[..., :3], axis=-1)
    lengths = np.array([params.l1, params.l2, params.l3])
    px = np.sum(lengths * np.cos(phi), axis=-1) - 1.0
    pz = np.sum(lengths * np.sin(phi), axis=-1) - 0.6
    theta_rm = np.arctan2(pz, px) - np.pi / 2
    return np.stack([np.hypot(px, pz) - 0.25, np.asarray(wrap(phi[..., 2] - theta_rm))], axis=-1)


@functools.cache
def numpy_rhs(name, mode="dynamic"):
    """The paper scenario's closed-loop xdot as a numpy function of one state (for scipy)."""
    system, sc = jaxmm.get_system(name), jaxmm.scenario(name)
    p = sc.plant
    f = jax.jit(lambda x: system.rhs(x, sc.gains, p, p, sc.task, mode=mode)[0])
    return lambda t, x: np.asarray(f(x))


def dop853(name, x0, t_final, mode="dynamic", tol=1e-11):
    sol = solve_ivp(numpy_rhs(name, mode), (0.0, t_final), np.asarray(x0), method="DOP853", rtol=tol, atol=tol)
    assert sol.success, sol.message
    return sol.y[:, -1]


# --- shared rollouts -------------------------------------------------------------------------
@pytest.fixture(scope="module", params=SYSTEMS)
def paper_dynamic(request):
    """The paper scenario, dynamic mode, 20 s at dt = 1e-3, saved every 0.01 s (one compile per system)."""
    sim = jaxmm.Simulator(request.param, t_final=20.0, dt=DT, save_dt=0.01)
    res = sim.run()
    return sim, res, sim.signals(res)


@pytest.fixture(scope="module")
def nhnh_kinematic():
    """(nh,nh) in kinematic mode, 3 s at dt = 1e-3, saved every 0.005 s; runs with new gains reuse it."""
    return jaxmm.Simulator("nhnh", t_final=3.0, dt=DT, mode="kinematic", save_dt=0.005)


# --- 1. rollouts against scipy ---------------------------------------------------------------
def test_dynamic_rollout_matches_dop853(paper_dynamic):
    sim, res, _ = paper_dynamic
    name = sim.system.name
    (i5,) = np.flatnonzero(np.isclose(res.t, 5.0, rtol=0, atol=1e-9))
    assert sim.n_steps == 20000 and sim.dt == DT and sim.save_every * i5 == 5000  # the 5 s state after 5000 steps
    ref = dop853(name, jaxmm.get_system(name).paper_state(), 5.0)
    # RK4 at dt = 1e-3: measured 3.1e-9 (nhnh, the K = 100 velocity loop is the stiff part) and
    # 7e-12 (nhh) against DOP853 at rtol = atol = 1e-11; 1e-7 leaves a margin of 30x.
    np.testing.assert_allclose(res.state[i5], ref, rtol=0, atol=1e-7)


@pytest.mark.slow
def test_20s_rollout_matches_dop853(paper_dynamic):
    """The whole 20 s horizon of the paper scenarios against DOP853 (nhnh's takes 40-75 s in scipy)."""
    sim, res, _ = paper_dynamic
    ref = dop853(sim.system.name, sim.system.paper_state(), 20.0)
    # Measured 3.1e-9 (nhnh) and 1.2e-11 (nhh): as at 5 s (the loops contract).
    np.testing.assert_allclose(res.state[-1], ref, rtol=0, atol=1e-7)


@pytest.mark.parametrize("paper_dynamic", ["nhh"], indirect=True)
def test_alternative_coriolis_changes_the_closed_loop(paper_dynamic):
    """docs/model.md section 4: at the (nh,h) paper gains the 3 s end states of the two factorizations
    (both with C_K) differ by up to 3.5 (rad/s), since the controller uses C* + C_K."""
    sim, res, _ = paper_dynamic
    alt = jaxmm.Simulator("nhh", t_final=3.0, dt=DT, coriolis="alternative").run()
    (i3,) = np.flatnonzero(np.isclose(res.t, 3.0, rtol=0, atol=1e-9))
    diff = np.abs(alt.state[-1] - res.state[i3])
    # docs/model.md gives one decimal (measured 3.543, in th3dot).
    assert diff.max() == pytest.approx(3.5, abs=0.05), diff
    assert jaxmm.NHH.state_names[int(np.argmax(diff))] == "th3dot"


def test_kinematic_rollout_matches_dop853(nhnh_kinematic):
    sim = nhnh_kinematic
    res = sim.run()
    system, sc = sim.system, jaxmm.scenario("nhnh")
    x0 = system.initial_state(sc.x0, sc.gains, sc.nominal, sc.task, "kinematic")
    # The rollout starts from zeta = zeta_r(x0), not from the zero velocities of x0.
    np.testing.assert_allclose(res.state[0], x0, rtol=0, atol=1e-15)
    assert np.max(np.abs(res.state[0, 7:])) > 0.1
    ref = dop853("nhnh", x0, 3.0, mode="kinematic")
    # Positions q: measured 1.5e-12 against DOP853 at rtol = atol = 1e-11.
    np.testing.assert_allclose(res.state[-1, :7], ref[:7], rtol=0, atol=1e-8)
    # The velocity slots carry zeta_r, advanced with its exact derivative: still zeta_r(q(T)).
    q, _, c = system.split(jnp.asarray(res.state[-1]))
    zr = system.reference(q, c, sc.gains, sc.nominal, sc.task)[0]
    np.testing.assert_allclose(res.state[-1, 7:], zr, rtol=0, atol=1e-8)  # measured 1.4e-13


# --- 2. RK4 order ---------------------------------------------------------------------------
def test_rk4_fourth_order_on_closed_loop():
    """End-point error at T = 1.6 s of the (nh,h) dynamic loop for dt = 0.02 ... 0.0025.

    One compiled rollout (dt traced, 8 x 80 steps): the state at T is saved index
    T / (80 dt), so every dt reads its T state from the same compiled code.
    """
    sc = jaxmm.scenario("nhh")
    T, every = 1.6, 80
    sim = jaxmm.Simulator("nhh", t_final=T, dt=0.01)
    field = sim.field(*sim.prepare()[:2])  # the default (generated) right-hand side
    args = (sc.gains, sc.plant, sc.plant, sc.task)
    roll = jax.jit(lambda dt: jaxmm.rollout(field, sc.x0, args, dt=dt, n_save=8, save_every=every)[0])
    dts = np.array([0.02, 0.01, 0.005, 0.0025])
    idx = np.rint(T / (every * dts)).astype(int)
    np.testing.assert_allclose(idx * every * dts, T, rtol=1e-14)
    ends = np.stack([np.asarray(roll(dt))[i] for dt, i in zip(dts, idx, strict=True)])
    ref = dop853("nhh", sc.x0, T, tol=1e-13)
    errs = np.max(np.abs(ends - ref), axis=1)
    # Measured errors 7.8e-7 ... 1.9e-10: the smallest is still ~60x above the DOP853 reference's
    # own error (it moves by 3e-12 from rtol 1e-12 to 1e-13) and far above round-off.
    assert errs[-1] > 2e-11, errs
    assert np.all(np.isfinite(errs)) and np.all(np.diff(errs) < 0), errs
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - 4.0) < 0.3, (slope, errs)  # measured 4.0007


# --- 3. kinematic-mode identities -----------------------------------------------------------
def _random_platform(rng, n, path):
    """n platform poses (x, y, theta) inside the path's Frenet validity, theta~ away from +-pi."""
    if isinstance(path, Circle):
        r = rng.uniform(0.4, 1.7, n) * path.radius
        a = rng.uniform(-np.pi, np.pi, n)
        xy = np.asarray(path.center) + r[:, None] * np.stack([np.cos(a), np.sin(a)], axis=-1)
        tangent = a + np.pi / 2 * (-1.0 if path.clockwise else 1.0)
    else:
        xy = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 2.5, n)], axis=-1)
        tangent = np.zeros(n)
    return np.concatenate([xy, (tangent + rng.uniform(-2.8, 2.8, n))[:, None]], axis=-1)


PLATFORM_PATHS = {
    "line": None,  # the paper's line (each system's paper_task)
    "ccw_circle": Circle(center=jnp.array([0.5, -0.3]), radius=jnp.array(2.0), phase=jnp.array(0.3)),
    "cw_circle": Circle(center=jnp.array([0.0, 1.0]), radius=jnp.array(1.5), clockwise=True),
}


@pytest.mark.parametrize("path_name", list(PLATFORM_PATHS))
@pytest.mark.parametrize("name", SYSTEMS)
def test_samson_V1_decreases_at_rate_k3_theta2(name, path_name):
    """dV1/dt = -k3 theta~^2 along the kinematic xdot, at random platform states (non-unit gains)."""
    system, sc = jaxmm.get_system(name), jaxmm.scenario(name)
    task = sc.task
    if PLATFORM_PATHS[path_name] is not None:
        task = dataclasses.replace(task, platform_path=PLATFORM_PATHS[path_name])
    path = task.platform_path
    gains = dataclasses.replace(sc.gains, v=0.7, k2=0.6, k3=1.7)
    rng = np.random.default_rng(1)
    X = np.tile(np.asarray(sc.x0), (24, 1))
    X[:, :3] = _random_platform(rng, 24, path)
    X = jnp.asarray(X)

    def rates(x):
        xdot = system.rhs(x, gains, sc.plant, sc.plant, task, mode="kinematic")[0]
        V1, dV1 = jax.jvp(lambda x_: V1_ref(path, x_, gains), (x,), (xdot,))
        th = platform_frenet(path, x)[1]
        return dV1, -gains.k3 * th**2, V1, system.signals(x, gains, sc.plant, task)["V1"]

    dV1, expected, V1, V1_core = jax.jit(jax.vmap(rates))(X)
    np.testing.assert_allclose(V1_core, V1, rtol=1e-12, atol=1e-14)  # the core's V1 is the same function
    assert np.median(np.abs(expected)) > 0.1  # the identity is not checked at 0 = 0
    # Both sides are O(1) (median 5): measured agreement <= 5.3e-15; 1e-11 leaves room for round-off.
    np.testing.assert_allclose(dV1, expected, rtol=1e-11, atol=1e-12)


def test_V1_along_kinematic_trajectory(nhnh_kinematic):
    """V1(t) - V1(0) = -k3 int_0^t theta~^2 along a saved kinematic rollout (non-paper k2, k3)."""
    sim = nhnh_kinematic
    gains = dataclasses.replace(jaxmm.NHNH.paper_gains(), k2=0.4, k3=1.5)
    res = sim.run(gains=gains)
    task = jaxmm.NHNH.paper_task()
    l, th = jax.vmap(lambda x: platform_frenet(task.platform_path, x))(jnp.asarray(res.state))
    V1 = 0.5 * gains.k2 * np.asarray(l) ** 2 + 0.5 * np.asarray(th) ** 2
    integral = cumulative_simpson(-gains.k3 * np.asarray(th) ** 2, x=res.t, initial=0.0)
    assert V1[0] - V1[-1] > 0.5  # it decreases by O(1) over the 3 s
    # Simpson's rule on the 0.005 s save grid dominates: measured 5.3e-9 (8.4e-8 on a 0.01 s grid,
    # the h^4 scaling of quadrature error; RK4's own error is ~1e-12).
    np.testing.assert_allclose(V1 - V1[0], integral, rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    "Lam", [np.diag([1.5, 3.0]), np.array([[2.0, 0.5], [0.5, 3.0]])], ids=["diagonal", "symmetric"]
)
def test_arm_errors_decay_as_matrix_exponential(nhnh_kinematic, Lam):
    """(nh,nh) kinematic mode: xi_m(t) = expm(-Lambda t) xi_m(0), since d xi_m/dt = K_l u_r = -Lambda xi_m."""
    sim = nhnh_kinematic
    gains = dataclasses.replace(jaxmm.NHNH.paper_gains(), Lambda=jnp.asarray(Lam))
    res = sim.run(gains=gains)
    xi = pendulum_xi(res.state[:, 3:7])
    sig = sim.signals(res)
    # The core's Frenet coordinates of the tip agree with the ones written out here.
    np.testing.assert_allclose(np.stack([sig["l_m"], sig["theta_m_err"]], axis=-1), xi, rtol=0, atol=1e-13)
    ref = np.stack([scipy.linalg.expm(-Lam * t) @ xi[0] for t in res.t])
    assert np.max(np.abs(xi[0])) > 0.05 and np.max(np.abs(ref[-1])) > 1e-4  # a decay still visible at 3 s
    # RK4 at dt = 1e-3 on this linear decay (rates up to 3.2 /s): measured 1.4e-14 max abs;
    # 1e-10 leaves room for round-off while far below the O(1e-4) a wrong Lambda would leave.
    np.testing.assert_allclose(xi, ref, rtol=0, atol=1e-10)


# --- 4. dynamic mode: dV_E/dt = -E^T K E ----------------------------------------------------
def _random_states(name, n, seed=0):
    """Random states near the paper pose: platform anywhere, arm perturbed, O(1) velocities."""
    system = jaxmm.get_system(name)
    rng = np.random.default_rng(seed)
    nq, nz = len(system.q_names), len(system.zeta_names)
    X = np.tile(np.asarray(system.paper_state()), (n, 1))
    X[:, :3] = rng.uniform([-1.0, -1.0, -2.5], [1.0, 2.0, 2.5], (n, 3))
    X[:, 3:nq] += rng.uniform(-0.3, 0.3, (n, nq - 3))
    X[:, nq : nq + nz] = rng.normal(0.0, 1.0, (n, nz))
    X[:, nq + nz :] = rng.uniform(-0.3, 0.3, (n, system.n_x - nq - nz))  # (nh,h): s, sdot
    return jnp.asarray(X)


FACTORIZATIONS = (("christoffel", True), ("alternative", True), ("christoffel", False), ("alternative", False))


@functools.cache
def VE_rates(name, n=12):
    """dV_E/dt by jvp of V_E along the closed-loop xdot for each (coriolis, correction) in
    FACTORIZATIONS (n, 4), -E^T K E (n,), V_E and the core's signals()["V_E"] (n,), at n random states.

    V_E(x) = 1/2 E^T Q*(q) E with E(x) = zeta - zeta_r(q, c) (paper (34), (39)); exact model
    (plant == nominal). One compile per system for all four closed loops.
    """
    system, sc = jaxmm.get_system(name), jaxmm.scenario(name)
    gains, p, task = sc.gains, sc.plant, sc.task
    K = system.K_diag(gains)

    def VE(x):
        q, zeta, c = system.split(x)
        E = zeta - system.reference(q, c, gains, p, task)[0]
        return 0.5 * E @ system.reduced(q, zeta, p).Qs @ E, E

    def one(x):
        (V, E), lin = jax.linearize(VE, x)
        rhs = lambda cor, corr: system.rhs(x, gains, p, p, task, mode="dynamic", coriolis=cor, correction=corr)[0]
        dV = jnp.stack([lin(rhs(cor, corr))[0] for cor, corr in FACTORIZATIONS])
        return dV, -E @ (K * E), V, system.signals(x, gains, p, task)["V_E"]

    return [np.asarray(a) for a in jax.jit(jax.vmap(one))(_random_states(name, n))]


@pytest.mark.parametrize("coriolis, correction", FACTORIZATIONS[:3])
@pytest.mark.parametrize("name", SYSTEMS)
def test_VE_derivative_is_minus_ETKE(name, coriolis, correction):
    """With C_K (paper (32), (38)) for both factorizations, and without it for Christoffel's C (C_K = 0)."""
    dV, expected, V, V_core = VE_rates(name)
    np.testing.assert_allclose(V_core, V, rtol=1e-12)
    assert np.all(expected < -1.0)  # states with a sizeable velocity error
    # Exact model: an algebraic identity, measured to ~3e-16 relative (|E^T K E| up to ~2e4 for
    # nhnh's K = 100); 1e-10 relative is far below the negative control's >= 5e-3.
    np.testing.assert_allclose(dV[:, FACTORIZATIONS.index((coriolis, correction))], expected, rtol=1e-10)


@pytest.mark.parametrize("name", SYSTEMS)
def test_VE_identity_needs_CK_for_alternative_coriolis(name):
    """Negative control (paper Property 1): the alternative C* without C_K breaks the identity."""
    dV, expected, _, _ = VE_rates(name)
    rel = np.max(np.abs(dV[:, FACTORIZATIONS.index(("alternative", False))] - expected) / np.abs(expected))
    # Measured: 5.4e-3 (nhnh, where K = 100 dominates) and 0.87 (nhh); the identity holds to 1e-15.
    assert rel > 1e-4, rel


# --- 5. the paper scenarios over 20 s --------------------------------------------------------
def test_paper_scenario_20s(paper_dynamic, record_property):
    sim, res, sig = paper_dynamic
    d = res.diagnostics
    assert np.all(np.isfinite(res.state)) and np.all(np.isfinite(res.tau))
    assert not int(d.flags) & outcomes.FLAG_NONFINITE
    assert res.t[-1] == pytest.approx(20.0, abs=1e-12)
    l = sig["l"]
    # Independent Frenet l of the platform against y = sqrt2/2.
    np.testing.assert_allclose(l, res.column("y") - np.sqrt(2) / 2, rtol=0, atol=1e-14)
    assert l[0] == pytest.approx(1.2928932188134525, abs=1e-12)  # 2 - sqrt2/2
    i_max = int(np.argmax(l))
    # After the initial excursion (measured max 2.52 at 2.46 s (nhnh), 1.34 at 2.16 s (nhh)) l
    # decreases monotonically (largest saved step-to-step change measured -7.5e-7 / -4.0e-7) ...
    assert res.t[i_max] < 5.0
    assert np.all(np.diff(l[i_max:]) <= 1e-12)
    # ... to well below its initial value (measured 0.41 (nhnh), 0.53 (nhh) at 20 s).
    assert l[-1] < 0.5 * l[0]
    if sim.system.name == "nhnh":
        # The arm's Frenet errors converge exponentially (K = 100, Lambda = 2I): measured 2.4e-14 and
        # 5.0e-14 at 20 s.
        assert abs(sig["l_m"][-1]) < 1e-6 and abs(sig["theta_m_err"][-1]) < 1e-6
        assert not int(d.flags) & outcomes.FLAG_FRENET_ARM
    # Reported, not asserted: the RTR arm (nh,h) may pass sin th3 = 0 with the paper's small K2
    # (measured: SINGULAR from step 7106, min rcond of J 9e-9).
    record_property("flags", outcomes.describe_flags(int(d.flags)))
    record_property("first_flag_step", int(d.first_flag_step))
    words = outcomes.describe_flags(int(d.flags))
    print(f"{sim.system.name}: flags {words}, first flag step {int(d.first_flag_step)}, "
          f"min rcond {float(d.min_rcond):.3g}")  # fmt: skip
