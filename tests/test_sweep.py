"""Sweeps: spec semantics and validation, the chunked executor and its store, resume after an
interruption, the outcome classes, and the shipped sweep files in ``sweeps/``.

Compiling one batched configuration costs 10-40 s on a loaded machine, so the
computing tests share a few tiny configurations (t_final 0.3 s, chunks of 2):

- every in-process sweep of (nh,nh), dynamic mode, with the summary settings
  of ``HEADER`` reuses one compiled Simulator (``reuse_compiled_simulators``
  memoises ``jaxmm.studies.sweep.run.make_simulator``; the store, the chunking and the
  resume logic still run unchanged);
- the full-trajectory rollouts that re-derive the summaries, the outcome cases,
  the small-dt stiff case and the kinematic converging case compile once each.

Slow tests (``-m slow``): the same summary check for (nh,h), SIGKILL of a real
``jaxmm sweep`` process, and the quick-start sweep end to end.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmm
from jaxmm import InputError, Simulator, apply_overrides, cli, get_system, scenario, stack
from jaxmm import summaries as S
from jaxmm.controllers.frenet_arm import arm_frenet, frenet_arm_control
from jaxmm.outcomes import OUTCOMES
from jaxmm.studies.sweep import load_spec, parse_spec
from jaxmm.studies.sweep import run as sweep_run
from jaxmm.studies.sweep.store import SweepStore, open_results
from jaxmm.summaries import RK4_STABILITY_BOUND
from jaxmm.systems.base import StepInfo

ROOT = Path(__file__).resolve().parents[1]
SWEEPS_DIR = ROOT / "sweeps"

# The shared configuration of the in-process sweeps (one compile). The summary
# settings are chosen so that the checked metrics are non-trivial: tol (TOL) is
# crossed mid-run by some error (an interior settling time), and tail_start
# puts the rate fit's start between two samples (t_tail = 0.12963 s, dt = 1 ms),
# so which samples enter the fit does not hinge on the last bit of k * dt.
HEADER = """
[sweep]
system = "{system}"
mode = "dynamic"
t_final = 0.3
dt = 1e-3
chunk_size = 2

[summary]
tol = {tol}
tail_start = 0.4321
"""
# (nh,nh): the arm error (Lambda = 8 I) crosses 0.05 at ~0.1 s; (nh,h) moves slowly in 0.3 s and
# its platform error crosses 0.122 at ~0.2 s in half of the runs.
TOL = {"nhnh": 0.05, "nhh": 0.122}


def header(system: str) -> str:
    return HEADER.format(system=system, tol=TOL[system])


# 2 x 2 grid x 2 Monte-Carlo samples = 8 runs in 4 chunks of 2.
BODY = {
    "nhnh": """
[set]
"init.theta_err" = 0.1
"gains.Lambda" = 8.0
"x0.v" = 1.0

[[axis]]
key = "gains.k3"
values = [-2.0, 1.0]

[[axis]]
key = "x0.th1"
lin = [-0.1, 0.1, 2]

[montecarlo]
samples = {samples}
seed = 7

[montecarlo.box]
"init.l" = [-0.3, 0.3]
""",
    "nhh": """
[set]
"init.theta_err" = 0.1

[[axis]]
key = "gains.Kd"
values = [1.0, 3.0]

[[axis]]
key = "x0.th2"
lin = [0.6, 0.75, 2]

[montecarlo]
samples = {samples}
seed = 7

[montecarlo.box]
"init.l" = [-0.3, 0.3]
""",
}
THETA_ERR = 0.1  # the [set] init.theta_err above


def spec_text(system: str, samples: int = 2) -> str:
    return "# test sweep\n" + header(system) + BODY[system].format(samples=samples)


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def run_cli(argv):
    """(exit status, stdout, stderr) of one in-process run of the command line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def sweep_cli(spec_path, out, *extra):
    return run_cli(["sweep", spec_path, "--out", out, "--no-report", "-q", *extra])


def as_runs(ds, spec, name):
    """Metric ``name`` as (n_runs, *trailing dims) (the store's C-order layout flattened back)."""
    v = ds[name].values
    return v.reshape(spec.n_runs, *v.shape[len(spec.dims) :])


