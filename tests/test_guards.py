"""Refused before compute: sizes that cannot fit, step counts beyond int32, non-physical parameters, unwritable
outputs; and errors that say what to do. None of these tests runs a rollout (``no_compute``), except where
said; a property-based test throws generated specs and ``--set`` values at the validation and the CLI.

Independent references: the store's bytes per run are read from a real (empty) store's arrays, the divisors
of a step count by brute force, eigenvalues of Lambda by NumPy, the jaxpr of a rollout by its printed shapes.
"""

from __future__ import annotations

import contextlib
import errno
import io
import math
import re
import textwrap
import types
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import jaxmm
import jaxmm.resources
import jaxmm.simulate
import jaxmm.systems.theory
from jaxmm import InputError, Simulator, cli
from jaxmm.models.mobile_manipulator import POSITIVE_PARAMS
from jaxmm.studies.sweep import budget, load_spec, parse_spec
from jaxmm.studies.sweep import run as sweep_run
from jaxmm.studies.sweep.store import VARIABLES, SweepStore
from jaxmm.summaries import SummaryConfig

GiB = 1024**3


def run_cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture
def no_compute(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a rollout was computed for input that must be refused")

    monkeypatch.setattr(Simulator, "run", refuse)


@pytest.fixture
def machine(monkeypatch):
    """This machine, as the size checks see it: 16 GiB of memory available, 100 GiB of disk free."""
    import jaxmm.resources
    import jaxmm.simulate as sim_mod

    for mod in (budget, sim_mod, jaxmm.resources):
        monkeypatch.setattr(mod, "available_memory", lambda: 16 * GiB)
    for mod in (budget, jaxmm.resources):
        monkeypatch.setattr(mod, "free_disk", lambda path: 100 * GiB)


def spec_text(axes: str, sweep: str = "", head: str = "t_final = 0.3\ndt = 1e-3\nchunk_size = 4") -> str:
    return f'# t\n[sweep]\nsystem = "nhnh"\n{head}\n{sweep}\n{textwrap.dedent(axes)}'


def sweep_file(tmp_path, axes, **kw) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(spec_text(axes, **kw))
    return p


def refused(rc, out, err, tmp_path, *words):
    assert rc == 2, err
    assert out == "" or "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxmm: error: "), err
    for w in words:
        assert w in err, (w, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"], "a refused sweep left something behind"


# --- sizes --------------------------------------------------------------------------------------------------
def _bytes_per_run_of_a_real_store(tmp_path) -> int:
    """Bytes per run of the arrays an (empty, just created) store holds: the independent reference."""
    import xarray as xr

    spec = parse_spec(spec_text('[[axis]]\nkey = "gains.K2"\nvalues = [1.0, 2.0, 3.0]'), "x.toml")
    SweepStore._build(tmp_path / "empty", spec, 1e-3, "cpu:0 cpu", None)
    ds = xr.open_zarr(tmp_path / "empty" / "results.zarr", consolidated=False)
    return sum(v.dtype.itemsize * math.prod(v.shape[1:]) for v in ds.data_vars.values())


def test_store_size_estimate_is_what_a_store_holds(tmp_path):
    spec = parse_spec(spec_text('[[axis]]\nkey = "gains.K2"\nvalues = [1.0]'), "x.toml")
    assert budget.bytes_per_run(spec) == _bytes_per_run_of_a_real_store(tmp_path)


@pytest.mark.parametrize(
    "axes, runs",
    [
        ('[[axis]]\nkey = "gains.K2"\nlin = [0.1, 1.0, 1000000000]', 10**9),
        ('[[axis]]\nkey = "gains.K2"\nlin = [0.1, 1.0, 100000]\n'
         '[[axis]]\nkey = "gains.K1"\nlin = [1, 2, 100000]', 10**10),
    ],
    ids=["1e9 runs", "1e5 x 1e5 grid"],
)  # fmt: skip
def test_huge_sweep_is_refused_naming_its_size(tmp_path, tmp_path_factory, no_compute, machine, axes, runs):
    per_run = _bytes_per_run_of_a_real_store(tmp_path_factory.mktemp("ref"))
    path = sweep_file(tmp_path, axes)
    rc, out, err = run_cli(["sweep", path, "--out", tmp_path / "out", "-q", "--no-report"])
    size = jaxmm.resources.fmt_bytes(runs * per_run)
    refused(rc, out, err, tmp_path, f"{runs} rollouts", size, "fewer rollouts")


def test_spec_of_a_billion_runs_parses_without_materialising_its_axis():
    """Validation reads only the axis's bounds: no 8 GB linspace before the size check can refuse it."""
    spec = parse_spec(spec_text('[[axis]]\nkey = "gains.K2"\nlin = [0.1, 1.0, 1000000000]'), "x.toml")
    assert spec.n_runs == 10**9 and "values" not in vars(spec.axes[0])  # cached_property not computed
    assert spec.axes[0].bounds == (0.1, 1.0)


def test_store_is_created_without_allocating_its_runs(tmp_path, monkeypatch):
    """_init_zarr writes metadata only: 10 million runs, no array of that size allocated, unwritten runs NaN/-1."""
    import xarray as xr

    real_full = np.full

    def small_full(shape, *a, **k):
        assert math.prod(np.atleast_1d(shape)) < 10**6, f"np.full of shape {shape}"
        return real_full(shape, *a, **k)

    spec = parse_spec(spec_text('[[axis]]\nkey = "gains.K2"\nlin = [1.0, 2.0, 10000000]', head="chunk_size = 256"))
    monkeypatch.setattr(np, "full", small_full)
    SweepStore._build(tmp_path / "big", spec, 1e-3, "cpu:0 cpu", None)
    monkeypatch.undo()
    ds = xr.open_zarr(tmp_path / "big" / "results.zarr", consolidated=False)
    assert ds.sizes["run"] == 10**7
    assert int(ds["outcome"][12345]) == -1 and np.isnan(float(ds["max_lam_dt"][777]))
    assert ds["outcome"].dtype == np.int32
    root = tmp_path / "big" / "results.zarr"
    coords = {k for k in ds.coords if ds[k].dims == ("run",)}
    assert coords == {"gains_K2"}
    for name in ds.data_vars:  # the per-run variables: metadata only, no chunk written
        files = [p.relative_to(root / name) for p in (root / name).rglob("*") if p.is_file()]
        assert [str(f) for f in files] == ["zarr.json"], f"{name}: {files[:5]}"
    # the coordinates are data (one swept value per run): at most their raw size, in a few files
    files = [p for p in (root / "gains_K2").rglob("*") if p.is_file()]
    assert len(files) <= 24 and sum(p.stat().st_size for p in files) <= 8 * 10**7 + 10**5
    np.testing.assert_allclose(ds["gains_K2"][[0, 777, 10**7 - 1]], [1.0, 1.0 + 777 / (10**7 - 1), 2.0], rtol=1e-15)


def test_chunk_size_above_the_run_count_is_clipped_with_a_note(tmp_path, monkeypatch):
    path = sweep_file(tmp_path, '[[axis]]\nkey = "gains.K2"\nvalues = [1.0, 2.0, 3.0]', head="chunk_size = 1000000000")
    spec = load_spec(path)
    assert spec.chunk_size == 3 and spec.n_chunks == 1
    assert "chunk_size = 1000000000" in spec.notes[0] and "clipped to 3" in spec.notes[0]
    seen = {}
    monkeypatch.setattr(sweep_run, "run_sweep", lambda spec, out, **kw: seen.setdefault("spec", spec) and _Stop())
    with pytest.raises(_StopSweep), contextlib.redirect_stderr(io.StringIO()) as err:
        cli.main(["sweep", str(path), "--out",
                 str(tmp_path / "out"), "--no-report"])  # fmt: skip
    assert seen["spec"].chunk_size == 3
    assert "note: [sweep] chunk_size = 1000000000 is more than the sweep's 3 rollouts" in err.getvalue()


class _StopSweep(Exception):
    pass


def _Stop():
    raise _StopSweep


def test_chunk_working_set_beyond_memory_is_refused(tmp_path, no_compute, machine, monkeypatch):
    monkeypatch.setattr(budget, "available_memory", lambda: 64 * 1024**2)  # 64 MiB
    path = sweep_file(tmp_path, '[[axis]]\nkey = "gains.K2"\nlin = [1.0, 2.0, 100000]', head="chunk_size = 50000")
    rc, out, err = run_cli(["sweep", path, "--out", tmp_path / "out", "-q"])
    refused(rc, out, err, tmp_path, "chunk_size = 50000", "smaller chunk_size")


def test_store_beyond_free_disk_is_refused(tmp_path, no_compute, machine, monkeypatch):
    monkeypatch.setattr(budget, "free_disk", lambda path: 10 * 1024**2)  # 10 MiB
    path = sweep_file(tmp_path, '[[axis]]\nkey = "gains.K2"\nlin = [1.0, 2.0, 1000000]', head="chunk_size = 256")
    rc, out, err = run_cli(["sweep", path, "--out", tmp_path / "out", "-q"])
    refused(rc, out, err, tmp_path, "free on the disk", str(tmp_path / "out"))


def test_sweep_horizon_beyond_int32_steps_is_refused(tmp_path, no_compute):
    path = sweep_file(tmp_path, '[[axis]]\nkey = "gains.K2"\nvalues = [1.0]', head="t_final = 1e12")
    rc, out, err = run_cli(["sweep", path, "--out", tmp_path / "out", "-q"])
    steps = 1e12 / 1e-2  # dt = "auto" (the default) with dt_max = 1e-2
    refused(rc, out, err, tmp_path, f"{steps:.4g} RK4 steps", "int32", "dt_max >=")


def test_rollout_materialises_nothing_sized_by_the_step_count():
    """A sweep keeps no trajectory; nothing in its compiled rollout may grow with the steps (2e9 here)."""
    sim = Simulator("nhnh", t_final=2e6, dt=1e-3, save_dt=None, rhs="reference", summary=SummaryConfig())
    assert sim.n_steps == 2 * 10**9 and sim.save_every == sim.n_steps
    args, in_axes, _ = sim.prepare()
    jaxpr = jax.make_jaxpr(lambda a: sim._batched(**a, field=sim.field(args, in_axes), in_axes=in_axes))(args)
    sizes = [math.prod(int(d) for d in m.split(",")) for m in re.findall(r"\[(\d+(?:,\d+)*)\]", str(jaxpr))]
    assert max(sizes) < 1000, f"an array of {max(sizes)} elements in the rollout"


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--t-final", "1e9"], ["1e+12 RK4 steps", "int32", "dt >="]),
        (["--dt", "1e-300"], ["RK4 steps", "int32"]),
        (["--dt", "1e-320"], ["RK4 steps", "int32"]),  # t_final / dt overflows to inf
        (["--t-final", "1e9", "--dt", "1"], ["saved states", "GiB", "--save-dt"]),  # 1e9 steps, 1e9 states
    ],
    ids=["t_final 1e9", "dt 1e-300", "dt 1e-320", "1e9 saved states"],
)
def test_simulate_sizes_refused_before_compute(tmp_path, no_compute, machine, extra, words):
    out = tmp_path / "run"
    rc, stdout, err = run_cli(["simulate", "--system", "nhh", "--out", out, "-q", *extra])
    assert rc == 2 and stdout == "" and err.count("\n") == 1, err
    assert all(w in err for w in words), err
    assert list(tmp_path.iterdir()) == []


