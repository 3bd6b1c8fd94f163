"""Run a sweep's chunks as tasks on a Dask distributed cluster (the optional extra ``jaxmm[dist]``).

    jaxmm sweep FILE.toml --out DIR --scheduler local:N          # a LocalCluster of N worker processes here
    jaxmm sweep FILE.toml --out DIR --scheduler tcp://host:8786  # a running scheduler (dask-jobqueue, dask-mpi...)
    jaxmm sweep FILE.toml --out DIR --scheduler scheduler.json   # ... found through its scheduler file

Who does what:

- The client (the ``jaxmm sweep`` process) validates the spec, asks one worker
  which device it computes on, creates the store (or reopens it with
  ``--resume``), submits one task per missing chunk, shows progress as they
  finish, and marks the store complete once every chunk's marker exists. It
  never compiles the rollout.
- A worker process builds the sweep's Simulator once, on its first chunk
  (a per-process cache keyed by the spec text, the device and the x64
  setting, :func:`_worker_state`), and reuses the compiled rollout for every
  later chunk: a chunk task costs its rollouts, not a compile.
- Writes: a worker that sees the store writes its chunk's data and then its
  marker itself, exactly as a local run does (different chunks are different
  zarr chunk files, see :mod:`jaxmm.studies.sweep.store`). That needs a filesystem
  shared by the client and the workers (NFS, Lustre, GPFS: the usual case on
  a cluster) and is what happens there; the results then never pass through
  the client. A worker that does not see the store (the client's token file
  is not there: no shared filesystem) instead returns the chunk's metrics and
  the client writes them ("gathered"). Gathering is the fallback rather than
  the rule because it funnels every write through one process, but it is
  cheap (about 30 numbers per rollout) and keeps such clusters usable. The
  store's ``execution`` attribute records how many chunks went each way.
- Failures: a worker that dies loses only the chunk it was computing (its
  partial data has no marker, so it is never read) and the scheduler
  reschedules that task on a live worker (at most
  ``distributed.scheduler.allowed-failures`` times, then :class:`ClusterError`).
  Chunks are computed by the same compiled program on any worker, so the
  store equals a single-process run's bit for bit (tested in float64 on CPU).
  A client interrupted by Ctrl-C cancels its tasks; the chunks already written
  keep their markers, and ``--resume`` continues on any scheduler, or none.

Worker processes on one machine each use one XLA host device and one thread
(:func:`worker_env`), so N workers on N cores do not oversubscribe them.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

from ...errors import InputError
from ...io import device_description, write_text_atomic
from ...runtime import Settings, select_device, set_x64
from . import run as _run
from .spec import SweepSpec, parse_spec
from .store import SweepStore

# The client's token in DIR: a worker that reads the same token sees the client's store (shared filesystem).
TOKEN = ".jaxmm-client"
INSTALL_HINT = "pip install 'jaxmm[dist]'"
# Compiled simulators a worker keeps (one per sweep it has served; a long-lived shared cluster serves many).
_CACHE_SIZE = 4


class ClusterError(RuntimeError):
    """The cluster could not finish a chunk (its task killed too many workers); the store keeps the rest."""


# --- configuration ----------------------------------------------------------------------
def parse_scheduler(text: str) -> tuple[str, int | str]:
    """``--scheduler`` -> ("local", n_workers), ("file", path) or ("address", address); InputError otherwise."""
    text = str(text)
    if text == "local" or text.startswith("local:"):
        n = os.cpu_count() or 1
        if text != "local":
            try:
                n = int(text.split(":", 1)[1])
            except ValueError:
                n = 0
        if n < 1:
            raise InputError(f"--scheduler {text!r}: local:N needs a whole number of workers N >= 1")
        return "local", n
    if text.endswith(".json"):
        if not Path(text).is_file():
            raise InputError(f"--scheduler {text}: scheduler file not found")
        return "file", text
    if ":" in text:
        return "address", text
    raise InputError(f"--scheduler {text!r}: expected local:N, a scheduler address (tcp://host:8786) "
                     "or a scheduler file (scheduler.json)")  # fmt: skip


def worker_env(device: str = "auto", xla_flags: str = "") -> dict[str, str]:
    """Environment variables for jaxmm's Dask worker processes (applied by LocalCluster here; on a
    cluster, export them in the job script, e.g. dask-jobqueue's ``job_script_prologue``).

    One XLA host device (the XLA flag, replacing any device count in ``xla_flags``, the
    client's XLA_FLAGS): a worker runs one chunk at a time, and the machine's cores go to
    the other workers. One thread for XLA's Eigen kernels and for BLAS/OpenMP, for the same
    reason. No GPU memory preallocation, so several workers can share a GPU; with
    ``device="cpu"``, JAX_PLATFORMS=cpu keeps workers off a GPU altogether.
    """
    ours = ("--xla_force_host_platform_device_count=1", "--xla_cpu_multi_thread_eigen=false")
    keep = [f for f in xla_flags.split() if not f.startswith(tuple(o.split("=")[0] for o in ours))]
    flags = [*keep, *ours]
    env = dict(XLA_FLAGS=" ".join(flags), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", XLA_PYTHON_CLIENT_PREALLOCATE="false")  # fmt: skip
    if device == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    return env


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise InputError(f"--scheduler needs Dask's distributed scheduler (not installed): {INSTALL_HINT}") from None
    return distributed


@contextlib.contextmanager
def connect(scheduler: str, device: str = "auto", xla_flags: str = ""):
    """A ``distributed.Client`` for ``--scheduler`` (starting and closing a LocalCluster for ``local:N``)."""
    distributed = _import_distributed()
    kind, where = parse_scheduler(scheduler)
    if kind == "local":
        import dask

        # One task at a time per worker thread (not the default 1.1): "in flight" is then exactly one chunk.
        with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
            cluster = distributed.LocalCluster(n_workers=where, threads_per_worker=1, processes=True,
                                               env=worker_env(device, xla_flags), dashboard_address=None)  # fmt: skip
        with cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(scheduler_file=where) if kind == "file" else distributed.Client(where)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    with client:
        yield client


# --- the worker side ----------------------------------------------------------------------
_CACHE: dict = {}
_LOCK = threading.Lock()


def _worker_state(spec_text: str, spec_path: str | None, device: str, x64: bool, settings: Settings):
    """(spec, simulator, dt="auto" simulators, device description), built once per worker process.

    The simulator is jitted and compiles on its first chunk; every later chunk
    of the same sweep reuses it. The lock serialises the first build where a
    worker runs several threads.
    """
    key = (spec_text, device, x64, settings)
    with _LOCK:
        if key not in _CACHE:
            set_x64(x64)  # mirror the client (the CLI turns x64 on): this worker process's own set-up
            dev = select_device(device)
            spec = parse_spec(spec_text, spec_path)
            if len(_CACHE) >= _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
            sim = _run.make_simulator(spec, settings=settings)
            kind = _run.prepare_fields(spec, sim)
            _CACHE[key] = (spec, sim, {}, device_description(dev), kind)
        return _CACHE[key]


def probe_device(device: str) -> str:
    """On a worker: the description of the device ``device`` selects; InputError if there is none."""
    return device_description(select_device(device))


def _sees_store(out_dir: str, token: str) -> bool:
    try:
        return (Path(out_dir) / TOKEN).read_text() == token
    except OSError:
        return False


def compute_chunk(spec_text: str, spec_path: str | None, out_dir: str, token: str, i: int, device: str, x64: bool,
                  settings: Settings):  # fmt: skip
    """On a worker: compute chunk ``i``; write it into the store if this worker sees it, else return it.

    Returns (i, number of rollouts, metrics or None when written here, info
    with the worker's name, device and compile count).
    """
    spec, sim, auto_sims, dev, kind = _worker_state(spec_text, spec_path, device, x64, settings)
    store = SweepStore(out_dir, spec) if _sees_store(out_dir, token) else None
    info = dict(worker=f"{socket.gethostname()}:{os.getpid()}", device=dev, rhs=kind)
    if store is not None and i in store.done():
        # Already written: Dask reruns a finished task whose result was still on a worker that died
        # (or a cancelled task of an earlier client ran to its end). The marker says the data is there.
        return i, _run.n_runs_in(spec, [i]), None, dict(info, compiles=_compiles(sim, auto_sims), rerun=True)
    metrics = _run.run_chunk(spec, sim, i, auto_sims)
    info["compiles"] = _compiles(sim, auto_sims)
    n = len(metrics["outcome"])
    if store is not None:
        store.write_chunk(i, metrics)
        return i, n, None, info
    return i, n, metrics, info


def _compiles(sim, auto_sims) -> int:
    return sim.n_traces + sum(s.n_traces for s in auto_sims.values())


# --- the client side ------------------------------------------------------------------------
def run_sweep_dask(spec: SweepSpec, out_dir, scheduler: str, *, resume: bool = False, progress: bool = True,
                   device: str = "auto", settings: Settings | None = None, log=None) -> SweepStore:  # fmt: skip
    """Run every chunk not yet in the store as a task on the cluster ``scheduler``, then mark it complete.

    Same store, markers and resume semantics as :func:`jaxmm.studies.sweep.run.run_sweep`
    (see the module docstring for who writes what). Raises InputError for a bad
    ``--scheduler`` or ``--device`` (before anything is written), and
    :class:`ClusterError` when a chunk's task keeps killing workers. ``settings`` travel to
    the workers with each task.
    """
    import jax
    from tqdm import tqdm

    distributed = _import_distributed()
    _run.check_budget(spec, out_dir)  # the client's view: the store it will read; workers size their own chunks
    t0 = time.perf_counter()
    x64 = bool(jax.config.jax_enable_x64)
    settings = settings or Settings()
    with connect(scheduler, device, settings.xla_flags) as client:
        # One worker checks the device first: a --device gpu without a GPU fails here, before anything is written.
        dev = client.submit(probe_device, device, pure=False).result()
        # For its step and what it will run only; the client never runs (so never compiles) it.
        sim = _run.make_simulator(spec, settings=settings)
        store = SweepStore.create_or_resume(out_dir, spec, resume=resume, dt_used=sim.dt, device=dev,
                                            rhs_kind=sim.rhs_kind)  # fmt: skip
        _run.repair(store, range(spec.n_chunks), log)
        token = uuid.uuid4().hex
        write_text_atomic(store.dir / TOKEN, token)
        done = store.done()
        todo = [i for i in range(spec.n_chunks) if i not in done]
        n_workers = len(client.nthreads())
        bar = tqdm(total=spec.n_runs, initial=_run.n_runs_in(spec, done), unit="rollout", disable=not progress,
                   file=sys.stderr, desc=f"{spec.system} {spec.mode} on dask", dynamic_ncols=True)  # fmt: skip
        bar.set_postfix_str(f"{n_workers} workers compiling")
        out_abs = str(store.dir.absolute())
        pending = {i: client.submit(compute_chunk, spec.text, spec.path, out_abs, token, i, device, x64, settings,
                                    key=f"jaxmm-chunk-{i:06d}-{token[:8]}", priority=-i) for i in todo}  # fmt: skip
        workers: dict[str, dict] = {}
        gathered = 0
        try:
            for fut in distributed.as_completed(list(pending.values())):
                try:
                    i, n, metrics, info = fut.result()
                    # Let go of the result at once: Dask recomputes a lost result that is still wanted, so a
                    # worker that dies would otherwise take the results of all its finished chunks with it.
                    del pending[i]
                    fut.release()
                except distributed.KilledWorker:
                    raise ClusterError(
                        "a chunk's task was on a worker that died, more often than distributed.scheduler."
                        "allowed-failures permits, and was given up; the finished chunks are kept, --resume continues"
                    ) from None
                if metrics is not None:
                    store.write_chunk(i, metrics)
                    gathered += 1
                w = workers.setdefault(info["worker"], dict(chunks=0, device=info["device"], rhs=info["rhs"],
                                                            compiles=0))  # fmt: skip
                w["chunks"] += 1
                w["compiles"] = max(w["compiles"], info["compiles"])
                bar.update(n)
                bar.set_postfix_str(f"chunk {i + 1}/{spec.n_chunks}, {len(workers)} workers")
        except BaseException:
            client.cancel(list(pending.values()))  # running tasks finish (and write) or die with the cluster
            raise
        finally:
            bar.close()
            (store.dir / TOKEN).unlink(missing_ok=True)
    execution = dict(scheduler=scheduler, n_chunks=len(todo), written_by_workers=len(todo) - gathered,
                     gathered_by_client=gathered, workers=workers)  # fmt: skip
    store.update_attrs(execution=json.dumps(execution))
    _await_markers(store)
    store.mark_complete()
    store.elapsed = time.perf_counter() - t0
    store.execution = execution
    return store


def _await_markers(store: SweepStore, timeout: float = 60.0):
    """Give a shared filesystem time to show the client the markers other hosts wrote (NFS caches
    directory listings for up to ~30 s); every task has reported its chunk written by now."""
    deadline = time.monotonic() + timeout
    while store.missing() and time.monotonic() < deadline:
        time.sleep(1.0)
