"""Test configuration: what a program using jaxmm does first, and strict dtypes.

- one XLA CPU host device per core (jaxmm.use_host_devices, before any JAX computation), so batches are split
  over the cores as in the CLI;
- float64 everywhere (the project's default for correctness);
- strict dtype promotion: an implicit int/float or float32/float64 mix is an error, not a silent cast;
- no persistent XLA compilation cache (the CLI's, JAXMM_XLA_CACHE=0) but where a test sets one up.
"""

import os

import jax

import jaxmm

# The in-process CLI runs would otherwise turn on the persistent XLA cache for the whole test process (every
# compile of the suite written to ~/.cache/jaxmm/xla, and results depending on what earlier runs left there);
# tests/test_cli.py checks the cache itself, in subprocesses with their own directories.
os.environ["JAXMM_XLA_CACHE"] = "0"

jaxmm.use_host_devices(int(os.environ["JAXMM_HOST_DEVICES"]) if os.environ.get("JAXMM_HOST_DEVICES") else None,
                       xla_flags=os.environ.get("XLA_FLAGS", ""))  # fmt: skip
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


# --- the sweep tests' shared fixtures (tests/test_sweep_*.py; helpers in sweep_support.py) ---------------------
import time  # noqa: E402

import pytest  # noqa: E402
from sweep_support import spec_text, sweep_cli, write  # noqa: E402

from jaxmm import Simulator  # noqa: E402
from jaxmm.studies.sweep import load_spec  # noqa: E402
from jaxmm.studies.sweep import run as sweep_run  # noqa: E402
from jaxmm.studies.sweep.store import open_results  # noqa: E402

_real_make_simulator = sweep_run.make_simulator
_SIMULATORS: dict = {}


def _shared_simulator(spec, dt=None, settings=None, log=None):
    key = (spec.system, spec.mode, spec.t_final, spec.dt, dt, spec.coriolis, spec.correction, spec.summary,
           spec.dtype, spec.rhs)  # fmt: skip
    if key not in _SIMULATORS:
        _SIMULATORS[key] = _real_make_simulator(spec, dt, settings, log)
    return _SIMULATORS[key]


@pytest.fixture(scope="module")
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


@pytest.fixture(scope="session")
def nhnh_sweep(tmp_path_factory):
    return _sweep_fixture(tmp_path_factory, "nhnh")


@pytest.fixture(scope="session")
def nhh_sweep(tmp_path_factory):
    return _sweep_fixture(tmp_path_factory, "nhh")
