"""Run a sweep: chunks of rollouts through the jitted batched simulator into the store."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import numpy as np

from ...runtime import Settings
from ...simulate import AUTO_REFINEMENTS, Simulator, dt_classes, finest_class, needs_smaller_step
from ...systems.theory import violation_bits
from .budget import check_budget
from .shard import shard_chunks
from .spec import SweepSpec
from .store import IncompleteError, SweepStore, corrupt_message, incomplete_message


def make_simulator(spec: SweepSpec, dt: float | None = None, settings: Settings | None = None, log=None) -> Simulator:
    """The summaries-only simulator of a sweep (no trajectory is kept); ``dt`` overrides spec.dt."""
    dt = dt if dt is not None else (spec.dt_max if spec.dt == "auto" else spec.dt)
    return spec_simulator(spec, dt, settings, log, save_dt=None, shard=False, warn_numerics=False)


def spec_simulator(spec: SweepSpec, dt: float, settings: Settings | None, log, **options) -> Simulator:
    """A Simulator of the sweep ``spec``'s configuration at step ``dt``; ``options``: the rest of its arguments
    (``save_dt``, ``shard``, ``warn_numerics``). The one place that maps a sweep file onto a Simulator: the sweep's
    own (:func:`make_simulator`) and ``jaxmm inspect``'s re-runs (``jaxmm.cli.inspect.rerun_simulator``)."""
    settings = settings or Settings()
    return Simulator(spec.system, t_final=spec.t_final, dt=dt, mode=spec.mode, coriolis=spec.coriolis,
                     correction=spec.correction, summary=spec.summary, frenet_tol=spec.frenet_tol,
                     singular_tol=spec.singular_tol, dtype=spec.dtype, rhs=spec.rhs, backend=settings.backend,
                     settings=settings, log=log, **options)  # fmt: skip


def prepare_fields(spec: SweepSpec, sim: Simulator):
    """Build ``sim``'s vector field for the sweep's runs now (derivation and C build happen here, once, before
    any chunk is traced on a device thread). Returns what computes them (the field's kind)."""
    args, in_axes, _ = sim.prepare(**spec.batch(np.arange(min(2, spec.n_runs))))
    return sim.field(args, in_axes).kind


def run_chunk(spec: SweepSpec, sim: Simulator, i: int, auto_sims: dict | None = None) -> dict:
    """Metrics of chunk ``i`` (numpy arrays with a leading run axis): the summaries, the step each run used
    (``dt``) and the sufficient conditions its gains violate (``conditions_violated``,
    :func:`jaxmm.systems.theory.violation_bits`, K2 judged against the run's own sup ||K_l||).

    The last chunk is padded to ``chunk_size`` (repeating its last run) so
    every chunk reuses one compiled batch shape; the padding is dropped.
    With ``dt = "auto"``, ``auto_sims`` caches the simulator of each step class
    across chunks (see :func:`_run_auto`).
    """
    sl = spec.chunk_slice(i)
    idx = np.arange(sl.start, sl.stop)
    batch = spec.batch(idx)
    if spec.dt == "auto":
        out = _run_auto(spec, sim, batch, {} if auto_sims is None else auto_sims)
    else:
        rows = np.concatenate([np.arange(len(idx)), np.full(spec.chunk_size - len(idx), len(idx) - 1)])
        res = sim.run(**_take(batch, rows, spec.task_varies))
        out = {k: v[: len(idx)] for k, v in res.summary.items()}
        out["dt"] = np.full(len(idx), sim.dt)
        out["dt_refinements"] = np.zeros(len(idx), np.int32)
    out["conditions_violated"] = violation_bits(spec.system, spec.mode, batch["gains"], out["max_kl_norm"])
    out["start_margin"] = np.broadcast_to(np.asarray(batch["task"].start_margin, dtype=spec.dtype), len(idx)).copy()
    return out


def _take(batch: dict, rows, task_batched: bool = False) -> dict:
    """The runs ``rows`` of a batch of Simulator.run arguments (the task too where each run has its own)."""
    take = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], tree)  # noqa: E731
    return {k: (v if k == "task" and not task_batched else take(v)) for k, v in batch.items()}


def _padded_run(sim: Simulator, batch: dict, rows, task_batched: bool = False) -> dict:
    """Run ``rows`` of ``batch`` padded to the next power of two (few compiled shapes), padding dropped."""
    n = 1 << max(0, int(np.ceil(np.log2(len(rows)))))
    padded = np.concatenate([rows, np.full(n - len(rows), rows[-1])])
    res = sim.run(**_take(batch, padded, task_batched))
    return {k: v[: len(rows)] for k, v in res.summary.items()}