def assert_same_results(a, b):
    """Two opened stores hold the same metrics, bit for bit, on the same coordinates."""
    assert set(a.data_vars) == set(b.data_vars)
    for k in a.data_vars:
        assert a[k].dims == b[k].dims and a[k].dtype == b[k].dtype, k
        assert a[k].values.tobytes() == b[k].values.tobytes(), f"{k} differs"
    for c in a.coords:
        np.testing.assert_array_equal(a[c].values, b[c].values)


def marker_indices(out: Path) -> set[int]:
    d = out / "chunks"
    return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


# --- shared compiled simulators -----------------------------------------------------------
_real_make_simulator = sweep_run.make_simulator
_SIMULATORS: dict = {}


def _shared_simulator(spec, dt=None, settings=None, log=None):
    key = (spec.system, spec.mode, spec.t_final, spec.dt, dt, spec.coriolis, spec.correction, spec.summary,
           spec.dtype, spec.rhs)  # fmt: skip
    if key not in _SIMULATORS:
        _SIMULATORS[key] = _real_make_simulator(spec, dt, settings, log)
    return _SIMULATORS[key]


@pytest.fixture(scope="module", autouse=True)
def reuse_compiled_simulators():
    """Sweeps of the same configuration share one Simulator, hence one compile."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep_run, "make_simulator", _shared_simulator)
        yield


@pytest.fixture
def count_chunks(monkeypatch):
    """The chunk indices run_chunk computes (appended in order)."""
    calls, real = [], sweep_run.run_chunk

    def counting(spec, sim, i, *rest):
        calls.append(i)
        return real(spec, sim, i, *rest)

    monkeypatch.setattr(sweep_run, "run_chunk", counting)
    return calls


@pytest.fixture
def no_compute(monkeypatch):
    """Any rollout is a test failure: bad input must be refused before computing."""

    def refuse(*args, **kwargs):
        raise AssertionError("a rollout was computed for bad input")

    monkeypatch.setattr(Simulator, "run", refuse)


def _sweep_fixture(tmp_path_factory, system):
    d = tmp_path_factory.mktemp(f"{system}_sweep")
    spec_path = write(d / f"{system}.toml", spec_text(system))
    out = d / "out"
    t0 = time.perf_counter()
    rc, stdout, stderr = sweep_cli(spec_path, out)
    assert rc == 0, stderr
    return dict(spec_path=spec_path, out=out, spec=load_spec(spec_path), ds=open_results(out), stdout=stdout,
                seconds=time.perf_counter() - t0)  # fmt: skip


@pytest.fixture(scope="module")
def nhnh_sweep(tmp_path_factory):
    return _sweep_fixture(tmp_path_factory, "nhnh")


@pytest.fixture(scope="module")
def nhh_sweep(tmp_path_factory):
    return _sweep_fixture(tmp_path_factory, "nhh")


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
    assert float(frac.sel({"gains.k3": -2.0}).min()) > 0
    assert float(frac.sel({"gains.k3": 1.0}).max()) == 0


# =============================================================================================
# Store layout and the run order as seen in the results
# =============================================================================================
def test_store_layout(nhnh_sweep):
    spec, ds, out = nhnh_sweep["spec"], nhnh_sweep["ds"], nhnh_sweep["out"]
    assert spec.n_runs == 8 and spec.n_chunks == 4
    assert ds["final_error"].dims == ("gains.k3", "x0.th1", "sample", "subsystem")
    assert ds["peak_tau"].dims == ("gains.k3", "x0.th1", "sample", "tau")
    assert ds["outcome"].dims == ("gains.k3", "x0.th1", "sample")
    np.testing.assert_array_equal(ds["gains.k3"].values, [-2.0, 1.0])
    np.testing.assert_array_equal(ds["x0.th1"].values, [-0.1, 0.1])
    np.testing.assert_array_equal(ds["init.l"].values, spec.samples()["init.l"])
    assert ds["init.l"].dims == ("sample",)
    assert list(ds["subsystem"].values) == ["platform", "arm"]
    assert list(ds["tau"].values) == ["tau_R", "tau_L", "tau_1", "tau_w"]
    assert ds.attrs["spec_toml"] == nhnh_sweep["spec_path"].read_text()
    assert (out / "spec.toml").read_text() == nhnh_sweep["spec_path"].read_text()
    assert ds.attrs["complete"] == 1 and ds.attrs["dt_used"] == pytest.approx(1e-3, rel=1e-12)
    assert json.loads(ds.attrs["outcome_names"]) == list(OUTCOMES)
    assert json.loads(ds.attrs["summary_config"])["tol"] == 0.05
    assert marker_indices(out) == {0, 1, 2, 3}
    for i in range(4):
        assert (out / "chunks" / f"{i:06d}").read_text().split() == [str(2 * i), str(2 * i + 2)]
    assert json.loads((out / "COMPLETE").read_text()) == dict(n_runs=8, n_chunks=4)
    assert np.all(ds["outcome"].values >= 0), "a run was left at the store's fill value"
    assert str(out / "results.zarr") in nhnh_sweep["stdout"]


def test_results_follow_the_run_order(nhnh_sweep):
    """Grid x samples in C order (samples last): each run's initial errors match its overrides."""
    spec, ds = nhnh_sweep["spec"], nhnh_sweep["ds"]
    e0 = ds["initial_error"]
    # The platform starts at (l, theta~) = (the run's sample of init.l, 0.1).
    want = np.hypot(ds["init.l"].values, THETA_ERR)
    np.testing.assert_allclose(e0.sel(subsystem="platform").values, np.broadcast_to(want, (2, 2, 2)), rtol=1e-12)
    assert abs(want[0] - want[1]) > 1e-3
    # The arm's start depends on x0.th1 only: equal along k3 and the samples, different along th1.
    arm = e0.sel(subsystem="arm").values
    np.testing.assert_allclose(arm, np.broadcast_to(arm[:1, :, :1], arm.shape), rtol=1e-12)
    assert abs(arm[0, 0, 0] - arm[0, 1, 0]) > 1e-3
    # k3 reaches the gains: the platform errors differ along k3.
    fe = ds["final_error"].sel(subsystem="platform").values
    assert np.all(np.abs(fe[0] - fe[1]) > 1e-6)
    # And the flat order is spec.overrides(i).
    for i in range(spec.n_runs):
        ov = spec.overrides(i)
        k3, th1, smp = np.unravel_index(i, spec.shape)
        assert ov["gains.k3"] == ds["gains.k3"].values[k3] and ov["x0.th1"] == ds["x0.th1"].values[th1]
        assert ov["init.l"] == ds["init.l"].values[smp]


