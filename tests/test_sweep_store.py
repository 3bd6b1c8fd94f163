"""The sweep store: its layout, the run order, resume after an interruption, killed writes never read as
complete. Slow (``-m slow``): SIGKILL of a real ``jaxmm sweep`` process, then resume.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from sweep_support import (
    THETA_ERR,
    _console_script,
    assert_same_results,
    marker_indices,
    run_cli,
    spec_text,
    sweep_cli,
    write,
)

from jaxmm import InputError
from jaxmm.outcomes import OUTCOMES
from jaxmm.studies.sweep import load_spec
from jaxmm.studies.sweep.store import SweepStore, open_results

pytestmark = pytest.mark.usefixtures("reuse_compiled_simulators")


# =============================================================================================
# Store layout and the run order as seen in the results
# =============================================================================================
def test_store_layout(nhnh_sweep):
    spec, ds, out = nhnh_sweep["spec"], nhnh_sweep["ds"], nhnh_sweep["out"]
    assert spec.n_runs == 8 and spec.n_chunks == 4
    # dimensions named for keyword selection (gains.k3 -> gains_k3), the sweep file's key kept as an attribute
    assert ds["final_error"].dims == ("gains_k3", "x0_th1", "sample", "subsystem")
    assert ds["peak_tau"].dims == ("gains_k3", "x0_th1", "sample", "tau")
    assert ds["outcome"].dims == ("gains_k3", "x0_th1", "sample")
    np.testing.assert_array_equal(ds["gains_k3"].values, [-2.0, 1.0])
    np.testing.assert_array_equal(ds["x0_th1"].values, [-0.1, 0.1])
    np.testing.assert_array_equal(ds["init_l"].values, spec.samples()["init.l"])
    assert ds["init_l"].dims == ("sample",)
    assert [ds[d].attrs["key"] for d in ("gains_k3", "x0_th1", "init_l")] == ["gains.k3", "x0.th1", "init.l"]
    assert list(ds["subsystem"].values) == ["platform", "arm"]
    assert list(ds["tau"].values) == ["tau_R", "tau_L", "tau_1", "tau_w"]
    assert ds.attrs["spec_toml"] == nhnh_sweep["spec_path"].read_text()
    assert (out / "spec.toml").read_text() == nhnh_sweep["spec_path"].read_text()
    assert ds.attrs["complete"] == 1 and ds.attrs["dt_used"] == pytest.approx(1e-3, rel=1e-12)
    assert json.loads(ds.attrs["outcome_names"]) == list(OUTCOMES)
    assert json.loads(ds.attrs["summary_config"])["tol"] == 0.05
    assert marker_indices(out) == {0, 1, 2, 3}
    for i in range(4):  # each marker: the runs it covers and a checksum per array (tests/test_integrity.py)
        marker = json.loads((out / "chunks" / f"{i:06d}").read_text())
        assert marker["runs"] == [2 * i, 2 * i + 2] and set(marker["sha256"]) == set(ds.data_vars)
    assert json.loads((out / "COMPLETE").read_text()) == dict(n_runs=8, n_chunks=4)
    assert np.all(ds["outcome"].values >= 0), "a run was left at the store's fill value"
    assert str(out / "results.zarr") in nhnh_sweep["stdout"]


def test_results_follow_the_run_order(nhnh_sweep):
    """Grid x samples in C order (samples last): each run's initial errors match its overrides."""
    spec, ds = nhnh_sweep["spec"], nhnh_sweep["ds"]
    e0 = ds["initial_error"]
    # The platform starts at (l, theta~) = (the run's sample of init.l, 0.1).
    want = np.hypot(ds["init_l"].values, THETA_ERR)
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
        assert ov["gains.k3"] == ds["gains_k3"].values[k3] and ov["x0.th1"] == ds["x0_th1"].values[th1]
        assert ov["init.l"] == ds["init_l"].values[smp]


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
    # Chunks are written as they finish, so with two devices the two written may be 0 and 2 (chunk 1's device
    # slower, e.g. still compiling): the store holds exactly those, and the resume computes exactly the others.
    written = set(writes[:2])
    assert marker_indices(out) == written and not (out / "COMPLETE").exists()
    with pytest.raises(InputError, match="incomplete"):
        open_results(out)

    monkeypatch.setattr(SweepStore, "write_chunk", real_write)
    count_chunks.clear()
    rc, _, err = sweep_cli(spec_path, out, "--resume")
    assert rc == 0, err
    assert sorted(count_chunks) == sorted(set(range(n)) - written), "finished chunks recomputed or missing skipped"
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