def _run_auto(spec: SweepSpec, sim: Simulator, batch: dict, sims: dict) -> dict:
    """dt = "auto": group the chunk's rollouts by the step class their initial stiffness needs,
    run each group at its step, then rerun the ones still numerically unresolved along the
    motion (:func:`jaxmm.simulate.needs_smaller_step`) at half the step (at most
    :data:`jaxmm.simulate.AUTO_REFINEMENTS` times, the number Simulator uses; each rollout's count is
    returned as ``dt_refinements``). Steps finer than
    :func:`~jaxmm.simulate.finest_class` (more than 2**31 - 1 steps) are not used: such a rollout stays
    unresolved."""

    def sim_for(k):
        if k not in sims:
            sims[k] = make_simulator(spec, dt=spec.dt_max / 2**k, settings=sim.settings, log=sim.log)
        return sims[k]

    n = len(batch["x0"])
    k_cap = finest_class(spec.t_final, spec.dt_max)
    k = np.minimum(dt_classes(sim.stiffness(**batch), spec.dt_max, spec.dt_safety), k_cap)
    out, todo = {}, np.arange(n)
    refinements = np.zeros(n, np.int32)
    for attempt in range(AUTO_REFINEMENTS + 1):
        for kk in np.unique(k[todo]):
            rows = todo[k[todo] == kk]
            res = _padded_run(sim_for(int(kk)), batch, rows, spec.task_varies)
            res["dt"] = np.full(len(rows), sim_for(int(kk)).dt)
            for name, v in res.items():
                out.setdefault(name, np.empty((n, *v.shape[1:]), v.dtype))[rows] = v
        todo = np.flatnonzero(needs_smaller_step(out, spec.singular_tol) & (k < k_cap))
        if attempt == AUTO_REFINEMENTS or not len(todo):
            break
        k[todo] += 1
        refinements[todo] += 1
    out["dt_refinements"] = refinements
    return out


def n_runs_in(spec: SweepSpec, chunks) -> int:
    """The number of rollouts in ``chunks`` (the last chunk may be short)."""
    return sum(spec.chunk_slice(i).stop - spec.chunk_slice(i).start for i in chunks)


def _chunks_over_devices(spec: SweepSpec, sim: Simulator, todo, meanwhile=None):
    """Yield (i, metrics) for the chunks ``todo``, as they finish.

    With several CPU host devices (:mod:`jaxmm.host_devices`) each device runs
    whole chunks, one thread per device. A chunk is never split over devices:
    its numbers then depend only on the sweep file (one compiled batch shape
    on one device), bit for bit the same as a single-device run or a Dask
    worker (a batch split over devices differs in the last bits).
    The store is written by the caller, in this thread. ``meanwhile`` (no arguments) is called in this thread
    before the first chunk is yielded: once the device threads have their chunks, or, with one device, before
    the first is computed (nothing runs beside it then).
    """
    import jax

    devices = jax.devices()
    if len(devices) < 2 or devices[0].platform != "cpu" or len(todo) < 2:
        auto_sims: dict = {}
        if todo and meanwhile is not None:
            meanwhile()
        for i in todo:
            yield i, run_chunk(spec, sim, i, auto_sims)
        return
    import queue
    import threading
    from concurrent.futures import ThreadPoolExecutor, as_completed

    slots: queue.SimpleQueue = queue.SimpleQueue()
    for k in range(len(devices)):
        slots.put(k)
    local = threading.local()
    auto = [{} for _ in devices]  # dt = "auto" simulators, one cache per device thread

    def claim():
        local.k = slots.get()

    def work(i):
        with jax.default_device(devices[local.k]):
            return i, run_chunk(spec, sim, i, auto[local.k])

    pool = ThreadPoolExecutor(max_workers=len(devices), initializer=claim, thread_name_prefix="jaxmm-device")
    try:
        futures = [pool.submit(work, i) for i in todo]
        if meanwhile is not None:
            meanwhile()
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # an interrupt loses only the chunks in flight


