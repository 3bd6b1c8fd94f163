"""Host devices: an explicit call (jaxmm.use_host_devices) gives one XLA CPU device per core, and batches are
split over them; ``import jaxmm`` changes nothing (jaxmm.runtime)."""

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxmm
from jaxmm import runtime
from jaxmm.simulate import batch_sharding
from jaxmm.studies.sweep.store import open_results


def _python(code: str, **env) -> subprocess.CompletedProcess:
    e = dict(os.environ, **env)
    e.pop("XLA_FLAGS", None)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=e, capture_output=True, text=True,
                          timeout=120)  # fmt: skip


def test_import_changes_nothing_and_the_call_sets_the_count():
    """import jaxmm leaves XLA_FLAGS, jax.config and sys.modules alone (no SymPy, no matplotlib); the explicit
    call before JAX starts gives the count asked for; after, it warns and reports the count JAX started with."""
    r = _python("""
        import os, sys, warnings
        import jax
        before = dict(jax.config.values)
        import jaxmm, jaxmm.simulate, jaxmm.studies.sweep.run
        assert os.environ.get("XLA_FLAGS") is None, os.environ.get("XLA_FLAGS")
        assert dict(jax.config.values) == before, "import changed jax.config"
        heavy = [m for m in ("sympy", "matplotlib") if m in sys.modules]
        assert not heavy, heavy
        assert jaxmm.use_host_devices(3) == 3 and len(jax.devices()) == 3
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            assert jaxmm.use_host_devices(2) == 3
        assert any("too late" in str(x.message) for x in w), [str(x.message) for x in w]
        print("ok")
    """)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_without_the_call_jax_keeps_its_one_cpu_device():
    r = _python("import jax, jaxmm; assert len(jax.devices()) == 1, jax.devices(); print('ok')")
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_settings_read_the_environment_once_and_name_bad_variables():
    s = runtime.Settings.from_env({"JAXMM_HOST_DEVICES": "3", "JAXMM_FAST_BACKEND": "XLA", "JAXMM_CACHE_DIR": "/x",
                                   "CC": "clang", "XLA_FLAGS": "--xla_dump_to=/tmp/x"})  # fmt: skip
    assert (s.host_devices, s.backend, str(s.cache_dir), s.cc, s.xla_flags) == (
        3,
        "xla",
        "/x",
        "clang",
        "--xla_dump_to=/tmp/x",
    )
    assert runtime.Settings.from_env({"JAXMM_CC": "gcc-12", "CC": "clang"}).cc == "gcc-12"
    assert runtime.Settings.from_env({}) == runtime.Settings()
    for bad in ("0", "two", "-2"):
        with pytest.raises(jaxmm.InputError, match="JAXMM_HOST_DEVICES"):
            runtime.Settings.from_env({"JAXMM_HOST_DEVICES": bad})


def test_the_user_s_own_device_count_wins():
    """A device count already in XLA_FLAGS is left alone by the explicit call."""
    r = _python("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
        import jax, jaxmm
        assert jaxmm.use_host_devices(2, xla_flags=os.environ["XLA_FLAGS"]) == 3 and len(jax.devices()) == 3
        print("ok")
    """)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


def test_this_process_uses_every_core():
    """The test configuration calls jaxmm.use_host_devices() first: one device per core (unless opted out)."""
    want = int(os.environ.get("JAXMM_HOST_DEVICES") or runtime.default_device_count())
    if "--xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        pytest.skip("XLA_FLAGS sets its own device count")
    assert len(jax.devices()) == want


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two host devices (a multi-core machine)")
@pytest.mark.slow  # compiles the reference rollout twice: ~30 s; the sweep test below checks two devices by default
def test_sharded_batch_matches_one_device():
    """The batch split over the devices gives the one-device numbers to rounding, and the output is sharded."""
    n = len(jax.devices())
    x0 = np.asarray(jaxmm.NHNH.paper_state()) + np.random.default_rng(0).normal(0, 0.05, (2 * n, 11))
    kw = dict(t_final=0.5, dt=1e-3, mode="kinematic", save_dt=0.1, rhs="reference")
    one = jaxmm.Simulator("nhnh", shard=False, **kw).run(x0=x0)
    split = jaxmm.Simulator("nhnh", **kw).run(x0=x0)
    np.testing.assert_allclose(split.state, one.state, rtol=1e-13, atol=1e-13)
    assert batch_sharding(2 * n) is not None
    assert batch_sharding(2 * n + 1) is None  # uneven: one device runs it


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two host devices (a multi-core machine)")
def test_sharded_fast_path_matches_one_device():
    """The generated path splits the batch explicitly (shard_map: XLA cannot partition the C kernel's custom call)."""
    n = len(jax.devices())
    x0 = np.asarray(jaxmm.NHNH.paper_state()) + np.random.default_rng(1).normal(0, 0.05, (4 * n, 11))
    kw = dict(t_final=0.2, dt=1e-3, save_dt=0.1)
    one = jaxmm.Simulator("nhnh", shard=False, **kw).run(x0=x0)
    split = jaxmm.Simulator("nhnh", **kw).run(x0=x0)
    np.testing.assert_allclose(split.state, one.state, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(split.summary["peak_tau"], one.summary["peak_tau"], rtol=1e-13, atol=1e-13)


SPEC = """
[sweep]
system = "nhnh"
mode = "kinematic"
t_final = 0.5
dt = 5e-3
chunk_size = 4

[[axis]]
key = "gains.k2"
log = [0.05, 1.0, 6]

[[axis]]
key = "gains.Lambda"
values = [1.0, 3.0]
"""


def test_sweep_store_is_bit_identical_for_one_and_two_devices(tmp_path):
    """A sweep gives each device whole chunks, so its store does not depend on the device count."""
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code = textwrap.dedent(f"""
        import sys
        from jaxmm import cli
        sys.exit(cli.main(["sweep", {str(spec)!r}, "--out", sys.argv[1], "--no-report", "-q"]))
    """)
    for n in ("1", "2"):
        env = dict(os.environ, JAXMM_HOST_DEVICES=n, JAX_ENABLE_X64="1")
        env.pop("XLA_FLAGS", None)
        out = tmp_path / f"dev{n}"
        r = subprocess.run([sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    a, b = open_results(tmp_path / "dev1"), open_results(tmp_path / "dev2")
    assert set(a.data_vars) == set(b.data_vars) and len(a.data_vars) > 5
    for name in a.data_vars:
        np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)
