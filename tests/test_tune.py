"""Gain tuning (jaxmm.studies.tune, jaxmm tune): gradients, closed-form optima, the stopping rule, the grid, the report.

Float64 (conftest). References are independent of the code under test: central differences of the objective,
the closed-form cost, decay rate and settling time of the linearised Samson loop, the objective without the
mismatched plant. Horizons are short; tests share compiled objectives through module fixtures.
"""

from __future__ import annotations

import argparse
import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_lyapunov
from scipy.optimize import minimize_scalar

import jaxmm
from jaxmm.studies import tune as T


def central_fd(values, th, h=1e-5):
    """Central differences of a batched value function at th (k,): one call for all 2k points."""
    k = th.shape[0]
    pts = np.concatenate([th + h * np.eye(k), th - h * np.eye(k)])
    v = values(pts)
    return (v[:k] - v[k:]) / (2 * h)


# --- a small shared objective: nhh kinematic, k3 and k2, 2 s ---------------------------------------------
@pytest.fixture(scope="module")
def small():
    obj = T.RolloutObjective("nhh", ("gains.k3", "gains.k2"), mode="kinematic", t_final=2.0, dt=0.1, block=3,
                             time_weight=0.5)  # fmt: skip
    return obj, T.initial_states("nhh", 2, seed=3)


def test_forward_mode_gradient_matches_central_differences(small):
    obj, x0s = small
    th = np.asarray(obj.log_gains0()) + np.array([0.1, -0.2])
    J, g = obj.value_and_grad(th, x0s)
    fd = central_fd(lambda p: obj.values(p, x0s), th)
    assert np.isfinite(J) and J > 0
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-10 * J)
    assert np.all(np.abs(fd) > 1e-6 * J)  # both gains matter: the check is not vacuous
    assert float(obj(jnp.asarray(th), x0s)) == pytest.approx(J, rel=1e-13)  # values, __call__ and vg agree


def nhnh_dynamic():
    """(nh,nh) dynamic with K1 = K2 = 5 (|lambda dt| ~ 0.5 at dt = 0.01; the paper's 100 needs dt <= 1e-3),
    ise plus an active torque penalty (tau_max = 0.5), a ragged last checkpoint block."""
    base = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", {"gains.K1": 5.0, "gains.K2": 5.0})
    obj = T.RolloutObjective("nhnh", ("gains.K2", "gains.Lambda_1"), mode="dynamic", t_final=0.2, dt=0.01,
                             objective="ise_torque", tau_max=0.5, block=3, time_weight=0.5, base=base)  # fmt: skip
    return obj, T.initial_states("nhnh", 2, seed=3)


@pytest.fixture(scope="module")
def nhnh():
    return nhnh_dynamic()  # its gradient compiles for minutes on 2 cores: used by slow tests only


def check_gradient(obj, x0s):
    th = np.asarray(obj.log_gains0()) + np.array([0.1, -0.2])
    J, g = obj.value_and_grad(th, x0s)
    fd = central_fd(lambda p: obj.values(p, x0s), th)
    assert np.isfinite(J) and J > 0
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * J)
    assert np.all(np.abs(fd) > 1e-6 * J)  # both gains matter


@pytest.mark.slow
def test_nhnh_dynamic_gradient_matches_central_differences(nhnh):
    check_gradient(*nhnh)


@pytest.mark.slow
def test_nhh_dynamic_gradient_matches_central_differences():
    obj = T.RolloutObjective("nhh", ("gains.K1", "gains.k3"), mode="dynamic", t_final=0.2, dt=0.01,
                             objective="ise_torque", tau_max=0.5, block=3, time_weight=0.5)  # fmt: skip
    check_gradient(obj, T.initial_states("nhh", 2, seed=3))


@pytest.mark.slow
def test_reverse_mode_gradient_equals_forward_mode(small):
    obj, x0s = small
    th = jnp.asarray(obj.log_gains0()) + 0.3
    g_rev = np.asarray(jax.jit(jax.grad(obj))(th, x0s))  # checkpointed reverse mode
    np.testing.assert_allclose(g_rev, obj.value_and_grad(th, x0s)[1], rtol=1e-10)


