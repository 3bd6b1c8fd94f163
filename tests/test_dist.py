"""Scale-out: a sweep on a Dask cluster, with a worker killed mid-sweep, interrupted on the client,
and as job-array shards merged afterwards, always gives the single-process store, bit for bit.

Costs are compiles (a few seconds each for the kinematic (nh,nh) loop used here) and cluster starts:

- the single-process reference and every in-process run (shards, merges, resumes) share one
  compiled Simulator (``shared_simulator`` memoises ``jaxmm.studies.sweep.run.make_simulator``, as in
  test_sweep.py; the store, chunking, shard and merge logic run unchanged);
- ``--scheduler local:2`` starts its own LocalCluster (two worker processes, each compiling once);
- the worker-kill and client-interrupt tests share one LocalCluster (``cluster``), whose workers
  compile once for both; the worker started in place of the killed one compiles once more.

"Identical" compares every data variable byte for byte (float64) and every coordinate; of the
attributes, all but ``provenance`` (the creating process's host, platform and device, which may
legitimately differ) and ``execution`` (who computed which chunks, only written by Dask runs) must
be equal too.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sweep_support import run_cli, sweep_cli

from jaxmm.studies.sweep import load_spec
from jaxmm.studies.sweep import run as sweep_run
from jaxmm.studies.sweep.shard import describe_missing, parse_shard, shard_chunks, shard_of
from jaxmm.studies.sweep.store import InputError, SweepStore, open_results

# 4 x 3 grid x 10 Monte-Carlo samples = 120 runs in 60 chunks of 2: 400 RK4 steps per rollout,
# ~50 ms per chunk, so a sweep lasts a few seconds after its compile and a kill lands mid-sweep.
SPEC = """
# scale-out test sweep
[sweep]
system = "nhnh"
mode = "kinematic"
t_final = 2.0
dt = 5e-3
chunk_size = 2

[[axis]]
key = "gains.k2"
log = [0.05, 1.0, 4]

[[axis]]
key = "gains.Lambda"
values = [1.0, 2.0, 4.0]

[montecarlo]
samples = 10
seed = 3

[montecarlo.box]
"init.l" = [-0.3, 0.3]
"""
N_CHUNKS = 60
LEGITIMATELY_DIFFERENT_ATTRS = {"provenance", "execution", "complete"}


def markers(out: Path) -> set[int]:
    d = out / "chunks"
    return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


def assert_identical(a, b):
    """Two opened stores hold the same results, bit for bit (see the module docstring)."""
    assert set(a.data_vars) == set(b.data_vars)
    for k in a.data_vars:
        assert a[k].dims == b[k].dims and a[k].dtype == b[k].dtype, k
        assert a[k].values.tobytes() == b[k].values.tobytes(), f"{k} differs"
    assert set(a.coords) == set(b.coords)
    for c in a.coords:
        assert a[c].values.tobytes() == b[c].values.tobytes(), c
    keys = (set(a.attrs) | set(b.attrs)) - LEGITIMATELY_DIFFERENT_ATTRS
    assert {k: a.attrs.get(k) for k in keys} == {k: b.attrs.get(k) for k in keys}
    assert a.attrs["complete"] == b.attrs["complete"] == 1


@pytest.fixture(scope="module", autouse=True)
def restore_environ():
    """Dask's nanny sets OMP_NUM_THREADS and friends in the starting process's environment; undo that."""
    saved = dict(os.environ)
    yield
    os.environ.clear()
    os.environ.update(saved)


_real_make_simulator = sweep_run.make_simulator
_SIMULATORS: dict = {}


@pytest.fixture(scope="module", autouse=True)
def shared_simulator():
    """In-process sweeps of the same spec share one Simulator, hence one compile (workers compile their own)."""

    def shared(spec, dt=None, settings=None, log=None):
        key = (spec.text, dt)
        if key not in _SIMULATORS:
            _SIMULATORS[key] = _real_make_simulator(spec, dt, settings, log)
        return _SIMULATORS[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep_run, "make_simulator", shared)
        yield


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("spec") / "scale.toml"
    p.write_text(textwrap.dedent(SPEC))
    assert load_spec(p).n_chunks == N_CHUNKS
    return p


@pytest.fixture(scope="module")
def reference(spec_path, tmp_path_factory):
    """The single-process run of the sweep."""
    out = tmp_path_factory.mktemp("reference") / "out"
    rc, _, err = sweep_cli(spec_path, out)
    assert rc == 0, err
    return open_results(out)


def _execution(out: Path) -> dict:
    return json.loads(open_results(out).attrs["execution"])


# =============================================================================================
# Dask
# =============================================================================================
@pytest.mark.slow  # a Dask LocalCluster of fresh workers: ~65 s
def test_local_cluster_equals_single_process(spec_path, reference, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    rc, stdout, err = sweep_cli(spec_path, out, "--scheduler", "local:2")
    assert rc == 0, err
    assert (out / "COMPLETE").exists() and markers(out) == set(range(N_CHUNKS))
    assert_identical(open_results(out), reference)
    ex = _execution(out)
    # A shared filesystem here: the workers wrote every chunk themselves, the client none.
    assert ex["written_by_workers"] == N_CHUNKS and ex["gathered_by_client"] == 0
    assert sum(w["chunks"] for w in ex["workers"].values()) == N_CHUNKS
    assert all(w["compiles"] == 1 for w in ex["workers"].values()), ex["workers"]  # once per worker, not per task
    assert all(w["device"].startswith("cpu") for w in ex["workers"].values())
    assert json.loads(open_results(out).attrs["provenance"])["device"].startswith("cpu")
    assert "written by the workers" in stdout
    assert not (out / ".jaxmm-client").exists()


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two worker processes (configured as jaxmm's local:N) and a client to it."""
    distributed = pytest.importorskip("distributed")
    import dask

    from jaxmm.studies.sweep.dist import worker_env

    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, env=worker_env(),
                                      dashboard_address=None)  # fmt: skip
    with lc, distributed.Client(lc) as client:
        yield lc, client


