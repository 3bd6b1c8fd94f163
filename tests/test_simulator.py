"""The Simulator edge: batching, compilation reuse, diagnostics codes, input errors, step plan, float32."""

from __future__ import annotations

import dataclasses
import re

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import jaxmm
from jaxmm import outcomes

T_FINAL, DT = 0.5, 1e-3
N_SAVE = 500  # save_dt = dt: every step is saved


@pytest.fixture(scope="module")
def sim():
    """(nh,h) dynamic, 0.5 s at dt = 1e-3, every step saved. Each batching pattern compiles once."""
    return jaxmm.Simulator("nhh", t_final=T_FINAL, dt=DT, save_dt=DT)


@pytest.fixture(scope="module")
def sim_nhnh():
    """(nh,nh) dynamic, 0.2 s, every step saved; Frenet validity counts as lost at 1 - c l_m <= 0.5.

    With the default tolerance 0 no start can be flagged: for a circle 1 - c l = d / R (d the
    tip's distance from the centre) is positive everywhere but at the centre itself.
    """
    return jaxmm.Simulator("nhnh", t_final=0.2, dt=DT, save_dt=DT, frenet_tol=0.5)


def x0_batch(n, seed=0):
    """n (nh,h) starts around the paper's: platform pose and arm joints perturbed."""
    rng = np.random.default_rng(seed)
    X = np.tile(np.asarray(jaxmm.NHH.paper_state()), (n, 1))
    X[:, :6] += rng.uniform(-0.2, 0.2, (n, 6))
    return X


def gain_list(n=3):
    g = jaxmm.NHH.paper_gains()
    changes = [dict(k2=0.3, K1=2.0), dict(K2=0.5, Kd=2.0), dict(v=0.5), dict(k3=2.0), dict(Km=3.0), dict(K1=0.7, v=1.2)]
    return [dataclasses.replace(g, **c) for c in changes[:n]]


def looped(sim, **batched):
    """Stack of single rollouts, one per batch element (the reference for batched runs)."""
    size = len(next(iter(batched.values())))
    singles = [sim.run(**{k: v[i] for k, v in batched.items()}) for i in range(size)]
    assert all(r.batch_size is None for r in singles)
    return singles


def assert_batch_equals_loop(res, singles):
    assert res.batch_size == len(singles)
    # vmap vs single rollout: the same arithmetic, vectorised; measured after 500 steps: 1.1e-16
    # in the states, 1.8e-15 in the torques (|tau| up to 15); 1e-12 allows another reduction order.
    np.testing.assert_allclose(res.state, np.stack([r.state for r in singles]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.tau, np.stack([r.tau for r in singles]), rtol=0, atol=1e-12)
    for field in dataclasses.fields(res.diagnostics):
        got = getattr(res.diagnostics, field.name)
        want = np.stack([getattr(r.diagnostics, field.name) for r in singles])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=field.name)


# --- batched == looped -------------------------------------------------------------------------
def test_single_result_shapes(sim):
    res = sim.run()
    assert res.batch_size is None and res.mode == "dynamic" and res.dt == DT
    assert res.t.shape == (N_SAVE + 1,) and res.state.shape == (N_SAVE + 1, 13) and res.tau.shape == (N_SAVE + 1, 5)
    # t = k * dt_used; dt_used = 0.5 / 500 is 1e-3 to the last bit, so only product rounding (1 ulp).
    np.testing.assert_allclose(res.t, np.arange(N_SAVE + 1) * DT, rtol=1e-15, atol=1e-15)
    assert res.t[-1] == pytest.approx(T_FINAL, abs=1e-15)
    np.testing.assert_array_equal(res.state[0], jaxmm.NHH.paper_state())
    assert res.diagnostics.flags.shape == () and res.diagnostics.peak_tau.shape == (5,)
    np.testing.assert_array_equal(res.column("th3"), res.state[:, 5])


def test_batch_over_initial_states(sim):
    X = x0_batch(3)
    res = sim.run(x0=X)
    assert res.state.shape == (3, N_SAVE + 1, 13) and res.tau.shape == (3, N_SAVE + 1, 5)
    assert res.diagnostics.flags.shape == (3,) and res.diagnostics.peak_tau.shape == (3, 5)
    assert_batch_equals_loop(res, looped(sim, x0=X))
    assert np.ptp(res.state[:, -1, 0]) > 1e-2  # the rollouts really differ