def test_simulator_refuses_a_batch_whose_trajectories_exceed_memory(machine):
    sim = Simulator("nhnh", t_final=1000.0, dt=1e-3, save_dt=1e-3)  # 1e6 saved states x 15 values x 8 B x 2
    sim._jitted = sim.field = lambda *a, **k: pytest.fail("computed (or built a field) for a refused batch")
    per = 2 * (10**6 + 1) * (11 + 4) * 8
    with pytest.raises(InputError, match=r"1000 rollouts x 1000001 saved states.*memory available") as exc:
        sim.run(x0=np.tile(np.asarray(jaxmm.NHNH.paper_state()), (1000, 1)))
    assert jaxmm.resources.fmt_bytes(1000 * (per + jaxmm.simulate.ROLLOUT_WORKING_BYTES)) in str(exc.value)


@pytest.mark.parametrize("n", [1, 2, 12, 97, 360, 1000, 65536, 999983, 2 * 3 * 5 * 7 * 11 * 13 * 17])
def test_divisors_against_brute_force(n):
    from jaxmm.simulate import _divisors

    if n <= 10**6:
        assert _divisors(n) == [k for k in range(1, n + 1) if n % k == 0]
    assert all(n % k == 0 for k in _divisors(n)) and len(set(_divisors(n))) == len(_divisors(n))


