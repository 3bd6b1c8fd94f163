"""Gain tuning through differentiable rollouts (jaxmm.tune): gradients, a closed-form optimum, the CLI handler.

Float64 (conftest). Horizons are short; each test compiles one or two rollouts.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_lyapunov
from scipy.optimize import minimize_scalar

import jaxmm
from jaxmm.studies import tune as T


def central_fd(f, th, x0s, h=1e-5):
    return np.array([(f(th + h * e, x0s) - f(th - h * e, x0s)) / (2 * h) for e in jnp.eye(th.shape[0])])


@pytest.mark.parametrize(
    "system,mode,keys,t_final,dt,objective",
    [
        ("nhh", "kinematic", ("gains.k3", "gains.k2"), 1.0, 0.05, "ise"),
        # the dynamic gradient's compilation takes ~1-2 min on 2 cores: in the slow suite (make test-slow)
        pytest.param("nhh", "dynamic", ("gains.K1", "gains.k3"), 0.2, 0.01, "ise_torque", marks=pytest.mark.slow),
    ],
)
def test_gradient_matches_central_differences(system, mode, keys, t_final, dt, objective):
    # tau_max = 0.5 keeps the torque penalty active in the dynamic case; block=3 checkpoints a ragged last block.
    obj = T.RolloutObjective(system, keys, mode=mode, t_final=t_final, dt=dt, objective=objective, tau_max=0.5,
                             block=3, time_weight=0.5)  # fmt: skip
    x0s = T.initial_states(system, 2, seed=3)
    th = obj.log_gains0() + jnp.array([0.1, -0.2])
    vg = jax.jit(jax.value_and_grad(obj))
    J, g = vg(th, x0s)
    fd = central_fd(lambda t, x: vg(t, x)[0], th, x0s)  # reuses the one compilation
    assert np.isfinite(float(J)) and float(J) > 0
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-9 * abs(float(J)))
    assert np.all(np.abs(fd) > 1e-6 * abs(float(J)))  # both gains matter: the check is not vacuous


def test_checkpoint_block_does_not_change_the_objective():
    x0s = T.initial_states("nhh", 2, seed=1)
    a = T.RolloutObjective("nhh", ("gains.k3",), t_final=0.7, dt=0.05, block=4)
    b = T.RolloutObjective("nhh", ("gains.k3",), t_final=0.7, dt=0.05, block=14)
    assert a.n_steps == 14 and a.n_blocks == 4
    np.testing.assert_allclose(float(a(a.log_gains0(), x0s)), float(b(b.log_gains0(), x0s)), rtol=1e-13)


K2, TF = 1.0, 12.0
X0_FRENET = np.array([[0.01, 0.0], [0.0, 0.01], [-0.007, 0.005]])  # (l, theta~): linear regime


def linear_cost(k3):
    """Mean over X0 of int_0^T (l^2 + theta~^2) dt for l' = v theta~, theta~' = -k2 v l - k3 theta~ (v = 1)."""
    A = np.array([[0.0, 1.0], [-K2, -k3]])
    P = solve_continuous_lyapunov(A.T, -np.eye(2))  # A^T P + P A = -I
    E = expm(A * TF)
    M = P - E.T @ P @ E  # the finite-horizon Gramian
    return np.mean([x @ M @ x for x in X0_FRENET])


def test_tuning_finds_the_closed_form_optimum_of_the_linearised_samson_loop():
    k3_star = minimize_scalar(linear_cost, bounds=(0.1, 20.0), method="bounded", options=dict(xatol=1e-9)).x
    assert 1.5 < k3_star < 2.5  # far from the paper's k3 = 1
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhh"), "nhh", {"gains.k2": K2})
    h = float(np.sqrt(2.0) / 2)  # the paper's platform path is the line y = h, heading 0
    x0s = np.repeat(np.asarray(sc.x0)[None], len(X0_FRENET), axis=0)
    x0s[:, 0], x0s[:, 1], x0s[:, 2] = 0.0, h + X0_FRENET[:, 0], X0_FRENET[:, 1]
    obj = T.RolloutObjective("nhh", ("gains.k3",), mode="kinematic", t_final=TF, dt=0.1, error_weights=(1.0, 0.0),
                             base=sc)  # fmt: skip
    res = T.tune(obj, jnp.asarray(x0s), iters=40, lr=0.05)
    assert res.initial == {"gains.k3": 1.0}
    np.testing.assert_allclose(res.history[0], linear_cost(1.0), rtol=1e-3)  # the real loop is the linear one here
    k3 = res.tuned["gains.k3"]
    assert abs(k3 - k3_star) / k3_star < 0.01, (k3, k3_star)
    assert res.history[-1] < res.history[0] and min(res.history) <= linear_cost(k3_star) * (1 + 1e-3)
    inc = np.diff(res.history[:10])  # the approach from k3 = 1 is monotone before Adam starts to oscillate
    assert np.all(inc < 0), res.history[:10]
    assert res.skipped == 0 and np.all(np.isfinite(res.grad_norms))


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


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--gains", "gains.bogus"], "gains.bogus"),
        (["--gains", "gains.Lambda_1"], "gains.Lambda_1"),  # a (nh,nh) gain: nhh has no Lambda
        (["--gains", "gains.k3", "--iters", "0"], "--iters"),
        (["--gains", "gains.k3", "--lr", "-0.1"], "--lr"),
        (["--gains", "gains.k3", "--dt", "0"], "--dt"),
    ],
)
def test_cli_rejects_bad_input(tmp_path, extra, needle):
    out = tmp_path / "never"
    with pytest.raises(jaxmm.InputError, match=needle.replace(".", r"\.")):
        run(["tune", "--system", "nhh", "--out", str(out), *extra])
    assert not out.exists()  # nothing written before the input is checked


def test_cli_tiny_run_writes_tune_json(tmp_path, capsys):
    out = tmp_path / "tune"
    argv = ["tune", "--system", "nhh", "--gains", "gains.k3", "--t-final", "2", "--dt", "0.1", "--iters", "6",
            "--lr", "0.1", "--n-init", "2", "--grid", "3", "--out", str(out)]  # fmt: skip
    assert run(argv) == 0
    rec = json.loads((out / "tune.json").read_text())
    hist = rec["history"]
    assert len(hist) == 7 and hist[-1] < hist[0] and np.all(np.diff(hist) < 0), hist
    assert rec["command"][1:] == argv and rec["keys"] == ["gains.k3"]
    assert rec["tuned_gains"]["gains.k3"] != rec["initial_gains"]["gains.k3"] == 1.0
    assert set(rec["validation"]) == {"paper", "tuned", "grid_best"}
    v = rec["validation"]
    assert v["tuned"]["objective"] < v["paper"]["objective"]  # held-out initial conditions
    for row in v.values():
        assert len(row["final_error_mean"]) == 2 and len(row["settling_time_max"]) == 2
    assert np.array(rec["grid"]["objective"]).shape == (3,)
    for name in ("objective_history.png", "validation_errors.png"):
        assert (out / name).stat().st_size > 1000
    assert "tune.json" in capsys.readouterr().out
