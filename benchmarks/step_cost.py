"""Where a generated-rhs rollout step's time goes: integration vs the per-step torque, diagnostics and summaries.

    JAXMM_HOST_DEVICES=1 .venv/bin/python benchmarks/step_cost.py [--batch 1024] [--steps 100] [--system nhnh] \\
        [--backend auto]

A tiny smoke run: ``JAXMM_HOST_DEVICES=1 benchmarks/step_cost.py --batch 8 --steps 5 --system nhh``.

Each variant is jit(vmap) over the batch, float64, dynamic mode, the generated closed-form field
(``jaxmm.fields.generated_field``, built before jit on ``--backend``: ``auto`` = the C kernels where a
compiler works; traced gains, parameters and paths, as in a Simulator), median of 3 steady calls after
the compile:

- ``integrate``: a bare scan of RK4 steps that only needs xdot (``field.rate``: what a diffrax RK4 solve
  computes);
- ``integrate-fused``: a bare scan of the fused C step (``field.step``: one kernel call per RK4 step,
  which also evaluates the torque, diagnostics and stiffness estimate at the step's start; the C backend
  only);
- ``rollout-state``: ``jaxmm.rollout``, only its final state used (XLA drops everything else);
- ``rollout-no-summaries``: all of rollout's outputs, with the in-scan summary update replaced by
  the identity (the saved torque remains);
- ``rollout``: all outputs (states, torques, diagnostics, summaries), i.e. ``Simulator.run``.

Each variant runs in its own subprocess (the summary patch must not leak), which asks for
``$JAXMM_HOST_DEVICES`` XLA host devices (``jaxmm.use_host_devices``; default one per core) before any
JAX computation; the batch is not sharded here (one ``jit(vmap)``), so 1 is the meaningful count.
Settings (cache directory, C compiler) come from the environment (``jaxmm.Settings.from_env()``).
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


def child(variant, system, B, steps, backend="auto", dt=1e-3):
    import jax

    import jaxmm

    settings = jaxmm.Settings.from_env()
    jaxmm.use_host_devices(settings.host_devices, xla_flags=settings.xla_flags)  # before any JAX computation
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxmm.integrate as I
    from jaxmm import fields
    from jaxmm.summaries import SummaryConfig

    S = jaxmm.get_system(system)
    mode = "dynamic"
    g, p, t = jax.tree_util.tree_map(jnp.asarray, (S.paper_gains(), S.Params(), S.paper_task()))
    noise = 1e-2 * np.random.default_rng(0).standard_normal((B, S.n_x))
    x = np.tile(np.asarray(S.paper_state()), (B, 1)) + noise
    if variant == "rollout-no-summaries":
        I._summ.update = lambda acc, k, x, info, **kw: acc
    # built here, before jit (derived or loaded from the disk cache, the C kernels compiled); exact model
    field = fields.generated_field(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                                   example=(x[0], (g, p, p, t)), backend=backend, settings=settings)  # fmt: skip
    if variant == "integrate-fused" and field.step is None:
        raise SystemExit(f"integrate-fused: the {field.kind} field has no fused step (the C backend only)")

    def one(x0, g, p, t):
        args = (g, p, p, t)
        if variant.startswith("integrate"):
            f = lambda x: (field.rate(x, args), None)  # noqa: E731
            if variant == "integrate-fused":
                return jax.lax.scan(lambda x, _: (field.step(x, dt, args)[0], None), x0, None, length=steps)[0]
            return jax.lax.scan(lambda x, _: (I.rk4_step(f, x, dt)[0], None), x0, None, length=steps)[0]
        x_start = S.initial_state(x0, g, p, t, mode)  # as the Simulator does (the identity in dynamic mode)
        out = I.rollout(field, x_start, args, dt=jnp.asarray(dt), n_save=1, save_every=steps,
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
    return dict(variant=variant, system=system, batch=B, steps=steps, devices=len(jax.devices()), field=field.kind,
                us_per_rollout_step=med / (B * steps) * 1e6, compile_s=first - med,
                load=os.getloadavg()[0])  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--system", default="nhnh", choices=("nhnh", "nhh"))
    ap.add_argument("--backend", default="auto", choices=("auto", "c", "xla"), help="of the generated field")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.system, a.batch, a.steps, a.backend)))
        return
    print("| variant | us/rollout-step | compile s | devices | field | load |\n|---|---|---|---|---|---|")
    for v in VARIANTS:
        cmd = [sys.executable, __file__, "--child", v, "--batch", str(a.batch), "--steps", str(a.steps),
               "--system", a.system, "--backend", a.backend]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"| {v} | error: {out.stderr.strip().splitlines()[-1:]} | | | | |", flush=True)
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| {v} | {r['us_per_rollout_step']:.2f} | {r['compile_s']:.1f} | {r['devices']} | {r['field']} "
              f"| {r['load']:.1f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
