"""The multi-step C kernel (many RK4 steps per call, the summaries folded in, generated from jaxmm.summaries.update)
against the per-step path it replaces (one fused RK4 step per call, the summaries in XLA).

Both run the same generated right-hand side, so they must agree to rounding: states, torques and every metric to
1e-12 (observed: bit for bit except the tail-rate fit's log sums), flags and outcome codes exactly.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import per_step as _per_step
from helpers import rel as _rel

import jaxmm
from jaxmm.fastpath import c as C
from jaxmm.integrate import VectorField
from jaxmm.runtime import Settings
from jaxmm.summaries import SummaryConfig

SETTINGS = Settings()  # the suite's one closed-form cache (see tests/test_fast.py)
pytestmark = pytest.mark.skipif(C.probe(SETTINGS.closed_form_dir) is not None, reason="no working C compiler")


def _assert_close(a, b):
    """Two results of the same rollouts: states, torques and float metrics to 1e-12, integer codes exactly."""
    assert _rel(a.state, b.state) < 1e-12 and _rel(a.tau, b.tau) < 1e-12
    for key, v in a.summary.items():
        if np.issubdtype(np.asarray(v).dtype, np.integer):
            np.testing.assert_array_equal(v, b.summary[key], err_msg=key)
        else:
            assert _rel(v, b.summary[key]) < 1e-12, key


def _assert_row_equal(one, batch, i):
    """A batch-1 result equals row ``i`` of a batched one bit for bit: states, torques, every metric."""
    np.testing.assert_array_equal(one.state, batch.state[i])
    np.testing.assert_array_equal(one.tau, batch.tau[i])
    for key, v in one.summary.items():
        np.testing.assert_array_equal(v, np.asarray(batch.summary[key])[i], err_msg=key)


def _lane_kernels(sim, x0):
    """``sim``'s multi-step kernels for runs like ``x0``, each told to try the lanes again, without an injected
    mismatch (the kernel library is shared by the process, and an earlier test may have met or injected one)."""
    kernels = list(sim.field(*sim.prepare(x0=x0)[:2]).steps.kernels.values())
    for k in kernels:
        k.inject_lane_fault(None)
        k.retry_lanes()
    return kernels


def _compare(sim_kw, run_kw, name):
    fused = jaxmm.Simulator(name, settings=SETTINGS, **sim_kw)
    plain = jaxmm.Simulator(name, settings=SETTINGS, **sim_kw)
    plain.field(*plain.prepare(**run_kw)[:2])
    a = fused.run(**run_kw)
    assert fused.field(*fused.prepare(**run_kw)[:2]).steps is not None  # the kernel ran
    b = _per_step(plain).run(**run_kw)
    assert plain.field(*plain.prepare(**run_kw)[:2]).steps is None
    _assert_close(a, b)
    for f in dataclasses.fields(a.diagnostics):
        np.testing.assert_array_equal(getattr(a.diagnostics, f.name), getattr(b.diagnostics, f.name), f.name)
    return a


@pytest.mark.parametrize(
    "name,mode", [("nhnh", "dynamic"), ("nhh", "dynamic"), ("nhh", "kinematic"), ("nhnh", "kinematic")]
)
def test_kernel_equals_the_per_step_path(name, mode):
    """A trajectory of 150 save points (three kernel calls of up to 64 intervals, the last one partial), a batch
    that is not a whole number of vector blocks, under model mismatch (the plant heavier than its model)."""
    S = jaxmm.get_system(name)
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(3).normal(0.0, 0.05, (5, S.n_x))
    plant = dataclasses.replace(S.Params(), m_p=12.0)
    res = _compare(dict(t_final=0.3, dt=1e-3, mode=mode, save_dt=2e-3), dict(x0=x0, plant=plant), name)
    assert res.state.shape == (5, 151, S.n_x)


def test_kernel_equals_the_per_step_path_for_summaries_only():
    """A sweep's rollouts: start and end states only, all steps in one call per rollout; a flagged rollout too
    (K2 = 1e5 at this step: numerically unresolved) so the flag and outcome codes are exercised."""
    S = jaxmm.NHNH
    gains = jaxmm.stack([S.paper_gains(), dataclasses.replace(S.paper_gains(), K2=1e5)])
    res = _compare(dict(t_final=0.5, dt=1e-3), dict(gains=gains), "nhnh")
    assert res.state.shape == (2, 2, S.n_x)
    assert list(np.asarray(res.summary["outcome"])) != [0, 0]


@pytest.mark.slow
def test_kernel_derivative_is_the_per_step_paths():
    """jax.jvp through a rollout on the kernel equals that on the per-step path (the kernel's JVP is the JAX form's
    rollout): differentiation of Simulator-style rollouts keeps working on the default path."""
    S = jaxmm.NHH
    # kinematic mode and one save interval keep the JAX form's JVP (compiled for the check) small
    sim = jaxmm.Simulator("nhh", t_final=0.02, dt=1e-3, mode="kinematic", settings=SETTINGS)
    args, axes, _ = sim.prepare()
    field = sim.field(args, axes)
    plain = VectorField(fn=field.fn, rate=field.rate, step=field.step, kind=field.kind)
    a = (args["gains"], args["plant"], args["nominal"], args["task"])
    kw = dict(dt=jnp.asarray(1e-3), n_save=1, save_every=20, summary=SummaryConfig())

    def end_error(f, k3):
        g = dataclasses.replace(a[0], k3=k3)
        xs, _, _, m = jaxmm.rollout(f, jnp.asarray(args["x0"]), (g, *a[1:]), **kw)
        return xs[-1].sum() + m["peak_error"].sum()

    v1, t1 = jax.jvp(lambda k: end_error(field, k), (1.0,), (1.0,))
    v2, t2 = jax.jvp(lambda k: end_error(plain, k), (1.0,), (1.0,))
    assert _rel(v1, v2) < 1e-12 and _rel(t1, t2) < 1e-10 and abs(float(t2)) > 1e-6
    assert S.n_x == args["x0"].shape[-1]


@pytest.mark.slow  # 15 s; the default suite's budget
def test_kernel_equals_the_per_step_path_under_a_binding_torque_limit():
    """Actuator limits that bind: the clip in the right-hand side and the saturated evaluations' count folded into
    the kernel's summaries (saturation_fraction; tail_rms_error beside it) are the per-step path's, and the limits
    did bind (the comparison could not miss them): some but not all evaluations at the limit."""
    S = jaxmm.NHNH
    plant = dataclasses.replace(S.Params(), tau_max=jnp.array([0.5, 0.5, jnp.inf, 0.05]))
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(4).normal(0.0, 0.05, (3, S.n_x))
    res = _compare(dict(t_final=0.2, dt=1e-3, save_dt=2e-3), dict(x0=x0, plant=plant), "nhnh")
    frac = np.asarray(res.summary["saturation_fraction"])
    assert frac.shape == (3, 4) and np.all(frac[:, 2] == 0)  # tau_1 unlimited: never at a limit
    assert np.all(frac[:, [0, 1, 3]] > 0) and np.any(frac < 1)
    assert np.all(np.abs(res.tau[..., [0, 1]]) <= 0.5) and np.all(np.abs(res.tau[..., 3]) <= 0.05)


def test_a_perturbed_rollout_runs_step_by_step():
    """rollout's ``perturb`` (measurement noise: a new input each RK4 step) never reaches the multi-step kernel,
    which runs many steps on one set of arguments: such a rollout takes the per-step path, bit for bit."""
    sim = jaxmm.Simulator("nhnh", t_final=0.05, dt=1e-3, mode="kinematic", settings=SETTINGS)
    args, axes, _ = sim.prepare()
    field = sim.field(args, axes)
    assert field.steps is not None

    def refuse(*a, **k):
        raise AssertionError("the multi-step kernel was called for a perturbed rollout")

    guarded = VectorField(fn=field.fn, rate=field.rate, step=field.step, kind=field.kind, steps=refuse,
                          steps_config=field.steps_config)  # fmt: skip
    plain = VectorField(fn=field.fn, rate=field.rate, step=field.step, kind=field.kind)
    cfg, singular_tol, frenet_tol = field.steps_config
    a = (args["gains"], args["plant"], args["nominal"], args["task"])
    kw = dict(dt=jnp.asarray(1e-3), n_save=5, save_every=10, summary=cfg, singular_tol=singular_tol,
              frenet_tol=frenet_tol)  # fmt: skip
    x0 = jnp.asarray(args["x0"])
    got = jax.jit(lambda x: jaxmm.rollout(guarded, x, a, perturb=lambda args, k: args, **kw))(x0)
    want = jax.jit(lambda x: jaxmm.rollout(plain, x, a, **kw))(x0)
    for u, v in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize(
    "name,mode",
    [("nhh", "kinematic"), ("nhh", "dynamic"), pytest.param("nhnh", "dynamic", marks=pytest.mark.slow),
     pytest.param("nhnh", "kinematic", marks=pytest.mark.slow)],
)  # fmt: skip
def test_one_rollout_equals_its_row_of_a_batch_bit_for_bit(name, mode):
    """A batch of 1 runs the kernel's single-rollout path (kernels/steps.c.in: the lanes carry consecutive steps,
    stage 1 from the xdot-only block, each checked against the all-outputs block, which shares its body), a batch
    of 3 the standard one: equal bits in states, torques, every summary and diagnostic. The kernel library is
    shared by the process, so a mismatch an earlier test injected is forgotten first (``retry_lanes``); the count
    of steps the lanes carried shows that the path ran for every step, the blocks agreeing throughout."""
    S = jaxmm.get_system(name)
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(5).normal(0.0, 0.05, (3, S.n_x))
    sim = jaxmm.Simulator(name, t_final=0.3, dt=1e-3, mode=mode, save_dt=3e-3, settings=SETTINGS)
    kernels = _lane_kernels(sim, x0[0])
    lanes = C.time_lanes_pay(kernels[0].rhs.c_source, kernels[0].rhs.name)
    before = sum(k.lane_steps() for k in kernels)
    singles = [sim.run(x0=x) for x in x0]
    carried = sum(k.lane_steps() for k in kernels) - before
    batch = sim.run(x0=x0)
    for i, one in enumerate(singles):
        _assert_row_equal(one, batch, i)
        for f in dataclasses.fields(one.diagnostics):
            np.testing.assert_array_equal(getattr(one.diagnostics, f.name), getattr(batch.diagnostics, f.name)[i])
    disagree = [k.lanes_disagree() for k in kernels]  # per variant (1 and 64 save intervals per call)
    if lanes:
        assert not any(disagree) and carried == 3 * sim.n_steps
    else:  # (nh,nh) kinematic: its all-outputs block costs too little over the xdot-only one for the path to pay
        assert all(disagree) and carried == 0


@pytest.mark.parametrize("after", [0, 3, 4, 6, 9])
def test_a_mismatch_in_the_lanes_is_redone_on_the_standard_path(after):
    """The single-rollout path's fallback, which agreeing blocks never take: a mismatch injected at the ``after``-th
    step the lanes carry (save intervals of 10 steps, one call for all of them, carried in groups of 4 that run on
    across interval starts: 0 and 4 start a group, 3 ends one (the step whose stage 1 the all-outputs call gives),
    6 is inside one, 9 ends an interval inside a group) makes the kernel redo that step from its start as a
    standard step, finish on the standard path and not try the lanes again in this process; the result still
    equals the batch's row bit for bit (a redo that did not restart from the step's start, or lost or repeated a
    step's summary update, would not)."""
    S = jaxmm.get_system("nhh")
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(7).normal(0.0, 0.05, (2, S.n_x))
    sim = jaxmm.Simulator("nhh", t_final=0.05, dt=1e-3, mode="dynamic", save_dt=1e-2, settings=SETTINGS)
    kernels = _lane_kernels(sim, x0[0])
    try:
        for k in kernels:
            k.inject_lane_fault(after)
        before = sum(k.lane_steps() for k in kernels)
        one = sim.run(x0=x0[1])
        carried = sum(k.lane_steps() for k in kernels) - before
        assert any(k.lanes_disagree() for k in kernels)
    finally:
        _lane_kernels(sim, x0[0])  # no fault left behind for later tests
    assert carried == after  # the steps before the injected mismatch went through the lanes, none after
    _assert_row_equal(one, sim.run(x0=x0), 1)