def test_checkpoint_block_does_not_change_the_objective():
    x0s = T.initial_states("nhh", 2, seed=1)
    a = T.RolloutObjective("nhh", ("gains.k3",), t_final=0.7, dt=0.05, block=4)
    b = T.RolloutObjective("nhh", ("gains.k3",), t_final=0.7, dt=0.05, block=14)
    assert a.n_steps == 14 and a.n_blocks == 4
    np.testing.assert_allclose(float(a(a.log_gains0(), x0s)), float(b(b.log_gains0(), x0s)), rtol=1e-13)


# --- the linearised Samson loop: closed forms --------------------------------------------------------------
K2, TF = 1.0, 12.0
X0_FRENET = np.array([[0.01, 0.0], [0.0, 0.01], [-0.007, 0.005]])  # (l, theta~): linear regime


def linear_A(k3, k2=K2):
    return np.array([[0.0, 1.0], [-k2, -k3]])  # l' = v theta~, theta~' = -k2 v l - k3 theta~ (v = 1)


def linear_cost(k3):
    """Mean over X0 of int_0^T (l^2 + theta~^2) dt for the linear loop."""
    A = linear_A(k3)
    P = solve_continuous_lyapunov(A.T, -np.eye(2))  # A^T P + P A = -I
    E = expm(A * TF)
    M = P - E.T @ P @ E  # the finite-horizon Gramian
    return np.mean([x @ M @ x for x in X0_FRENET])


def samson_setup(objective="ise", t_final=TF, dt=0.1, x0_frenet=X0_FRENET, **kw):
    """The paper's (nh,h) platform near its line y = h (heading 0), arm weight 0: the Samson loop alone."""
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhh"), "nhh", {"gains.k2": K2})
    h = float(np.sqrt(2.0) / 2)
    x0s = np.repeat(np.asarray(sc.x0)[None], len(x0_frenet), axis=0)
    x0s[:, 0], x0s[:, 1], x0s[:, 2] = 0.0, h + x0_frenet[:, 0], x0_frenet[:, 1]
    obj = T.RolloutObjective("nhh", ("gains.k3",), mode="kinematic", t_final=t_final, dt=dt, objective=objective,
                             error_weights=(1.0, 0.0), base=sc, **kw)  # fmt: skip
    return obj, jnp.asarray(x0s)


@pytest.fixture(scope="module")
def samson():
    return samson_setup()


def test_lbfgs_reaches_the_closed_form_optimum_of_the_linearised_samson_loop_in_under_30_iterations(samson):
    obj, x0s = samson
    k3_star = minimize_scalar(linear_cost, bounds=(0.1, 20.0), method="bounded", options=dict(xatol=1e-9)).x
    assert 1.5 < k3_star < 2.5  # far from the paper's k3 = 1
    run = T.minimize(obj, x0s, obj.log_gains0(), optimizer="lbfgs")
    np.testing.assert_allclose(run.history[0], linear_cost(1.0), rtol=1e-3)  # the real loop is the linear one here
    k3 = float(np.exp(run.log_gains[run.best_index, 0]))
    assert abs(k3 - k3_star) / k3_star < 1e-3, (k3, k3_star)
    assert run.best_objective <= linear_cost(k3_star) * (1 + 1e-3)
    assert run.converged and run.status in ("gtol", "rtol") and run.iterations < 30, (run.status, run.iterations)
    assert np.all(np.diff(run.history) <= 0)  # the line search only accepts decrease


def test_adam_with_its_schedule_approaches_the_same_optimum(samson):
    obj, x0s = samson
    k3_star = minimize_scalar(linear_cost, bounds=(0.1, 20.0), method="bounded", options=dict(xatol=1e-9)).x
    run = T.minimize(obj, x0s, obj.log_gains0(), optimizer="adam", lr=0.1, stop=T.StopRule(max_iters=150))
    k3 = float(np.exp(run.log_gains[run.best_index, 0]))
    assert abs(k3 - k3_star) / k3_star < 0.02, (k3, k3_star, run.status)


def test_a_run_stopped_by_the_cap_says_so(samson):
    obj, x0s = samson
    run = T.minimize(obj, x0s, obj.log_gains0(), stop=T.StopRule(max_iters=2))
    assert run.status == "max_iters" and not run.converged and run.iterations == 2
    assert "iteration cap" in run.message and "not converged" in run.message


