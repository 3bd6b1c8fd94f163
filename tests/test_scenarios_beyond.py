"""Scenarios beyond the paper's straight lines (issue 14): curved paths, actuator limits, measurement noise.

Checked against closed forms and independent references, on the default (generated) right-hand side:

- every path kind, the torque limit and the noise input run on the generated closed form (no fallback) and agree
  with the autodiff reference at random states to 1e-12;
- Samson's loop on a circle converges at the rate its linearisation predicts (the curvature term cancels the
  circle's own turning exactly, so the error dynamics are those of a line), and a start requested at l beyond
  the radius on the inner side is outside the Frenet chart: classed "left Frenet validity" from step 0;
- limits above the unlimited run's peak torque change nothing, bit for bit; a binding limit on the (nh,h)
  platform's forward motion gives the saturated closed form (a ramp, then the exponential);
- zero noise is the noise-free run bit for bit, a rollout's noise depends on its seed alone, and the steady-state
  RMS of the kinematic (nh,nh) arm loop under noise held over each RK4 step is the closed-form stationary one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmm
from jaxmm import fields
from jaxmm.controllers import arm_frenet
from jaxmm.errors import InputError
from jaxmm.keys import parse_key
from jaxmm.outcomes import CONVERGED, FLAG_FRENET_PLATFORM, LEFT_FRENET, NOT_CONVERGED
from jaxmm.paths import Circle, Ellipse, Line, Sinusoid, SpatialCircle, SpatialLine, frenet
from jaxmm.runtime import Settings
from jaxmm.scenarios import apply_overrides, get_value, path_summary, scenario, set_path
from jaxmm.studies.sweep.spec import parse_spec
from jaxmm.systems.base import Sensor, measurement_error

# Derived from scratch unless JAXMM_TEST_CACHE names a cache to reuse (the closed forms of new structures take
# 10-40 s each to derive).
SETTINGS = Settings(cache_dir=Path(os.environ.get("JAXMM_TEST_CACHE") or tempfile.mkdtemp(prefix="jaxmm_test_i14_")))
TOL = 1e-12  # generated against reference, relative with an absolute floor of 1 (as tests/test_fast.py)


def _sim(system, **kw):
    kw.setdefault("log", None)
    return jaxmm.Simulator(system, settings=SETTINGS, **kw)


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):
        err = np.where(both_inf, 0.0, np.abs(a - b) / (1.0 + np.abs(np.where(both_inf, 0.0, a))))
    return float(np.max(err)) if err.size else 0.0


# ==================================================================================================
# Keys
# ==================================================================================================
def test_key_syntax():
    k = parse_key("path.platform.radius")
    assert (k.group, k.part, k.name, k.entry) == ("path", "platform", "radius", None)
    k = parse_key("path.arm.center_2")
    assert (k.part, k.name, k.entry) == ("arm", "center", 1)
    k = parse_key("plant.tau_max.tau_R")
    assert (k.group, k.name, k.item) == ("plant", "tau_max", "tau_R")
    k = parse_key("noise.sigma.th3")
    assert (k.group, k.name, k.item) == ("noise", "sigma", "th3")
    assert parse_key("noise.seed").name == "seed" and parse_key("noise.sigma_q").item is None
    for bad in ("path.radius", "path.hand.radius", "path.platform.a.b", "noise.sigma", "noise.colour",
                "gains.K2.x", "plant.m_p.x"):  # fmt: skip
        with pytest.raises(InputError, match="unknown key"):
            parse_key(bad)


def test_overrides_place_paths_limits_and_noise():
    sc = set_path(scenario("nhnh"), "nhnh", "platform", {"kind": "circle", "radius": 5.0, "direction": "cw"})
    sc = apply_overrides(sc, "nhnh", ["path.platform.radius=3", "path.platform.center=1,2", "init.l=0.5",
                                      "init.theta_err=0.2", "init.s=1.0", "plant.tau_max=10",
                                      "plant.tau_max.tau_w=2", "noise.sigma.th3=1e-3", "noise.bias_zeta=0.1",
                                      "noise.seed=7"])  # fmt: skip
    assert path_summary("nhnh", sc.task)["platform"] == dict(kind="circle", direction="cw", center=[1.0, 2.0],
                                                             radius=3.0, phase=0.0)  # fmt: skip
    # the start sits at the requested Frenet coordinates of the new circle (clockwise: c = -1/3)
    fr = frenet(sc.task.platform_path, sc.x0[:2], sc.x0[2])
    np.testing.assert_allclose([fr.l, fr.theta, fr.s], [0.5, 0.2, 1.0], atol=1e-12)
    np.testing.assert_allclose(sc.task.start_margin, 1 + 0.5 / 3, atol=1e-15)
    # limits: the plant's; the nominal copy mirrors them (the controller never reads it)
    np.testing.assert_array_equal(sc.plant.tau_max, [10, 10, 10, 2])
    np.testing.assert_array_equal(sc.nominal.tau_max, sc.plant.tau_max)
    s = sc.task.sensor
    assert float(s.seed) == 7 and float(s.sigma[5]) == 1e-3 and np.count_nonzero(s.sigma) == 1
    np.testing.assert_array_equal(s.bias, [0.0] * 7 + [0.1] * 4)
    assert get_value(sc, "nhnh", "path.platform.center_2") == 2.0 and get_value(sc, "nhnh", "plant.tau_max.tau_w") == 2
    assert get_value(sc, "nhnh", "noise.sigma.th3") == 1e-3
    # a pose set afterwards is a pose again: no Frenet request
    assert float(apply_overrides(sc, "nhnh", ["x0.x=3"]).task.start_margin) == math.inf


@pytest.mark.parametrize(
    "key,words",
    [("path.platform.radiu=3", "has parameters"), ("path.platform.radius=-1", "must be positive"),
     ("nominal.tau_max=3", "the controller does not know"), ("plant.tau_max.foo=1", "has inputs"),
     ("plant.tau_max=0", "must be positive"), ("plant.tau_max=1,2", "one number"),
     ("noise.sigma.s=1", "not a coordinate"), ("noise.seed=1.5", "whole number"), ("noise.sigma.th3=-1", ">= 0"),
     ("path.platform.direction=up", "direction must be one of"), ("path.platform.center_3=1", "2 components"),
     ("path.arm.s_max=1", r"only the \(nh,h\) arm")],
)  # fmt: skip
def test_bad_overrides_are_refused(key, words):
    sc = set_path(scenario("nhnh"), "nhnh", "platform", {"kind": "circle"})
    with pytest.raises(InputError, match=words):
        apply_overrides(sc, "nhnh", [key])


def test_path_kinds_per_system():
    with pytest.raises(InputError, match=r"one of \['line', 'circle'\]"):  # (nh,h): Pi(s) is a curve in space
        set_path(scenario("nhh"), "nhh", "arm", {"kind": "ellipse"})
    sc = set_path(scenario("nhh"), "nhh", "arm", {"kind": "circle"})
    assert isinstance(sc.task.arm_path, SpatialCircle)
    sc = apply_overrides(sc, "nhh", ["path.arm.radius=0.05", "path.arm.s_max=0.3"])
    assert float(sc.task.arm_path.radius) == 0.05 and float(sc.task.s_max) == 0.3
    assert isinstance(set_path(scenario("nhnh"), "nhnh", "arm", {"kind": "ellipse"}).task.arm_path, Ellipse)


# ==================================================================================================
# The generated right-hand side expresses every kind, the limits and the noise input
# ==================================================================================================
def _agreement(system, mode, task, plant, n=24, sensor_samples=False):
    S = jaxmm.get_system(system)
    g = dataclasses.replace(S.paper_gains(), k2=0.7, K1=13.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a fallback to the reference warns: an error here
        example = (S.paper_state(), (g, plant, plant, task))
        fast = fields.generated_field(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                                      example=example, settings=SETTINGS)  # fmt: skip
    assert fast.kind.startswith("generated"), fast.kind
    rng = np.random.default_rng(5)
    xs = np.asarray(S.paper_state()) + rng.normal(0.0, 0.3, (n, S.n_x))
    xs[:, len(S.q_names) :] = rng.normal(0.0, 0.5, (n, S.n_x - len(S.q_names)))
    xs = jnp.asarray(xs)
    tasks = task
    if sensor_samples:  # a different measurement error per state
        samples = jnp.asarray(rng.normal(0.0, 0.05, (n, task.sensor.sigma.shape[0])))
        tasks = jax.vmap(lambda w: dataclasses.replace(task, sensor=dataclasses.replace(task.sensor, sample=w)))(
            samples
        )
    axes = 0 if sensor_samples else None
    ref = jax.jit(jax.vmap(lambda x, t: S.rhs(x, g, plant, plant, t, mode=mode), in_axes=(0, axes)))(xs, tasks)
    got = jax.jit(jax.vmap(lambda x, t: fast(x, (g, plant, plant, t)), in_axes=(0, axes)))(xs, tasks)
    errs = jax.tree_util.tree_map(_rel, ref, got)
    assert max(jax.tree_util.tree_leaves(errs)) < TOL, errs
    return got


def _sensor(system, sigma=0.0):
    S = jaxmm.get_system(system)
    n = len(S.q_names) + len(S.zeta_names)
    return Sensor(seed=jnp.asarray(3.0), sigma=jnp.full(n, sigma), bias=jnp.zeros(n), sample=jnp.zeros(n))


@pytest.mark.slow  # derives a configuration of its own and compiles its reference: ~45 s
def test_generated_form_of_a_curved_limited_noisy_loop():
    """(nh,nh) dynamic on a circle, with binding torque limits and a measurement-noise input: one closed form,
    no fallback, equal to the reference to 1e-12 (saturated and unsaturated states alike)."""
    S = jaxmm.NHNH
    task = dataclasses.replace(S.paper_task(), platform_path=Circle(center=jnp.array([0.0, -3.0]),
                                                                    radius=jnp.array(4.0), phase=jnp.array(0.3)),
                               sensor=_sensor("nhnh", 0.01))  # fmt: skip
    plant = dataclasses.replace(S.Params(), tau_max=jnp.array([5.0, 3.0, jnp.inf, 0.5]))
    got = _agreement("nhnh", "dynamic", task, plant, sensor_samples=True)
    sat = np.asarray(got[1].saturated)
    assert sat[:, 3].all() and not sat[:, 2].any() and 0 < sat[:, 0].mean() < 1  # both branches met


PLATFORM_PATHS = {
    "circle cw": Circle(center=jnp.array([0.0, -3.0]), radius=jnp.array(4.0), phase=jnp.array(0.3), clockwise=True),
    "ellipse": Ellipse(center=jnp.array([0.5, 0.0]), a=jnp.array(5.0), b=jnp.array(3.0), angle=jnp.array(0.2)),
    "sinusoid": Sinusoid(
        point=jnp.zeros(2), angle=jnp.array(0.1), amplitude=jnp.array(1.0), wavelength=jnp.array(15.0)
    ),  # fmt: skip
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PLATFORM_PATHS))
def test_generated_form_of_every_platform_path(name):
    S = jaxmm.NHNH
    plant = dataclasses.replace(S.Params(), tau_max=jnp.array([5.0, 3.0, jnp.inf, 0.5]))
    _agreement("nhnh", "dynamic", dataclasses.replace(S.paper_task(), platform_path=PLATFORM_PATHS[name]), plant)


@pytest.mark.slow
@pytest.mark.parametrize(
    "system,arm",
    [("nhnh", Ellipse(center=jnp.array([1.0, 0.6]), a=jnp.array(0.3), b=jnp.array(0.2), angle=jnp.array(0.1))),
     ("nhnh", Sinusoid(point=jnp.array([0.8, 0.6]), angle=jnp.array(0.0), amplitude=jnp.array(0.05),
                       wavelength=jnp.array(0.5))),
     ("nhh", SpatialCircle(center=jnp.array([0.4, 0.0, 0.5]), radius=jnp.array(0.1), u=jnp.array([0.0, 1.0, 0.0]),
                           w=jnp.array([0.0, 0.0, 1.0])))],
)  # fmt: skip
def test_generated_form_of_arm_paths(system, arm):
    S = jaxmm.get_system(system)
    task = dataclasses.replace(S.paper_task(), arm_path=arm, platform_path=PLATFORM_PATHS["ellipse"])
    _agreement(system, "dynamic", task, S.Params())


# ==================================================================================================
# Samson on a circle: the linearisation, and the Frenet chart
# ==================================================================================================
def _circle_sc(R, direction, overrides=(), system="nhnh"):
    sc = set_path(scenario(system), system, "platform", {"kind": "circle", "center": (0.0, 0.0), "radius": R,
                                                          "phase": 0.0, "direction": direction})  # fmt: skip
    return apply_overrides(sc, system, list(overrides))


@pytest.mark.slow  # 10 s; the same linearisation is checked end to end by the rate test below
def test_linearised_error_dynamics_on_a_circle_are_those_of_a_line():
    """In the Frenet chart of a circle (curvature c), l' = v sin th~ and th~' = omega - c v cos th~ / (1 - c l);
    with Samson's omega_r the curvature terms cancel exactly: th~' = -k2 v l sinc th~ - k3 th~, whose linearisation
    at (0, 0) is [[0, v], [-k2 v, -k3]] whatever c: l'' + k3 l' + k2 v^2 l = 0. Checked on the closed loop itself:
    the Jacobian of (l, th~)' (through the projection and the kinematic right-hand side) at the path."""
    S = jaxmm.NHNH
    for R, direction in ((2.0, "ccw"), (5.0, "cw")):
        sc = _circle_sc(R, direction, ["init.l=0", "init.theta_err=0", "init.s=0.7"])
        g, task = sc.gains, sc.task

        def err_rate(e, x0=sc.x0):
            x = jnp.asarray(x0)
            pose = set_path_pose(task.platform_path, x, e)
            x = x.at[:3].set(pose)
            xdot, _ = S.rhs(S.initial_state(x, g, sc.nominal, task, "kinematic"), g, sc.plant, sc.nominal, task,
                            mode="kinematic")  # fmt: skip

            def fr(q):
                f = frenet(task.platform_path, q[:2], q[2])
                return jnp.stack([f.l, f.theta])

            return jax.jvp(fr, (x[:3],), (xdot[:3],))[1]

        J = np.asarray(jax.jit(jax.jacfwd(err_rate))(jnp.zeros(2)))  # compiled: op by op takes 30 s
        v, k2, k3 = float(g.v), float(g.k2), float(g.k3)
        np.testing.assert_allclose(J, [[0.0, v], [-k2 * v, -k3]], atol=1e-12)