@pytest.mark.slow  # two C builds at 8 lanes
@pytest.mark.parametrize("name,mode", [("nhh", "kinematic"), ("nhh", "dynamic")])
def test_eight_lane_kernels_agree_with_four_lane_ones(name, mode, monkeypatch):
    """What an AVX-512 CPU may choose (c.lane_widths offers 4 and 8 there), built here: GCC lowers 8-double vectors
    to pairs of AVX2 registers, so the code path is the same C. Batch 1 (the single-rollout path with 8 steps per
    all-outputs call, or its fallback) equals its row of a batch of 9 (a full block and a padded one) bit for bit,
    and both equal the 4-lane kernels' results to rounding."""
    S = jaxmm.get_system(name)
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(6).normal(0.0, 0.05, (9, S.n_x))
    kw = dict(t_final=0.2, dt=1e-3, mode=mode, save_dt=2e-3, settings=SETTINGS)
    four = jaxmm.Simulator(name, **kw).run(x0=x0)
    monkeypatch.setattr(C, "lane_widths", lambda flags=None: (8,))
    sim = jaxmm.Simulator(name, **kw)
    kernels = _lane_kernels(sim, x0[0])
    before = sum(k.lane_steps() for k in kernels)
    one = sim.run(x0=x0[4])
    carried = sum(k.lane_steps() for k in kernels) - before
    eight = sim.run(x0=x0)
    _assert_row_equal(one, eight, 4)
    _assert_close(eight, four)
    # The blocks share one body at 8 lanes too: every step went through the lanes
    assert carried == sim.n_steps and not any(k.lanes_disagree() for k in kernels)