def test_save_plan_divides_large_step_counts():
    """Beyond 1e7 steps the save interval still divides the step count (it used to fall back to every step)."""
    n, dt, every = jaxmm.step_plan(2.0e4, 1e-3, 0.01)  # 2e7 steps
    assert (n, every) == (2 * 10**7, 10)
    assert jaxmm.step_plan(2.0e6, 1.0e-3, None)[0] == 2 * 10**9  # within int32
    with pytest.raises(InputError, match="int32"):
        jaxmm.step_plan(3.0e6, 1.0e-3, None)  # 3e9 > 2**31 - 1


# --- physics ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["plant.m_p", "params.m_p", "nominal.I_w", "plant.l2", "params.r", "params.b"])
@pytest.mark.parametrize("value", ["-1", "0"])
def test_non_positive_physical_parameters_are_refused(tmp_path, no_compute, key, value):
    rc, out, err = run_cli(["simulate", "--system", "nhnh", "--set", f"{key}={value}", "--out", tmp_path / "o"])
    what = POSITIVE_PARAMS[key.split(".")[1]]
    assert rc == 2 and err.count("\n") == 1 and f"{key} = {value}: {what} must be positive" in err, err
    assert list(tmp_path.iterdir()) == []


def test_positive_parameters_are_the_masses_inertias_lengths_radius_and_track():
    """Every mass, inertia and length field of both parameter sets is checked; offsets and gravity are not."""
    for cls in (jaxmm.NHH.Params, jaxmm.NHNH.Params):
        names = {f for f in cls.__dataclass_fields__}
        physical = {n for n in names if n[0] in "mlI" or n in ("r", "b")}
        assert physical <= set(POSITIVE_PARAMS), physical - set(POSITIVE_PARAMS)
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", ["params.d=-0.1", "params.g=0", "plant.a2=-0.1"])
    assert float(sc.plant.d) == -0.1 and float(sc.nominal.g) == 0.0


