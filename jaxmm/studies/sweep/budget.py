"""What a sweep will need, checked before anything is computed or written.

:func:`check_budget` estimates, from the spec alone (no rollout, no array of
axis values):

- the **step count** of a rollout at the sweep's step (``dt``, or ``dt_max`` with
  ``dt = "auto"``): at most :data:`jaxmm.simulate.MAX_STEPS` (the step index is
  int32); finer auto classes are capped at the step count that fits
  (:func:`jaxmm.simulate.finest_class`);
- the **store**: n_runs x the bytes of every variable of one run
  (:data:`jaxmm.studies.sweep.store.VARIABLES`, uncompressed, an upper bound): it
  must fit on the disk of the output directory (its nearest existing parent),
  and twice over in memory, since :func:`~jaxmm.studies.sweep.store.open_results`
  and the report read it whole;
- the **chunk working set**: chunk_size x :data:`jaxmm.simulate.ROLLOUT_WORKING_BYTES`
  (plus the chunk's inputs) for each chunk computed at once (one per host
  device), plus the Monte-Carlo samples and the axis coordinates.

Anything that does not fit raises :class:`jaxmm.InputError` naming the size and
what to change. Nothing here depends on more than the spec and the machine.
"""

from __future__ import annotations

import math

import numpy as np

from ...errors import InputError
from ...resources import available_memory, fmt_bytes, free_disk
from ...simulate import MAX_STEPS, ROLLOUT_WORKING_BYTES
from ...summaries import SUBSYSTEMS
from ...systems import get_system
from .spec import SweepSpec
from .store import SPEC, VARIABLES

# Python-side inputs of one rollout while a chunk's batch is built (its scenario's arrays and objects).
INPUT_BYTES = 8 * 1024


def bytes_per_run(spec: SweepSpec) -> int:
    """Uncompressed bytes of one run in the store (every variable)."""
    sizes = {"subsystem": len(SUBSYSTEMS), "tau": len(get_system(spec.system).tau_names)}
    item = np.dtype(spec.dtype).itemsize
    return sum(math.prod(sizes[d] for d in dims) * (4 if integer else item) for dims, integer, _ in VARIABLES.values())


def step_count(spec: SweepSpec) -> float:
    """RK4 steps of one rollout at the sweep's largest step (a float: t_final / dt may be beyond any int)."""
    dt = spec.dt_max if spec.dt == "auto" else spec.dt
    ratio = spec.t_final / dt
    return float(math.ceil(ratio - 1e-9)) if math.isfinite(ratio) else math.inf


def check_budget(spec: SweepSpec, out_dir, n_parallel: int = 1) -> dict:
    """Refuse (InputError) a sweep that cannot fit on this machine; returns the estimates (bytes).

    ``n_parallel``: chunks computed at once in this process (one per host device). The disk is checked only
    for a store still to be created (an existing one already holds its space).
    """
    where = f"{spec.path}: " if spec.path else ""
    steps = step_count(spec)
    key = "dt_max" if spec.dt == "auto" else "dt"
    if steps > MAX_STEPS:
        raise InputError(f"{where}[sweep] t_final / {key} = {spec.t_final:g} / "
                         f"{spec.dt_max if spec.dt == 'auto' else spec.dt:g} = {steps:.4g} RK4 steps per rollout: "
                         f"more than the {MAX_STEPS} a rollout can count (its step index is int32); use {key} >= "
                         f"{spec.t_final / MAX_STEPS:.4g} s or a shorter t_final")  # fmt: skip
    n = spec.n_runs
    store = n * bytes_per_run(spec)
    coords = sum(a.size for a in spec.axes) * 8 + (spec.montecarlo.samples * len(spec.montecarlo.box) * 8 * 2
                                                    if spec.montecarlo else 0)  # fmt: skip
    chunk = n_parallel * spec.chunk_size * (ROLLOUT_WORKING_BYTES + INPUT_BYTES)
    est = dict(steps=steps, store=store, chunk=chunk, coords=coords)
    mem = available_memory()
    fewer = "fewer rollouts (shorter axes, fewer samples)"
    if mem is not None:
        if 2 * store + coords > mem:
            raise InputError(f"{where}{n} rollouts x {bytes_per_run(spec)} bytes make a result store of "
                             f"{fmt_bytes(store)}, which is read whole (twice over) to report it: more than the "
                             f"{fmt_bytes(mem)} of memory available here; sweep {fewer}, or split the sweep "
                             "into several files")  # fmt: skip
        if chunk + coords > mem:
            raise InputError(f"{where}[sweep] chunk_size = {spec.chunk_size}: {n_parallel} chunk(s) of "
                             f"{spec.chunk_size} rollouts at once need about {fmt_bytes(chunk)} of memory, more than "
                             f"the {fmt_bytes(mem)} available here; use a smaller chunk_size")  # fmt: skip
    from pathlib import Path

    if not (Path(out_dir) / SPEC).exists():
        free = free_disk(out_dir)
        if free is not None and store > free:
            raise InputError(f"{where}{n} rollouts x {bytes_per_run(spec)} bytes make a result store of up to "
                             f"{fmt_bytes(store)}, more than the {fmt_bytes(free)} free on the disk of --out "
                             f"{out_dir}; sweep {fewer}, or write to a larger disk")  # fmt: skip
    return est