def test_batch_over_gains(sim):
    gl = gain_list()
    res = sim.run(gains=jaxmm.stack(gl))
    assert res.state.shape == (3, N_SAVE + 1, 13)
    assert_batch_equals_loop(res, looped(sim, gains=gl))
    assert np.ptp(res.state[:, -1, 6]) > 1e-2


def test_batch_zipped_states_and_gains(sim):
    X, gl = x0_batch(6, seed=1), gain_list(6)  # batch 6, like the grid below: one compile for both
    res = sim.run(x0=X, gains=jaxmm.stack(gl))
    assert_batch_equals_loop(res, looped(sim, x0=X, gains=gl))


def test_grid_outer_product(sim):
    X, gl = x0_batch(2, seed=2), gain_list()
    kwargs = jaxmm.grid(x0=list(X), gains=gl)
    res = sim.run(**kwargs)
    assert res.batch_size == 6 and res.state.shape == (6, N_SAVE + 1, 13)
    # C order, last argument fastest: element 3 * i + j is (X[i], gl[j]).
    singles = [sim.run(x0=X[i], gains=gl[j]) for i in range(2) for j in range(3)]
    assert_batch_equals_loop(res, singles)


def test_result_records_its_inputs(sim):
    """The Result records the inputs it used (batched leaves keep their batch axis)."""
    gl = gain_list()
    res = sim.run(gains=jaxmm.stack(gl))
    np.testing.assert_array_equal(res.inputs["gains"].K1, [g.K1 for g in gl])
    assert res.inputs["x0"].shape == (13,)


# --- compilation reuse ------------------------------------------------------------------------
def test_new_values_do_not_recompile(sim):
    base = sim.run()  # compiled here or by an earlier test
    n = sim.n_traces
    g = dataclasses.replace(jaxmm.NHH.paper_gains(), K1=3.0, k3=2.0)
    other = sim.run(x0=x0_batch(1, seed=5)[0], gains=g)
    assert sim.n_traces == n  # new gain and state values reuse the compiled rollout ...
    assert np.max(np.abs(other.state[-1] - base.state[-1])) > 1e-2  # ... and are really used
    # A batch over the (exact-model) parameters is a batching pattern no other test uses: one
    # trace, and new batched values (same batch size) reuse it.
    p = jaxmm.NHH.Params()
    sim.run(plant=jaxmm.stack([p, dataclasses.replace(p, m_p=12.0)]))
    assert sim.n_traces == n + 1
    sim.run(plant=jaxmm.stack([dataclasses.replace(p, m3=0.6), dataclasses.replace(p, I_p=0.4)]))
    sim.run(x0=x0_batch(1, seed=6)[0], gains=dataclasses.replace(g, K2=0.2))
    assert sim.n_traces == n + 1


# --- diagnostics are codes --------------------------------------------------------------------
def test_peak_tau_and_no_flags_on_paper_start(sim):
    res = sim.run()
    d = res.diagnostics
    assert int(d.flags) == 0 and int(d.first_flag_step) == -1
    # Every step is saved (save_dt = dt), with the torque applied at that step's state:
    # the running maximum must be exactly the maximum over the saved torques.
    np.testing.assert_array_equal(d.peak_tau, np.max(np.abs(res.tau), axis=0))
    assert np.all(d.peak_tau > 0)


