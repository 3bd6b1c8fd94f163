"""Run a sweep: chunks of rollouts through the jitted batched simulator into the store."""

from __future__ import annotations

import sys
import time

import numpy as np

from ..simulate import Simulator
from .spec import SweepSpec
from .store import SweepStore

# With dt = "auto", a rollout still unresolved at its class is rerun at the next
# class (half the step), at most this many times.
AUTO_REFINEMENTS = 3


def make_simulator(spec: SweepSpec, dt: float | None = None) -> Simulator:
    """The summaries-only simulator of a sweep (no trajectory is kept); ``dt`` overrides spec.dt."""
    dt = dt if dt is not None else (spec.dt_max if spec.dt == "auto" else spec.dt)
    return Simulator(spec.system, t_final=spec.t_final, dt=dt, mode=spec.mode, save_dt=None,
                     coriolis=spec.coriolis, correction=spec.correction, summary=spec.summary,
                     frenet_tol=spec.frenet_tol, singular_tol=spec.singular_tol, dtype=spec.dtype)  # fmt: skip


def run_chunk(spec: SweepSpec, sim: Simulator, i: int, auto_sims: dict | None = None) -> dict:
    """Metrics of chunk ``i`` (numpy arrays with a leading run axis).

    The last chunk is padded to ``chunk_size`` (repeating its last run) so
    every chunk reuses one compiled batch shape; the padding is dropped.
    With ``dt = "auto"``, ``auto_sims`` caches the simulator of each step class
    across chunks (see :func:`_run_auto`).
    """
    sl = spec.chunk_slice(i)
    idx = np.arange(sl.start, sl.stop)
    if spec.dt == "auto":
        return _run_auto(spec, sim, idx, {} if auto_sims is None else auto_sims)
    padded = np.concatenate([idx, np.full(spec.chunk_size - len(idx), idx[-1])])
    res = sim.run(**spec.batch(padded))
    out = {k: v[: len(idx)] for k, v in res.summary.items()}
    out["dt"] = np.full(len(idx), sim.dt)
    return out


def _padded_run(sim: Simulator, spec: SweepSpec, idx) -> dict:
    """Run ``idx`` padded to the next power of two (few compiled shapes), padding dropped."""
    n = 1 << max(0, int(np.ceil(np.log2(len(idx)))))
    padded = np.concatenate([idx, np.full(n - len(idx), idx[-1])])
    res = sim.run(**spec.batch(padded))
    return {k: v[: len(idx)] for k, v in res.summary.items()}


def _run_auto(spec: SweepSpec, sim: Simulator, idx, sims: dict) -> dict:
    """dt = "auto": group the chunk's rollouts by the step class their initial stiffness needs,
    run each group at its step, then rerun the ones still numerically unresolved along the
    motion at half the step (at most AUTO_REFINEMENTS times)."""
    from ..simulate import dt_classes
    from ..summaries import UNRESOLVED

    def sim_for(k):
        if k not in sims:
            sims[k] = make_simulator(spec, dt=spec.dt_max / 2**k)
        return sims[k]

    k = dt_classes(sim.stiffness(**spec.batch(idx)), spec.dt_max, spec.dt_safety)
    out, todo = {}, np.arange(len(idx))
    for attempt in range(AUTO_REFINEMENTS + 1):
        for kk in np.unique(k[todo]):
            rows = todo[k[todo] == kk]
            res = _padded_run(sim_for(int(kk)), spec, idx[rows])
            res["dt"] = np.full(len(rows), sim_for(int(kk)).dt)
            for name, v in res.items():
                out.setdefault(name, np.empty((len(idx), *v.shape[1:]), v.dtype))[rows] = v
        todo = np.flatnonzero(out["outcome"] == UNRESOLVED)
        if attempt == AUTO_REFINEMENTS or not len(todo):
            break
        k[todo] += 1
    return out


def run_sweep(spec: SweepSpec, out_dir, *, resume: bool = False, progress: bool = True) -> SweepStore:
    """Run every chunk not yet in the store, then mark the store complete.

    Chunks are written as they finish; an interruption loses at most the
    chunk in flight, and ``resume=True`` continues with the same results.
    """
    from tqdm import tqdm

    sim = make_simulator(spec)
    store = SweepStore.create_or_resume(out_dir, spec, resume=resume, dt_used=sim.dt)
    done = store.done()
    todo = [i for i in range(spec.n_chunks) if i not in done]
    n_done = sum(len(range(*spec.chunk_slice(i).indices(spec.n_runs))) for i in done)
    bar = tqdm(total=spec.n_runs, initial=n_done, unit="rollout", disable=not progress, file=sys.stderr,
               desc=f"{spec.system} {spec.mode}", dynamic_ncols=True)  # fmt: skip
    t0 = time.perf_counter()
    auto_sims: dict = {}
    try:
        for n, i in enumerate(todo):
            if n == 0:
                bar.set_postfix_str("compiling")
            metrics = run_chunk(spec, sim, i, auto_sims)
            store.write_chunk(i, metrics)
            bar.update(len(metrics["outcome"]))
            bar.set_postfix_str(f"chunk {i + 1}/{spec.n_chunks}")
    finally:
        bar.close()
    store.mark_complete()
    store.elapsed = time.perf_counter() - t0
    return store