@pytest.mark.parametrize(
    "axes, words",
    [
        ('[[axis]]\nkey = "plant.m_p"\nlin = [5.0, -5.0, 11]', ["[[axis]] 'plant.m_p'", "a mass must be positive"]),
        ('[[axis]]\nkey = "params.I_w"\nvalues = [0.05, 0.0]', ["[[axis]] 'params.I_w'", "inertia"]),
        ('[[axis]]\nkey = "plant.m_p"\nvalues = [1.0, -0.5]\nrelative = true', ["plant.m_p", "mass"]),
        ('[montecarlo]\nsamples = 4\n[montecarlo.box]\n"plant.l1" = [-0.1, 0.5]', ["[montecarlo.box] 'plant.l1'"]),
        ('[set]\n"params.r" = -0.1\n[[axis]]\nkey = "gains.K2"\nvalues = [1.0]', ["[set]", "params.r"]),
    ],
    ids=["mass axis through -5", "zero inertia", "negative factor", "box of lengths", "[set] radius"],
)
def test_sweep_refuses_non_physical_axes_at_validation(tmp_path, no_compute, axes, words):
    path = sweep_file(tmp_path, axes)
    rc, out, err = run_cli(["sweep", path, "--out", tmp_path / "out", "-q"])
    refused(rc, out, err, tmp_path, str(path), *words)


@pytest.mark.parametrize("value", ["-1", "1,2,2,1", "0.4"])
def test_indefinite_or_small_lambda_is_allowed_and_reported(value):
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", [f"gains.Lambda={value}"])
    eig = np.linalg.eigvalsh(np.asarray(sc.gains.Lambda))
    assert eig.min() <= 0.5  # independent: these violate Lambda > I/2
    assert "Lambda > I/2" in jaxmm.systems.theory.violated("nhnh", "dynamic", sc.gains)


def test_asymmetric_lambda_is_refused():
    with pytest.raises(InputError, match="symmetric"):
        jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", ["gains.Lambda=1,2,2.0000001,1"])


def test_sweep_start_message_counts_condition_violations(tmp_path, monkeypatch):
    path = sweep_file(tmp_path, '[[axis]]\nkey = "gains.k3"\nvalues = [0.2, 0.4, 1.0]\n'
                                '[[axis]]\nkey = "gains.Lambda"\nvalues = [-1.0, 2.0]')  # fmt: skip
    monkeypatch.setattr(sweep_run, "run_sweep", lambda *a, **k: _Stop())
    with pytest.raises(_StopSweep):
        with contextlib.redirect_stderr(io.StringIO()) as err:
            cli.main(["sweep", str(path), "--out", str(tmp_path / "out"), "--no-report"])
    text = err.getvalue()
    # independent count: k3 <= 1/2 for 2 of 3 values, Lambda = -I for 1 of 2, over 6 runs
    assert "k3 > 1/2 in 4 of 6 rollouts" in text and "Lambda > I/2 in 3 of 6 rollouts" in text, text


