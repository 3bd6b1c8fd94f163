"""Run a sweep: chunks of rollouts through the jitted batched simulator into the store."""

from __future__ import annotations

import sys
import time

import numpy as np

from ..simulate import Simulator
from .spec import SweepSpec
from .store import SweepStore


def make_simulator(spec: SweepSpec) -> Simulator:
    """The summaries-only simulator of a sweep (no trajectory is kept)."""
    return Simulator(spec.system, t_final=spec.t_final, dt=spec.dt, mode=spec.mode, save_dt=None,
                     coriolis=spec.coriolis, correction=spec.correction, summary=spec.summary,
                     frenet_tol=spec.frenet_tol, singular_tol=spec.singular_tol, dtype=spec.dtype)  # fmt: skip


def run_chunk(spec: SweepSpec, sim: Simulator, i: int) -> dict:
    """Metrics of chunk ``i`` (numpy arrays with a leading run axis).

    The last chunk is padded to ``chunk_size`` (repeating its last run) so
    every chunk reuses one compiled batch shape; the padding is dropped.
    """
    sl = spec.chunk_slice(i)
    idx = np.arange(sl.start, sl.stop)
    padded = np.concatenate([idx, np.full(spec.chunk_size - len(idx), idx[-1])])
    res = sim.run(**spec.batch(padded))
    return {k: v[: len(idx)] for k, v in res.summary.items()}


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
    try:
        for n, i in enumerate(todo):
            if n == 0:
                bar.set_postfix_str("compiling")
            metrics = run_chunk(spec, sim, i)
            store.write_chunk(i, metrics)
            bar.update(len(metrics["outcome"]))
            bar.set_postfix_str(f"chunk {i + 1}/{spec.n_chunks}")
    finally:
        bar.close()
    store.mark_complete()
    store.elapsed = time.perf_counter() - t0
    return store