def _executing(dask_worker):
    return dask_worker.state.executing_count  # includes cancelled tasks still running in a thread


def _idle(client, timeout=60):
    """Wait until the cluster runs no task (cancelled ones included) and has two workers.

    The scheduler forgets a cancelled task at once (``processing`` is empty), but its worker thread runs on
    and may still write its chunk: the workers' own count of executing tasks covers those.
    """
    deadline = time.monotonic() + timeout
    while (any(client.processing().values()) or len(client.nthreads()) < 2
           or any(client.run(_executing).values())):  # fmt: skip
        assert time.monotonic() < deadline, "the cluster did not settle"
        time.sleep(0.05)


@pytest.mark.slow
def test_killed_worker_loses_only_its_chunk(spec_path, reference, cluster, tmp_path):
    lc, client = cluster
    _idle(client)
    pids = client.run(os.getpid)  # {worker address: pid}
    out = tmp_path / "out"
    seen: dict = {}

    def kill_one_worker_mid_sweep():
        deadline = time.monotonic() + 300
        while len(markers(out)) < 3:
            if time.monotonic() > deadline:
                return
            time.sleep(0.005)
        busy = [addr for addr, keys in client.processing().items() if keys and addr in pids]
        addr = busy[0] if busy else next(iter(pids))
        seen["finished"] = {i: os.stat(out / "chunks" / f"{i:06d}") for i in markers(out)}
        os.kill(pids[addr], signal.SIGKILL)
        seen["killed"] = pids[addr]

    killer = threading.Thread(target=kill_one_worker_mid_sweep)
    killer.start()
    rc, _, err = sweep_cli(spec_path, out, "--scheduler", lc.scheduler_address)
    killer.join()
    assert rc == 0, err
    assert "killed" in seen, "no worker was killed"
    assert 3 <= len(seen["finished"]) < N_CHUNKS, "the kill did not land mid-sweep"
    with pytest.raises(ProcessLookupError):
        os.kill(seen["killed"], 0)
    # The chunks finished before the kill were not recomputed (their markers are the same files) ...
    for i, st in seen["finished"].items():
        now = os.stat(out / "chunks" / f"{i:06d}")
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns), f"chunk {i} was written again"
    # ... the killed worker's in-flight chunk was rescheduled, and the store is the single-process one.
    assert (out / "COMPLETE").exists() and markers(out) == set(range(N_CHUNKS))
    assert_identical(open_results(out), reference)
    assert all(w["compiles"] == 1 for w in _execution(out)["workers"].values())