def run_sweep(spec: SweepSpec, out_dir, *, resume: bool = False, progress: bool = True,
              shard: tuple[int, int] | None = None, settings: Settings | None = None,
              log=None, meanwhile=None) -> SweepStore:  # fmt: skip
    """Run every chunk not yet in the store, then mark the store complete.

    Chunks are written as they finish; an interruption loses at most the
    chunk in flight, and ``resume=True`` continues with the same results.

    ``shard=(I, N)`` runs only shard I's chunks (:mod:`jaxmm.studies.sweep.shard`) of a
    job array: it joins the store another shard created (no ``resume``
    needed), skips its chunks already there, and leaves marking the store
    complete to :func:`merge_sweep`, run once every shard has finished.
    ``settings`` (a :class:`jaxmm.Settings`) and ``log`` (progress messages) go to the Simulator.

    ``meanwhile``: work for this thread while the chunks compute on the host devices' threads (it waits for
    them anyway; with one device it runs before the first chunk, see :func:`_chunks_over_devices`), e.g.
    compiling what comes after the sweep (``jaxmm sweep``: the report's re-runs); called once, after a new
    store is created, also when no chunk is left to do. Its exceptions propagate, losing the chunks in flight
    as an interruption does; catch what must not stop the sweep.
    """
    from tqdm import tqdm

    check_budget(spec, out_dir, n_parallel=_n_parallel())
    sim = make_simulator(spec, settings=settings, log=log)
    kind = prepare_fields(spec, sim)
    create = dict(resume=resume, dt_used=sim.dt, join=shard is not None, rhs_kind=kind)
    mine = range(spec.n_chunks) if shard is None else shard_chunks(spec.n_chunks, *shard)
    out = Path(out_dir)
    if shard is None and (not out.exists() or (out.is_dir() and not any(out.iterdir()))):
        # A new store (every chunk to do) is built while the first chunks compute, before any is written: its
        # set-up (importing xarray, writing the empty arrays) took 0.9 s of a 16 s sweep here (session 14).
        store, done = None, set()
    else:
        store = SweepStore.create_or_resume(out, spec, **create)
        if shard is not None:
            store.record_shards(shard[1])
        repair(store, mine, log)
        done = store.done()
    todo = [i for i in mine if i not in done]

    def while_computing():
        nonlocal store
        if store is None:  # refused (InputError) where another process created a store here meanwhile
            store = SweepStore.create_or_resume(out, spec, **create)
        if meanwhile is not None:
            meanwhile()

    desc = f"{spec.system} {spec.mode}" + (f" shard {shard[0]}/{shard[1]}" if shard else "")
    bar = tqdm(total=n_runs_in(spec, mine), initial=n_runs_in(spec, set(mine) & done), unit="rollout",
               disable=not progress, file=sys.stderr, desc=desc, dynamic_ncols=True)  # fmt: skip
    t0 = time.perf_counter()
    try:
        if todo:
            bar.set_postfix_str("compiling")
        for i, metrics in _chunks_over_devices(spec, sim, todo, while_computing):
            store.write_chunk(i, metrics)
            bar.update(len(metrics["outcome"]))
            bar.set_postfix_str(f"chunk {i + 1}/{spec.n_chunks}")
        if not todo:
            while_computing()
    finally:
        bar.close()
    if shard is None:
        store.mark_complete()
    store.elapsed = time.perf_counter() - t0
    return store


def _n_parallel() -> int:
    """Chunks this process computes at once (one per CPU host device)."""
    devices = jax.devices()
    return len(devices) if devices[0].platform == "cpu" else 1


def repair(store: SweepStore, chunks, log=None) -> dict[int, list[str]]:
    """Verify the finished chunks among ``chunks`` against their markers and withdraw the markers of those that
    do not match (:meth:`SweepStore.repair`), so the run recomputes exactly them; says so through ``log``."""
    bad = store.repair(chunks)
    if bad and log is not None:
        log(corrupt_message(store, bad, advice=False).replace("does not match", "did not match")
            + f"; recomputing {len(bad)} chunk{'s' if len(bad) > 1 else ''}")  # fmt: skip
    return bad


def merge_sweep(out_dir) -> SweepStore:
    """Check that every chunk of the sweep in ``out_dir`` is there, then mark it complete.

    The step after a job array's shards. Raises
    :class:`~jaxmm.studies.sweep.store.IncompleteError` naming the missing chunks and
    the shards they belong to; merging a complete store changes nothing.
    """
    store = SweepStore.open(out_dir)
    bad = store.repair()  # every chunk's data against its marker; a damaged chunk counts as missing
    if bad:
        raise IncompleteError(corrupt_message(store, bad, advice=False) + "; their markers were withdrawn: "
                              + incomplete_message(store))  # fmt: skip
    if not store.is_complete():
        store.mark_complete()
    return store
