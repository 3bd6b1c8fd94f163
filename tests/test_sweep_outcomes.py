"""Sweeps' outcomes: the store's summaries equal those re-derived from full trajectories, and each outcome class
(converged, diverged, left Frenet validity, singular, numerically unresolved) is what the physics says.

Slow (``-m slow``): the summary check for (nh,h).
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sweep_support import _axis, as_runs, header, sweep_cli, write

import jaxmm
from jaxmm import Simulator, apply_overrides, get_system, scenario, stack
from jaxmm import summaries as S
from jaxmm.controllers.frenet_arm import arm_frenet, frenet_arm_control
from jaxmm.outcomes import OUTCOMES
from jaxmm.studies.sweep.store import open_results
from jaxmm.summaries import RK4_STABILITY_BOUND
from jaxmm.systems.base import StepInfo

pytestmark = pytest.mark.usefixtures("reuse_compiled_simulators")


# =============================================================================================
# 1. The store's summaries equal those re-derived from full trajectories
# =============================================================================================
def _arm_matrix_fn(system):
    """x -> the matrix whose spectral norm the diagnostics track: K_l (nh,nh) or J (nh,h)."""
    sys_ = get_system(system)

    if system == "nhnh":

        def fn(x, gains, nominal, task):
            return frenet_arm_control(x[3:7], nominal, task.arm_path, gains.Lambda)[2]

    else:

        def fn(x, gains, nominal, task):
            return sys_.arm_errors(x[3:6], x[11], nominal, task)[1]

    return fn


def _trajectory_fixture(sweep):
    spec = sweep["spec"]
    sim = Simulator(spec.system, t_final=spec.t_final, dt=spec.dt, mode=spec.mode, save_dt=spec.dt,
                    coriolis=spec.coriolis, correction=spec.correction, summary=spec.summary)  # fmt: skip
    assert sim.save_every == 1 and sim.n_save == sim.n_steps  # every step's start state, plus the end state
    batch = spec.batch(range(spec.n_runs))
    res = sim.run(**batch)
    sig = sim.signals(res)
    over_time = jax.vmap(_arm_matrix_fn(spec.system), in_axes=(0, None, None, None))
    # each run carries its own task where the runs differ in it (here: the requested start's Frenet margin)
    mats = jax.jit(jax.vmap(over_time, in_axes=(0, 0, 0, 0 if spec.task_varies else None)))(
        jnp.asarray(res.state), res.inputs["gains"], res.inputs["nominal"], res.inputs["task"]
    )
    return dict(sim=sim, res=res, sig=sig, mats=np.asarray(mats))


@pytest.fixture(scope="module")
def nhnh_trajectories(nhnh_sweep):
    return _trajectory_fixture(nhnh_sweep)


@pytest.fixture(scope="module")
def nhh_trajectories(nhh_sweep):
    return _trajectory_fixture(nhh_sweep)


def _error_norms(system, sig):
    """(B, n + 1, 2) path-following error norms (platform, arm) from the saved signals."""
    platform = np.hypot(sig["l"], sig["theta_err"])
    if system == "nhnh":
        arm = np.hypot(sig["l_m"], sig["theta_m_err"])  # ||xi_m||
    else:
        arm = np.sqrt(sig["e_x"] ** 2 + sig["e_y"] ** 2 + sig["e_z"] ** 2 + sig["e_s"] ** 2)  # ||(e_p, e_s)||
    return np.stack([platform, arm], axis=-1)


def _settling(e, t, tol):
    """The time from which on every sample is within tol (0: always; the horizon: not at the end)."""
    above = ~(e <= tol)
    if not above.any():
        return 0.0
    if above[-1]:
        return t[-1]
    return t[np.flatnonzero(above)[-1] + 1]


def _rate(e, t, t_tail, floor):
    """Minus the least-squares slope of log e over the tail (samples above the round-off floor)."""
    m = (t >= t_tail) & (e > floor) & np.isfinite(e)
    if m.sum() < 3:
        return np.nan
    return -np.polyfit(t[m], np.log(e[m]), 1)[0]


@pytest.mark.parametrize("system", ["nhnh", pytest.param("nhh", marks=pytest.mark.slow)])
def test_summaries_match_full_trajectories(system, request):
    sweep = request.getfixturevalue(f"{system}_sweep")
    traj = request.getfixturevalue(f"{system}_trajectories")
    spec, ds, sim, res, sig = sweep["spec"], sweep["ds"], traj["sim"], traj["res"], traj["sig"]
    cfg, dt, n = spec.summary, sim.dt, sim.n_steps
    t = np.arange(n + 1) * dt
    t_tail = cfg.tail_start * n * dt
    err = _error_norms(system, sig)
    assert np.all(np.isfinite(err))
    store = {k: as_runs(ds, spec, k) for k in ds.data_vars}

    # The two sides are different compiled programs (a batch of 2 summarised in-scan
    # vs a batch of 8 saving every step) doing the same float64 arithmetic, so they
    # agree to round-off (observed ~1e-15 relative), not bit for bit: rtol 1e-9.
    close = dict(rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(store["initial_error"], err[:, 0], **close)
    np.testing.assert_allclose(store["final_error"], err[:, -1], **close)  # the end state is summarised too
    np.testing.assert_allclose(store["peak_error"], err.max(axis=1), **close)

    # Settling: no sample within 1e-9 (relative) of tol, so both sides decide every
    # comparison alike; the times are then whole steps and must agree exactly.
    assert np.all(np.abs(err - cfg.tol) > 1e-9 * cfg.tol)
    settle = np.array([[_settling(err[b, :, j], t, cfg.tol) for j in range(2)] for b in range(spec.n_runs)])
    np.testing.assert_allclose(store["settling_time"], settle, rtol=0, atol=1e-12)
    assert np.any((settle > 0) & (settle < t[-1])), "no interior settling time: the check would be weak"

    # Rate: the accumulator's normal equations vs numpy's least squares over the
    # same samples (about 170, t >= t_tail, error above log_floor): rtol 1e-7.
    rate = np.array([[_rate(err[b, :, j], t, t_tail, cfg.log_floor) for j in range(2)] for b in range(spec.n_runs)])
    assert np.all(np.isfinite(rate))
    np.testing.assert_allclose(store["rate"], rate, rtol=1e-7, atol=1e-9)

    # Lyapunov increases: V_{k+1} - V_k > lyapunov_tol (1 + |V_k|), counted over the n
    # steps and divided by n. No step lies within 1e-12 (relative) of the threshold, so
    # round-off cannot flip a count and the fractions must be equal.
    V = sig["lyapunov"]
    dV, thr = np.diff(V, axis=1), cfg.lyapunov_tol * (1.0 + np.abs(V[:, :-1]))
    assert np.all(np.abs(dV - thr) > 1e-12 * (1.0 + np.abs(V[:, :-1])))
    np.testing.assert_array_equal(store["lyapunov_increase_fraction"], (dV > thr).sum(axis=1) / n)
    np.testing.assert_allclose(store["lyapunov0"], V[:, 0], rtol=1e-12)
    np.testing.assert_allclose(store["lyapunov_peak_increase"], dV.max(axis=1), rtol=1e-6, atol=1e-12)

    # ||K_l|| (nh,nh) or ||J|| (nh,h): the closed-form norm of the diagnostics vs an SVD.
    kl_norm = np.linalg.svd(traj["mats"], compute_uv=False)[..., 0].max(axis=1)
    np.testing.assert_allclose(store["max_kl_norm"], kl_norm, rtol=1e-9)
    # Peak torques: the torque at every step start and at the end state is saved here.
    np.testing.assert_allclose(store["peak_tau"], np.abs(res.tau).max(axis=1), **close)
    np.testing.assert_allclose(store["min_margin_platform"], sig["margin_platform"].min(axis=1), **close)
    if system == "nhnh":
        np.testing.assert_allclose(store["min_margin_arm"], sig["margin_arm"].min(axis=1), **close)

    # Saving every step changes nothing in the summaries themselves.
    np.testing.assert_array_equal(store["outcome"], res.summary["outcome"])
    for k in ("final_error", "peak_error", "rate", "max_lam_dt"):
        np.testing.assert_allclose(store[k], res.summary[k], rtol=1e-9, atol=1e-12)


def test_nhnh_sweep_has_lyapunov_increases(nhnh_sweep):
    """With k3 = -2 (k3 > 1/2 violated) V rises once the velocity error has decayed (the platform
    starts at the reference speed v = 1, so that error is small), so the count above is exercised."""
    frac = nhnh_sweep["ds"]["lyapunov_increase_fraction"]
    assert float(frac.sel(gains_k3=-2.0).min()) > 0
    assert float(frac.sel(gains_k3=1.0).max()) == 0


# =============================================================================================
# 5. Outcome classes on hand-made cases
# =============================================================================================
ARM_CENTRE, ARM_RADIUS = np.array([1.0, 0.6]), 0.25
FRENET_TOL = 0.05  # Simulator(frenet_tol=...): 1 - c l at or below this counts as Frenet validity lost


def tip_at(target, th1=0.2):
    """(th1, th2, th3) of the pendulum with its tip at ``target`` in (x_b, z_b) (two-link IK for links 2, 3)."""
    p = get_system("nhnh").Params()
    l1, l2, l3 = float(p.l1), float(p.l2), float(p.l3)
    d = np.asarray(target) - l1 * np.array([np.cos(th1), np.sin(th1)])
    r = np.linalg.norm(d)
    th3 = np.arccos((r**2 - l2**2 - l3**2) / (2 * l2 * l3))
    phi2 = np.arctan2(d[1], d[0]) - np.arctan2(l3 * np.sin(th3), l2 + l3 * np.cos(th3))
    return th1, phi2 - th1, th3


FRENET_TIP = tip_at(ARM_CENTRE + [0.01, 0.0])  # the tip 1 cm from the circle's centre
OUTCOME_CASES = {
    "paper": {},
    "K1 negative": {"gains.K1": -50.0},
    "singular K_l": {"x0.th1": 0.0, "x0.th2": 0.0},
    "tip 1 cm from the circle's centre": dict(zip(("x0.th1", "x0.th2", "x0.th3"), FRENET_TIP, strict=True)),
    "K2 = 1e4 at dt = 1e-3": {"gains.K2": 1e4},
}


@pytest.fixture(scope="module")
def outcomes():
    """Summaries (one dict per case) of the hand-made cases: (nh,nh), dynamic, 0.3 s at dt = 1e-3."""
    base = scenario("nhnh")
    scs = [apply_overrides(base, "nhnh", ov) for ov in OUTCOME_CASES.values()]
    sim = Simulator("nhnh", t_final=0.3, dt=1e-3, frenet_tol=FRENET_TOL)
    res = sim.run(x0=jnp.stack([s.x0 for s in scs]), gains=stack([s.gains for s in scs]))
    out = {}
    for b, name in enumerate(OUTCOME_CASES):
        out[name] = {k: v[b] for k, v in res.summary.items()}
        out[name]["first_step"] = res.diagnostics.first_step[b]
        out[name]["word"] = OUTCOMES[int(out[name]["outcome"])]
    return out


def test_paper_case_is_unflagged(outcomes):
    s = outcomes["paper"]
    assert s["word"] == "not converged in time" and int(s["flags"]) == 0
    assert s["max_lam_dt"] < RK4_STABILITY_BOUND
    assert s["min_margin_arm"] > FRENET_TOL  # the paper start is far from the band


def test_negative_lambda_diverges_in_a_sweep(tmp_path):
    """Lambda = -10 I: xi_m grows like exp(10 t); the arm error ends far above its start, states finite.

    Run through the store (the shared compiled configuration, default frenet_tol = 0):
    the tip passes close to the circle's centre on the way, which the band of the
    ``outcomes`` fixture would (rightly) call "left Frenet validity".
    """
    text = header("nhnh") + _axis("gains.Lambda", "values = [-10.0, 2.0]")
    spec_path = write(tmp_path / "div.toml", text)
    rc, _, err = sweep_cli(spec_path, tmp_path / "out")
    assert rc == 0, err
    ds = open_results(tmp_path / "out")
    words = [OUTCOMES[int(c)] for c in ds["outcome"].values]
    assert words == ["diverged", "not converged in time"]
    e0, e1 = ds["initial_error"].values[0], ds["final_error"].values[0]
    assert int(ds["flags"].values[0]) == 0 and e1[1] > 10 * e0[1]


def test_negative_K1_diverges(outcomes):
    """K1 = -50: the platform velocity loop is unstable and the state blows up (non-finite at ~0.18 s).

    Before the blow-up |lambda dt| stays ~1.98 (< 2.78: RK4 resolves the motion; at
    dt = 5e-4 the same run is classed "diverged"), so the cause met first is
    divergence. The outcome must be "diverged", not "numerically unresolved".
    """
    s = outcomes["K1 negative"]
    assert s["first_step"][0] >= 0, "expected a non-finite state"
    # On the way to NaN the state is thrown about and passes det K_l = 0 (the singular flag, raised between
    # steps); that comes after the errors blew up, so it is a consequence and the class stays "diverged".
    assert s["first_step"][0] == min(int(k) for k in s["first_step"][:3] if k >= 0), "non-finite comes first"
    assert s["word"] == "diverged", (s["word"], float(s["max_lam_dt"]))


def test_singular_pendulum_start(outcomes):
    """th1 = th2 = 0: u2 moves neither th2 (a2 sin th1) nor th3 (a3 sin th2 cos th1), so K_l is singular."""
    s = outcomes["singular K_l"]
    assert s["word"] == "singular K_l/J"
    assert s["min_rcond"] < 1e-6 and s["first_step"][3] == 0


def test_tip_near_the_arm_circle_centre_leaves_frenet_validity(outcomes):
    """Frenet validity of the arm: 1 - c l_m with c = -4 (clockwise circle, radius 0.25).

    The circle's projection is along the ray from the centre, so l_m >= -R and
    1 - c l_m = |tip - centre| / R: it vanishes only at the centre, and a tip
    "beyond" the centre is projected to the other side (never l_m < -R). A start
    1 cm from the centre has margin 0.04, inside the band frenet_tol = 0.05.
    """
    q_r = jnp.array([*FRENET_TIP, 0.0])
    fr = arm_frenet(q_r, get_system("nhnh").Params(), scenario("nhnh").task.arm_path)
    assert float(fr.l) == pytest.approx(0.01 - ARM_RADIUS, abs=1e-12)
    assert float(fr.margin) == pytest.approx(0.01 / ARM_RADIUS, abs=1e-12)
    beyond = ARM_CENTRE + [-0.03, -0.04]  # 5 cm past the centre, seen from the path point to the upper right
    fr = arm_frenet(jnp.array([*tip_at(beyond), 0.0]), get_system("nhnh").Params(), scenario("nhnh").task.arm_path)
    assert float(fr.l) == pytest.approx(0.05 - ARM_RADIUS, abs=1e-12) and float(fr.margin) == pytest.approx(0.2)
    s = outcomes["tip 1 cm from the circle's centre"]
    assert s["word"] == "left Frenet validity"
    assert s["first_step"][2] == 0 and s["min_margin_arm"] <= FRENET_TOL


def test_stiff_gain_at_large_dt_is_unresolved(outcomes):
    s = outcomes["K2 = 1e4 at dt = 1e-3"]
    assert s["max_lam_dt"] > RK4_STABILITY_BOUND
    assert s["word"] == "numerically unresolved"


def test_stiff_gain_in_a_sweep_is_unresolved_not_diverged(tmp_path):
    """Through the store: the K2 = 1e4 run is "numerically unresolved", the K2 = 100 run is resolved."""
    spec_path = write(tmp_path / "stiff.toml", header("nhnh") + _axis(spec="values = [100.0, 1e4]"))
    rc, _, err = sweep_cli(spec_path, tmp_path / "out")
    assert rc == 0, err
    ds = open_results(tmp_path / "out")
    words = [json.loads(ds.attrs["outcome_names"])[int(c)] for c in ds["outcome"].values]
    assert words == ["not converged in time", "numerically unresolved"]
    lam = ds["max_lam_dt"].values
    assert lam[0] < RK4_STABILITY_BOUND < lam[1]


def test_stiff_gain_at_small_dt_is_resolved():
    """The same K2 = 1e4 at dt = 1e-5 (|lambda dt| ~ 2): resolved, finite, not diverged."""
    sc = apply_overrides(scenario("nhnh"), "nhnh", {"gains.K2": 1e4})
    res = Simulator("nhnh", t_final=0.01, dt=1e-5).run(x0=sc.x0, gains=sc.gains)
    s = res.summary
    assert s["max_lam_dt"] < RK4_STABILITY_BOUND
    assert OUTCOMES[int(s["outcome"])] not in ("numerically unresolved", "diverged")
    assert int(s["flags"]) == 0 and np.all(np.isfinite(res.state))


def test_kinematic_arm_only_converges():
    """Platform on its line, ideal arm loop xi_m dot = -Lambda xi_m with Lambda = 10 I, for 1 s."""
    sc = apply_overrides(scenario("nhnh"), "nhnh", {"init.l": 0.0, "init.theta_err": 0.0, "gains.Lambda": 10.0})
    cfg = S.SummaryConfig()
    res = Simulator("nhnh", t_final=1.0, dt=1e-3, mode="kinematic", summary=cfg).run(x0=sc.x0, gains=sc.gains)
    s = res.summary
    assert OUTCOMES[int(s["outcome"])] == "converged"
    e0 = s["initial_error"][1]
    assert s["final_error"][0] == 0.0 and s["final_error"][1] < 1e-5
    assert s["final_error"][1] == pytest.approx(e0 * math.exp(-10.0), rel=1e-6)  # RK4 error (10 dt)^5/120 per step
    assert s["rate"][1] == pytest.approx(10.0, rel=1e-6) and np.isnan(s["rate"][0])  # platform: no error to fit
    assert abs(s["settling_time"][1] - math.log(e0 / cfg.tol) / 10.0) <= 2e-3
    assert s["lyapunov_increase_fraction"] == 0.0


def _info(scale, n_tau=4):
    """A StepInfo whose every field is ``scale`` times a healthy value (NaN: a blown-up state)."""
    one = jnp.array(1.0)
    return StepInfo(tau=jnp.full(n_tau, 5.0) * scale, zeta_r=jnp.zeros(4), margin_platform=one * scale,
                    margin_arm=0.7 * one * scale, rcond=0.04 * one * scale, kl_norm=3.0 * one * scale,
                    det=-0.04 * one * scale, errors=jnp.array([2.0, 0.1]) * scale, lyapunov=one * scale,
                    stiffness=100.0 * one, saturated=jnp.zeros(n_tau))  # fmt: skip


def test_state_blowing_up_in_one_step_is_diverged():
    """A state that is finite, then NaN at the next step (every by-product NaN with it), diverged.

    NaN rcond and NaN margins are not a singularity met nor a Frenet margin
    crossed; the only cause is the non-finite state, so the class is "diverged".
    """
    cfg = S.SummaryConfig()
    kw = dict(dt=1e-3, t_tail=0.0, cfg=cfg, singular_tol=1e-6, frenet_tol=0.0)
    acc = S.init(4, jnp.float64)
    x = jnp.ones(11)
    acc = S.update(acc, 0, x, _info(1.0), **kw)
    acc = S.update(acc, 1, 2 * x, _info(2.0), **kw)
    acc = S.update(acc, 2, x * jnp.nan, _info(jnp.nan), **kw)
    out = S.finalize(acc, dt=1e-3, n_steps=2, cfg=cfg)
    assert int(out["flags"]) & jaxmm.outcomes.FLAG_NONFINITE
    assert OUTCOMES[int(out["outcome"])] == "diverged", OUTCOMES[int(out["outcome"])]