def set_path_pose(path, x, e):
    """(x, y, theta) at Frenet coordinates (s of x's projection, l = e[0], th~ = e[1]) of ``path`` (traceable)."""
    s = frenet(path, x[:2], x[2]).s
    th_r = path.tangent_angle(s)
    p = path.position(s) + e[0] * jnp.stack([-jnp.sin(th_r), jnp.cos(th_r)])
    return jnp.concatenate([p, (th_r + e[1])[None]])


@pytest.mark.parametrize("direction", ["ccw", pytest.param("cw", marks=pytest.mark.slow)])
def test_samson_on_a_circle_converges_at_the_linearised_rate(direction):
    """From a small offset, the fitted tail rate of ||(l, th~)|| is the slow root of r^2 + k3 r + k2 v^2 on
    circles of every radius (both gain sets have real roots; the fast mode has decayed by e^-20 in the tail). The
    horizon keeps the errors above 1e-8: RK4's truncation error on the circular motion, ~(dt / R)^5 R per step,
    holds the numerical error near 1e-11 (a floor that would bend the fit)."""
    radii = np.array([2.0, 5.0, 20.0])
    for k2, k3, t_final in ((0.1, 1.0, 60.0), (1.0, 3.0, 36.0)):
        scs = [_circle_sc(R, direction, ["init.l=0.05", "init.theta_err=0.0", f"gains.k2={k2}", f"gains.k3={k3}"])
               for R in radii]  # fmt: skip
        sim = _sim("nhnh", t_final=t_final, dt=1e-2, mode="kinematic")
        res = sim.run(x0=jnp.stack([s.x0 for s in scs]), gains=jaxmm.stack([s.gains for s in scs]),
                      task=jaxmm.stack([s.task for s in scs]))  # fmt: skip
        assert res.field_kind == "generated (c)" or res.field_kind == "generated (xla)"
        slow = 0.5 * (k3 - math.sqrt(k3**2 - 4 * k2))
        np.testing.assert_allclose(res.summary["rate"][:, 0], slow, rtol=2e-4)
        assert np.all(res.summary["outcome"] == CONVERGED)