def test_bounds_hold_and_a_bound_below_the_optimum_stops_on_it(samson):
    obj, x0s = samson
    bounds = T.parse_bounds(["gains.k3=0.5:1.5"], obj.keys)  # the optimum k3* ~ 2 lies above
    run = T.minimize(obj, x0s, obj.log_gains0(), bounds=bounds)
    k3 = np.exp(run.log_gains[:, 0])
    assert np.all((k3 >= 0.5) & (k3 <= 1.5)), k3
    assert k3[run.best_index] == pytest.approx(1.5, rel=1e-3) and run.converged, (k3[-1], run.message)


def test_grid_values_match_the_closed_form_and_the_grid_widens_past_an_edge(samson):
    obj, x0s = samson
    # k3 in [1/1.5, 1.5] around the paper's 1: the optimum k3* ~ 2 lies beyond the upper edge
    g = T.grid_search(obj, x0s, n=3, span=1.5, widen=4)
    k3 = np.exp(g.axes[0])
    np.testing.assert_allclose(g.objective, [linear_cost(v) for v in k3], rtol=2e-3)
    assert g.widened and g.widened[0][:2] == ("gains.k3", "upper")
    assert g.edges == ("",), g.edges  # the best point is inside after widening
    k3_star = minimize_scalar(linear_cost, bounds=(0.1, 20.0), method="bounded").x
    assert k3[g.best_index[0] - 1] < k3_star < k3[g.best_index[0] + 1]
    g0 = T.grid_search(obj, x0s, n=3, span=1.5, widen=0)  # not allowed to widen: it says so plainly
    assert g0.edges == ("upper",) and any("upper edge" in n for n in g0.notes), g0.notes
    gb = T.grid_search(obj, x0s, n=3, span=1.5, widen=4, bounds=T.parse_bounds(["gains.k3=:1.5"], obj.keys))
    assert gb.edges == ("upper bound",) and not gb.widened and "bound you set" in gb.notes[0]


def test_tuned_result_is_never_worse_than_the_grid(samson):
    obj, x0s = samson
    res = T.tune(obj, x0s, starts=2, grid_n=4, grid_span=3.0)
    assert res.objective <= res.grid.best_objective
    assert len(res.runs) == 2 and res.converged
    # from the grid's best points L-BFGS finds the closed-form optimum, which lies between grid points
    k3_star = minimize_scalar(linear_cost, bounds=(0.1, 20.0), method="bounded", options=dict(xatol=1e-9)).x
    assert res.tuned["gains.k3"] == pytest.approx(k3_star, rel=1e-3)
    assert res.objective < res.grid.best_objective * (1 - 1e-4)


def test_rate_objective_is_the_slow_eigenvalue_of_the_linear_loop():
    # k3 = 3, k2 = 1: eigenvalues -0.38 and -2.62; over the tail [6, 12] s the slow mode dominates ln ||e||
    obj, x0s = samson_setup("rate", x0_frenet=X0_FRENET[:1], dt=0.05)
    J = obj.values(np.log([[3.0]]), x0s)[0]
    slow = np.max(np.linalg.eigvals(linear_A(3.0)).real)
    assert J == pytest.approx(slow, rel=2e-3)  # J = -rate = the slope of ln e


def test_settling_objective_is_the_soft_time_above_tol():
    tol, s = 1e-3, 0.5
    obj, x0s = samson_setup("settling", x0_frenet=X0_FRENET[:2], dt=0.02, tol=tol, soft_width=s, t_final=8.0)
    J = obj.values(np.log([[2.0]]), x0s)[0]
    t = np.linspace(0.0, 8.0, 8001)
    step = expm(linear_A(2.0) * (t[1] - t[0]))  # the exact solution, sampled: x(t + h) = expm(A h) x(t)
    ref = []
    for x in X0_FRENET[:2]:
        xs = [x]
        for _ in t[1:]:
            xs.append(step @ xs[-1])
        e = np.linalg.norm(np.array(xs), axis=1)
        ref.append(np.trapezoid(1.0 / (1.0 + np.exp(-np.log(e / tol) / s)), t))
    assert J == pytest.approx(np.mean(ref), rel=2e-3)
    assert 0 < J < 8.0


