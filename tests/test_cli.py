"""The ``jaxmm simulate`` command line: output files, figures, run.json, input errors.

Runs are in-process (``jaxmm.cli.main``) and short (t_final 0.2 s); each run
compiles its rollout once (~5-8 s), so the runs are module-scoped fixtures
shared by the tests that read their outputs. One test runs the installed
console script in a subprocess.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import jaxmm
from jaxmm import cli
from jaxmm.io import write_atomic
from jaxmm.outcomes import OUTCOMES

T_FINAL = 0.2
PLATFORM_FIGS = ["platform_xy.png", "platform_l.png", "platform_theta.png", "torques.png"]
FIGS = {
    "nhh": ["errors.png", "ee_errors.png", *PLATFORM_FIGS],
    "nhnh": ["errors.png", "tip_errors.png", "arm_frenet_errors.png", *PLATFORM_FIGS],
}
SIGNALS = {
    "nhh": ["l", "theta_err", "s_platform", "margin_platform", "e_x", "e_y", "e_z", "e_s", "E", "V1", "V_E",
            "lyapunov"],
    "nhnh": ["l", "theta_err", "s_platform", "margin_platform", "l_m", "theta_m_err", "s_m", "margin_arm", "e_x",
             "e_z", "E", "V1", "V_E", "lyapunov", "kl_norm"],
}  # fmt: skip


def run_cli(argv):
    """(exit status, stdout, stderr) of one in-process run."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def simulate_args(system, out, *extra):
    return ["simulate", "--system", system, "--scenario", "paper", "--t-final", str(T_FINAL), "--out", str(out),
            *extra]  # fmt: skip


@pytest.fixture(scope="module")
def nhh_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nhh") / "run"  # does not exist yet: the CLI creates it
    results, real_run = [], jaxmm.Simulator.run

    def recording(self, *args, **kwargs):
        results.append(real_run(self, *args, **kwargs))
        return results[-1]

    with pytest.MonkeyPatch.context() as mp:  # keep the Result, to replay it without recompiling
        mp.setattr(jaxmm.Simulator, "run", recording)
        rc, stdout, stderr = run_cli(simulate_args("nhh", out))
    return dict(system="nhh", out=out, rc=rc, stdout=stdout, stderr=stderr, overrides=[], results=results)


@pytest.fixture(scope="module")
def nhnh_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nhnh")  # exists (empty): the CLI writes into it
    sets = ["x0.th1=0.2", "gains.K2=10", "gains.Lambda=2,3"]
    extra = [a for s in sets for a in ("--set", s)]
    rc, stdout, stderr = run_cli(simulate_args("nhnh", out, *extra))
    return dict(system="nhnh", out=out, rc=rc, stdout=stdout, stderr=stderr, overrides=sets)


@pytest.fixture(scope="module", params=["nhh", "nhnh"])
def run(request, nhh_run, nhnh_run):
    return nhh_run if request.param == "nhh" else nhnh_run


def load_npz(path):
    with np.load(path, allow_pickle=False) as data:  # no pickled objects: names are plain string arrays
        return {k: data[k] for k in data.files}


def expected_x0(system, overrides=()):
    sys_ = jaxmm.get_system(system)
    x0 = np.array(sys_.paper_state(), dtype=float)
    for item in overrides:
        key, value = item.split("=")
        if key.startswith("x0."):
            x0[sys_.state_names.index(key[3:])] = float(value)
    return x0


# --- successful runs --------------------------------------------------------------------------
def test_run_succeeds_and_reports(run):
    assert run["rc"] == 0, run["stderr"]
    out, stdout = run["out"], run["stdout"]
    assert f"trajectory: {out / 'trajectory.npz'}" in stdout
    for name in FIGS[run["system"]]:
        assert str(out / name) in stdout
    summary = [line for line in stdout.splitlines() if line.startswith("diagnostics:")]
    assert len(summary) == 1 and "peak |tau|" in summary[0]
    assert "compiling" in run["stderr"] and " s" in run["stderr"]  # progress with elapsed seconds on stderr