# --- errors that say what to do ----------------------------------------------------------------------------
def test_out_on_a_pseudo_filesystem_exits_2(tmp_path, no_compute):
    if not Path("/proc").is_dir():
        pytest.skip("no /proc")
    spec = sweep_file(tmp_path, '[[axis]]\nkey = "gains.K2"\nvalues = [1.0]')
    for argv in (["simulate", "--system", "nhh", "--out", "/proc/jaxmm-x"], ["sweep", spec, "--out", "/proc/x"]):
        rc, _, err = run_cli(argv)
        assert rc == 2 and err.startswith("jaxmm: error: --out '/proc/") and "cannot create" in err, err


def test_a_full_disk_names_the_path(tmp_path):
    from jaxmm.io import write_atomic

    def full(f):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as exc:
        write_atomic(tmp_path / "x.npz", full)
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(tmp_path / "x.npz")
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_during_a_chunk_write_names_the_store(tmp_path, monkeypatch):
    import xarray as xr

    spec = parse_spec(spec_text('[[axis]]\nkey = "gains.K2"\nvalues = [1.0, 2.0]'), "x.toml")
    SweepStore._build(tmp_path / "s", spec, 1e-3, "cpu:0 cpu", None)
    store = SweepStore(tmp_path / "s", spec)

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(xr.Dataset, "to_zarr", full)
    metrics = {k: np.zeros((2, *store._trailing_shape(k))) for k in VARIABLES}
    with pytest.raises(OSError) as exc:
        store.write_chunk(0, metrics)
    assert exc.value.filename == str(store.zarr_path) and store.done() == set()


# --- property: every input runs or exits 2 in one line, never a traceback, never a partial directory -------
KEYS = ["gains.K2", "gains.k3", "gains.Lambda", "gains.Lambda_1", "gains.Kd", "x0.th1", "x0.psi", "init.l",
        "plant.m_p", "params.I_w", "nominal.l2", "params.d", "plant.foo", "gain.K2", "x0", "gains.", ""]  # fmt: skip
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12),
                    st.sampled_from([0, -1, 1e-300, 1e300]))  # fmt: skip
PLAUSIBLE = st.sampled_from([0.1, 0.5, 1.0, 2.0, 3, 10.0, -0.5])
NUMBERS = st.one_of(
    PLAUSIBLE, PLAUSIBLE, PLAUSIBLE, PLAUSIBLE, NUMBERS
)  # valid inputs often enough that both branches are exercised
VALUES = st.one_of(NUMBERS.map(str), st.sampled_from(["", "ten", "1,2", "1,2,2,1", "1,2,3,4", "1,,2", "nan", "inf"]))
GOOD_KEYS = st.sampled_from(["gains.K2", "gains.k3", "gains.Lambda", "x0.th1", "init.l", "plant.m_p", "params.d"])
KEY = st.one_of(GOOD_KEYS, GOOD_KEYS, st.sampled_from(KEYS))


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return repr(v)


SWEEP_VALUES = {
    "t_final": st.one_of(st.sampled_from([0.3, 1.0]), NUMBERS),
    "dt": st.one_of(st.sampled_from(["auto", 1e-3]), NUMBERS, st.just("x")),
    "dt_max": st.one_of(st.sampled_from([1e-2, 1e-3]), NUMBERS),
    "chunk_size": st.one_of(st.sampled_from([1, 4, 10**9]), NUMBERS),
    "dt_safety": st.one_of(st.sampled_from([0.5, 1.0]), NUMBERS),
    "frenet_tol": NUMBERS,
    "mode": st.sampled_from(["dynamic", "kinematic", "x", 1]),
    "rhs": st.sampled_from(["generated", "reference", "fast"]),
}