# --- flatness ------------------------------------------------------------------------------------------------
def test_hessian_matches_second_differences_and_the_ranges_hit_the_level(small):
    obj, x0s = small
    run = T.minimize(obj, x0s, np.asarray(obj.log_gains0()) + 1.0)  # a minimum, so that the ranges exist
    assert run.converged
    th = run.log_gains[run.best_index]
    fl = T.flatness(obj, x0s, th)
    assert fl.positive_definite and not any(fl.profile_lower)
    h = 1e-3
    k = len(th)
    E = np.eye(k) * h
    pts = [th]
    for i in range(k):
        for j in range(k):
            pts += [th + E[i] + E[j], th + E[i] - E[j], th - E[i] + E[j], th - E[i] - E[j]]
    v = obj.values(np.array(pts), x0s)
    H = np.array([[(v[1 + 4 * (i * k + j)] - v[2 + 4 * (i * k + j)] - v[3 + 4 * (i * k + j)] + v[4 + 4 * (i * k + j)])
                   / (4 * h * h) for j in range(k)] for i in range(k)])  # fmt: skip
    np.testing.assert_allclose(fl.hessian, H, rtol=1e-4, atol=1e-6 * abs(fl.objective))
    np.testing.assert_allclose(fl.eigenvalues, np.linalg.eigvalsh(H), rtol=1e-4, atol=1e-6 * abs(fl.objective))
    level = fl.objective * 1.05
    for i in range(k):  # J at the measured range's ends is the 5 % level (up to the profile's interpolation)
        for d in fl.measured_range[i]:
            if math.isfinite(d):
                p = th.copy()
                p[i] += d
                assert obj.values(p[None], x0s)[0] == pytest.approx(level, rel=5e-3)
    text = " ".join(fl.sentences())
    assert "k3 can vary" in text and "k2 can vary" in text and "5 % worse" in text


# --- bounds and keys -----------------------------------------------------------------------------------------
def test_chart_round_trip_and_bounds_parsing():
    keys = ("gains.k3", "gains.k2", "gains.K1", "gains.K2")
    b = T.parse_bounds(["gains.k3=0.1:10", "gains.k2=0.5:", "gains.K1=:4"], keys)
    assert b.lo == (0.1, 0.5, 0.0, 0.0) and b.hi[:3] == (10.0, math.inf, 4.0) and b.hi[3] == math.inf
    ch = T.Chart.of(b, 4)
    th = np.log([2.0, 3.0, 1.0, 50.0])
    u = ch.u(th)
    np.testing.assert_allclose(np.asarray(ch.theta(jnp.asarray(u))), th, rtol=1e-12, atol=1e-14)
    du = np.asarray(jax.jacfwd(ch.theta)(jnp.asarray(u))).diagonal()
    np.testing.assert_allclose(ch.dtheta_du(u), du, rtol=1e-12)
    big = np.asarray(ch.theta(jnp.array([40.0, -40.0, 40.0, 0.0])))
    assert big[0] <= math.log(10.0) and big[1] >= math.log(0.5) and big[2] <= math.log(4.0)


@pytest.mark.parametrize(
    "spec,needle",
    [
        (["gains.k3=1"], "KEY=LO:HI"),
        (["gains.k3=a:2"], "must be numbers"),
        (["gains.k3=2:1"], "LO < HI"),
        (["gains.k3=-1:1"], "positive"),
        (["gains.K1=1:2"], "not one of the tuned gains"),
        (["gains.k3=1:2", "gains.k3=1:3"], "bounded twice"),
    ],
)
def test_bad_bounds_are_rejected_naming_the_flag(spec, needle):
    with pytest.raises(jaxmm.InputError, match="--bounds") as e:
        T.parse_bounds(spec, ("gains.k3", "gains.k2"))
    assert needle in str(e.value)


# --- model mismatch ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_mismatch_factor_one_reproduces_the_exact_model():
    obj = T.RolloutObjective("nhh", ("gains.K1",), mode="dynamic", t_final=0.3, dt=0.01)
    x0s = T.initial_states("nhh", 2, seed=2)
    sets = {"paper": {"gains.K1": 1.0}, "other": {"gains.K1": 3.0}}
    mm = T.mismatch(obj, sets, x0s, factors=(1.0, 1.5))
    for name in sets:  # factor 1 through the mismatched (non-exact) field equals the exact model's objective
        assert mm.objective[name][0] == pytest.approx(mm.nominal_objective[name], rel=1e-10)
        assert abs(mm.degradation(name)[1]) > 1e-6  # a heavier plant changes it
    assert set(mm.keys) == {"m_p", "I_p", "m1", "m2", "m3", "I1"}
    assert all(sum(o.values()) == 2 for o in mm.outcomes["paper"])