def test_trajectory_contents(run):
    system = jaxmm.get_system(run["system"])
    d = load_npz(run["out"] / "trajectory.npz")
    n = round(T_FINAL / 0.01) + 1
    assert d["t"].shape == (n,)
    assert d["t"][0] == 0.0 and d["t"][-1] == pytest.approx(T_FINAL, rel=1e-12)
    assert np.allclose(np.diff(d["t"]), 0.01)
    assert d["state"].shape == (n, system.n_x)
    assert d["tau"].shape == (n, len(system.tau_names))
    assert list(d["state_names"]) == list(system.state_names)
    assert list(d["tau_names"]) == list(system.tau_names)
    for name in SIGNALS[run["system"]]:
        assert name in d, name
        assert d[name].shape[0] == n, name
        assert np.all(np.isfinite(d[name])), name
    assert np.all(np.isfinite(d["state"])) and np.all(np.isfinite(d["tau"]))
    # The run starts from the paper's initial state (with the --set x0.* overrides).
    np.testing.assert_array_equal(d["state"][0], expected_x0(run["system"], run["overrides"]))
    assert not np.allclose(d["state"][-1], d["state"][0])  # it moved
    assert np.any(d["tau"] != 0.0)  # dynamic mode: torques applied


def test_nhh_initial_error_matches_spec(nhh_run):
    # docs/model.md section 2: the printed q_r(0) is within 5.1e-6 of Pi(0), off only in z.
    d = load_npz(nhh_run["out"] / "trajectory.npz")
    e0 = np.array([d["e_x"][0], d["e_y"][0], d["e_z"][0]])
    assert 0 < np.linalg.norm(e0) < 5.1e-6
    assert abs(e0[0]) < 1e-12 and abs(e0[1]) < 1e-12


def test_override_shows_in_state_and_run_json(nhnh_run):
    d = load_npz(nhnh_run["out"] / "trajectory.npz")
    th1 = list(d["state_names"]).index("th1")
    assert d["state"][0, th1] == 0.2
    info = json.loads((nhnh_run["out"] / "run.json").read_text())
    assert info["overrides"] == nhnh_run["overrides"]
    assert info["gains"]["K2"] == 10.0  # the gains the rollout actually used
    assert info["gains"]["K1"] == 100.0  # untouched gains keep the paper values
    assert info["gains"]["Lambda"] == [[2.0, 0.0], [0.0, 3.0]]
    assert info["x0"]["th1"] == 0.2


def _strict_json(path):
    def bad_constant(name):
        raise AssertionError(f"non-standard JSON constant {name} in {path}")

    return json.loads(Path(path).read_text(), parse_constant=bad_constant)


def test_run_json(run):
    system = jaxmm.get_system(run["system"])
    info = _strict_json(run["out"] / "run.json")
    assert info["system"] == run["system"]
    assert info["mode"] == "dynamic" and info["scenario"] == "paper" and info["coriolis"] == "christoffel"
    assert info["overrides"] == run["overrides"]
    assert info["t_final"] == T_FINAL
    assert info["dt_requested"] == 1e-3 and info["dt_used"] == pytest.approx(1e-3)
    assert info["save_interval"] == pytest.approx(0.01)
    assert set(info["versions"]) >= {"jaxmm", "jax", "numpy"}
    assert info["versions"]["jaxmm"] == jaxmm.__version__
    diag = info["diagnostics"]
    assert isinstance(diag["flags"], list)
    assert list(diag["peak_tau"]) == list(system.tau_names)
    for key in ("min_margin_platform", "min_rcond", "max_kl_norm"):
        assert isinstance(diag[key], float), key
    assert diag["matrix"] == {"nhh": "J", "nhnh": "K_l"}[run["system"]]
    # peak |tau| covers every step, so it bounds the saved torques.
    tau = load_npz(run["out"] / "trajectory.npz")["tau"]
    peaks = np.array(list(diag["peak_tau"].values()))
    assert np.all(peaks >= np.abs(tau).max(axis=0) - 1e-12)
    assert info["files"]["figures"] == FIGS[run["system"]]
    assert info["summary"]["outcome"] in OUTCOMES
    assert set(info["summary"]["final_error"]) == {"platform", "arm"}
    assert f"outcome: {info['summary']['outcome']}" in run["stdout"]


def test_figures_are_images(run):
    for name in FIGS[run["system"]]:
        path = run["out"] / name
        assert path.is_file(), name
        img = matplotlib.image.imread(path)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, (name, img.shape)
        assert float(np.std(img[..., :3])) > 0.01, f"{name} looks blank"


def test_no_temporary_files_left(run):
    leftovers = [p.name for p in run["out"].iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]
    assert leftovers == []
    assert sorted(p.name for p in run["out"].iterdir()) == sorted(["trajectory.npz", "run.json", *FIGS[run["system"]]])