# =============================================================================================
# 2. Resume after an interruption
# =============================================================================================
def test_interrupted_sweep_resumes_to_the_same_store(nhnh_sweep, tmp_path, monkeypatch, count_chunks):
    spec_path, n = nhnh_sweep["spec_path"], nhnh_sweep["spec"].n_chunks
    out = tmp_path / "out"
    real_write, writes = SweepStore.write_chunk, []

    def interrupted_on_third(self, i, metrics):
        writes.append(i)
        if len(writes) == 3:
            raise KeyboardInterrupt  # Ctrl-C while the third chunk is being written
        return real_write(self, i, metrics)

    monkeypatch.setattr(SweepStore, "write_chunk", interrupted_on_third)
    rc, _, err = sweep_cli(spec_path, out)
    assert rc == 130
    assert f"interrupted: 2 of {n} chunks written" in err and "--resume" in err
    # one chunk in flight per host device (jaxmm.host_devices): with two, chunk 3 may be computing too
    assert {0, 1, 2} <= set(count_chunks) <= set(range(2 + len(jax.devices())))
    assert marker_indices(out) == {0, 1} and not (out / "COMPLETE").exists()
    with pytest.raises(InputError, match="incomplete"):
        open_results(out)

    monkeypatch.setattr(SweepStore, "write_chunk", real_write)
    count_chunks.clear()
    rc, _, err = sweep_cli(spec_path, out, "--resume")
    assert rc == 0, err
    assert count_chunks == [2, 3], "finished chunks were recomputed, or missing ones skipped"
    assert (out / "COMPLETE").exists()
    assert_same_results(open_results(out), nhnh_sweep["ds"])

    # Resuming a complete sweep computes nothing and changes nothing.
    count_chunks.clear()
    rc, _, err = sweep_cli(spec_path, out, "--resume")
    assert rc == 0, err
    assert count_chunks == []
    assert_same_results(open_results(out), nhnh_sweep["ds"])


# =============================================================================================
# 3. A killed write is never read as complete
# =============================================================================================
def _scribble_chunk(out: Path, spec, i: int):
    """Overwrite chunk i's data with garbage, as a write killed half-way may leave it."""
    import xarray as xr

    sl = spec.chunk_slice(i)
    flat_ds = xr.open_zarr(out / "results.zarr", consolidated=False)
    garbage = {k: np.full((sl.stop - sl.start, *flat_ds[k].shape[1:]), 12345, flat_ds[k].dtype)
               for k in flat_ds.data_vars}  # fmt: skip
    data = {k: (flat_ds[k].dims, v) for k, v in garbage.items()}
    xr.Dataset(data).to_zarr(out / "results.zarr", region={"run": sl}, consolidated=False)


