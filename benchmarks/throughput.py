"""Rollout throughput of jaxmm against baselines (issue: performance).

    .venv/bin/python benchmarks/throughput.py [--steps 100] [--batches 1,256,4096] [--repeats 3]
                                              [--systems nhnh,nhh] [--modes dynamic,kinematic]
                                              [--dtypes float64,float32] [--baselines] [--out FILE.json]

Each configuration runs in a fresh subprocess (so compile time and peak
resident memory are its own): compile time = first call minus a steady call;
throughput = median of ``--repeats`` steady calls, reported as microseconds
per rollout-step and rollout-steps per second. ``--baselines`` adds, on the
same closed loop and step count: scipy ``solve_ivp`` (RK45, rtol 1e-8) per
rollout calling the jitted single-rollout right-hand side, and diffrax's
fixed-step RK4, vmapped, on the same right-hand side (if diffrax is
installed). It also reports float32 against float64 end-state differences.
Results print as a Markdown table and, with ``--out``, as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time


def _setup(dtype):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    return jax


def _batch_x0(system, B, jnp, jax, dtype):
    x = jnp.tile(system.paper_state(), (B, 1))
    noise = 1e-2 * jax.random.normal(jax.random.PRNGKey(0), x.shape)
    return (x + noise).astype(dtype)


def bench_one(system_name, mode, B, dtype, steps, repeats, dt=1e-3):
    jax = _setup(dtype)
    import jax.numpy as jnp

    import jaxmm

    sim = jaxmm.Simulator(system_name, t_final=steps * dt, dt=dt, mode=mode, dtype=dtype)
    x0 = _batch_x0(sim.system, B, jnp, jax, dtype) if B > 1 else sim.system.paper_state().astype(dtype)
    t0 = time.perf_counter()
    r = sim.run(x0=x0)
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        r = sim.run(x0=x0 + (i + 1) * 1e-6)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    us = med / (B * sim.n_steps) * 1e6
    return dict(system=system_name, mode=mode, batch=B, dtype=dtype, steps=sim.n_steps, compile_s=first - med,
                median_s=med, us_per_rollout_step=us, rollout_steps_per_s=1e6 / us,
                peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                end_state=r.state[..., -1, :].reshape(-1).tolist()[: sim.system.n_x],
                device=str(jax.devices()[0]))  # fmt: skip


def bench_scipy(system_name, steps, n_rollouts=3, dt=1e-3):
    jax = _setup("float64")
    import numpy as np
    from scipy.integrate import solve_ivp

    import jaxmm

    S = jaxmm.get_system(system_name)
    g, p, task = S.paper_gains(), S.Params(), S.paper_task()
    f = jax.jit(lambda x: S.rhs(x, g, p, p, task)[0])
    f(S.paper_state()).block_until_ready()
    rhs = lambda t, x: np.asarray(f(x))  # noqa: E731
    times = []
    for i in range(n_rollouts):
        x0 = np.asarray(S.paper_state()) + 1e-3 * i
        t0 = time.perf_counter()
        solve_ivp(rhs, (0.0, steps * dt), x0, method="RK45", rtol=1e-8, atol=1e-8)
        times.append(time.perf_counter() - t0)
    us = statistics.median(times) / steps * 1e6
    return dict(system=system_name, baseline="scipy solve_ivp RK45 rtol 1e-8, per rollout (jitted JAX rhs)",
                us_per_rollout_step=us, steps=steps)  # fmt: skip


def bench_diffrax(system_name, B, steps, repeats, dt=1e-3):
    jax = _setup("float64")
    import jax.numpy as jnp

    try:
        import diffrax
    except ImportError:
        return dict(system=system_name, baseline="diffrax", skipped="diffrax not installed")
    import jaxmm

    S = jaxmm.get_system(system_name)
    g, p, task = S.paper_gains(), S.Params(), S.paper_task()
    term = diffrax.ODETerm(lambda t, y, args: S.rhs(y, g, p, p, task)[0])

    def one(x0):
        sol = diffrax.diffeqsolve(term, diffrax.RK4(), 0.0, steps * dt, dt, x0, saveat=diffrax.SaveAt(t1=True),
                                  stepsize_controller=diffrax.ConstantStepSize(), max_steps=steps + 1)  # fmt: skip
        return sol.ys[-1]

    f = jax.jit(jax.vmap(one))
    x0 = _batch_x0(S, B, jnp, jax, "float64")
    f(x0).block_until_ready()
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        f(x0 + (i + 1) * 1e-6).block_until_ready()
        times.append(time.perf_counter() - t0)
    us = statistics.median(times) / (B * steps) * 1e6
    return dict(system=system_name, baseline=f"diffrax RK4 fixed step, vmapped, batch {B}", us_per_rollout_step=us)


def _child(argv):
    kind, *rest = argv
    fn = {"jaxmm": bench_one, "scipy": bench_scipy, "diffrax": bench_diffrax}[kind]
    args = json.loads(rest[0])
    print(json.dumps(fn(**args)))


def _run_child(kind, **kw):
    out = subprocess.run([sys.executable, __file__, "--child", kind, json.dumps(kw)], capture_output=True, text=True,
                         env=dict(os.environ))  # fmt: skip
    if out.returncode != 0:
        return dict(kind=kind, **kw, error=out.stderr.strip().splitlines()[-1:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        return _child(sys.argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batches", default="1,256,4096")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--systems", default="nhnh,nhh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--baselines", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()
    rows = []
    print("| system | mode | batch | dtype | us/rollout-step | rollout-steps/s | compile s | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    for sysname in a.systems.split(","):
        for mode in a.modes.split(","):
            for dtype in a.dtypes.split(","):
                for B in map(int, a.batches.split(",")):
                    r = _run_child("jaxmm", system_name=sysname, mode=mode, B=B, dtype=dtype, steps=a.steps,
                                   repeats=a.repeats)  # fmt: skip
                    rows.append(r)
                    if "error" in r:
                        print(f"| {sysname} | {mode} | {B} | {dtype} | error: {r['error']} | | | |", flush=True)
                        continue
                    print(f"| {sysname} | {mode} | {B} | {dtype} | {r['us_per_rollout_step']:.3g} | "
                          f"{r['rollout_steps_per_s']:.3g} | {r['compile_s']:.1f} | {r['peak_rss_mb']:.0f} |",
                          flush=True)  # fmt: skip
    # float32 vs float64 end-state differences (batch 1: the paper start)
    import numpy as np

    for sysname in a.systems.split(","):
        for mode in a.modes.split(","):
            same = [r for r in rows if r.get("system") == sysname and r.get("mode") == mode]
            e = {r["dtype"]: np.array(r["end_state"]) for r in same if r.get("batch") == 1 and "error" not in r}
            if len(e) == 2:
                d = float(np.max(np.abs(e["float32"] - e["float64"])))
                print(f"float32 vs float64 end state, {sysname} {mode}, {a.steps} steps: max |diff| = {d:.3g}")
                rows.append(dict(system=sysname, mode=mode, float32_vs_float64_max_abs=d, steps=a.steps))
    if a.baselines:
        for sysname in a.systems.split(","):
            for r in (_run_child("scipy", system_name=sysname, steps=a.steps),
                      _run_child("diffrax", system_name=sysname, B=256, steps=a.steps, repeats=a.repeats)):  # fmt: skip
                rows.append(r)
                print(json.dumps(r), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