def test_kinematic_mode_and_step_plan(tmp_path):
    out = tmp_path / "kin"
    rc, _, err = run_cli(simulate_args("nhh", out, "--mode", "kinematic", "--coriolis", "alternative",
                                       "--dt", "0.0035", "--save-dt", "0.05"))  # fmt: skip
    assert rc == 0, err
    d = load_npz(out / "trajectory.npz")
    info = json.loads((out / "run.json").read_text())
    assert info["mode"] == "kinematic" and info["coriolis"] == "alternative"
    # dt is an upper bound: 58 steps of 0.2/58 s keep the horizon exactly.
    assert info["dt_requested"] == 0.0035
    assert info["n_steps"] == 58 and info["dt_used"] == pytest.approx(T_FINAL / 58, rel=1e-12)
    assert d["t"][-1] == pytest.approx(T_FINAL, rel=1e-12)
    assert len(d["t"]) == info["n_saved"]
    assert np.allclose(np.diff(d["t"]), info["save_interval"])
    np.testing.assert_array_equal(d["tau"], 0.0)  # kinematic mode computes no torques
    system = jaxmm.get_system("nhh")
    nq = len(system.q_names)
    x0 = expected_x0("nhh")
    np.testing.assert_array_equal(d["state"][0, :nq], x0[:nq])
    assert np.any(d["state"][0, nq : nq + len(system.zeta_names)] != 0.0)  # velocities start at zeta_r
    for name in FIGS["nhh"]:  # every figure but the torques: kinematic mode has none to draw
        assert (out / name).is_file() == (name != "torques.png")
    assert "torques.png" not in info["files"]["figures"]


# --- rejected input ---------------------------------------------------------------------------
BAD = [
    # (id, arguments replacing the defaults, words the message must contain, from argparse)
    ("unknown-system", ["--system", "nhx"], ["nhx"], True),
    ("unknown-mode", ["--mode", "static"], ["static"], True),
    ("unknown-scenario", ["--scenario", "paperz"], ["paperz"], True),
    ("unknown-coriolis", ["--coriolis", "euler"], ["euler"], True),
    ("non-number-dt", ["--dt", "fast"], ["--dt", "fast"], True),
    ("unknown-gain", ["--set", "gains.Kd=1"], ["gains.Kd"], False),  # Kd is an (nh,h) gain only
    ("unknown-state", ["--set", "x0.phi=0.1"], ["x0.phi"], False),
    ("unknown-group", ["--set", "gain.K2=1"], ["gain.K2"], False),
    ("unknown-param", ["--set", "plant.mass=1"], ["plant.mass"], False),
    ("malformed-value", ["--set", "gains.K2=ten"], ["gains.K2", "ten"], False),
    ("malformed-lambda", ["--set", "gains.Lambda=1,2,3"], ["gains.Lambda"], False),
    ("missing-equals", ["--set", "gains.K2"], ["gains.K2", "KEY=VALUE"], False),
    ("zero-dt", ["--dt", "0"], ["--dt"], False),
    ("negative-dt", ["--dt", "-0.001"], ["--dt"], False),
    ("zero-t-final", ["--t-final", "0"], ["--t-final"], False),
    ("negative-t-final", ["--t-final", "-1"], ["--t-final"], False),
    ("nan-t-final", ["--t-final", "nan"], ["--t-final"], False),
    ("zero-save-dt", ["--save-dt", "0"], ["--save-dt"], False),
]


@pytest.fixture
def no_compute(monkeypatch):
    """Make any rollout fail loudly: rejected input must be refused before computing."""

    def fail(*args, **kwargs):
        raise AssertionError("a rollout was started for rejected input")

    monkeypatch.setattr(jaxmm.Simulator, "run", fail)


def _args_with(tmp_out, replace):
    base = {"--system": "nhnh", "--scenario": "paper", "--t-final": "0.2", "--out": str(tmp_out)}
    extra = []
    for flag, value in zip(replace[::2], replace[1::2], strict=True):
        if flag in base:
            base[flag] = value
        else:
            extra += [flag, value]
    return ["simulate", *[a for kv in base.items() for a in kv], *extra]