@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_start_beyond_the_radius_on_the_inner_side_is_outside_the_frenet_chart(direction):
    """On a circle of radius R (ccw: the left normal points inwards, c = 1/R; cw: outwards, c = -1/R), a start
    requested at l beyond R on the inner side has 1 - c l < 0: it is outside the Frenet chart (its pose lies past
    the centre, where the projection turns to the opposite point), and is classed "left Frenet validity" from
    step 0, never converged or diverged; the same |l| on the outer side is an ordinary start."""
    R, sgn = 2.0, (1.0 if direction == "ccw" else -1.0)
    starts = [2.5, 1.5, -2.5]  # inner beyond R, inner within R, outer (times sgn)
    scs = [_circle_sc(R, direction, [f"init.l={sgn * l}", "init.theta_err=0.0"]) for l in starts]
    margins = [float(s.task.start_margin) for s in scs]
    np.testing.assert_allclose(margins, [1 - 2.5 / R, 1 - 1.5 / R, 1 + 2.5 / R], atol=1e-14)
    sim = _sim("nhnh", t_final=20.0, dt=1e-2, mode="kinematic")
    res = sim.run(x0=jnp.stack([s.x0 for s in scs]), task=jaxmm.stack([s.task for s in scs]))
    out = res.summary["outcome"]
    assert out[0] == LEFT_FRENET and res.diagnostics.first_step[0, 1] == 0
    assert res.summary["flags"][0] & FLAG_FRENET_PLATFORM and res.summary["min_margin_platform"][0] == margins[0]
    assert out[1] in (CONVERGED, NOT_CONVERGED) and out[2] in (CONVERGED, NOT_CONVERGED)
    assert not res.summary["flags"][1] & FLAG_FRENET_PLATFORM and not res.summary["flags"][2] & FLAG_FRENET_PLATFORM
    # the pose of the invalid request has Frenet coordinates of its own, well inside the chart (2R - l from the
    # opposite point): only the request marks the run
    fr = frenet(scs[0].task.platform_path, scs[0].x0[:2], scs[0].x0[2])
    np.testing.assert_allclose(fr.l, sgn * (2 * R - 2.5), atol=1e-12)