def test_absurd_gain_sets_nonfinite(sim):
    # K1 / Q*_vv ~ 7e4 /s: |lambda dt| ~ 70 at dt = 1e-3, far outside RK4's stability region (~2.8).
    gains = dataclasses.replace(jaxmm.NHH.paper_gains(), K1=1e6)
    res = sim.run(gains=gains)  # no exception: a code
    d = res.diagnostics
    assert int(d.flags) & outcomes.FLAG_NONFINITE
    finite = np.isfinite(res.state).all(axis=1) & np.isfinite(res.tau).all(axis=1)
    first_bad = int(np.argmin(finite))
    assert not finite[-1] and 0 < first_bad < 10  # finite at the start, blows up within a few steps
    # Step k folds in the state at its start, saved index k (save_dt = dt), and the torque there:
    # NONFINITE is first raised exactly at the first non-finite saved index; any flag no later.
    assert int(d.first_step[list(outcomes.FLAG_NAMES).index(outcomes.FLAG_NONFINITE)]) == first_bad
    assert 0 <= int(d.first_flag_step) <= first_bad
    assert "non-finite state or torque" in outcomes.describe_flags(int(d.flags))
    # The running maximum ignores NaN: it equals the max over the finite saved torques.
    np.testing.assert_array_equal(d.peak_tau, np.nanmax(np.abs(np.where(finite[:, None], res.tau, np.nan)), axis=0))


def test_nonfinite_blowup_does_not_claim_arm_frenet_loss_on_nhh(sim):
    """(nh,h) has no arm Frenet frame (margin_arm = +inf): FRENET_ARM must never be set for it.

    Fails at present: once the state is NaN, margin_arm = inf + 0 * s is NaN and the
    ``margin > tol`` test counts NaN as a violation, so a blow-up sets every bit.
    """
    res = sim.run(gains=dataclasses.replace(jaxmm.NHH.paper_gains(), K1=1e6))
    assert int(res.diagnostics.flags) & outcomes.FLAG_NONFINITE
    flags = int(res.diagnostics.flags)
    assert not flags & outcomes.FLAG_FRENET_ARM, outcomes.describe_flags(flags)


def pendulum_ik(target, th1, params=None):
    """(th1, th2, th3) putting the 3-pendulum tip at ``target`` (x_b, z_b), elbow chosen by hand."""
    P = params or jaxmm.NHNH.Params()
    p1 = P.l1 * np.array([np.cos(th1), np.sin(th1)])
    v = np.asarray(target) - p1
    d = np.hypot(*v)
    phi2 = np.arctan2(v[1], v[0]) + np.arccos((P.l2**2 + d**2 - P.l3**2) / (2 * P.l2 * d))
    w = np.asarray(target) - p1 - P.l2 * np.array([np.cos(phi2), np.sin(phi2)])
    phi3 = np.arctan2(w[1], w[0])
    return np.array([th1, phi2 - th1, phi3 - phi2])


def test_paper_start_keeps_arm_frenet_margin(sim_nhnh):
    d = sim_nhnh.run().diagnostics
    assert int(d.flags) == 0
    # docs/model.md section 8: l_m(0) = -0.0600561, so 1 - c l_m = 1 - 4 * 0.0600561 at the start (the minimum);
    # the spec's 7 digits fix it to 2e-7, hence 1e-6.
    assert float(d.min_margin_arm) == pytest.approx(1 - 4 * 0.0600561, abs=1e-6)


def test_start_near_arm_circle_centre_sets_frenet_arm(sim_nhnh):
    centre, R = np.array([1.0, 0.6]), 0.25
    offset = np.array([0.02, 0.01])
    x0 = np.asarray(jaxmm.NHNH.paper_state()).copy()
    x0[3:6] = pendulum_ik(centre + offset, th1=0.4)
    res = sim_nhnh.run(x0=x0)
    d = res.diagnostics
    assert int(d.flags) == outcomes.FLAG_FRENET_ARM and int(d.first_flag_step) == 0
    # For the clockwise circle 1 - c l_m = d / R (d: tip-centre distance); the tip starts at rest,
    # so its start is the smallest margin met. IK round-off: measured 2e-16.
    assert float(d.min_margin_arm) == pytest.approx(np.hypot(*offset) / R, abs=1e-12)
    assert np.all(np.isfinite(res.state))