def test_mismatch_is_skipped_in_kinematic_mode_with_a_reason(small):
    obj, x0s = small
    mm = T.mismatch(obj, {"paper": {"gains.k3": 1.0, "gains.k2": 0.1}}, x0s)
    assert "kinematic mode" in mm.skipped and mm.sentences() == [mm.skipped]


# --- the two acceptance cases: the README example and a (nh,nh) dynamic case -----------------------------------
@pytest.mark.slow
def test_tuned_objective_is_at_most_the_grid_best_on_the_readme_example():
    obj = T.RolloutObjective("nhh", ("gains.k3", "gains.k2"), mode="kinematic", t_final=8.0, dt=0.05)
    x0s = T.initial_states("nhh", 3, 0)
    res = T.tune(obj, x0s)
    assert res.objective <= res.grid.best_objective
    assert res.converged and res.objective < res.base_objective / 10
    _, g = obj.value_and_grad(res.log_gains, x0s)
    assert np.linalg.norm(g) <= 1e-4 * res.objective  # a stationary point, not a grid point


@pytest.mark.slow
def test_tuned_objective_is_at_most_the_grid_best_on_a_nhnh_dynamic_case(nhnh):
    obj, x0s = nhnh
    bounds = T.parse_bounds(["gains.K2=0.5:10"], obj.keys)  # |lambda dt| ~ 0.2 K2: K2 <= 10 keeps RK4 stable
    res = T.tune(obj, x0s, starts=2, grid_n=3, widen=1, bounds=bounds, stop=T.StopRule(max_iters=15))
    assert res.objective <= res.grid.best_objective and math.isfinite(res.objective)
    assert 0.5 <= np.exp(res.log_gains[0]) <= 10


# --- the command line ------------------------------------------------------------------------------------------
def parser():
    from jaxmm.cli import tune as cli_tune

    p = argparse.ArgumentParser()
    cli_tune.add_parser(p.add_subparsers(dest="command"))
    return p


def run(argv):
    from jaxmm.cli._common import Context
    from jaxmm.runtime import Settings

    args = parser().parse_args(argv)
    return args.func(args, Context(argv=list(argv), settings=Settings(), quiet=True))


def test_cli_choices_agree_with_the_library():
    from jaxmm.cli import tune as cli_tune

    assert cli_tune.OBJECTIVES == T.OBJECTIVES and cli_tune.OPTIMIZERS == T.OPTIMIZERS


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--gains", "gains.bogus"], "gains.bogus"),
        (["--gains", "gains.Lambda_1"], "gains.Lambda_1"),  # a (nh,nh) gain: nhh has no Lambda
        (["--gains", "gains.k3", "--iters", "0"], "--iters"),
        (["--gains", "gains.k3", "--lr", "-0.1"], "--lr"),
        (["--gains", "gains.k3", "--dt", "0"], "--dt"),
        (["--gains", "gains.k3", "--bounds", "gains.k3=2:1"], "--bounds"),
        (["--gains", "gains.k3", "--bounds", "gains.k2=1:2"], "--bounds"),
        (["--gains", "gains.k3", "--weights", "1"], "--weights"),
        (["--gains", "gains.k3", "--weights", "0,0"], "--weights"),
        (["--gains", "gains.k3", "--tau-max", "1,x"], "--tau-max"),
        (["--gains", "gains.k3", "--tau-max", "1,2"], "--tau-max"),  # nhh has 5 inputs
        (["--gains", "gains.k3", "--mismatch", "0.8,-1"], "--mismatch"),
        (["--gains", "gains.k3", "--grid-span", "1"], "--grid-span"),
        (["--gains", "gains.k3", "--starts", "0"], "--starts"),
        (["--gains", "gains.k3", "--set", "gains.kx=1"], "gains.kx"),
        (["--gains", "gains.k3", "--set", "plant.m_p=-1"], "plant.m_p"),
        (["--gains", "gains.k3", "--set", "noise.sigma_q=0.01"], "noise"),
    ],
)
def test_cli_rejects_bad_input(tmp_path, extra, needle):
    out = tmp_path / "never"
    with pytest.raises(jaxmm.InputError, match=re.escape(needle)):
        run(["tune", "--system", "nhh", "--out", str(out), *extra])
    assert not out.exists()  # nothing written before the input is checked