# ==================================================================================================
# Torque limits
# ==================================================================================================
def test_limits_above_the_peak_torque_change_nothing_bit_for_bit():
    """Limits that never bind: the run is that of tau_max = inf (the same compiled loop, with its clip) bit for bit,
    and that of the loop without limits (tau_max None, no clip compiled: the default) to rounding."""
    sim = _sim("nhnh", t_final=1.0, dt=1e-3, save_dt=0.1)
    free = sim.run()
    peak = free.summary["peak_tau"]
    assert np.all(free.summary["saturation_fraction"] == 0)
    P = jaxmm.NHNH.Params()
    unlimited = sim.run(plant=dataclasses.replace(P, tau_max=jnp.full(4, jnp.inf)))
    # The peak is read at each step's start; RK4's inner stages meet somewhat larger torques where tau changes
    # fast (the first steps): 20 % above it is above all of them.
    held = sim.run(plant=dataclasses.replace(P, tau_max=jnp.asarray(peak * 1.2)))
    np.testing.assert_array_equal(held.state, unlimited.state)
    for k, v in unlimited.summary.items():
        np.testing.assert_array_equal(held.summary[k], v, err_msg=k)
    assert _rel(unlimited.state, free.state) < 1e-12
    # ... and a limit below the peak does bind (the comparison above could not miss a clip)
    low = sim.run(plant=dataclasses.replace(P, tau_max=jnp.asarray(peak * 0.5)))
    assert np.all(low.summary["saturation_fraction"] > 0) and np.all(low.summary["peak_tau"] <= peak * 0.5)
    assert np.abs(low.state - free.state).max() > 1e-3