def test_singular_pendulum_start_sets_singular(sim_nhnh):
    x0 = np.asarray(jaxmm.NHNH.paper_state()).copy()
    # th1 = th2 = 0: G2's second column (0, a2 sin th1, a3 sin th2 cos th1, 1) has zero joint rows,
    # so K_l = (d xi_m / d q_r) G2 has a zero column (psi does not move the tip): rcond exactly 0.
    x0[3:6] = [0.0, 0.0, 0.3]
    d = sim_nhnh.run(x0=x0).diagnostics
    assert int(d.flags) & outcomes.FLAG_SINGULAR and int(d.first_flag_step) == 0
    assert float(d.min_rcond) == 0.0
    # Near it (th1 = th2 = 1e-6): rcond ~ 1.6e-7 < singular_tol = 1e-6 flags SINGULAR at step 0,
    # while the state and torque there are still finite (the blow-up comes steps later).
    x0[3:6] = [1e-6, 1e-6, 0.3]
    res = sim_nhnh.run(x0=x0)
    d = res.diagnostics
    assert int(d.flags) & outcomes.FLAG_SINGULAR and int(d.first_flag_step) == 0
    assert 0 < float(d.min_rcond) < 1e-6
    assert np.all(np.isfinite(res.state[0])) and np.all(np.isfinite(res.tau[0]))


# --- input errors at the Python boundary ----------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(system="nhx"), "unknown system 'nhx'"),
        (dict(mode="dynamical"), "unknown mode 'dynamical'"),
        (dict(coriolis="lagrange"), "'lagrange'"),
        (dict(dtype="float16"), "'float16'"),
        (dict(dt=0.0), "dt .*got 0.0"),
        (dict(dt=-1e-3), "dt .*got -0.001"),
        (dict(dt=float("nan")), "dt .*got nan"),
        (dict(dt=float("inf")), "dt .*got inf"),
        (dict(t_final=0.0), "t_final .*got 0.0"),
        (dict(t_final=-2.0), "t_final .*got -2.0"),
        (dict(t_final=float("nan")), "t_final .*got nan"),
        (dict(t_final=float("inf")), "t_final .*got inf"),
        (dict(save_dt=0.0), "save_dt .*got 0.0"),
        (dict(save_dt=float("nan")), "save_dt .*got nan"),
    ],
)
def test_bad_simulator_arguments_raise_input_error(kwargs, pattern):
    args = dict(system="nhh", t_final=1.0, dt=1e-3) | kwargs
    with pytest.raises(jaxmm.InputError, match=pattern):
        jaxmm.Simulator(args.pop("system"), **args)


def test_wrong_state_length_raises(sim):
    with pytest.raises(jaxmm.InputError, match=re.escape("x0 has shape (11,)")):
        sim.run(x0=np.zeros(11))
    with pytest.raises(jaxmm.InputError, match=re.escape("(2, 3, 13)")):
        sim.run(x0=np.zeros((2, 3, 13)))


@pytest.mark.parametrize(
    "name, override, missing",
    [("nhh", "gains.Lambda=2", "Lambda"), ("nhnh", "gains.Kd=1", "Kd"), ("nhh", "gains.k4=1", "k4")],
)
def test_unknown_gain_raises(name, override, missing):
    with pytest.raises(jaxmm.InputError, match=f"'gains.{missing}'.*no gain '{missing}'"):
        jaxmm.apply_overrides(jaxmm.scenario(name), name, [override])


def test_known_gain_override_applies():
    """The positive side of the check above (the error is not raised for everything)."""
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", ["gains.K2=10", "gains.Lambda=2,3"])
    assert sc.gains.K2 == 10.0
    np.testing.assert_array_equal(sc.gains.Lambda, np.diag([2.0, 3.0]))


def test_mismatched_batch_sizes_raise(sim):
    gl = gain_list()
    with pytest.raises(jaxmm.InputError, match=r"batch size.*'x0': 2.*'gains': 3"):
        sim.run(x0=x0_batch(2), gains=jaxmm.stack(gl))
    ragged = dataclasses.replace(jaxmm.stack(gl), K1=jnp.array([1.0, 2.0]))  # K1 has 2, the others 3
    with pytest.raises(jaxmm.InputError, match=r"gains.*different batch sizes \[2, 3\]"):
        sim.run(gains=ragged)


