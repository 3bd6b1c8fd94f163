"""Sweep specs: validation (every bad input refused before compute, naming the key and file), their semantics
(axes, relative axes, Monte-Carlo, C order, chunks, batches) and the shipped sweep files in ``sweeps/``.

Slow (``-m slow``): the quick-start sweep end to end.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import time
import types
from pathlib import Path

import jax
import numpy as np
import pytest
from sweep_support import AXIS, NHH_SWEEP, SWEEP, SWEEPS_DIR, _axis, _console_script, _mc, sweep_cli, write

from jaxmm import InputError, apply_overrides, get_system, stack
from jaxmm.outcomes import OUTCOMES
from jaxmm.studies.sweep import load_spec, parse_spec
from jaxmm.studies.sweep import run as sweep_run
from jaxmm.studies.sweep.store import open_results
from jaxmm.summaries import RK4_STABILITY_BOUND

pytestmark = pytest.mark.usefixtures("reuse_compiled_simulators")


# =============================================================================================
# 4. Bad specs: one line naming the file and the key, exit status 2, nothing written
# =============================================================================================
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
    [(True, ["holds a different sweep"]), (False, ["holds a different sweep", "choose another directory"])],
    ids=["different sweep with --resume", "different sweep without --resume"],
)
def test_out_holding_another_sweep(tmp_path, no_compute, resume, words):
    spec_path, out = _good_spec(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "spec.toml").write_text(SWEEP + _axis(spec="values = [3.0]"))
    before = _listing(out)
    rc, _, err = sweep_cli(spec_path, out, *(["--resume"] if resume else []))
    assert rc == 2 and err.startswith("jaxmm: error: ") and str(out) in err
    assert all(w in err for w in words), err
    assert str(spec_path) in err and ("--resume" in err) is False  # following the advice must not fail
    assert _listing(out) == before


def test_out_not_empty_without_a_sweep(tmp_path, no_compute):
    spec_path, out = _good_spec(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc, _, err = sweep_cli(spec_path, out)
    assert rc == 2 and "holds no sweep" in err and str(out) in err
    assert _listing(out) == [("notes.txt", b"mine")]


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
    spec = parse_spec(SWEEP.replace("chunk_size = 2", f"chunk_size = {chunk}\ndt = 1e-3")
                      + _axis(spec=f"lin = [1.0, 2.0, {n_runs}]"), "x.toml")  # fmt: skip
    chunk = min(chunk, n_runs)  # a chunk_size above the run count is clipped (with a note)
    assert spec.chunk_size == chunk and bool(spec.notes) == (
        chunk < int(spec.text.split("chunk_size = ")[1].split()[0])
    )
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
    assert k2.axes[0].values.min() < 3.2649191**2 / 2 < k2.axes[0].values.max()  # spans Kmax^2/2 (docs/model.md 8)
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


@pytest.mark.parametrize(
    "extra",
    [
        _axis("init.l", "lin = [-1.0, 1.0, 3]") + _axis("init.theta_err", "values = [0.5, -2.0]"),
        _axis("gains.Lambda_2", "values = [1.5, 3.0]", "relative = true") + _axis("params.m1", "values = [0.5, 2.0]"),
        _axis("gains.Lambda", "values = [1.0, 4.0]")
        + _axis("x0.th1", "values = [0.1, 0.2]")
        + _mc('"init.s" = [-1.0, 1.0]\n"plant.m_p" = [8.0, 12.0]', "samples = 3"),
        # issue 14: init.* on curved paths (each run's start_margin), path numbers, torque limits, noise
        '[path.platform]\nkind = "circle"\nradius = 3.0\n'
        + _axis("path.platform.radius", "values = [2.0, 4.0]")
        + _axis("init.l", "values = [-2.5, 0.5, 3.5]")
        + _axis("plant.tau_max.tau_R+tau_L", "values = [inf, 2.0]"),
        '[path.platform]\nkind = "ellipse"\ndirection = "cw"\n[set]\n"noise.sigma_q" = 1e-3\n'
        + _axis("path.platform.center_2", "values = [0.0, 1.5]")
        + _axis("noise.seed", "values = [0, 7]")
        + _mc('"init.theta_err" = [-1.0, 1.0]\n"init.s" = [-2.0, 2.0]\n"noise.sigma.th3" = [0.0, 1e-2]', "samples = 2"),
        '[path.arm]\nkind = "sinusoid"\n[set]\n"plant.tau_max" = 5.0\n'
        + _axis("path.arm.amplitude", "values = [0.01, 0.1]")
        + _axis("params.tau_max.tau_w", "values = [1.0, inf]")
        + _axis("x0.theta", "values = [2.0]"),
        'NHH:[path.arm]\nkind = "circle"\n'
        + _axis("path.arm.radius", "values = [0.05, 0.2]")
        + _axis("path.arm.s_max", "values = [0.1, 0.3]")
        + _axis("plant.tau_max.f_2", "values = [3.0]"),
        'NHH:[path.arm]\nkind = "circle"\n'  # u, w: built run by run (they must stay orthonormal together)
        + _axis("path.arm.u_2", "values = [1.0]")
        + _axis("init.l", "values = [0.1, 0.2]"),
    ],
)
def test_batch_equals_one_scenario_per_run(extra):
    """spec.batch (all runs' arrays at once) gives each run exactly what apply_overrides gives it alone, the task
    too (shared where no key changes it; else every run's own: its path, start_margin and sensor)."""
    text = NHH_SWEEP + extra.removeprefix("NHH:") if extra.startswith("NHH:") else SWEEP + extra
    spec = parse_spec(text, "x.toml")
    idx = np.arange(spec.n_runs)[::-1]  # any order
    got = spec.batch(idx)
    base = spec.baseline()
    want = [apply_overrides(base, spec.system, spec.overrides(int(i))) for i in idx]
    np.testing.assert_array_equal(got["x0"], np.stack([np.asarray(w.x0) for w in want]))
    for group in ("gains", "plant", "nominal"):
        a_tree, b_tree = got[group], stack([getattr(w, group) for w in want])
        assert jax.tree_util.tree_structure(a_tree) == jax.tree_util.tree_structure(b_tree), group
        for a, b in zip(jax.tree_util.tree_leaves(a_tree), jax.tree_util.tree_leaves(b_tree), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=group)
    if spec.task_varies:
        want_task = stack([w.task for w in want])
    else:
        assert all(w.task is base.task for w in want)
        want_task = base.task
    assert jax.tree_util.tree_structure(got["task"]) == jax.tree_util.tree_structure(want_task)
    for a, b in zip(jax.tree_util.tree_leaves(got["task"]), jax.tree_util.tree_leaves(want_task), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg="task")