def test_binding_limit_gives_the_saturated_closed_form():
    """(nh,h) platform on the line y = 0 from rest, heading along it, arm on its path at a pose where forward motion
    does not couple into the arm (th1 = th3 = 0: Q*[v, arm] = 0) and s_max = s = 0: the arm stays at rest, omega
    stays 0, and the v row is M vdot = (tau_R + tau_L) / r with the controller's tau_R = tau_L = r K1 (1 - v) / 2.
    With |tau_R|, |tau_L| <= T: vdot = min(K1 (1 - v), 2 T / r) / M, a ramp at 2 T / (r M) up to v1 = 1 - 2 T /
    (r K1) at t1 = v1 r M / (2 T), then v = 1 - (1 - v1) exp(-K1 (t - t1) / M)."""
    S = jaxmm.NHH
    P = S.Params()
    x0 = np.zeros(S.n_x)
    x0[4] = 0.5  # th2: the prismatic height
    q_r = jnp.asarray(x0[3:6])
    task = dataclasses.replace(S.paper_task(), platform_path=Line(point=jnp.zeros(2), angle=jnp.array(0.0)),
                               arm_path=SpatialLine(point=S.mechanism.end_effector(q_r, P),
                                                    direction=jnp.array([0.0, 0.866, 0.5])),
                               s_max=jnp.array(0.0))  # fmt: skip
    red = S.reduced(jnp.asarray(x0[:6]), jnp.zeros(5), P)
    M = float(red.Qs[0, 0])
    np.testing.assert_allclose(np.asarray(red.Qs)[0, 1:], 0.0, atol=1e-15)  # the premise: no coupling of v
    K1, T, r = 10.0, 0.2, float(P.r)
    gains = dataclasses.replace(S.paper_gains(), K1=K1)
    plant = dataclasses.replace(P, tau_max=jnp.array([T, T, jnp.inf, jnp.inf, jnp.inf]))
    sim = _sim("nhh", t_final=8.0, dt=1e-3, save_dt=0.05)
    res = sim.run(x0=x0, gains=gains, plant=plant, task=task)
    t, v = res.t, res.column("v")
    v1, a = 1 - 2 * T / (r * K1), 2 * T / (r * M)
    t1 = v1 / a
    want = np.where(t <= t1, a * t, 1 - (1 - v1) * np.exp(-K1 * (t - t1) / M))
    np.testing.assert_allclose(v, want, rtol=0, atol=1e-9)
    for name in ("omega", "th1dot", "th2dot", "th3dot", "s"):
        np.testing.assert_allclose(res.column(name), 0.0, atol=1e-12, err_msg=name)
    frac = res.summary["saturation_fraction"]
    np.testing.assert_allclose(frac[:2], t1 / 8.0, atol=2e-3 / 8.0)  # the saturated steps' share, to a step
    assert np.all(frac[2:] == 0) and np.all(np.abs(res.tau[:, :2]) <= T)
    # unlimited, the same start is the exponential from t = 0 (the comparison above sees the limit)
    free = sim.run(x0=x0, gains=gains, task=task)
    np.testing.assert_allclose(free.column("v"), 1 - np.exp(-K1 * t / M), atol=1e-9)


# ==================================================================================================
# Measurement noise
# ==================================================================================================
def test_zero_noise_is_the_noise_free_run_bit_for_bit():
    sim = _sim("nhnh", t_final=1.0, dt=1e-2, mode="kinematic", save_dt=0.1)
    free = sim.run()
    for sc in (apply_overrides(scenario("nhnh"), "nhnh", ["noise.sigma.th3=0", "noise.seed=4"]),):
        assert sc.task.sensor is not None
        zero = sim.run(x0=sc.x0, task=sc.task)
        np.testing.assert_array_equal(zero.state, free.state)
        for k, v in free.summary.items():
            np.testing.assert_array_equal(zero.summary[k], v, err_msg=k)
    # a sensor that does add something changes the run (the noise reaches the controller)
    noisy = apply_overrides(scenario("nhnh"), "nhnh", ["noise.sigma.th3=1e-3"])
    assert np.abs(sim.run(x0=noisy.x0, task=noisy.task).state - free.state).max() > 1e-6


def test_measurement_error_is_counter_based():
    s = _sensor("nhnh", 1.0)
    a = measurement_error(s, jnp.int32(5))
    np.testing.assert_array_equal(a, measurement_error(s, jnp.int32(5)))
    assert not np.array_equal(a, measurement_error(s, jnp.int32(6)))
    assert not np.array_equal(a, measurement_error(dataclasses.replace(s, seed=jnp.asarray(4.0)), jnp.int32(5)))
    # ... and the same under vmap, at any position of any batch
    seeds = jnp.asarray([9.0, 3.0, 1.0])
    batch = jax.vmap(lambda k: measurement_error(dataclasses.replace(s, seed=k), jnp.int32(5)))(seeds)
    np.testing.assert_array_equal(batch[1], a)


def test_a_rollout_noise_depends_on_its_seed_alone():
    sim = _sim("nhnh", t_final=0.5, dt=1e-2, mode="kinematic", save_dt=0.1, shard=False)
    base = apply_overrides(scenario("nhnh"), "nhnh", ["noise.sigma_q=1e-3", "noise.sigma_zeta=1e-2"])
    tasks = [apply_overrides(base, "nhnh", [f"noise.seed={k}"]).task for k in (11, 3, 5, 7)]
    alone = sim.run(task=tasks[1])
    x0s = jnp.stack([base.x0] * 4)
    batch = sim.run(x0=x0s, task=jaxmm.stack(tasks))
    swapped = sim.run(x0=x0s[:2], task=jaxmm.stack([tasks[1], tasks[0]]))
    for other in (batch.state[1], swapped.state[0]):
        np.testing.assert_array_equal(other, alone.state)
    assert not np.array_equal(batch.state[0], batch.state[1])


def _rk4_amplification(h):
    """RK4's factor on y' = -lambda y for h = lambda dt: the Taylor polynomial of exp(-h) to degree 4."""
    return 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24