@pytest.mark.parametrize("damage", ["chunk marker missing", "COMPLETE missing"])
def test_killed_write_is_not_read_as_complete(nhnh_sweep, tmp_path, count_chunks, damage):
    spec = nhnh_sweep["spec"]
    out = tmp_path / "out"
    shutil.copytree(nhnh_sweep["out"], out)
    (out / "COMPLETE").unlink()
    if damage == "chunk marker missing":  # killed after chunk 1's data, before its marker
        (out / "chunks" / "000001").unlink()
        _scribble_chunk(out, spec, 1)
    want_done = 3 if damage == "chunk marker missing" else 4

    with pytest.raises(InputError, match="incomplete") as exc:
        open_results(out)
    assert f"{want_done} of 4 chunks" in str(exc.value) and "--resume" in str(exc.value)
    rc, _, err = run_cli(["report", out])
    assert rc == 2 and err.startswith("jaxmm: error:") and "incomplete" in err
    assert not (out / "report").exists()
    partial = open_results(out, allow_incomplete=True)
    assert partial.attrs["complete"] == 0

    rc, _, err = sweep_cli(nhnh_sweep["spec_path"], out, "--resume")
    assert rc == 0, err
    assert count_chunks == ([1] if damage == "chunk marker missing" else [])
    assert_same_results(open_results(out), nhnh_sweep["ds"])


def test_directory_without_a_sweep(tmp_path):
    with pytest.raises(InputError, match="no sweep here"):
        open_results(tmp_path)
    rc, _, err = run_cli(["report", tmp_path])
    assert rc == 2 and "no sweep here" in err


def _console_script():
    exe = Path(sys.executable).with_name("jaxmm")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "jaxmm.cli"]


