"""The performance issue's targets, measured side by side in one run: jaxmm against the machine's floor.

    .venv/bin/python benchmarks/targets.py [--systems nhh,nhnh] [--modes dynamic,kinematic] [--batch 4096]
        [--steps 1000] [--rounds 5] [--roa 64] [--roa-t 20] [--roa-rounds 2] [--skip-roa] [--floor-blk 4,8]
        [--json PATH]

A smoke run: ``benchmarks/targets.py --systems nhh --modes kinematic --batch 64 --steps 50 --rounds 1 --roa 4
--roa-t 0.05 --roa-rounds 1``.

For each system and mode (one process, so the ratios compare like with like on the machine at hand):

- the floor (:mod:`floor`, this folder: the generated xdot formulas in a plain C RK4 program, -O3 -ffast-math,
  OpenMP) at ``--batch`` on 2 threads, and its batch-1 cost (one RK4 step of one vector on one thread); built at
  every vector width jaxmm's kernels choose from on this CPU (AVX-512: 4 and 8 doubles; ``--floor-blk``), each
  figure the fastest width's;
- ``Simulator(system, mode=...)`` (the default path: the multi-step C kernel with the summaries folded in),
  batch ``--batch``, both cores (``jaxmm.use_host_devices(2)``), us per rollout-step (warm);
- one rollout (batch 1) of the paper scenario, 20 s at dt 1e-3 saving every 0.01 s (what ``jaxmm simulate``
  runs), us per RK4 step and ms per rollout (warm);
- the ratios of each to the floor.

The four are measured ``--rounds`` times in turn (floor, jaxmm, floor, jaxmm, ...) and each figure is the
minimum over the rounds: on a shared host the noise comes and goes over seconds to minutes (the floor alone has
moved by 40 % between runs minutes apart), and taken in turns both sides meet the same quiet moments.

Then the user-facing row (``--skip-roa`` skips it): a ``--roa`` x ``--roa`` region-of-attraction sweep (init.l x
init.theta_err) of (nh,nh) dynamic rollouts, ``--roa-t`` s at dt 1e-3, chunk_size 512, through
``jaxmm.studies.sweep.run.run_sweep`` (the code ``jaxmm sweep`` runs), cold once (a fresh closed-form cache and
XLA caches off: derivation and compilation included), then warm ``--roa-rounds`` times (new directories, the
closed form cached), each warm sweep in turn with the floor and with one ``Simulator`` batch of the same number
of rollouts over the same time (what the sweep runner must not lose against), against the floor's time for the
same number of rollout-steps. Last, the same sweep through the CLI, ``jaxmm sweep``, in fresh processes (wall
clock of everything a user waits for): cold once, then ``--roa-rounds`` rounds of a floor run, a warm sweep with
the report and one with ``--no-report``, each against its round's floor (minimum and range printed).

Times are wall clock; the CPU and its SIMD flags are printed. Machines change: compare only ratios from one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jaxmm  # noqa: E402
from jaxmm.fastpath import c as fastpath_c  # noqa: E402

jaxmm.use_host_devices(2)

sys.path.insert(0, os.path.dirname(__file__))
import floor  # noqa: E402

ROA_SPEC = """description = "benchmark: {n}x{n} ROA map of the (nh,nh) platform, dynamic, {t} s"
[sweep]
system = "nhnh"
mode = "dynamic"
t_final = {t}
dt = 1e-3
chunk_size = 512
[[axis]]
key = "init.l"
lin = [-2.0, 2.0, {n}]
[[axis]]
key = "init.theta_err"
lin = [-3.0, 3.0, {n}]
"""


def timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def floors(system, mode, directory, widths):
    """The floor program of ``system`` and ``mode`` at each vector width of ``widths``: [(Generated, exe)]. Where
    the CPU offers two (AVX-512: 4 and 8 doubles), each floor figure is the faster width's, as jaxmm's kernels
    take the faster too (:func:`jaxmm.fastpath.c.choose_lanes`)."""
    out = []
    for w in widths:
        gen = floor.generated_c(system, mode, blk=w)
        out.append((gen, floor.build(gen, directory)[0]))
    return out


def measure(system, mode, batch, steps, rounds, directory, settings, widths):
    """One system and mode: the floor (the fastest of ``widths``) and jaxmm, batch ``batch`` and batch 1, measured
    ``rounds`` times round robin (floor, jaxmm, floor, jaxmm, ...), each figure the minimum over the rounds. Host
    noise comes and goes over seconds to minutes on shared machines (the floor alone moved by 40 % between runs
    minutes apart); taken in turns, both sides see the same quiet moments, so the ratio of minima is what one quiet
    run would give."""
    progs = floors(system, mode, directory, widths)
    x0s = floor.initial_states(progs[0][0], batch)
    n1 = 20000
    sim = jaxmm.Simulator(system, t_final=steps * 1e-3, dt=1e-3, mode=mode, settings=settings)
    one = jaxmm.Simulator(system, t_final=20.0, dt=1e-3, mode=mode, save_dt=0.01, settings=settings)
    sim.run(x0=x0s)  # compile (and derive) outside the rounds
    one.run()
    fl2 = big = fl1 = t1 = float("inf")
    for _ in range(rounds):
        # reps=2: the floor program's best of two (its first pass pays page faults and thread start).
        for gen, exe in progs:
            fl2 = min(fl2, floor.run_floor(exe, gen.start(x0s), threads=2, steps=steps, reps=2, dt=1e-3)[0])
        big = min(big, timed(lambda: sim.run(x0=x0s)))
        for gen, exe in progs:  # one vector: BLK rollouts
            fl1 = min(fl1, floor.run_floor(exe, gen.start(x0s[: gen.blk]), threads=1, steps=n1, reps=2, dt=1e-3)[0])
        t1 = min(t1, timed(one.run), timed(one.run))
    fl2, big = fl2 / (batch * steps) * 1e6, big / (batch * steps) * 1e6
    fl1 = fl1 / n1 * 1e6
    return dict(system=system, mode=mode, batch=batch, rounds=rounds, floor_blk=list(widths), rhs=sim.rhs_kind,
                floor_us=fl2, sim_us=big,
                ratio=big / fl2, floor_vector_step_us=fl1, batch1_step_us=t1 / one.n_steps * 1e6,
                batch1_rollout_ms=t1 * 1e3, batch1_ratio=(t1 / one.n_steps * 1e6) / fl1)  # fmt: skip


def roa(n, t, rounds, directory, settings, widths):
    """The user-facing row: a cold sweep once, then ``rounds`` warm sweeps, each between a run of the floor (the
    (nh,nh) dynamic program on 2 threads, batch n*n, 1000 steps) and one ``Simulator`` batch of the same n*n
    rollouts over the same t seconds (the "one big batch" the sweep runner should not lose against); each figure
    the minimum over its rounds."""
    from jaxmm.runtime import Settings
    from jaxmm.studies.sweep import parse_spec
    from jaxmm.studies.sweep.run import run_sweep

    spec = parse_spec(ROA_SPEC.format(n=n, t=t), "roa.toml")
    cold = Settings(cache_dir=os.path.join(directory, "cold_cache"), xla_cache="0")
    progs = floors("nhnh", "dynamic", directory, widths)
    x0s = floor.initial_states(progs[0][0], spec.n_runs)
    fl_steps = 1000
    big = jaxmm.Simulator("nhnh", t_final=t, dt=1e-3, mode="dynamic", save_dt=t, settings=settings)

    def sweep(label):
        return timed(lambda: run_sweep(spec, os.path.join(directory, f"roa_{label}"), progress=False,
                                       settings=cold))  # fmt: skip

    out = dict(cold_s=sweep("cold"), warm_s=float("inf"), floor_step_s=float("inf"), batch_s=float("inf"))
    big.run(x0=x0s)  # compile outside the rounds (a batch's shape is part of what is compiled)
    for r in range(rounds):
        for gen, exe in progs:
            fl = floor.run_floor(exe, gen.start(x0s), threads=2, steps=fl_steps, reps=2, dt=1e-3)[0]
            out["floor_step_s"] = min(out["floor_step_s"], fl / (spec.n_runs * fl_steps))
        out["warm_s"] = min(out["warm_s"], sweep(f"warm{r}"))
        out["batch_s"] = min(out["batch_s"], timed(lambda: big.run(x0=x0s)))
    steps = spec.n_runs * round(t / 1e-3)
    fl = out.pop("floor_step_s") * steps
    return dict(n_runs=spec.n_runs, rollout_steps=steps, rounds=rounds, floor_s=fl, **out,
                cold_ratio=out["cold_s"] / fl, warm_ratio=out["warm_s"] / fl, batch_ratio=out["batch_s"] / fl,
                warm_over_batch=out["warm_s"] / out["batch_s"])  # fmt: skip


def roa_floor(n, t, directory, widths):
    """A callable timing the floor once (the fastest width, best of 2 passes) on the n x n ROA sweep's rollouts
    (batch n*n, 1000 steps, 2 threads), scaled to its t seconds at dt 1e-3: seconds."""
    progs = floors("nhnh", "dynamic", directory, widths)
    x0s = floor.initial_states(progs[0][0], n * n)
    scale = round(t / 1e-3) / 1000
    return lambda: scale * min(floor.run_floor(exe, gen.start(x0s), threads=2, steps=1000, reps=2, dt=1e-3)[0]
                               for gen, exe in progs)  # fmt: skip


def cli_sweep(spec, out, cache, extra=(), tree=None) -> float:
    """Wall seconds of one ``jaxmm sweep SPEC --out OUT -q [extra]`` in a fresh process, ``$JAXMM_CACHE_DIR`` =
    ``cache``; ``tree``: a source tree whose ``jaxmm`` it imports (``PYTHONPATH``, run from a temporary directory so
    the current one's package does not shadow it), else the installed one. Exits naming the command on failure."""
    import subprocess

    env = dict(os.environ, JAXMM_CACHE_DIR=cache)
    if tree is not None:
        env["PYTHONPATH"] = os.path.abspath(tree)
    cmd = [sys.executable, "-m", "jaxmm.cli", "sweep", spec, "--out", out, "-q", *extra]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True,
                          cwd=tempfile.gettempdir() if tree is not None else None)  # fmt: skip
    wall = time.perf_counter() - t0
    if done.returncode:
        sys.exit(f"{' '.join(cmd)} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return wall


def cli(n, t, rounds, floor_s, floor_once, directory):
    """The same sweep as a user runs it: ``jaxmm sweep FILE --out DIR`` in a fresh process (imports, JAX's start,
    loading the closed form and the C library, the store, compiling, the report with its re-run representative
    rollouts: everything), wall clock. Cold: a new cache directory (``$JAXMM_CACHE_DIR``), once, against
    ``floor_s``; warm: ``rounds`` rounds on that cache (the CLI keeps XLA's compiled programs there too), each a
    fresh floor run (``floor_once``), a sweep with the report and one with ``--no-report``, each ratio against its
    round's floor (the host's noise moves both within a round); minima and the ratios' range reported."""
    spec = os.path.join(directory, "roa_cli.toml")
    with open(spec, "w") as f:
        f.write(ROA_SPEC.format(n=n, t=t))
    cache = os.path.join(directory, "cli_cache")

    def sweep(label, extra=()):
        return cli_sweep(spec, os.path.join(directory, f"cli_{label}"), cache, extra)

    cold = sweep("cold")
    out = dict(cold_s=cold, cold_ratio=cold / floor_s, rounds=[])
    for r in range(rounds):
        fl = floor_once()
        w, nr = sweep(f"warm{r}"), sweep(f"warm_no_report{r}", ["--no-report"])
        out["rounds"].append(dict(floor_s=fl, warm_s=w, warm_no_report_s=nr, warm_ratio=w / fl,
                                  warm_no_report_ratio=nr / fl))  # fmt: skip
    for k in ("warm", "warm_no_report"):
        ratios = [x[f"{k}_ratio"] for x in out["rounds"]]
        out.update({f"{k}_s": min(x[f"{k}_s"] for x in out["rounds"]), f"{k}_ratio": min(ratios),
                    f"{k}_ratio_max": max(ratios)})  # fmt: skip
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", default="nhh,nhnh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--roa", type=int, default=64)
    ap.add_argument("--roa-t", type=float, default=20.0)
    ap.add_argument("--skip-roa", action="store_true")
    ap.add_argument("--rounds", type=int, default=5, help="round-robin rounds per system and mode (minima)")
    ap.add_argument("--roa-rounds", type=int, default=2, help="warm sweeps, each beside the floor and one batch")
    ap.add_argument("--floor-blk", help="vector widths of the floor, comma-separated (default: those jaxmm's kernels "
                    "choose from on this CPU, jaxmm.fastpath.c.lane_widths; the fastest counts)")  # fmt: skip
    ap.add_argument("--json")
    a = ap.parse_args()
    widths = [int(w) for w in a.floor_blk.split(",")] if a.floor_blk else list(fastpath_c.lane_widths())
    info = floor.cpu_info()
    print(f"# {info}; floor vector widths {widths}", flush=True)
    rows, result = [], {}
    with tempfile.TemporaryDirectory() as d:
        settings = jaxmm.Settings(cache_dir=os.environ.get("JAXMM_CACHE_DIR") or os.path.join(d, "cache"))
        for s in a.systems.split(","):
            for m in a.modes.split(","):
                r = measure(s, m, a.batch, a.steps, a.rounds, d, settings, widths)
                rows.append(r)
                print(f"{s:5s} {m:9s} batch {a.batch}: jaxmm {r['sim_us']:.3f} us/rollout-step, floor "
                      f"{r['floor_us']:.3f} -> {r['ratio']:.2f}x | batch 1: {r['batch1_step_us']:.2f} us/step "
                      f"({r['batch1_rollout_ms']:.1f} ms per 20 s rollout), floor vector step "
                      f"{r['floor_vector_step_us']:.2f} -> {r['batch1_ratio']:.2f}x", flush=True)  # fmt: skip
        result["rows"] = rows
        if not a.skip_roa:
            r = roa(a.roa, a.roa_t, a.roa_rounds, d, settings, widths)
            result["roa"] = r
            print(f"ROA {a.roa}x{a.roa} (nh,nh) dynamic {a.roa_t:g} s: warm {r['warm_s']:.1f} s, cold "
                  f"{r['cold_s']:.1f} s, floor {r['floor_s']:.1f} s -> warm {r['warm_ratio']:.2f}x, cold "
                  f"{r['cold_ratio']:.2f}x | the same rollouts as one Simulator batch {r['batch_s']:.1f} s "
                  f"({r['batch_ratio']:.2f}x): sweep / batch {r['warm_over_batch']:.2f}", flush=True)  # fmt: skip
            c = cli(a.roa, a.roa_t, a.roa_rounds, r["floor_s"], roa_floor(a.roa, a.roa_t, d, widths), d)
            result["roa_cli"] = c
            print(f"`jaxmm sweep` of it, wall: cold {c['cold_s']:.1f} s ({c['cold_ratio']:.2f}x), warm "
                  f"{c['warm_s']:.1f} s ({c['warm_ratio']:.2f}-{c['warm_ratio_max']:.2f}x), warm --no-report "
                  f"{c['warm_no_report_s']:.1f} s ({c['warm_no_report_ratio']:.2f}-{c['warm_no_report_ratio_max']:.2f}x"
                  " the floor, each round against its own)", flush=True)  # fmt: skip
    result["cpu"] = info
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