@pytest.mark.slow  # 15-20 s; the default suite's budget
def test_steady_state_rms_of_the_arm_loop_under_noise_matches_the_stationary_variance():
    """Kinematic (nh,nh) arm, Lambda = lam I, noise of standard deviation sigma on the measured th3, drawn per RK4
    step and held over it. Linearised at xi_m = 0 the loop is xi' = -lam (xi + D n_k), D = d xi_m / d th3, and RK4
    (exact for the fixed point of a constant forcing) steps it as xi_{k+1} = a xi_k - (1 - a) D n_k with a =
    R(-lam dt), RK4's amplification factor. Its stationary covariance is P = (1 - a)^2 sigma^2 D D^T / (1 - a^2),
    so E||xi||^2 = sigma^2 |D|^2 (1 - a) / (1 + a): the mean tail RMS^2 over many seeds must match it within
    sampling error (4 standard errors of the mean over the rollouts)."""
    lam, sigma, dt, n = 2.0, 1e-3, 1e-2, 96
    base = apply_overrides(scenario("nhnh"), "nhnh", [f"gains.Lambda={lam}", f"noise.sigma.th3={sigma}"])
    tasks = [apply_overrides(base, "nhnh", [f"noise.seed={k}"]).task for k in range(n)]
    sim = _sim("nhnh", t_final=24.0, dt=dt, mode="kinematic")  # tail: the last 12 s, 1200 steps; e^-2lam t ~ 1e-21
    res = sim.run(x0=jnp.stack([base.x0] * n), gains=base.gains, task=jaxmm.stack(tasks))
    ms = res.summary["tail_rms_error"][:, 1] ** 2
    P = jaxmm.NHNH.Params()
    path = base.task.arm_path

    def xi(th3, q_r):
        fr = arm_frenet(q_r.at[2].set(th3), P, path)
        return jnp.stack([fr.l, fr.theta])

    qf = jnp.asarray(res.state[:, -1, 3:7])
    D = np.asarray(jax.vmap(lambda q: jax.jacfwd(xi)(q[2], q))(qf))  # (n, 2): d xi_m / d th3 at each end pose
    a = _rk4_amplification(lam * dt)
    want = sigma**2 * np.sum(D**2, axis=1) * (1 - a) / (1 + a)
    se = np.std(ms / want, ddof=1) / np.sqrt(n)
    assert abs(np.mean(ms / want) - 1.0) < 4 * se, (np.mean(ms / want), se)
    assert se < 0.05  # the test can tell a factor of dt or of 2 (noise drawn per stage, or continuous white noise)


# ==================================================================================================
# Sweep files
# ==================================================================================================
SPEC = """
description = "circle ROA"
[sweep]
system = "nhnh"
mode = "kinematic"
t_final = 2.0
dt = 1e-2
chunk_size = 8
[path.platform]
kind = "circle"
radius = 2.0
direction = "cw"
[set]
"plant.tau_max" = 50.0
"noise.sigma.th3" = 1e-4
[[axis]]
key = "path.platform.radius"
values = [1.0, 4.0]
[[axis]]
key = "init.l"
lin = [-3.0, 0.0, 3]
[[axis]]
key = "plant.tau_max.tau_R"
values = [inf, 5.0]
"""


def test_sweep_file_with_paths_limits_and_noise():
    spec = parse_spec(SPEC, "s.toml")
    assert spec.paths == {"platform": dict(kind="circle", radius=2.0, direction="cw")} and spec.task_varies
    assert np.isinf(spec.axes[2].values[0])
    base = spec.baseline()
    assert isinstance(base.task.platform_path, Circle) and base.task.platform_path.clockwise
    b = spec.batch(np.arange(spec.n_runs))
    np.testing.assert_array_equal(b["task"].platform_path.radius, np.repeat([1.0, 4.0], 6))
    # cw: inner side is l < 0, so init.l = -3 is beyond both radii... and -1.5 only beyond R = 1
    np.testing.assert_allclose(
        b["task"].start_margin, np.repeat(1 + np.array([-3, -1.5, 0, -3, -1.5, 0]) / np.repeat([1.0, 4.0], 3), 2)
    )
    np.testing.assert_array_equal(b["plant"].tau_max[:, 0], np.tile([np.inf, 5.0], 6))
    assert float(b["task"].sensor.sigma[0, 5]) == 1e-4


@pytest.mark.parametrize(
    "edit,words",
    [(("kind = \"circle\"", "kind = \"spiral\""), "one of"), (("radius = 2.0", "radius = -2.0"), "positive"),
     (("direction = \"cw\"", "direction = \"left\""), "direction must be one of"),
     (("[path.platform]", "[path.hand]"), "unknown path part"), (("radius = 2.0", "radiu = 2.0"), "radiu"),
     (("values = [inf, 5.0]", "values = [inf, -5.0]"), "positive"),
     (("values = [1.0, 4.0]", "values = [inf, 4.0]"), "finite number")],
)  # fmt: skip
def test_bad_sweep_files_are_refused(edit, words):
    with pytest.raises(InputError, match=words) as exc:
        parse_spec(SPEC.replace(*edit), "s.toml")
    assert "s.toml" in str(exc.value)


