"""Peak resident memory of a summaries-only run (issue: performance; target < 2 GB for 4096 x 100,000 steps).

    .venv/bin/python benchmarks/memory.py --runs nhh:kinematic:1000,nhh:kinematic:10000,nhh:kinematic:100000 \\
        [--batch 4096] [--dt 1e-3] [--dtype float64] [--devices 2] [--backend auto] [--out FILE.json]

A tiny smoke run: ``benchmarks/memory.py --runs nhh:kinematic:10 --batch 8 --devices 1``.

Each run (SYSTEM:MODE:STEPS) is one fresh subprocess doing a single
``Simulator(system, t_final=STEPS*dt, dt=dt, mode=MODE, save_dt=None,
backend=BACKEND).run(x0)`` (the generated right-hand side, the default) on BATCH
rollouts (start and end states and the in-scan summaries only), so its peak is
its own. The subprocess first calls ``jaxmm.use_host_devices(N)`` (``--devices``,
passed as ``$JAXMM_HOST_DEVICES``; default one per core); settings (cache
directory, C compiler) come from ``jaxmm.Settings.from_env()``. Reported: peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``), VmHWM from
/proc/self/status, VmHWM sampled every 50 ms during the run by a thread
(the same number, as a cross-check that the peak falls inside the run), the
RSS before the run (after imports), wall time of the call (derivation +
compile + run), the device count and ``os.getloadavg()``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time


def _status(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB -> MB
    return float("nan")


def child(system, mode, steps, batch, dt, dtype, backend="auto"):
    import resource

    import jax
    import numpy as np

    import jaxmm

    settings = jaxmm.Settings.from_env()
    jaxmm.use_host_devices(settings.host_devices, xla_flags=settings.xla_flags)  # before any JAX computation
    jax.config.update("jax_enable_x64", dtype == "float64")
    sim = jaxmm.Simulator(system, t_final=steps * dt, dt=dt, mode=mode, save_dt=None, rhs="generated",
                          backend=backend, dtype=dtype, settings=settings)  # fmt: skip
    x = np.tile(np.asarray(sim.system.paper_state(), np.float64), (batch, 1))
    x0 = (x + 1e-2 * np.random.default_rng(0).standard_normal(x.shape)).astype(dtype)
    jax.devices()
    rss_before = _status("VmRSS")
    samples, stop = [], threading.Event()

    def sample():
        while not stop.is_set():
            samples.append(_status("VmHWM"))
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    load0 = os.getloadavg()
    th.start()
    t0 = time.perf_counter()
    r = sim.run(x0=x0)
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    ok = bool(np.all(np.isfinite(r.state[:, -1])))
    return dict(system=system, mode=mode, steps=sim.n_steps, batch=batch, dtype=dtype, field=r.field_kind, wall_s=wall,
                us_per_rollout_step_incl_compile=wall / (batch * sim.n_steps) * 1e6,
                ru_maxrss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, vmhwm_mb=_status("VmHWM"),
                vmhwm_sampled_max_mb=max(samples) if samples else float("nan"), rss_before_run_mb=rss_before,
                state_shape=list(r.state.shape), finite_end=ok, n_devices=len(jax.devices()),
                load_before=load0, load_after=os.getloadavg())  # fmt: skip


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(child(**json.loads(sys.argv[2]))))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="nhh:kinematic:1000,nhh:kinematic:10000,nhh:kinematic:100000")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--devices", type=int, default=None,
                    help="host devices of the runs (jaxmm.use_host_devices; default: $JAXMM_HOST_DEVICES, else one "
                    "per core)")  # fmt: skip
    ap.add_argument("--backend", default="auto", choices=("auto", "c", "xla"), help="of the generated rhs")
    ap.add_argument("--out")
    a = ap.parse_args()
    env = dict(os.environ)
    if a.devices is not None:
        env["JAXMM_HOST_DEVICES"] = str(a.devices)
    rows = []
    print("| system | mode | batch | steps | dtype | field | devices | peak RSS MB (ru_maxrss) | VmHWM MB "
          "| RSS before run MB | wall s (incl. compile) | load before/after |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for spec in a.runs.split(","):
        system, mode, steps = spec.split(":")
        kw = dict(system=system, mode=mode, steps=int(steps), batch=a.batch, dt=a.dt, dtype=a.dtype, backend=a.backend)
        out = subprocess.run([sys.executable, __file__, "--child", json.dumps(kw)], capture_output=True, text=True,
                             env=env)  # fmt: skip
        if out.returncode != 0:
            r = dict(**kw, error=out.stderr.strip().splitlines()[-3:])
            print(f"| {system} | {mode} | {a.batch} | {steps} | {a.dtype} | | | error: {r['error']} |", flush=True)
        else:
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"| {system} | {mode} | {a.batch} | {r['steps']} | {a.dtype} | {r['field']} | {r['n_devices']} | "
                  f"{r['ru_maxrss_mb']:.0f} | {r['vmhwm_mb']:.0f} | {r['rss_before_run_mb']:.0f} | {r['wall_s']:.1f} | "
                  f"{r['load_before'][0]:.1f}/{r['load_after'][0]:.1f} |", flush=True)  # fmt: skip
        rows.append(r)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