@pytest.mark.parametrize("replace, words, from_argparse", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_rejected_input(tmp_path, no_compute, replace, words, from_argparse):
    out = tmp_path / "out"
    rc, stdout, stderr = run_cli(_args_with(out, replace))
    assert rc == 2
    assert stdout == ""
    for word in words:
        assert word in stderr, (word, stderr)
    if not from_argparse:
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("jaxmm: error: "), stderr
    assert not out.exists()  # nothing written, not even the directory
    assert list(tmp_path.iterdir()) == []


def test_out_is_a_file(tmp_path, no_compute):
    target = tmp_path / "taken"
    target.write_text("keep me")
    rc, stdout, stderr = run_cli(_args_with(target, []))
    assert rc == 2 and stdout == ""
    assert stderr.startswith("jaxmm: error: ") and str(target) in stderr and "not a directory" in stderr
    assert target.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_out_below_a_file(tmp_path, no_compute):
    (tmp_path / "taken").write_text("x")
    rc, _, stderr = run_cli(_args_with(tmp_path / "taken" / "sub", []))
    assert rc == 2 and "jaxmm: error: " in stderr and "not a directory" in stderr


def test_rejected_run_leaves_existing_dir_untouched(tmp_path, no_compute):
    out = tmp_path / "existing"
    out.mkdir()
    rc, _, stderr = run_cli(_args_with(out, ["--set", "gains.Kd=1"]))
    assert rc == 2 and "gains.Kd" in stderr
    assert list(out.iterdir()) == []


def test_usage_without_subcommand_and_help():
    rc, _, stderr = run_cli([])
    assert rc == 2 and "usage" in stderr
    rc, stdout, _ = run_cli(["simulate", "--help"])
    assert rc == 0 and "--set" in stdout and "--out" in stdout
    rc, stdout, _ = run_cli(["--version"])
    assert rc == 0 and jaxmm.__version__ in stdout


# --- atomic writes -----------------------------------------------------------------------------
def test_write_atomic_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "data.bin"
    path.write_bytes(b"old")

    def half_write(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, half_write)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]  # the temporary file is gone

    write_atomic(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0o600


def test_interrupted_figure_leaves_no_partial_file(tmp_path, monkeypatch, nhh_run):
    """A failure while a figure is being written leaves no half-written file under a final name."""
    from jaxmm.report import figures

    assert len(nhh_run["results"]) == 1
    # Replay the nhh run's rollout (same arguments) instead of compiling another one.
    monkeypatch.setattr(jaxmm.Simulator, "run", lambda self, **kwargs: nhh_run["results"][0])

    real = figures.save_png
    calls = []

    def flaky(fig, path):
        calls.append(path)
        if len(calls) == 2:
            return write_atomic(path, lambda f: (f.write(b"\x89PNG partial"), _raise()))
        return real(fig, path)

    def _raise():
        raise OSError(28, "No space left on device", "fake")

    monkeypatch.setattr(figures, "save_png", flaky)
    out = tmp_path / "out"
    rc, _, stderr = run_cli(simulate_args("nhh", out, "-q"))
    assert rc == 1 and "jaxmm: error: " in stderr and "No space left" in stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["trajectory.npz", Path(calls[0]).name])  # no second figure, no run.json, no temp file