def test_sweep_runs_and_stores_the_start_margin(tmp_path):
    from jaxmm.studies.sweep.run import run_sweep
    from jaxmm.studies.sweep.store import open_results

    spec = parse_spec(SPEC, str(tmp_path / "s.toml"))
    run_sweep(spec, tmp_path / "out", progress=False, settings=SETTINGS)
    ds = open_results(tmp_path / "out")
    assert json.loads(ds.attrs["paths"])["platform"]["kind"] == "circle" and ds.attrs["limits"] == 1
    assert ds.attrs["noise"] == 1 and ds.attrs["rhs"].startswith("generated")
    m = ds["start_margin"].isel(plant_tau_max_tau_R=0).values  # dimensions are named for keyword selection
    out = ds["outcome"].isel(plant_tau_max_tau_R=0).values
    assert ds["plant_tau_max_tau_R"].attrs["key"] == "plant.tau_max.tau_R"
    np.testing.assert_array_equal(out[m <= 0], LEFT_FRENET)
    assert not np.any(out[m > 0] == LEFT_FRENET)
    assert ds["saturation_fraction"].dims[-1] == "tau" and ds["tail_rms_error"].dims[-1] == "subsystem"
    # the store's conventions hold for what issue 14 adds: units and long names on every variable and coordinate
    for name, v in ds.variables.items():
        assert v.attrs.get("units") and v.attrs.get("long_name"), name
    assert ds["path_platform_radius"].attrs["units"] == "m" and ds["plant_tau_max_tau_R"].attrs["units"] == "N m"
    assert ds["start_margin"].attrs["units"] == "1" and ds["saturation_fraction"].attrs["units"] == "1"
    # the report draws what the sweep adds: the ROA over init.l x the radius, faceted by the limit axis, the
    # steady-state level and the time at the limit against each axis, the best gains under each limit
    from jaxmm.report import render

    rep = render.build(ds)
    names = [f.name for f in rep.figures]
    assert "roa_map.png" in names
    roa = rep.figures[names.index("roa_map.png")]
    assert "plant.tau_max.tau_R" in " ".join(a.get_title() for a in roa.fig.axes)  # the limit facets
    line = rep.figures[names.index("line_init_l.png")]
    assert "steady-state error" in line.caption and "time at the limit" in line.caption
    # kinematic mode computes no torques: no limit table (the dynamic case: test_best_gains_under_a_limit)
    assert not any(b.kind == "h2" and b.content == "Best gains under a torque limit" for b in rep.blocks)


# ==================================================================================================
# The command line and the shipped sweeps
# ==================================================================================================
def _cli(argv, monkeypatch):
    import contextlib
    import io

    from jaxmm import cli

    monkeypatch.setenv("JAXMM_CACHE_DIR", str(SETTINGS.cache_dir))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.slow  # 15-20 s; the default suite's budget
def test_cli_simulate_on_a_circle_with_limits_and_noise(tmp_path, monkeypatch):
    out = tmp_path / "run"
    rc, stdout, stderr = _cli(["simulate", "--system", "nhnh", "--mode", "kinematic", "--t-final", "0.5",
                               "--dt", "1e-2", "--path", "platform=circle", "--set", "path.platform.radius=3",
                               "--set", "init.l=3.5",
                               "--set", "plant.tau_max=20", "--set", "noise.sigma.th3=1e-3", "--set", "noise.seed=2",
                               "--out", str(out)], monkeypatch)  # fmt: skip
    assert rc == 0, stderr
    assert "fallback" not in stderr
    info = json.loads((out / "run.json").read_text())
    assert info["rhs"].startswith("generated") and info["paths"]["platform"]["radius"] == 3.0
    assert info["start_margin"] == pytest.approx(1 - 3.5 / 3) and info["sensor"]["seed"] == 2
    assert info["summary"]["outcome"] == "left Frenet validity"  # init.l beyond R on the inner side
    assert set(info["summary"]["saturation_fraction"]) == set(jaxmm.NHNH.tau_names)
    assert set(info["summary"]["tail_rms_error"]) == {"platform", "arm"}
    assert info["plant"]["tau_max"] == [20.0] * 4 and info["nominal"]["tau_max"] == [20.0] * 4


@pytest.mark.parametrize(
    "extra,words",
    [(["--path", "platform"], "expected PART=KIND"), (["--path", "hand=circle"], "unknown path part"),
     (["--path", "platform=spiral"], "one of"), (["--set", "path.platform.radius=3"], "has parameters"),
     (["--path", "platform=circle", "--set", "path.platform.radius=0"], "positive"),
     (["--set", "nominal.tau_max=3"], "controller does not know"), (["--set", "noise.sigma.q9=1"], "not a coordinate")],
)  # fmt: skip
def test_cli_refuses_bad_paths_limits_and_noise(tmp_path, monkeypatch, extra, words):
    out = tmp_path / "run"
    rc, stdout, stderr = _cli(["simulate", "--system", "nhnh", "--out", str(out), *extra], monkeypatch)
    assert rc == 2 and words in stderr and not out.exists()


def test_shipped_sweeps_of_issue_14_sweep_what_they_say():
    from jaxmm.studies.sweep.spec import load_spec

    sweeps = Path(__file__).resolve().parents[1] / "sweeps"
    roa = load_spec(sweeps / "roa_platform_circle.toml")
    assert [a.key for a in roa.axes] == ["path.platform.radius", "init.l"] and roa.paths["platform"]["kind"] == "circle"
    assert roa.axes[1].values.max() > roa.axes[0].values.min()  # the map reaches beyond the Frenet bound l = R
    rates = load_spec(sweeps / "rates_samson_circle.toml")
    assert [a.key for a in rates.axes] == ["gains.k2", "gains.k3"] and rates.paths["platform"]["kind"] == "circle"
    lim = load_spec(sweeps / "limits_wheels_rates.toml")
    assert lim.axes[-1].key == "plant.tau_max.tau_R+tau_L" and np.isinf(lim.axes[-1].values).any()


