"""The performance issue's targets, measured side by side in one run: jaxmm against the machine's floor.

    .venv/bin/python benchmarks/targets.py [--systems nhh,nhnh] [--modes dynamic,kinematic] [--batch 4096]
        [--steps 1000] [--roa 64] [--roa-t 20] [--skip-roa] [--json PATH]

For each system and mode (one process, so the ratios compare like with like on the machine at hand):

- the floor (:mod:`floor`, this folder: the generated xdot formulas in a plain C RK4 program, -O3 -ffast-math,
  OpenMP) at ``--batch`` on 2 threads, and its batch-1 cost (one RK4 step of one vector on one thread);
- ``Simulator(system, mode=...)`` (the default path: the multi-step C kernel with the summaries folded in),
  batch ``--batch``, both cores (``jaxmm.use_host_devices(2)``), us per rollout-step (best of 3, warm);
- one rollout (batch 1) of the paper scenario, 20 s at dt 1e-3 saving every 0.01 s (what ``jaxmm simulate``
  runs), us per RK4 step and ms per rollout (best of 5, warm);
- the ratios of each to the floor.

Then the user-facing row (``--skip-roa`` skips it): a ``--roa`` x ``--roa`` region-of-attraction sweep (init.l x
init.theta_err) of (nh,nh) dynamic rollouts, ``--roa-t`` s at dt 1e-3, chunk_size 512, through
``jaxmm.studies.sweep.run.run_sweep`` (the code ``jaxmm sweep`` runs), cold (a fresh closed-form cache and XLA
caches off: derivation and compilation included) and warm (a second sweep into a new directory), against the
floor's time for the same number of rollout-steps.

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


def best_of(fn, reps):
    fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return min(out)


def measure(system, mode, batch, steps, directory, settings):
    gen = floor.generated_c(system, mode)
    exe, _ = floor.build(gen, directory)
    x0s = floor.initial_states(gen, batch)
    fl2 = floor.run_floor(exe, gen.start(x0s), threads=2, steps=steps, reps=3, dt=1e-3)[0] / (batch * steps) * 1e6
    n1 = 20000
    fl1 = floor.run_floor(exe, gen.start(x0s[:4]), threads=1, steps=n1, reps=3, dt=1e-3)[0] / n1 * 1e6
    sim = jaxmm.Simulator(system, t_final=steps * 1e-3, dt=1e-3, mode=mode, settings=settings)
    big = best_of(lambda: sim.run(x0=x0s), 3) / (batch * steps) * 1e6
    one = jaxmm.Simulator(system, t_final=20.0, dt=1e-3, mode=mode, save_dt=0.01, settings=settings)
    t1 = best_of(lambda: one.run(), 5)
    return dict(system=system, mode=mode, batch=batch, rhs=sim.rhs_kind, floor_us=fl2, sim_us=big,
                ratio=big / fl2, floor_vector_step_us=fl1, batch1_step_us=t1 / one.n_steps * 1e6,
                batch1_rollout_ms=t1 * 1e3, batch1_ratio=(t1 / one.n_steps * 1e6) / fl1)  # fmt: skip


def roa(n, t, floor_us, directory):
    from jaxmm.runtime import Settings
    from jaxmm.studies.sweep import parse_spec
    from jaxmm.studies.sweep.run import run_sweep

    spec = parse_spec(ROA_SPEC.format(n=n, t=t), "roa.toml")
    cold = Settings(cache_dir=os.path.join(directory, "cold_cache"), xla_cache="0")
    out = {}
    for label, settings in (("cold", cold), ("warm", cold)):
        t0 = time.perf_counter()
        run_sweep(spec, os.path.join(directory, f"roa_{label}"), progress=False, settings=settings)
        out[label] = time.perf_counter() - t0
    steps = spec.n_runs * round(t / 1e-3)
    fl = floor_us * steps * 1e-6
    return dict(n_runs=spec.n_runs, rollout_steps=steps, floor_s=fl, cold_s=out["cold"], warm_s=out["warm"],
                cold_ratio=out["cold"] / fl, warm_ratio=out["warm"] / fl)  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", default="nhh,nhnh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--roa", type=int, default=64)
    ap.add_argument("--roa-t", type=float, default=20.0)
    ap.add_argument("--skip-roa", action="store_true")
    ap.add_argument("--json")
    a = ap.parse_args()
    info = floor.cpu_info()
    print(f"# {info}", flush=True)
    rows, result = [], {}
    with tempfile.TemporaryDirectory() as d:
        settings = jaxmm.Settings(cache_dir=os.environ.get("JAXMM_CACHE_DIR") or os.path.join(d, "cache"))
        for s in a.systems.split(","):
            for m in a.modes.split(","):
                r = measure(s, m, a.batch, a.steps, d, settings)
                rows.append(r)
                print(f"{s:5s} {m:9s} batch {a.batch}: jaxmm {r['sim_us']:.3f} us/rollout-step, floor "
                      f"{r['floor_us']:.3f} -> {r['ratio']:.2f}x | batch 1: {r['batch1_step_us']:.2f} us/step "
                      f"({r['batch1_rollout_ms']:.1f} ms per 20 s rollout), floor vector step "
                      f"{r['floor_vector_step_us']:.2f} -> {r['batch1_ratio']:.2f}x", flush=True)  # fmt: skip
        result["rows"] = rows
        if not a.skip_roa:
            fl = next((r["floor_us"] for r in rows if (r["system"], r["mode"]) == ("nhnh", "dynamic")), None)
            if fl is None:
                fl = measure("nhnh", "dynamic", a.batch, a.steps, d, settings)["floor_us"]
            r = roa(a.roa, a.roa_t, fl, d)
            result["roa"] = r
            print(f"ROA {a.roa}x{a.roa} (nh,nh) dynamic {a.roa_t:g} s: warm {r['warm_s']:.1f} s, cold "
                  f"{r['cold_s']:.1f} s, floor {r['floor_s']:.1f} s -> warm {r['warm_ratio']:.2f}x, cold "
                  f"{r['cold_ratio']:.2f}x", flush=True)  # fmt: skip
    result["cpu"] = info
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
