"""Numerically unresolved or non-finite results are warned about, dt = "auto" outside sweeps, singular passes
between steps, and the sufficient gain conditions said in the run output.

References: |lambda dt| at K2 = 1000 from the stiffness the issue quotes (19.8), the step that resolves it
checked by rerunning at it; det J of the RTR arm in closed form, -(l2 + l3 cos th3) l3 sin th3, and its zero
crossings read off the trajectory (sin th3 changes sign); the largest step class by its definition.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmm
import jaxmm.outcomes
from jaxmm import NumericsWarning, Simulator, cli
from jaxmm.diagnostics import init as diag_init
from jaxmm.diagnostics import update as diag_update
from jaxmm.outcomes import FLAG_NONFINITE, FLAG_SINGULAR, SINGULAR, UNRESOLVED
from jaxmm.simulate import dt_classes, needs_smaller_step, numerics_message
from jaxmm.summaries import RK4_STABILITY_BOUND

SAFETY = 0.7


def run_cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def k2_batch(values=(10.0, 100.0, 1000.0)):
    return jaxmm.stack([jaxmm.NHNH.Gains(K2=k) for k in values])


@pytest.fixture(scope="module")
def stiff():
    """The README's batch over K2 at dt = 1e-3, 0.05 s: K2 = 1000 is far beyond RK4's bound."""
    sim = Simulator("nhnh", t_final=0.05, dt=1e-3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = sim.run(gains=k2_batch())
    return sim, res, [w for w in caught if issubclass(w.category, NumericsWarning)]


def test_unresolved_batch_warns_once_naming_the_rollout_and_the_step(stiff):
    sim, res, caught = stiff
    lam = res.summary["unresolved_lam_dt"]  # |lambda dt| at the first step beyond the bound: here the start
    first = sim.stiffness(gains=k2_batch()) * res.dt  # |lambda dt| at t = 0, computed on its own
    assert lam[2] == pytest.approx(first[2], rel=1e-12) and 15.0 < lam[2] < 25.0  # the issue's 19.8 at K2 = 1000
    assert lam[0] == lam[1] == 0.0 and res.summary["max_lam_dt"][1] < RK4_STABILITY_BOUND
    assert res.summary["max_lam_dt"][2] > 1e6  # once the state has blown up: no guide to the step
    assert len(caught) == 1, [str(w.message) for w in caught]
    msg = str(caught[0].message)
    need = 1e-3 * RK4_STABILITY_BOUND * SAFETY / lam[2]
    assert re.search(r"rollout 2 of 3 numerically unresolved", msg), msg
    assert f"dt <= {need:.3g} s" in msg and 'dt = "auto"' in msg and "rollout 0" not in msg


def test_the_step_the_warning_names_resolves_the_rollout(stiff):
    _, res, _ = stiff
    need = 1e-3 * RK4_STABILITY_BOUND * SAFETY / res.summary["unresolved_lam_dt"][2]
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericsWarning)  # no warning now
        again = Simulator("nhnh", t_final=0.05, dt=need).run(gains=k2_batch([1000.0]))
    assert again.summary["max_lam_dt"][0] <= RK4_STABILITY_BOUND and again.summary["outcome"][0] != UNRESOLVED


def test_non_finite_rollout_is_named_with_its_time():
    """K1 = -50: the platform velocity loop is unstable; the state becomes NaN at ~0.18 s with |lambda dt| < 2.78."""
    sim = Simulator("nhnh", t_final=0.3, dt=1e-3)
    with pytest.warns(NumericsWarning) as rec:
        res = sim.run(gains=jaxmm.NHNH.Gains(K1=-50.0))
    assert res.diagnostics.flags & FLAG_NONFINITE
    t_bad = res.diagnostics.first_step[0] * res.dt
    msg = str(rec[0].message)
    assert res.summary["outcome"] == jaxmm.outcomes.DIVERGED
    assert "the rollout of 1 blew up (non-finite from" in msg and f"t = {t_bad:.4g} s" in msg, msg
    assert "not a step-size problem" in msg and "dt <=" not in msg


def test_auto_picks_one_step_for_the_batch_the_largest_that_resolves_it():
    sim = Simulator("nhnh", t_final=0.05, dt="auto", dt_max=1e-3)
    lam = sim.stiffness(gains=k2_batch())
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericsWarning)
        res = sim.run(gains=k2_batch())
    bound = SAFETY * RK4_STABILITY_BOUND
    assert lam.max() * res.dt <= bound < lam.max() * 2 * res.dt  # the largest dt_max / 2^k that resolves the stiffest
    assert np.log2(1e-3 / res.dt) == pytest.approx(round(np.log2(1e-3 / res.dt)))  # a class dt_max / 2^k
    assert np.all(res.summary["max_lam_dt"] <= RK4_STABILITY_BOUND)
    fixed = Simulator("nhnh", t_final=0.05, dt=res.dt).run(gains=k2_batch())
    assert fixed.dt == res.dt and fixed.state.tobytes() == res.state.tobytes()  # the same computation
    assert res.n_steps * res.dt == pytest.approx(0.05, rel=1e-14)


def test_auto_reruns_the_batch_at_half_the_step_while_unresolved(monkeypatch):
    """The refinement loop: classes 0 and 1 report an unresolved rollout, class 2 not."""
    sim = Simulator("nhnh", t_final=0.05, dt="auto", dt_max=1e-3)
    monkeypatch.setattr(sim, "stiffness", lambda **kw: np.array([1.0, 1.0]))  # class 0 at the start
    seen = []

    def fake_run(self, kw):
        seen.append(self.dt)
        unresolved = self.dt > 1e-3 / 4 * 1.0001
        s = dict(outcome=np.array([0, UNRESOLVED if unresolved else 0]), max_lam_dt=np.array([0.1, 3.0 if unresolved
                 else 1.0]), flags=np.zeros(2, int), min_rcond=np.ones(2))  # fmt: skip
        d = types_ns(flags=np.zeros(2, int), first_step=-np.ones((2, 4), int))
        return jaxmm.Result(system=self.system, mode="dynamic", t=np.zeros(2), state=None, tau=None, diagnostics=d,
                            summary=s, inputs={}, batch_size=2, dt=self.dt)  # fmt: skip

    monkeypatch.setattr(Simulator, "_run", fake_run)
    res = sim.run()
    assert seen == pytest.approx([1e-3, 5e-4, 2.5e-4]) and res.dt == pytest.approx(2.5e-4)


def types_ns(**kw):
    import types

    return types.SimpleNamespace(**kw)


def test_needs_smaller_step_reruns_jumps_across_a_singularity_but_not_genuine_crossings():
    s = dict(outcome=np.array([UNRESOLVED, SINGULAR, SINGULAR, SINGULAR, 0]),
             max_lam_dt=np.array([3.0, 5.0, 1.0, 5.0, 5.0]), flags=np.array([0, 8, 8, 8, 0]),
             min_rcond=np.array([1.0, 0.5, 0.5, 1e-9, 1.0]))  # fmt: skip
    np.testing.assert_array_equal(needs_smaller_step(s, 1e-6), [True, True, False, False, False])


# --- singular passes between steps ------------------------------------------------------------------------
def det_J_closed_form(th3, p):
    return -(p.l2 + p.l3 * np.cos(th3)) * p.l3 * np.sin(th3)


@pytest.mark.parametrize("rhs", [pytest.param("reference", marks=pytest.mark.slow), "generated"])
def test_step_info_det_is_the_closed_form_det_J(rhs):
    S_ = jaxmm.NHH
    p, g, task = S_.Params(), S_.paper_gains(), S_.paper_task()
    xs = np.asarray(S_.paper_state()) + np.random.default_rng(3).normal(0, 0.8, (32, S_.n_x))
    field = Simulator("nhh", t_final=1.0, dt=1e-3, rhs=rhs).field(
        *Simulator("nhh", t_final=1.0, dt=1e-3).prepare()[:2]
    )  # fmt: skip
    info = jax.jit(jax.vmap(lambda x: field(x, (g, p, p, task))[1]))(jnp.asarray(xs))
    np.testing.assert_allclose(info.det, det_J_closed_form(xs[:, 5], p), rtol=1e-12, atol=1e-14)


def test_det_sign_change_between_steps_raises_singular_without_small_rcond():
    base = jaxmm.systems.base.StepInfo(tau=jnp.zeros(4), zeta_r=jnp.zeros(4), margin_platform=jnp.array(1.0),
                                       margin_arm=jnp.array(1.0), rcond=jnp.array(0.5), kl_norm=jnp.array(1.0),
                                       det=jnp.array(0.3), errors=jnp.zeros(2), lyapunov=jnp.array(0.0),
                                       stiffness=jnp.array(1.0), saturated=jnp.zeros(4))  # fmt: skip
    d = diag_init(4, jnp.float64)
    kw = dict(singular_tol=1e-6, frenet_tol=0.0)
    d = diag_update(d, 0, jnp.zeros(11), base, **kw)
    d = diag_update(d, 1, jnp.zeros(11), dataclasses.replace(base, det=jnp.array(0.2)), **kw)
    assert int(d.flags) == 0
    d = diag_update(d, 2, jnp.zeros(11), dataclasses.replace(base, det=jnp.array(-0.25)), **kw)
    assert int(d.flags) == FLAG_SINGULAR and int(d.first_step[3]) == 2


@pytest.fixture(scope="module")
def paper_nhh():
    """The (nh,h) paper run for 6 s, every step saved."""
    return Simulator("nhh", t_final=6.0, dt=1e-3, save_dt=1e-3).run()


def test_fast_singular_passes_of_the_paper_run_are_flagged_at_the_first(paper_nhh):
    res = paper_nhh
    s = np.sin(res.column("th3"))
    crossings = np.flatnonzero(np.sign(s[1:]) * np.sign(s[:-1]) < 0) + 1  # det J = 0 between steps k-1 and k
    assert len(crossings) == 4 and np.allclose(crossings * res.dt, [1.49, 2.57, 3.91, 5.28], atol=0.01)
    d = res.diagnostics
    assert d.flags & FLAG_SINGULAR and int(d.first_step[3]) == crossings[0]
    assert d.min_rcond >= 1e-6, "rcond alone (sampled once per step) never saw these passes"
    assert np.sign(d.det_last) == np.sign(det_J_closed_form(res.column("th3")[-1], jaxmm.NHH.Params()))


# --- the run output says which sufficient conditions the gains violate ---------------------------------------
@pytest.fixture(scope="module")
def violating_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("viol") / "run"
    argv = ["simulate", "--system", "nhnh", "--t-final", "0.05", "--set", "gains.Lambda=1,2,2,1",
            "--set", "gains.K2=1000", "--out", out, "-q"]  # fmt: skip
    rc, stdout, err = run_cli(argv)
    return dict(rc=rc, out=out, err=err, info=json.loads((out / "run.json").read_text()) if rc == 0 else None)


def test_simulate_reports_violated_conditions_and_numerics(violating_run):
    r = violating_run
    assert r["rc"] == 0, r["err"]
    eig = np.linalg.eigvalsh(np.array([[1.0, 2.0], [2.0, 1.0]]))
    assert eig.min() < 0.5  # an indefinite Lambda: allowed, and below I/2
    assert "Lambda > I/2" in r["info"]["conditions_violated"]
    assert "warning: the gains violate the sufficient conditions of Theorem 2 (Lambda > I/2" in r["err"]
    # -q silences progress, not warnings: the unresolved step is said, once, and recorded
    lines = [ln for ln in r["err"].splitlines() if "numerically unresolved" in ln]
    assert len(lines) == 1 and r["info"]["warnings"] and "numerically unresolved" in r["info"]["warnings"][0]


def test_simulate_dt_auto(tmp_path):
    out = tmp_path / "auto"
    rc, _, err = run_cli(["simulate", "--system", "nhnh", "--t-final", "0.05", "--set", "gains.K2=1000",
                          "--dt", "auto", "--dt-max", "1e-3", "--out", out, "-q"])  # fmt: skip
    assert rc == 0, err
    info = json.loads((out / "run.json").read_text())
    assert info["dt_requested"] == "auto" and info["dt_max"] == 1e-3 and info["warnings"] == []
    assert info["summary"]["max_lam_dt"] <= RK4_STABILITY_BOUND
    k = round(np.log2(1e-3 / info["dt_used"]))
    assert info["dt_used"] == pytest.approx(1e-3 / 2**k) and info["n_steps"] * info["dt_used"] == pytest.approx(0.05)
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", ["gains.K2=1000"])
    lam = Simulator("nhnh", t_final=0.05, dt=1e-3).stiffness(gains=sc.gains)
    assert k == int(dt_classes(np.atleast_1d(lam), 1e-3, SAFETY)[0])


# --- tune --------------------------------------------------------------------------------------------------
def test_tune_auto_dt_picks_the_class_the_stiffest_grid_corner_needs():
    """nhh kinematic, tuning k3: at the grid corner k3 = 10 the Samson loop's fast root is
    (k3 + sqrt(k3^2 - 4 k2 v^2)) / 2 = 9.98 1/s; the largest dt_max / 2^k with 9.98 dt <= 0.7 * 2.78 is 1/8.
    (The library call; the CLI's whole study with --dt auto runs with -m slow.)"""
    from jaxmm.studies.tune import auto_dt, initial_states

    root = (10 + np.sqrt(100 - 4 * 0.1)) / 2
    assert root * 0.125 <= SAFETY * RK4_STABILITY_BOUND < root * 0.25
    x0s = initial_states("nhh", 2, 0)
    assert auto_dt("nhh", ["gains.k3"], x0s, t_final=2.0, dt_max=1.0) == pytest.approx(0.125)
    # the span sets the corner: at 3x the paper's k3 = 1 the fast root is 2.97 1/s, one halving
    assert auto_dt("nhh", ["gains.k3"], x0s, t_final=2.0, dt_max=1.0, span=3.0) == pytest.approx(0.5)


@pytest.mark.slow
def test_tune_dt_auto_picks_the_class_the_stiffest_grid_corner_needs(tmp_path):
    """The same through the CLI: tune.json records the request and the step (and no numerics warning)."""
    out = tmp_path / "tune"
    argv = ["tune", "--system", "nhh", "--gains", "gains.k3", "--t-final", "2", "--dt", "auto", "--dt-max", "1",
            "--iters", "2", "--n-init", "2", "--grid", "2", "--out", out, "-q"]  # fmt: skip
    rc, _, err = run_cli(argv)
    assert rc == 0, err
    rec = json.loads((out / "tune.json").read_text())
    root = (10 + np.sqrt(100 - 4 * 0.1)) / 2
    assert root * 0.125 <= SAFETY * RK4_STABILITY_BOUND < root * 0.25
    assert rec["dt_requested"] == "auto" and rec["dt"] == pytest.approx(0.125)
    # resolved everywhere (the step check may still note that halving dt moves the objective by ~1 %)
    assert all(row["numerics"] is None for row in rec["validation"].values())
    assert not [w for w in rec["warnings"] if "unresolved" in w or "non-finite" in w], rec["warnings"]


def test_tune_validation_warns_about_an_unresolved_gain_set():
    from jaxmm.studies.tune import RolloutObjective, initial_states, validate

    obj = RolloutObjective("nhh", ["gains.k3"], t_final=2.0, dt=1.0)
    with pytest.warns(NumericsWarning, match="stiff gains: rollouts 0, 1 of 2 numerically unresolved"):
        table, _ = validate(obj, {"stiff": {"gains.k3": 10.0}}, initial_states("nhh", 2, 0))
    assert "numerically unresolved" in table["stiff"]["numerics"]


def test_numerics_message_is_none_for_a_clean_result(paper_nhh):
    assert numerics_message(paper_nhh) is None


# --- the README's Python example -------------------------------------------------------------------------
@pytest.mark.slow
def test_readme_python_example_is_resolved():
    """The README's example, on a short horizon and without the reference run: no NumericsWarning, every rollout
    resolved, and the batch step it prints is the one its stiffest rollout (K2 = 1000) needs."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = readme.split("## Python API", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    code = "\n".join(ln for ln in code.splitlines() if 'rhs="reference"' not in ln and "use_host_devices" not in ln)
    code = code.replace("t_final=20.0", "t_final=0.05").replace("print(", "_print(")
    printed = []
    env = {"_print": lambda *a: printed.append(a)}
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericsWarning)
        exec(compile(code, "README.md", "exec"), env)
    batch = env["batch"]
    assert np.all(batch.summary["max_lam_dt"] <= RK4_STABILITY_BOUND)
    lam = env["sim"].stiffness(gains=env["gains"]).max()
    assert lam * batch.dt <= SAFETY * RK4_STABILITY_BOUND < 2 * lam * batch.dt
    assert f"({batch.dt:.3g})" in readme.split("print(batch.dt)", 1)[1].splitlines()[0]