def test_cli_set_gives_the_objective_its_base_scenario(tmp_path, monkeypatch):
    """--set plant.tau_max=... (tuning under torque limits) reaches the objective, the starts and auto_dt."""
    from jaxmm.studies import tune as T

    seen = {}

    class Captured(Exception):
        pass

    def capture(*a, **k):
        seen.update(k)
        raise Captured

    monkeypatch.setattr(T, "RolloutObjective", capture)
    with pytest.raises(Captured):
        run(["tune", "--system", "nhnh", "--mode", "dynamic", "--gains", "gains.K2", "--set", "plant.tau_max=3",
             "--set", "gains.K1=2", "--out", str(tmp_path / "t")])  # fmt: skip
    base = seen["base"]
    np.testing.assert_array_equal(base.plant.tau_max, np.full(4, 3.0))
    assert float(base.gains.K1) == 2.0 and not (tmp_path / "t").exists()


def _cli_tiny(tmp_path, iters):
    out = tmp_path / f"tune_{iters}"
    argv = ["tune", "--system", "nhh", "--gains", "gains.k3", "--t-final", "2", "--dt", "0.1", "--iters", str(iters),
            "--n-init", "2", "--grid", "3", "--starts", "1", "--widen", "0", "--out", str(out)]  # fmt: skip
    assert run(argv) == 0
    return out, argv


@pytest.mark.slow
def test_cli_tiny_run_converges_and_writes_tune_json_and_a_self_contained_report(tmp_path, capsys):
    out, argv = _cli_tiny(tmp_path, 50)
    stdout = capsys.readouterr().out
    rec = json.loads((out / "tune.json").read_text())
    assert rec["command"][1:] == argv and rec["keys"] == ["gains.k3"]
    assert rec["converged"] is True and rec["status"] in ("gtol", "rtol") and "NOT CONVERGED" not in stdout
    assert rec["tuned_objective"] <= rec["grid"]["best_objective"]
    assert rec["initial_gains"]["gains.k3"] == 1.0 and rec["tuned_gains"]["gains.k3"] != 1.0
    v = rec["validation"]
    assert set(v) == {"paper", "grid best", "tuned"}
    assert v["tuned"]["objective"] < v["paper"]["objective"]  # held-out initial conditions
    for row in v.values():
        assert len(row["final_error_mean"]) == 2 and len(row["peak_error_max"]) == 2
        assert [c["condition"] for c in row["conditions"]] == ["k3 > 1/2"]  # kinematic: K1 does not apply
    assert np.array(rec["grid"]["objective"]).shape == (3,)
    assert rec["mismatch"]["skipped"] and rec["flatness"]["sentences"]
    html = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    figs = rec["figures"]
    assert len(figs) >= 5 and html.count('src="data:image/png;base64,') == len(figs)
    assert not re.search(r'src="(?!data:)', html)  # no external file
    for name in figs:
        assert f"]({name})" in md and (out / name).stat().st_size > 1000
    for text in (html, md):
        assert "converged" in text.lower() and "Validation on held-out starts" in text
        assert "can vary by" in text and "kinematic mode" in text


def test_cli_run_stopped_by_the_cap_says_so_everywhere(tmp_path, capsys):  # the default suite's end-to-end CLI run
    out, _ = _cli_tiny(tmp_path, 1)  # one iteration from k3 = 1: far from the optimum
    stdout = capsys.readouterr().out
    rec = json.loads((out / "tune.json").read_text())
    assert rec["converged"] is False and rec["status"] == "max_iters"
    assert "NOT CONVERGED" in stdout and "iteration cap" in stdout
    assert "iteration cap" in rec["stop_reason"] and rec["runs"][0]["iterations"] == 1
    for name in ("report.html", "report.md"):
        text = (out / name).read_text()
        assert "NOT CONVERGED" in text and "--iters 1" in text, name
    html, md = (out / "report.html").read_text(), (out / "report.md").read_text()
    figs = rec["figures"]
    assert len(figs) >= 5 and html.count('src="data:image/png;base64,') == len(figs)  # self-contained
    assert not re.search(r'src="(?!data:)', html)
    for name in figs:
        assert f"]({name})" in md and (out / name).stat().st_size > 1000
    assert set(rec["validation"]) == {"paper", "grid best", "tuned"}