# ==================================================================================================
# The report, from a Dataset alone
# ==================================================================================================
def _roa_dataset(direction="ccw"):
    import xarray as xr

    R, l = np.array([0.5, 1.0, 2.0, 4.0]), np.linspace(-1.0, 3.0, 5)
    sgn = 1.0 if direction == "ccw" else -1.0
    margin = 1 - sgn * l[None, :] / R[:, None]
    outcome = np.where(margin <= 0, LEFT_FRENET, CONVERGED).astype(np.int32)
    shape = margin.shape
    dims = ("path.platform.radius", "init.l")
    sub = ((*dims, "subsystem"), np.full((*shape, 2), 0.1))
    data = dict(initial_error=sub, final_error=sub, peak_error=sub, settling_time=sub, rate=sub, tail_rms_error=sub,
                outcome=(dims, outcome), flags=(dims, np.zeros(shape, np.int32)), lyapunov0=(dims, np.ones(shape)),
                lyapunov_increase_fraction=(dims, np.zeros(shape)), lyapunov_peak_increase=(dims, np.zeros(shape)),
                max_lam_dt=(dims, np.zeros(shape)), max_kl_norm=(dims, np.ones(shape)),
                min_rcond=(dims, np.ones(shape)), min_margin_platform=(dims, margin), min_margin_arm=(dims, margin),
                peak_tau=((*dims, "tau"), np.ones((*shape, 4))),
                saturation_fraction=((*dims, "tau"), np.zeros((*shape, 4))),
                conditions_violated=(dims, np.zeros(shape, np.int32)), start_margin=(dims, margin))  # fmt: skip
    paths = dict(platform=dict(kind="circle", direction=direction, center=[0, 0], radius=1.0, phase=0.0))
    attrs = dict(system="nhnh", mode="kinematic", outcome_names=json.dumps(list(jaxmm.outcomes.OUTCOMES)),
                 paths=json.dumps(paths), limits=0, noise=0, summary_config="{}", spec_toml="", complete=1)  # fmt: skip
    ds = xr.Dataset(data, coords={"path.platform.radius": R, "init.l": l, "subsystem": ["platform", "arm"],
                                  "tau": list(jaxmm.NHNH.tau_names)}, attrs=attrs)  # fmt: skip
    ds["path.platform.radius"].attrs.update(scale="list", relative=0)
    ds["init.l"].attrs.update(scale="lin", relative=0)
    ds["conditions_violated"].attrs["condition_texts"] = "[]"
    return ds


@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_roa_map_over_a_path_axis_draws_the_frenet_bound(direction):
    from jaxmm.report import maps, render

    ds = _roa_dataset(direction)
    item = maps.roa_grid_map(ds, "init.l", "path.platform.radius")
    (ax,) = [a for a in item.fig.axes if a.get_visible()][:1]
    lines = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(lines) == 1
    x, y = lines[0].get_data()
    np.testing.assert_allclose(x, (1.0 if direction == "ccw" else -1.0) * y)  # l = +-R: 1 - c l = 0 exactly
    assert "Frenet validity bound" in item.caption
    rep = render.build(ds)
    assert any(f.name == "roa_map.png" for f in rep.figures)  # one initial-condition axis and a path axis suffice


def test_roa_map_draws_the_bound_of_any_path_from_the_stored_margins():
    from jaxmm.report import maps

    ds = _roa_dataset()
    ds.attrs["paths"] = json.dumps(dict(platform=dict(kind="ellipse")))
    item = maps.roa_grid_map(ds, "init.l", "path.platform.radius")
    ax = item.fig.axes[0]
    assert ax.collections and any("interpolated" in t.get_text() for t in item.fig.legends[0].get_texts())


def test_best_gains_under_a_limit():
    from jaxmm.report import maps

    lim = np.array([np.inf, np.inf, 5.0, 5.0, 1.0, 1.0])
    coords = {"gains.K1": np.array([3.0, 300.0] * 3), "plant.tau_max.tau_R+tau_L": lim}
    values = dict(converged=np.array([1, 1, 1, 1, 1, 0], bool), rate=np.array([0.1, 0.3, 0.1, 0.2, 0.09, 0.5]),
                  torque=np.array([4.0, 60.0, 4.0, 5.0, 1.0, 1.0]), settling=np.ones(6))  # fmt: skip
    rows, key = maps.limit_rows(coords, values)
    assert key == "plant.tau_max.tau_R+tau_L"
    assert [(r["limit"], r["index"]) for r in rows] == [(1.0, 4), (5.0, 3), (np.inf, 1)]  # index 5 did not converge
    # without a limit axis: per round limit, the fastest whose peak input stayed below it
    rows, key = maps.limit_rows({"gains.K1": coords["gains.K1"]}, values)
    assert key is None and [r["limit"] for r in rows] == [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
    assert [r["index"] for r in rows] == [4, 4, 3, 3, 3, 3, 1]
    assert maps.nice_levels(0.3, 7.0) == [0.2, 0.5, 1.0, 2.0, 5.0, 10.0] and maps.nice_levels(0.0, 1.0) == []


def test_an_unlimited_value_is_drawn_one_step_beyond_the_limits():
    from jaxmm.report import maps

    np.testing.assert_allclose(maps.positions([np.inf, 1.0, 10.0], log=True), [100.0, 1.0, 10.0])
    np.testing.assert_allclose(maps.positions([0.5, 1.5, np.inf], log=False), [0.5, 1.5, 2.5])
    fig, (ax,) = maps.new_figure(1)
    maps.value_ticks(ax, "x", [np.inf, 1.0, 10.0], True)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "10", "inf"]
    assert np.all(np.isfinite(ax.get_xticks()))