@pytest.mark.slow
def test_client_interrupted_resumes_on_another_scheduler(spec_path, reference, cluster, tmp_path, monkeypatch):
    """Ctrl-C on the client of a Dask run, then --resume without Dask: only the missing chunks are computed."""
    import distributed

    lc, client = cluster
    _idle(client)
    out = tmp_path / "out"
    real = distributed.as_completed

    def interrupted_after_5(futures):
        for n, fut in enumerate(real(futures)):
            if n == 5:
                raise KeyboardInterrupt
            yield fut

    monkeypatch.setattr(distributed, "as_completed", interrupted_after_5)
    rc, _, err = sweep_cli(spec_path, out, "--scheduler", lc.scheduler_address)
    assert rc == 130 and "interrupted" in err and "--resume" in err
    monkeypatch.setattr(distributed, "as_completed", real)
    _idle(client)  # tasks cancelled while running finish first (and may still write their chunk)
    done = markers(out)
    assert 5 <= len(done) < N_CHUNKS and not (out / "COMPLETE").exists()
    with pytest.raises(InputError, match="incomplete"):
        open_results(out)

    computed, real_chunk = [], sweep_run.run_chunk
    monkeypatch.setattr(
        sweep_run, "run_chunk", lambda spec, sim, i, *a: computed.append(i) or real_chunk(spec, sim, i, *a)
    )
    rc, _, err = sweep_cli(spec_path, out, "--resume")
    assert rc == 0, err
    assert sorted(computed) == sorted(set(range(N_CHUNKS)) - done)
    assert_identical(open_results(out), reference)


@pytest.mark.slow
def test_workers_without_the_store_return_their_chunks(spec_path, reference, cluster, tmp_path, monkeypatch):
    """No shared filesystem: the workers do not find the client's token, so the client writes every chunk."""
    from jaxmm.studies.sweep import dist

    lc, client = cluster
    _idle(client)
    monkeypatch.setattr(dist, "TOKEN", ".token-the-workers-look-for-elsewhere")  # this (client) process only
    out = tmp_path / "out"
    rc, stdout, err = sweep_cli(spec_path, out, "--scheduler", lc.scheduler_address)
    assert rc == 0, err
    ex = _execution(out)
    assert ex["gathered_by_client"] == N_CHUNKS and ex["written_by_workers"] == 0
    assert f"{N_CHUNKS} gathered by the client" in stdout
    assert_identical(open_results(out), reference)


# =============================================================================================
# Job-array shards
# =============================================================================================
def test_shards_merged_equal_single_process(spec_path, reference, tmp_path):
    out = tmp_path / "out"
    for i in (1, 2, 3):  # no --resume: the 2nd and 3rd shard join the store the 1st created
        rc, stdout, err = sweep_cli(spec_path, out, "--shard", f"{i}/3")
        assert rc == 0, err
        assert markers(out) == {c for c in range(N_CHUNKS) if shard_of(c, 3) <= i}
        assert "--merge" in stdout
    assert not (out / "COMPLETE").exists()  # shards never mark the store complete ...
    with pytest.raises(InputError, match="--merge"):
        open_results(out)
    rc, stdout, err = run_cli(["sweep", "--merge", out, "--no-report"])  # ... the merge does
    assert rc == 0, err
    assert "complete" in stdout
    assert_identical(open_results(out), reference)
    rc, _, err = run_cli(["sweep", "--merge", out, "--no-report"])  # merging again changes nothing
    assert rc == 0, err


@pytest.mark.slow
def test_missing_shard_is_named(spec_path, reference, tmp_path):
    out = tmp_path / "out"
    for i in (1, 3):
        rc, _, err = sweep_cli(spec_path, out, "--shard", f"{i}/3")
        assert rc == 0, err
    rc, _, err = run_cli(["sweep", "--merge", out, "--no-report"])
    assert rc == 1, err  # exit 1: the sweep is unfinished (2 is for bad input)
    want = describe_missing(shard_chunks(N_CHUNKS, 2, 3), 3)
    assert want.startswith("shard 2/3 missing chunks 1, 4, 7") and want in err, err
    assert "shard 1/3" not in err and "shard 3/3" not in err
    assert not (out / "COMPLETE").exists()
    rc, _, err = run_cli(["report", out])  # the report says the same
    assert rc == 2 and "shard 2/3 missing chunks 1, 4" in err
    # A shard count that disagrees with the store's is refused, naming the count in use.
    rc, _, err = sweep_cli(spec_path, out, "--shard", "2/4")
    assert rc == 2 and "3 shards" in err and "--shard I/3" in err

    rc, _, err = sweep_cli(spec_path, out, "--shard", "2/3")
    assert rc == 0, err
    rc, _, err = run_cli(["sweep", "--merge", out, "--no-report"])
    assert rc == 0, err
    assert_identical(open_results(out), reference)


def test_shard_arithmetic():
    assert parse_shard("2/3") == (2, 3)
    for bad in ("0/3", "4/3", "2", "a/b", "1/0"):
        with pytest.raises(InputError, match="--shard"):
            parse_shard(bad)
    parts = [shard_chunks(10, i, 3) for i in (1, 2, 3)]
    assert sorted(sum(parts, [])) == list(range(10)) and parts[1] == [1, 4, 7]
    assert all(shard_of(c, 3) == i for i, p in enumerate(parts, 1) for c in p)
    assert describe_missing([4, 1, 2], 3) == "shard 2/3 missing chunks 1, 4; shard 3/3 missing chunk 2"
    assert describe_missing([5], None) == "missing chunk 5"


