"""Where a fast-path rollout step's time goes: integration vs the per-step torque, diagnostics and summaries.

    JAXMM_HOST_DEVICES=1 .venv/bin/python benchmarks/step_cost.py [--batch 1024] [--steps 100] [--system nhnh]

Each variant is jit(vmap) over the batch, float64, the generated closed-form rhs (traced gains,
parameters and paths, as in a Simulator), median of 3 steady calls after the compile:

- ``integrate``: a bare scan of RK4 steps that only needs xdot (what a diffrax RK4 solve computes);
- ``integrate-fused``: a bare scan of the fused C step (``rhs.step``: one kernel call per RK4 step,
  which also evaluates the torque, diagnostics and stiffness estimate at the step's start);
- ``rollout-state``: ``jaxmm.rollout``, only its final state used (XLA drops everything else);
- ``rollout-no-summaries``: all of rollout's outputs, with the in-scan summary update replaced by
  the identity (the saved torque remains);
- ``rollout``: all outputs (states, torques, diagnostics, summaries), i.e. ``Simulator.run``.

Each variant runs in its own subprocess (the summary patch must not leak).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

VARIANTS = ("integrate", "integrate-fused", "rollout-state", "rollout-no-summaries", "rollout")


def child(variant, system, B, steps, dt=1e-3):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxmm.systems.closed_form import closed_loop_rhs

    import jaxmm
    import jaxmm.integrate as I
    from jaxmm.summaries import SummaryConfig

    S = jaxmm.get_system(system)
    g, p, t = jax.tree_util.tree_map(jnp.asarray, (S.paper_gains(), S.Params(), S.paper_task()))
    noise = 1e-2 * np.random.default_rng(0).standard_normal((B, S.n_x))
    x = np.tile(np.asarray(S.paper_state()), (B, 1)) + noise
    if variant == "rollout-no-summaries":
        I._summ.update = lambda acc, k, x, info, **kw: acc

    def one(x0, g, p, t):
        if variant.startswith("integrate"):
            rhs = closed_loop_rhs(S, mode="dynamic", coriolis="christoffel", correction=True, exact_model=True,
                                  example=(x0, g, p, p, t))  # fmt: skip
            f = lambda x: (rhs.rate(x, g, p, p, t), None)  # noqa: E731
            if variant == "integrate-fused":
                return jax.lax.scan(lambda x, _: (rhs.step(x, dt, g, p, p, t)[0], None), x0, None, length=steps)[0]
            return jax.lax.scan(lambda x, _: (I.rk4_step(f, x, dt)[0], None), x0, None, length=steps)[0]
        out = I.rollout(S, x0, g, p, p, t, dt=jnp.asarray(dt), n_save=1, save_every=steps, fast=True,
                        summary=SummaryConfig())  # fmt: skip
        return out[0][-1] if variant == "rollout-state" else out

    run = jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))
    t0 = time.perf_counter()
    jax.block_until_ready(run(x, g, p, t))
    first = time.perf_counter() - t0
    times = []
    for i in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(run(x + 1e-6 * (i + 1), g, p, t))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return dict(variant=variant, system=system, batch=B, steps=steps, devices=len(jax.devices()),
                us_per_rollout_step=med / (B * steps) * 1e6, compile_s=first - med,
                load=os.getloadavg()[0])  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--system", default="nhnh", choices=("nhnh", "nhh"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.system, a.batch, a.steps)))
        return
    print("| variant | us/rollout-step | compile s | devices | load |\n|---|---|---|---|---|")
    for v in VARIANTS:
        cmd = [sys.executable, __file__, "--child", v, "--batch", str(a.batch), "--steps", str(a.steps),
               "--system", a.system]  # fmt: skip
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
        print(f"| {v} | {r['us_per_rollout_step']:.2f} | {r['compile_s']:.1f} | {r['devices']} | {r['load']:.1f} |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