@st.composite
def sweep_specs(draw):
    """Sweep files, most of them well-formed, many of them valid, with every kind of wrong value mixed in."""
    lines = ["[sweep]", f"system = {_toml_value(draw(st.sampled_from(['nhnh', 'nhnh', 'nhh', 'nhh', 'nhx'])))}"]
    for key in draw(st.lists(st.sampled_from(sorted(SWEEP_VALUES)), max_size=3, unique=True)):
        lines.append(f"{key} = {_toml_value(draw(SWEEP_VALUES[key]))}")
    if draw(st.booleans()):
        lines += ["[set]", f"{_toml_value(draw(KEY))} = {_toml_value(draw(NUMBERS))}"]
    for _ in range(draw(st.sampled_from([1, 1, 2, 0]))):
        kind = draw(st.sampled_from(["lin", "log", "values"]))
        if kind == "values":
            spec = "[" + ", ".join(_toml_value(v) for v in draw(st.lists(NUMBERS, max_size=3))) + "]"
        else:
            n = draw(st.one_of(st.integers(1, 4), NUMBERS))
            spec = f"[{_toml_value(draw(NUMBERS))}, {_toml_value(draw(NUMBERS))}, {_toml_value(n)}]"
        lines += ["[[axis]]", f"key = {_toml_value(draw(KEY))}", f"{kind} = {spec}"]
        if draw(st.booleans()):
            lines.append(f"relative = {_toml_value(draw(st.sampled_from([True, False, 'yes'])))}".lower())
    if draw(st.booleans()):
        lines += ["[montecarlo]", f"samples = {_toml_value(draw(st.one_of(st.integers(1, 5), NUMBERS)))}",
                  "[montecarlo.box]", f"{_toml_value(draw(KEY))} = [{_toml_value(draw(NUMBERS))}, "
                  f"{_toml_value(draw(NUMBERS))}]"]  # fmt: skip
    return "\n".join(lines) + "\n"


@settings(max_examples=40, deadline=10000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=sweep_specs())
def test_generated_sweep_specs_validate_or_exit_2_in_one_line(tmp_path_factory, monkeypatch, text):
    d = tmp_path_factory.mktemp("prop")
    path = d / "s.toml"
    path.write_text(text)
    ran = []

    def fake_run_sweep(spec, out, **kw):  # validation passed: stands in for the compute
        budget.check_budget(spec, out)
        ran.append(spec)
        return types.SimpleNamespace(zarr_path=Path(out) / "results.zarr", elapsed=0.0, execution=None)

    monkeypatch.setattr(sweep_run, "run_sweep", fake_run_sweep)
    monkeypatch.setattr(Simulator, "run", lambda *a, **k: pytest.fail("computed"))
    rc, stdout, err = run_cli(["sweep", path, "--out", d / "out", "-q", "--no-report"])
    event(f"exit {rc}")
    assert "Traceback" not in err
    if rc == 2:
        assert err.startswith("jaxmm: error: ") and err.count("\n") == 1, err
        assert not ran and not (d / "out").exists(), "a refused sweep left an output directory"
    else:
        assert rc == 0 and ran, err
        spec = ran[0]
        assert spec.n_runs >= 1 and 1 <= spec.chunk_size <= spec.n_runs


class _Validated(BaseException):
    """Raised instead of computing: the input passed validation."""


@settings(max_examples=40, deadline=10000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(system=st.sampled_from(["nhh", "nhnh"]), sets=st.lists(st.tuples(KEY, VALUES), max_size=3),
       t_final=st.sampled_from(["1", "0", "-1", "nan", "1e12", "0.5"]),
       dt=st.sampled_from(["1e-3", "auto", "0", "1e-300", "x"]))  # fmt: skip
def test_generated_simulate_inputs_validate_or_exit_2_in_one_line(tmp_path_factory, monkeypatch, system, sets,
                                                                  t_final, dt):  # fmt: skip
    d = tmp_path_factory.mktemp("prop")

    def validated(*a, **k):
        raise _Validated

    monkeypatch.setattr(Simulator, "run", validated)
    argv = ["simulate", "--system", system, "--t-final", t_final, "--dt", dt, "--out", d / "out", "-q"]
    for k, v in sets:
        argv += ["--set", f"{k}={v}"]
    try:
        rc, stdout, err = run_cli(argv)
        event(f"exit {rc}")
    except _Validated:
        event("validated")
        assert not (d / "out").exists(), "the output directory was made before the run computed"
        return
    assert rc == 2 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert lines and (lines[0].startswith("usage:") or (len(lines) == 1 and lines[0].startswith("jaxmm: error: ")))
    assert not (d / "out").exists()