@pytest.mark.slow
def test_sigkill_mid_sweep_then_resume(tmp_path, count_chunks):
    """SIGKILL a real `jaxmm sweep` after a few chunks; the store reads as incomplete; --resume finishes it."""
    spec_path = write(tmp_path / "long.toml", spec_text("nhnh", samples=30))  # 120 runs, 60 chunks
    spec = load_spec(spec_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([*_console_script(), "sweep", str(spec_path), "--out", str(out), "--no-report", "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 400
    try:
        while len(marker_indices(out)) < 3:
            assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read()!r}"
            assert time.monotonic() < deadline, "no chunk was written in time"
            time.sleep(0.01)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    done = marker_indices(out)
    assert 3 <= len(done) < spec.n_chunks and not (out / "COMPLETE").exists()
    with pytest.raises(InputError, match="incomplete"):
        open_results(out)
    rc, _, err = run_cli(["report", out])
    assert rc == 2 and "incomplete" in err

    rc, _, err = sweep_cli(spec_path, out, "--resume")
    assert rc == 0, err
    assert sorted(count_chunks) == sorted(set(range(spec.n_chunks)) - done)
    rc, _, err = sweep_cli(spec_path, tmp_path / "reference")
    assert rc == 0, err
    assert_same_results(open_results(out), open_results(tmp_path / "reference"))


# =============================================================================================
# 4. Bad specs: one line naming the file and the key, exit status 2, nothing written
# =============================================================================================
SWEEP = """
[sweep]
system = "nhnh"
t_final = 0.2
chunk_size = 2
"""
AXIS = """
[[axis]]
key = "gains.K2"
values = [1.0, 2.0]
"""


def _axis(key="gains.K2", spec="values = [1.0, 2.0]", extra=""):
    return f'\n[[axis]]\nkey = "{key}"\n{spec}\n{extra}\n'


def _mc(box='"init.l" = [-1.0, 1.0]', head="samples = 3\nseed = 0"):
    return f"\n[montecarlo]\n{head}\n[montecarlo.box]\n{box}\n"


NHH_SWEEP = SWEEP.replace('"nhnh"', '"nhh"')
BAD_SPECS = [
    ("invalid TOML", SWEEP + "[[axis]\nkey = 3\n", ["not valid TOML"]),
    ("unknown top-level key", 'colour = "red"\n' + SWEEP + AXIS, ["unknown key 'colour'", "top level"]),
    ("unknown [sweep] key", SWEEP + "t_end = 3.0\n" + AXIS, ["unknown key 't_end'", "[sweep]"]),
    ("unknown [summary] key", SWEEP + "[summary]\ntolerance = 1e-3\n" + AXIS, ["unknown key 'tolerance'", "summary"]),
    ("unknown [[axis]] key", SWEEP + _axis(extra='scale = "log"'), ["unknown key 'scale'", "axis #1"]),
    ("missing [sweep]", AXIS, ["missing [sweep]"]),
    ("unknown system", SWEEP.replace('"nhnh"', '"abc"') + AXIS, ["[sweep] system", "'abc'"]),
    ("t_final a string", SWEEP.replace("t_final = 0.2", 't_final = "a"') + AXIS, ["[sweep] t_final", "'a'"]),
    ("t_final negative", SWEEP.replace("t_final = 0.2", "t_final = -1.0") + AXIS, ["[sweep] t_final", "positive"]),
    ("chunk_size 1.5", SWEEP.replace("chunk_size = 2", "chunk_size = 1.5") + AXIS, ["[sweep] chunk_size", "integer"]),
    ("relative a string", SWEEP + _axis(extra='relative = "yes"'), ["gains.K2", "relative", "'yes'"]),
    ("lin n = 0", SWEEP + _axis(spec="lin = [0.0, 1.0, 0]"), ["gains.K2", "empty range"]),
    ("lin lo == hi", SWEEP + _axis(spec="lin = [1.0, 1.0, 3]"), ["gains.K2", "empty range", "lo == hi"]),
    ("log lo == hi", SWEEP + _axis(spec="log = [2.0, 2.0, 3]"), ["gains.K2", "empty range"]),
    ("values empty", SWEEP + _axis(spec="values = []"), ["gains.K2", "non-empty"]),
    ("lin not a triple", SWEEP + _axis(spec="lin = [0.0, 1.0]"), ["gains.K2", "[lo, hi, n]"]),
    ("two value kinds", SWEEP + _axis(spec="values = [1.0]\nlin = [0.0, 1.0, 2]"), ["gains.K2", "exactly one"]),
    ("log lo = 0", SWEEP + _axis(spec="log = [0.0, 10.0, 3]"), ["gains.K2", "positive bounds"]),
    ("log hi < 0", SWEEP + _axis(spec="log = [1.0, -10.0, 3]"), ["gains.K2", "positive bounds"]),
    ("gains.Kd on nhnh", SWEEP + _axis("gains.Kd"), ["gains.Kd", "no gain 'Kd'"]),
    ("gains.Lambda_1 on nhh", NHH_SWEEP + _axis("gains.Lambda_1"), ["gains.Lambda_1", "no gain 'Lambda_1'"]),
    ("x0.psi on nhh", NHH_SWEEP + _axis("x0.psi"), ["x0.psi", "no state entry 'psi'"]),
    ("plant.foo", SWEEP + _axis("plant.foo"), ["plant.foo", "no parameter 'foo'"]),
    ("init.foo", SWEEP + _axis("init.foo"), ["init.foo"]),
    ("[set] unknown key", SWEEP + '[set]\n"gains.Kx" = 1.0\n' + AXIS, ["[set]", "gains.Kx"]),
    ("relative init.l", SWEEP + _axis("init.l", extra="relative = true"), ["init.l", "relative"]),
    ("relative gains.Lambda", SWEEP + _axis("gains.Lambda", extra="relative = true"), ["gains.Lambda", "relative"]),
    ("duplicate axis key", SWEEP + AXIS + AXIS, ["gains.K2", "more than once"]),
    ("axis and box share a key", SWEEP + _axis("init.l") + _mc(), ["init.l", "more than once"]),
    ("nothing to sweep", SWEEP, ["nothing to sweep"]),
    ("box lo > hi", SWEEP + _mc('"init.l" = [1.0, -1.0]'), ["init.l", "empty range"]),
    ("box lo == hi", SWEEP + _mc('"init.l" = [1.0, 1.0]'), ["init.l", "empty range"]),
    ("box key unknown", SWEEP + _mc('"x0.foo" = [0.0, 1.0]'), ["x0.foo", "montecarlo"]),
    ("samples = 0", SWEEP + _mc(head="samples = 0"), ["[montecarlo] samples", "positive"]),
    ("seed negative", SWEEP + _mc(head="samples = 3\nseed = -1"), ["[montecarlo] seed"]),
    ('dt = "fast"', SWEEP + 'dt = "fast"\n' + AXIS, ["[sweep] dt", "auto"]),
    ("tail_start = 1", SWEEP + "[summary]\ntail_start = 1.0\n" + AXIS, ["tail_start"]),
]


def _listing(root: Path):
    return sorted((str(p.relative_to(root)), p.read_bytes() if p.is_file() else None) for p in root.rglob("*"))


@pytest.mark.parametrize("text, words", [c[1:] for c in BAD_SPECS], ids=[c[0] for c in BAD_SPECS])
def test_bad_spec_is_refused(tmp_path, no_compute, text, words):
    spec_path = write(tmp_path / "bad.toml", text)
    out = tmp_path / "out"
    rc, stdout, err = sweep_cli(spec_path, out)
    assert rc == 2
    assert err.startswith("jaxmm: error: ") and err.count("\n") == 1, err
    assert str(spec_path) in err, "the message must name the file"
    for w in words:
        assert w in err, f"{w!r} missing from {err!r}"
    assert not out.exists(), "a refused sweep wrote its output directory"
    assert _listing(tmp_path) == [("bad.toml", spec_path.read_bytes())]
    # The library raises the same InputError (the CLI only formats it).
    with pytest.raises(InputError) as exc:
        load_spec(spec_path)
    assert str(spec_path) in str(exc.value)


def test_missing_file_and_directory_are_refused(tmp_path, no_compute):
    for path, words in ((tmp_path / "missing.toml", ["sweep file not found"]),
                        (tmp_path / "adir.toml", ["sweep file not found", "it is a directory"])):  # fmt: skip
        if path.name == "adir.toml":
            path.mkdir()
        rc, _, err = sweep_cli(path, tmp_path / "out")
        assert rc == 2 and err.startswith("jaxmm: error: ") and str(path) in err
        assert all(w in err for w in words), err
        assert not (tmp_path / "out").exists()


def _good_spec(tmp_path):
    return write(tmp_path / "good.toml", SWEEP + AXIS)


def test_out_is_a_file(tmp_path, no_compute):
    spec_path, out = _good_spec(tmp_path), tmp_path / "afile"
    out.write_text("keep me")
    rc, _, err = sweep_cli(spec_path, out)
    assert rc == 2 and err.startswith("jaxmm: error: ") and str(out) in err and "not a directory" in err
    assert out.read_text() == "keep me"


@pytest.mark.parametrize(
    "resume, words",
    [(True, ["holds a different sweep"]), (False, ["already holds a sweep", "--resume"])],
    ids=["different sweep with --resume", "existing sweep without --resume"],
)
def test_out_holding_another_sweep(tmp_path, no_compute, resume, words):
    spec_path, out = _good_spec(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "spec.toml").write_text(SWEEP + _axis(spec="values = [3.0]"))
    before = _listing(out)
    rc, _, err = sweep_cli(spec_path, out, *(["--resume"] if resume else []))
    assert rc == 2 and err.startswith("jaxmm: error: ") and str(out) in err
    assert all(w in err for w in words), err
    if resume:
        assert str(spec_path) in err
    assert _listing(out) == before


def test_out_not_empty_without_a_sweep(tmp_path, no_compute):
    spec_path, out = _good_spec(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc, _, err = sweep_cli(spec_path, out)
    assert rc == 2 and "holds no sweep" in err and str(out) in err
    assert _listing(out) == [("notes.txt", b"mine")]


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
    assert s["first_step"][0] == min(int(k) for k in s["first_step"] if k >= 0), "non-finite is the first flag"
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
                    errors=jnp.array([2.0, 0.1]) * scale, lyapunov=one * scale, stiffness=100.0 * one,
                    saturated=jnp.zeros(n_tau))  # fmt: skip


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


# =============================================================================================
# 6. Spec semantics (no computing)
# =============================================================================================
def test_lin_log_values_axes():
    spec = parse_spec(SWEEP + _axis("gains.K2", "lin = [0.0, 1.0, 5]") + _axis("gains.K1", "log = [1.0, 1000.0, 4]")
                      + _axis("x0.th1", "values = [0.3, -0.1, 2]"), "x.toml")  # fmt: skip
    k2, k1, th1 = spec.axes
    np.testing.assert_allclose(k2.values, [0.0, 0.25, 0.5, 0.75, 1.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(k1.values, [1.0, 10.0, 100.0, 1000.0], rtol=1e-12)
    np.testing.assert_array_equal(th1.values, [0.3, -0.1, 2.0])
    assert (k2.scale, k1.scale, th1.scale) == ("lin", "log", "list")
    assert spec.dims == ("gains.K2", "gains.K1", "x0.th1") and spec.shape == (5, 4, 3) and spec.n_runs == 60
    single = parse_spec(SWEEP + _axis(spec="lin = [3.0, 3.0, 1]"), "x.toml")  # one value: lo == hi is fine
    np.testing.assert_array_equal(single.axes[0].values, [3.0])


def test_relative_axes_multiply_the_baseline():
    text = SWEEP + '[set]\n"gains.K2" = 10.0\n"x0.th2" = 1.2\n' + _axis("gains.K2", extra="relative = true") + _axis(
        "x0.th2", "values = [0.5]", "relative = true") + _axis("params.m1", "values = [2.0]", "relative = true"
    ) + _axis("gains.Lambda_2", "values = [1.5]", "relative = true")  # fmt: skip
    spec = parse_spec(text, "x.toml")
    m1 = float(get_system("nhnh").Params().m1)
    got = [spec.overrides(i) for i in range(spec.n_runs)]
    assert got == [{"gains.K2": 10.0 * f, "x0.th2": 0.6, "params.m1": 2.0 * m1, "gains.Lambda_2": 3.0} for f in (1, 2)]
    b = spec.batch(range(spec.n_runs))
    np.testing.assert_allclose(b["gains"].K2, [10.0, 20.0])
    np.testing.assert_allclose(b["x0"][:, get_system("nhnh").state_names.index("th2")], [0.6, 0.6])
    np.testing.assert_allclose(b["plant"].m1, [2.0 * m1] * 2)
    np.testing.assert_allclose(b["nominal"].m1, [2.0 * m1] * 2)  # params.* sets plant and nominal
    np.testing.assert_allclose(b["gains"].Lambda[:, 1, 1], [3.0, 3.0])
    np.testing.assert_allclose(b["gains"].Lambda[:, 0, 0], [2.0, 2.0])
    # The coordinates stay the factors.
    np.testing.assert_array_equal(spec.coords()["gains.K2"], [1.0, 2.0])


def test_montecarlo_reproducible_per_seed():
    def mc(seed):
        return parse_spec(SWEEP + _mc('"init.l" = [-1.0, 1.0]\n"x0.th1" = [0.1, 0.2]', f"samples = 50\nseed = {seed}"),
                          "x.toml").samples()  # fmt: skip

    a, again, other = mc(3), mc(3), mc(4)
    for k in ("init.l", "x0.th1"):
        np.testing.assert_array_equal(a[k], again[k])
        assert not np.allclose(a[k], other[k])
        assert a[k].shape == (50,)
    assert np.all((a["init.l"] >= -1) & (a["init.l"] < 1)) and np.all((a["x0.th1"] >= 0.1) & (a["x0.th1"] < 0.2))
    assert np.ptp(a["init.l"]) > 1.5  # spread over the box, not a constant


def test_grid_and_samples_in_c_order():
    spec = parse_spec(SWEEP + _axis("gains.K2", "values = [1.0, 2.0]") + _axis("x0.th1", "lin = [0.1, 0.3, 3]")
                      + _mc('"init.l" = [-1.0, 1.0]', "samples = 2\nseed = 5"), "x.toml")  # fmt: skip
    assert spec.dims == ("gains.K2", "x0.th1", "sample") and spec.n_runs == 12
    samples = spec.samples()["init.l"]
    combos = list(itertools.product([1.0, 2.0], np.linspace(0.1, 0.3, 3), range(2)))
    b = spec.batch(range(spec.n_runs))
    th1 = get_system("nhnh").state_names.index("th1")
    for i, (k2, t1, j) in enumerate(combos):
        assert spec.overrides(i) == {"gains.K2": k2, "x0.th1": t1, "init.l": samples[j]}
        assert float(b["gains"].K2[i]) == k2 and float(b["x0"][i, th1]) == t1
        sc = apply_overrides(spec.baseline(), "nhnh", spec.overrides(i))
        np.testing.assert_array_equal(b["x0"][i], sc.x0)


@pytest.mark.parametrize("n_runs, chunk", [(7, 3), (6, 3), (1, 4), (12, 1), (5, 5)])
def test_chunks_cover_every_run_once(n_runs, chunk):
    spec = parse_spec(SWEEP.replace("chunk_size = 2", f"chunk_size = {chunk}")
                      + _axis(spec=f"lin = [1.0, 2.0, {n_runs}]"), "x.toml")  # fmt: skip
    assert spec.n_chunks == math.ceil(n_runs / chunk)
    seen = [r for i in range(spec.n_chunks) for r in range(*spec.chunk_slice(i).indices(n_runs))]
    assert seen == list(range(n_runs))

    class Recorder:
        """Stands in for the Simulator: records the batch, returns each run's K2 as a metric."""

        dt = 1e-3  # the step a Simulator reports (run_chunk records it per run)

        def __init__(self):
            self.batches = []

        def run(self, **batch):
            self.batches.append(batch)
            k2 = np.asarray(batch["gains"].K2)
            return types.SimpleNamespace(
                summary={"outcome": k2, "final_error": np.stack([k2, -k2], axis=1), "max_kl_norm": np.ones_like(k2)}
            )

    sim = Recorder()
    got = np.concatenate([sweep_run.run_chunk(spec, sim, i)["outcome"] for i in range(spec.n_chunks)])
    np.testing.assert_array_equal(got, spec.axes[0].values)  # every run once, in order, padding dropped
    assert all(b["x0"].shape[0] == chunk for b in sim.batches)  # one batch shape: one compile
    last = np.asarray(sim.batches[-1]["gains"].K2)
    n_last = n_runs - (spec.n_chunks - 1) * chunk
    np.testing.assert_array_equal(last[n_last:], last[n_last - 1])  # padded with the last run


# =============================================================================================
# Task 2: the shipped sweeps
# =============================================================================================
SHIPPED = sorted(SWEEPS_DIR.glob("*.toml"))
EXPECTED_SWEEPS = {"quickstart", "paper_nhh", "paper_nhnh", "roa_platform_line", "roa_pendulum",
                   "rates_samson_k2_k3", "nhnh_K2_vs_Kmax"}  # fmt: skip


def test_shipped_sweeps_present():
    assert EXPECTED_SWEEPS <= {p.stem for p in SHIPPED}


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_sweep_parses_and_says_what_it_answers(path):
    spec = load_spec(path)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# ") and len(lines[0]) > 20, "the file must open with a comment saying its question"
    assert spec.description
    assert spec.n_runs <= 1000 and spec.chunk_size <= 256  # sensible sizes for a 2-core machine
    dt = spec.dt_max if spec.dt == "auto" else spec.dt  # with "auto", dt_max bounds the step count from below
    steps = math.ceil(spec.t_final / dt - 1e-9)
    assert spec.n_runs * steps <= 2e7, "too many rollout-steps for a shipped sweep"


def test_shipped_sweeps_sweep_what_they_say():
    keys = {p.stem: load_spec(p) for p in SHIPPED}
    assert [a.key for a in keys["roa_platform_line"].axes] == ["init.l", "init.theta_err"]
    assert [a.key for a in keys["roa_pendulum"].axes] == ["x0.th1", "x0.th2"]
    assert [a.key for a in keys["rates_samson_k2_k3"].axes] == ["gains.k2", "gains.k3"]
    k2 = keys["nhnh_K2_vs_Kmax"]
    assert k2.system == "nhnh" and k2.axes[0].key == "gains.K2" and k2.axes[0].scale == "log"
    assert k2.axes[0].values.min() < 3.2649191**2 / 2 < k2.axes[0].values.max()  # spans Kmax^2/2 (MODEL.md 8)
    assert k2.axes[1].key.startswith("gains.Lambda")


@pytest.mark.slow
def test_quickstart_end_to_end(tmp_path):
    out = tmp_path / "qs"
    t0 = time.perf_counter()
    proc = subprocess.run([*_console_script(), "sweep", str(SWEEPS_DIR / "quickstart.toml"), "--out", str(out),
                           "--no-report", "-q"], capture_output=True, text=True, timeout=300)  # fmt: skip
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr
    ds = open_results(out)
    assert ds.attrs["complete"] == 1
    words = {OUTCOMES[int(c)] for c in ds["outcome"].values.ravel()}
    assert words <= {"converged", "not converged in time"}, words
    assert np.all(ds["max_lam_dt"].values < RK4_STABILITY_BOUND)
    assert seconds < 60, f"quickstart took {seconds:.0f} s (compile included); it must stay under a minute"
