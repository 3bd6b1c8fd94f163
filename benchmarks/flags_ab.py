"""Compiler flags A/B where users meet them: ``Simulator`` runs with the closed loop's library built otherwise.

    .venv/bin/python benchmarks/flags_ab.py --system nhnh --mode dynamic [--rounds 8] [--batch 4096]
        [--cflags=FLAGS ...]

A tiny smoke run: ``benchmarks/flags_ab.py --system nhh --mode kinematic --rounds 1 --batch 8 --cflags=``.

For the loop given: one ``Simulator`` pair (batch 1: the 20 s paper run at dt 1e-3 saving every 0.01 s, what
``jaxmm simulate`` runs; a batch of ``--batch`` rollouts, the paper state times 1 + U(-1e-2, 1e-2), 200 steps,
both cores) on the libraries :func:`jaxmm.fastpath.c.build_tuned` picks here, and one pair per ``--cflags FLAGS``
whose libraries are built with exactly FLAGS on top of ``jaxmm.fastpath.c._FLAGS`` (``--cflags=`` alone: _FLAGS
alone), each pair in a cache directory of its own that holds copies of the derived closed forms (nothing is
derived again; each variant's libraries compile once). All in one process, run in turns (host noise meets every
variant), ``--rounds`` times: the minima, their ratio to the tuned pair's, and whether a variant's batch-1
trajectory has the same bits (flags that change no operation must give yes).

Why this exists: the kernel-alone programs of ``steps_cost.py`` place the code differently from the product's
libraries, and on these kernels placement alone moves the time by several per cent (BENCHMARKS.md, session 12):
a flag that wins there (``-fno-schedule-insns2``: 0.93 of the time for (nh,nh) dynamic at batch 1) lost here
(1.03). Ratios within about 2 % are noise (the same library in two processes: up to 4 % apart in absolute
time, so compare only within one run).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxmm  # noqa: E402
from jaxmm.fastpath import c  # noqa: E402

jaxmm.use_host_devices(2)


def pair(system, mode, batch_x0, cache: Path, extra, lanes=None):
    """The (batch 1, batch) Simulators on ``cache``, built (and run once) with FLAG_CANDIDATES = (extra,) where
    ``extra`` is not None (so build_tuned builds just that), else the tuned picks; at ``lanes`` rollouts per vector
    where given (c.lane_widths offering just that), else at the width jaxmm chooses here."""
    saved, saved_widths = c.FLAG_CANDIDATES, c.lane_widths
    if extra is not None:
        c.FLAG_CANDIDATES = (tuple(extra),)
    if lanes is not None:
        c.lane_widths = lambda flags=None: (lanes,)
    try:
        st = jaxmm.Settings(cache_dir=cache)
        one = jaxmm.Simulator(system, t_final=20.0, dt=1e-3, mode=mode, save_dt=0.01, settings=st)
        big = jaxmm.Simulator(system, t_final=0.2, dt=1e-3, mode=mode, settings=st)
        one.run()
        big.run(x0=batch_x0)
    finally:
        c.FLAG_CANDIDATES, c.lane_widths = saved, saved_widths
    return one, big


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="nhnh")
    ap.add_argument("--mode", default="dynamic")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--cflags", action="append", default=[], metavar="FLAGS",
                    help="a variant built with exactly these flags on top of _FLAGS (repeatable)")  # fmt: skip
    ap.add_argument("--lanes", action="append", type=int, default=[], metavar="N",
                    help="a variant built at N rollouts per vector, flags tuned (repeatable)")  # fmt: skip
    a = ap.parse_args()
    S = jaxmm.get_system(a.system)
    rng = np.random.default_rng(0)
    x0 = np.asarray(S.paper_state())[None, :] * (1.0 + rng.uniform(-1e-2, 1e-2, (a.batch, 1)))
    source = jaxmm.Settings.from_env().closed_form_dir
    variants = [
        ("tuned", None, None),
        *((f or "(_FLAGS alone)", f.split(), None) for f in a.cflags),
        *((f"{n} lanes, tuned", None, n) for n in a.lanes),
    ]
    sims = []
    with tempfile.TemporaryDirectory() as d:
        for k, (_, extra, lanes) in enumerate(variants):
            cache = Path(d) / str(k)
            (cache / "closed_form").mkdir(parents=True)
            for f in [*source.glob("*.py"), *source.glob("*.c")]:  # the derived forms, none of the libraries
                shutil.copy(f, cache / "closed_form" / f.name)
            sims.append(pair(a.system, a.mode, x0, cache, extra, lanes))
        one_t, big_t, states = [np.inf] * len(sims), [np.inf] * len(sims), [None] * len(sims)
        for r in range(a.rounds):
            for i in range(len(sims)) if r % 2 == 0 else reversed(range(len(sims))):
                one, big = sims[i]
                t0 = time.perf_counter()
                states[i] = one.run().state
                one_t[i] = min(one_t[i], time.perf_counter() - t0)
                t0 = time.perf_counter()
                big.run(x0=x0)
                big_t[i] = min(big_t[i], time.perf_counter() - t0)
    n1, nb = sims[0][0].n_steps, sims[0][1].n_steps * a.batch
    print(f"{a.system} {a.mode}, {a.rounds} rounds; load {os.getloadavg()[0]:.1f}")
    print("| build | batch 1: us per step | / tuned | batch: us per rollout-step | / tuned | same bits |")
    print("|---|---|---|---|---|---|")
    for i, (label, *_) in enumerate(variants):
        same = "yes" if np.array_equal(states[i], states[0]) else "no"
        print(f"| {label} | {one_t[i] / n1 * 1e6:.4f} | {one_t[i] / one_t[0]:.3f} | {big_t[i] / nb * 1e6:.4f} | "
              f"{big_t[i] / big_t[0]:.3f} | {same} |")  # fmt: skip


if __name__ == "__main__":
    main()