# --- the installed console script ---------------------------------------------------------------
@pytest.mark.slow
def test_console_script(tmp_path):
    exe = Path(sys.executable).with_name("jaxmm")
    if not exe.exists():
        pytest.skip(f"console script not installed next to {sys.executable}")
    out = tmp_path / "script"
    proc = subprocess.run([str(exe), "simulate", "--system", "nhnh", "--scenario", "paper", "--t-final", "0.1",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "diagnostics:" in proc.stdout and "compiling" in proc.stderr
    d = load_npz(out / "trajectory.npz")
    np.testing.assert_array_equal(d["state"][0], expected_x0("nhnh"))
    assert d["t"][-1] == pytest.approx(0.1)
    # docs/model.md section 8: the arm's Frenet errors at the paper pose, a float64 (x64 mode) number.
    assert d["l_m"][0] == pytest.approx(-0.0600561, abs=1e-7)
    assert d["theta_m_err"][0] == pytest.approx(0.0894792, abs=1e-7)
    assert d["state"].dtype == np.float64
    info = json.loads((out / "run.json").read_text())
    assert info["diagnostics"]["max_kl_norm"] == pytest.approx(3.2649191, abs=1e-6)  # ||K_l|| is largest at t = 0
    for name in FIGS["nhnh"]:
        assert (out / name).is_file()

    bad_args = ["simulate", "--system", "nhnh", "--set", "gains.Kd=1", "--out", str(tmp_path / "x")]
    bad = subprocess.run([str(exe), *bad_args], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("jaxmm: error: ") and "gains.Kd" in bad.stderr
    assert not (tmp_path / "x").exists()


def test_the_persistent_cache_keeps_programs_that_compile_fast(tmp_path):
    """The CLI's persistent XLA cache keeps every program, not only JAX's default of those compiling over 1 s:
    most of a CLI process's compiles take under a second each (a paper rollout's about 0.8 s)."""
    cache = tmp_path / "xla"
    code = ("import jax\nfrom jaxmm.runtime import Settings, persistent_compilation_cache\n"
            f"persistent_compilation_cache(Settings(xla_cache={str(cache)!r}))\n"
            "def quick(x):\n    return x * 2.0 + 1.0\n"
            "print(float(jax.jit(quick)(3.0)))\n")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.split()[-1] == "7.0", proc.stderr[-2000:]
    assert [p.name for p in cache.iterdir() if p.name.startswith("jit_quick")], sorted(os.listdir(cache))


@pytest.mark.slow
def test_a_warm_xla_cache_gives_the_same_rollout(tmp_path):
    """Two ``jaxmm simulate`` processes sharing an XLA cache: the second loads every program the first compiled
    (the rollout's C-kernel custom call included; it writes no new entry) and writes the same trajectory, bit
    for bit."""
    env = dict(os.environ, JAXMM_XLA_CACHE=str(tmp_path / "xla"))
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        argv = [sys.executable, "-m", "jaxmm.cli", "simulate", "--system", "nhh", "--t-final", "0.2", "--out", str(out)]
        proc = subprocess.run([*argv, "-q"], capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs.append((load_npz(out / "trajectory.npz"), sorted(os.listdir(tmp_path / "xla"))))
    (first, entries), (second, entries_after) = runs
    assert any(e.startswith("jit__batched") for e in entries), entries  # the rollout itself was kept
    assert entries_after == entries
    for k in ("state", "tau", "lyapunov"):
        np.testing.assert_array_equal(first[k], second[k])


def test_leave_runs_the_exit_handlers_flushes_and_keeps_the_status():
    """:func:`jaxmm.cli.leave` (the console script's end, skipping the interpreter's teardown) still runs every
    atexit handler, last registered first, delivers buffered output through a pipe and exits with the status."""
    code = ("import atexit, sys\nfrom jaxmm import cli\natexit.register(print, 'registered first')\n"
            "atexit.register(print, 'registered last')\nprint('buffered', end='')\nsys.stderr.write('err')\n"
            "cli.leave(3)\nprint('not reached')\n")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "bufferedregistered last\nregistered first\n" and proc.stderr == "err"


def test_python_m_jaxmm_cli_exits_with_the_commands_status(tmp_path):
    """``python -m jaxmm.cli`` (what the console script runs: cli.run): a finished command's files and stdout
    lines are all there with status 0; bad input is one error line with status 2."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "jaxmm.cli", "simulate", "--system", "nhh", "--t-final", "0.05", "--out", str(out)]
    proc = subprocess.run([*argv, "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads((out / "run.json").read_text())
    assert f"trajectory: {out / 'trajectory.npz'}" in proc.stdout and info["n_steps"] == 50
    bad = subprocess.run([*argv[:-2], "--t-final", "-1", "--out", str(tmp_path / "bad")], capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("jaxmm: error: --t-final"), bad.stderr
    assert not (tmp_path / "bad").exists()


def test_core_does_not_import_matplotlib():
    code = "import sys, jaxmm, jaxmm.cli; sys.exit(1 if 'matplotlib' in sys.modules else 0)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, "importing jaxmm or jaxmm.cli loaded matplotlib: " + proc.stderr


def test_summary_line_words_for_flags():
    diag = {
        "flags": ["K_l or J near-singular"],
        "first_flag_time": 7.1,
        "peak_tau": {"tau_R": 1.0},
        "min_margin_platform": 0.5,
        "min_margin_arm": None,
        "min_rcond": 1e-9,
        "max_kl_norm": 2.0,
        "matrix": "J",
    }
    line = cli.simulate.summary_line(diag)
    assert line.startswith("diagnostics: FLAGGED: K_l or J near-singular (first at t = 7.1 s)")
    assert "\n" not in line and "arm" not in line and math.isfinite(float(line.split("||J|| ")[1]))


def test_help_imports_no_jax():
    """``jaxmm --help`` (and each command's) answers without importing JAX, SymPy or matplotlib: it stays fast."""
    code = ("import sys\nfrom jaxmm.cli import main\n"
            "for argv in (['--help'], ['simulate', '--help'], ['sweep', '--help'], ['tune', '--help'],\n"
            "             ['conditions', '--help'], ['report', '--help'], ['inspect', '--help']):\n"
            "    assert main(argv) == 0\n"
            "heavy = [m for m in ('jax', 'sympy', 'matplotlib', 'numpy') if m in sys.modules]\n"
            "sys.exit(f'imported {heavy}' if heavy else 0)\n")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "(default: 20.0)" in proc.stdout and "(default: 6)" in proc.stdout  # every option shows its default
