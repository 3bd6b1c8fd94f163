"""Host devices: one XLA CPU device per core, batches split over them (jaxmm.host_devices)."""

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxmm
from jaxmm import host_devices
from jaxmm.sweep.store import open_results


def test_configure_sets_the_flag_from_the_environment():
    env = {"JAXMM_HOST_DEVICES": "3"}
    assert host_devices.configure(env) == 3
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    env = {"JAXMM_HOST_DEVICES": "1", "XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    assert host_devices.configure(env) is None and env["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=5"}  # the user's own count wins
    assert host_devices.configure(env) is None and env["XLA_FLAGS"].endswith("=5")
    env = {}
    n = host_devices.configure(env)
    assert (n is None) == (host_devices.default_count() == 1)
    for bad in ("0", "two", "-2"):
        with pytest.raises(ValueError, match="JAXMM_HOST_DEVICES"):
            host_devices.configure({"JAXMM_HOST_DEVICES": bad})


def test_this_process_uses_every_core():
    """The test process imported jaxmm before JAX's backend started: one device per core (unless opted out)."""
    want = 1 if os.environ.get("JAXMM_HOST_DEVICES") == "1" else host_devices.default_count()
    if "--xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "").replace(
        f"--xla_force_host_platform_device_count={want}", ""
    ):
        pytest.skip("XLA_FLAGS sets its own device count")
    assert len(jax.devices()) == want


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two host devices (a multi-core machine)")
def test_sharded_batch_matches_one_device():
    """The batch split over the devices gives the one-device numbers to rounding, and the output is sharded."""
    n = len(jax.devices())
    x0 = np.asarray(jaxmm.NHNH.paper_state()) + np.random.default_rng(0).normal(0, 0.05, (2 * n, 11))
    kw = dict(t_final=0.5, dt=1e-3, mode="kinematic", save_dt=0.1)
    one = jaxmm.Simulator("nhnh", shard=False, **kw).run(x0=x0)
    split = jaxmm.Simulator("nhnh", **kw).run(x0=x0)
    np.testing.assert_allclose(split.state, one.state, rtol=1e-13, atol=1e-13)
    assert host_devices.batch_sharding(2 * n) is not None
    assert host_devices.batch_sharding(2 * n + 1) is None  # uneven: one device runs it


@pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two host devices (a multi-core machine)")
def test_sharded_fast_path_matches_one_device():
    """The fast path splits the batch explicitly (shard_map: XLA cannot partition the C kernel's custom call)."""
    n = len(jax.devices())
    x0 = np.asarray(jaxmm.NHNH.paper_state()) + np.random.default_rng(1).normal(0, 0.05, (4 * n, 11))
    kw = dict(t_final=0.2, dt=1e-3, save_dt=0.1, fast=True)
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