# --- step plan ---------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(
    t_final=st.floats(1e-3, 100.0),
    ratio=st.floats(1.0, 2e4),  # t_final / dt: up to 2e4 steps
    save=st.one_of(st.none(), st.floats(1e-4, 50.0)),
)
@example(t_final=20.0, ratio=2e4, save=10.0)  # dt = 1e-3, save_dt = 0.01
@example(t_final=1.0, ratio=1.0, save=None)
def test_step_plan_properties(t_final, ratio, save):
    dt = t_final / ratio
    save_dt = None if save is None else save * dt
    n, dt_used, every = jaxmm.step_plan(t_final, dt, save_dt)
    assert isinstance(n, int) and n >= 1
    # The horizon is kept exactly: n * (t_final / n) is t_final up to a few ulp.
    assert n * dt_used == pytest.approx(t_final, rel=1e-14)
    # dt is an upper bound. step_plan forgives t_final / dt exceeding an integer by < 1e-9
    # (float noise in e.g. 0.3 / 0.1), which can put dt_used above dt by a relative 1e-9 / n.
    assert dt_used <= dt * (1 + 1e-9 / n)
    assert n == 1 or t_final / (n - 1) > dt  # and the step is the largest such
    assert 1 <= every <= n and n % every == 0
    if save_dt is None:
        assert every == n


@pytest.mark.parametrize(
    "args, expected",
    [
        ((20.0, 1e-3, 0.01), (20000, 1e-3, 10)),
        ((1.0, 0.3, None), (4, 0.25, 4)),
        ((1.0, 0.3, 0.5), (4, 0.25, 2)),
        ((0.3, 0.1, None), (3, 0.1, 3)),  # 0.3 / 0.1 = 2.9999999999999996: still 3 steps
        ((0.7, 0.1, 0.3), (7, 0.1, 1)),  # 7 steps: the divisor of 7 nearest to 3 is 1
        ((1.0, 2.0, 0.5), (1, 1.0, 1)),  # dt > t_final: one step
    ],
)
def test_step_plan_examples(args, expected):
    n, dt_used, every = jaxmm.step_plan(*args)
    assert (n, every) == (expected[0], expected[2])
    assert dt_used == pytest.approx(expected[1], rel=1e-14)  # t_final / n: a division, 1 ulp


def test_simulator_uses_step_plan(sim):
    assert (sim.n_steps, sim.save_every, sim.n_save) == (500, 1, 500)
    other = jaxmm.Simulator("nhnh", t_final=1.0, dt=0.3, save_dt=0.5)  # not run: no compile
    assert (other.n_steps, other.save_every, other.n_save) == (4, 2, 2) and other.dt == pytest.approx(0.25)


# --- float32 ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_float32_close_to_float64(sim):
    sim32 = jaxmm.Simulator("nhh", t_final=T_FINAL, dt=DT, save_dt=DT, dtype="float32")
    r32, r64 = sim32.run(), sim.run()
    assert r32.state.dtype == np.float32 and r32.tau.dtype == np.float32
    assert int(r32.diagnostics.flags) == 0
    diff = np.max(np.abs(r32.state[-1].astype(np.float64) - r64.state[-1]))
    # Measured on CPU (2-core Xeon): 1.9e-6 max abs over the end state (in th3dot; entries O(1),
    # float32 eps 1.2e-7, 500 steps). The bound 2e-5 is 10x that; other backends are unmeasured.
    assert diff < 2e-5, diff
    assert diff > 0  # it really ran in float32


def test_partially_batched_gains_run_or_raise_input_error(sim):
    """A gains pytree with only some leaves batched passes the shape check (simulate.py: "a leaf
    with one more leading axis ... is batched along it"); it must then either run, equal to the
    loop, or be refused with an InputError. Fails at present: vmap's own ValueError escapes.
    """
    gl = [dataclasses.replace(jaxmm.NHH.paper_gains(), K1=k) for k in (1.0, 2.0, 3.0)]
    partial = dataclasses.replace(jaxmm.NHH.paper_gains(), K1=jnp.array([g.K1 for g in gl]))
    try:
        res = sim.run(gains=partial)
    except jaxmm.InputError as exc:
        assert "K1" in str(exc) or "gains" in str(exc)
    else:
        assert_batch_equals_loop(res, looped(sim, gains=gl))
