"""Cost of the generated C kernels alone, without XLA: one standalone C program per system and mode.

    .venv/bin/python benchmarks/kernel_cost.py [--systems nhnh,nhh] [--modes dynamic] [--blocks 1024] [--reps 50]

A tiny smoke run: ``benchmarks/kernel_cost.py --systems nhh --modes kinematic --blocks 16 --reps 2``.

For each configuration: derive the closed loop (paper gains, parameters and paths; exact model;
:func:`jaxmm.fields.closed_form_of`), take its C source (:attr:`jaxmm.fastpath.ClosedForm.c_source`, the
kernels ``Simulator()`` runs on its default backend, C), append a ``main`` that times the block functions
on ``--blocks`` blocks of 4 rollouts (states = the paper start + uniform noise of width 1e-2; the other
inputs at their paper values) and compile it after :data:`jaxmm.fastpath.c.PRELUDE_HEADER` with the flags
of :mod:`jaxmm.fastpath.c` (``-shared -fPIC`` dropped). Settings (cache directory, C compiler) come from
the environment (``jaxmm.Settings.from_env()``: ``JAXMM_CACHE_DIR``, ``JAXMM_CC``/``CC``). Reports the best
of ``--reps`` passes, us per rollout:

- ``all``: every output (xdot, torque, diagnostics, Lyapunov function, stiffness estimate): RK4 stage 1;
- ``first``: xdot alone: RK4 stages 2-4;
- ``step``: the fused RK4 step (``all`` + 3 ``first`` + the stage updates), one call per step.

The difference to ``benchmarks/step_cost.py``'s ``integrate-fused`` is the handler's gather and scatter
and XLA's call; the difference to its ``rollout`` adds the summaries XLA computes per step.
"""

from __future__ import annotations

import argparse
import os
import string
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
import floor  # noqa: E402  (its C literal for a float64 input)

MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}
static const double base[$N_IN] = {$BASE};
int main(void) {
  const int nb = $NB, reps = $REPS, nx = $NX, n_out = $N_OUT;
  vd* in = aligned_alloc(64, sizeof(vd) * ($N_IN + 1) * nb);
  vd* out = aligned_alloc(64, sizeof(vd) * n_out * nb);
  srand(1);
  for (int b = 0; b < nb; b++) {
    for (int i = 0; i < $N_IN; i++)
      for (int l = 0; l < BLK; l++)
        in[b * ($N_IN + 1) + i][l] = base[i] + (i < nx ? 1e-2 * ((double)rand() / RAND_MAX - 0.5) : 0.0);
    in[b * ($N_IN + 1) + $N_IN] = VD($DT);
  }
  const char* names[3] = {"all", "first", "step"};
  for (int v = 0; v < 3; v++) {
    double best = 1e30, chk = 0.0;
    for (int r = 0; r < reps; r++) {
      double t0 = now();
      for (int b = 0; b < nb; b++) {
        const vd* x = in + b * ($N_IN + 1);
        vd* y = out + b * n_out;
        if (v == 0) ${NAME}_all_block(x, y); else if (v == 1) ${NAME}_first_block(x, y); else ${NAME}_step_block(x, y);
      }
      double dt = now() - t0;
      if (dt < best) best = dt;
    }
    for (int b = 0; b < nb; b++) chk += out[b * n_out][0];
    printf("%s %.4f %g\n", names[v], best / (nb * BLK) * 1e6, chk);
  }
  return 0;
}
"""


def one(system_name, mode, blocks, reps, dt=1e-3):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxmm
    from jaxmm import fields
    from jaxmm.fastpath import c

    settings = jaxmm.Settings.from_env()
    S = jaxmm.get_system(system_name)
    g, p, t = jax.tree_util.tree_map(jnp.asarray, (S.paper_gains(), S.Params(), S.paper_task()))
    x0 = jnp.asarray(S.paper_state())
    cf = fields.closed_form_of(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                               example=(x0, (g, p, p, t)), settings=settings)  # fmt: skip
    if not cf.has_step:
        raise SystemExit(f"{system_name} {mode}: no C step kernel")
    vals = np.concatenate([np.ravel(np.asarray(v, float)) for v in jax.tree_util.tree_leaves((x0, g, p, t))])
    main = string.Template(MAIN).substitute(
        N_IN=len(vals), BASE=", ".join(map(floor._c_double, vals)), NB=blocks, REPS=reps, NX=x0.size, DT=repr(dt),
        N_OUT=sum(int(np.prod(s)) for s in cf.out_shapes), NAME=cf.name,
    )  # fmt: skip
    cc = c.compiler(settings.cc)
    if cc is None:
        raise SystemExit("no C compiler (set JAXMM_CC or CC)")
    flags = [f for f in c._FLAGS if f not in ("-fPIC", "-shared")]
    with tempfile.TemporaryDirectory() as d:
        src, exe = os.path.join(d, "k.c"), os.path.join(d, "k")
        with open(src, "w") as f:
            f.write(c.PRELUDE_HEADER + cf.c_source + main)
        subprocess.run([*cc.split(), *flags, f"-I{jax.ffi.include_dir()}", src, "-o", exe, "-lm"], check=True)
        lines = subprocess.run([exe], check=True, capture_output=True, text=True).stdout.split("\n")
    return {ln.split()[0]: float(ln.split()[1]) for ln in lines if ln}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="nhnh,nhh")
    ap.add_argument("--modes", default="dynamic")
    ap.add_argument("--blocks", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=50)
    a = ap.parse_args()
    print(f"C kernels alone, {a.blocks} blocks of 4 rollouts, best of {a.reps}; load {os.getloadavg()[0]:.1f}",
          file=sys.stderr)  # fmt: skip
    print("| system | mode | all us | first us | step us |\n|---|---|---|---|---|")
    for s in a.systems.split(","):
        for m in a.modes.split(","):
            r = one(s, m, a.blocks, a.reps)
            print(f"| {s} | {m} | {r['all']:.4f} | {r['first']:.4f} | {r['step']:.4f} |", flush=True)


if __name__ == "__main__":
    main()