def test_concurrent_creation_makes_one_store(spec_path, tmp_path):
    """Shards starting together: one process creates the store, the others join it; none fails or wipes it."""
    spec = load_spec(spec_path)
    out = tmp_path / "out"
    out.mkdir()  # an empty directory made beforehand (as a job script would) is fine too
    barrier, results = threading.Barrier(4), []

    def create():
        barrier.wait()
        try:
            results.append(SweepStore.create_or_resume(out, spec, resume=False, dt_used=0.005, join=True))
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            results.append(exc)

    threads = [threading.Thread(target=create) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(isinstance(r, SweepStore) for r in results), results
    assert (out / "spec.toml").read_text() == spec.text
    assert sorted(p.name for p in out.iterdir()) == ["chunks", "results.zarr", "spec.toml"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "a temporary skeleton was left behind"
    # Without --shard (join), an existing store still needs --resume; another spec is refused either way.
    with pytest.raises(InputError, match="--resume"):
        SweepStore.create_or_resume(out, spec, resume=False, dt_used=0.005)
    other = load_spec(_write(tmp_path / "other.toml", SPEC.replace("seed = 3", "seed = 4")))
    with pytest.raises(InputError, match="different sweep"):
        SweepStore.create_or_resume(out, other, resume=False, dt_used=0.005, join=True)


def _write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


# =============================================================================================
# Flags: refused before anything is computed or written
# =============================================================================================
@pytest.fixture
def no_compute(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a chunk was computed for bad input")

    monkeypatch.setattr(sweep_run, "run_chunk", refuse)


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--scheduler", "local:0"], ["--scheduler", "local:N"]),
        (["--scheduler", "nowhere"], ["--scheduler", "tcp://host:8786"]),
        (["--scheduler", "missing.json"], ["--scheduler", "scheduler file not found"]),
        (["--shard", "4/3"], ["--shard", "1 <= I <= N"]),
        (["--shard", "1/3", "--scheduler", "local:2"], ["--scheduler and --shard"]),
        (["--device", "tpu"], ["--device", "invalid choice"]),
    ],
)
def test_bad_flags_are_refused(spec_path, tmp_path, no_compute, extra, words):
    out = tmp_path / "out"
    rc, _, err = sweep_cli(spec_path, out, *extra)
    assert rc == 2 and all(w in err for w in words), err
    assert not out.exists()


def test_merge_takes_no_sweep_file(spec_path, tmp_path, no_compute):
    rc, _, err = run_cli(["sweep", spec_path, "--merge", tmp_path])
    assert rc == 2 and "--merge DIR takes no FILE.toml" in err
    rc, _, err = run_cli(["sweep", "--merge", tmp_path / "nothing"])
    assert rc == 2 and "no sweep here" in err
    rc, _, err = run_cli(["sweep", "--out", tmp_path / "x"])
    assert rc == 2 and "FILE.toml" in err


def test_scheduler_without_dask_says_what_to_install(spec_path, tmp_path, no_compute, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` raises ImportError
    rc, _, err = sweep_cli(spec_path, tmp_path / "out", "--scheduler", "local:2")
    assert rc == 2 and "pip install 'jaxmm[dist]'" in err, err
    assert not (tmp_path / "out").exists()


def test_device_gpu_without_gpu_is_refused(spec_path, tmp_path, no_compute):
    import jax

    if any(d.platform == "gpu" for d in jax.devices()):
        pytest.skip("a GPU is visible here")
    rc, _, err = sweep_cli(spec_path, tmp_path / "out", "--device", "gpu")
    assert rc == 2 and "--device gpu" in err and "no GPU" in err, err
    assert not (tmp_path / "out").exists()


def test_worker_env_gives_one_device_and_one_thread():
    from jaxmm.studies.sweep.dist import worker_env

    env = worker_env("cpu", "--xla_force_host_platform_device_count=8 --xla_dump_to=/tmp/x")
    assert env["OMP_NUM_THREADS"] == "1" and env["JAX_PLATFORMS"] == "cpu"
    flags = env["XLA_FLAGS"].split()
    assert "--xla_dump_to=/tmp/x" in flags and "--xla_force_host_platform_device_count=1" in flags
    assert not any(f.endswith("=8") for f in flags)
    assert "JAX_PLATFORMS" not in worker_env("auto", "")
    assert np.all([isinstance(v, str) for v in env.values()])
