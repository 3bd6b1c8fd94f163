"""Cost of the generated C kernels alone, without XLA: one standalone C program per system and mode.

    .venv/bin/python benchmarks/kernel_cost.py [--systems nhnh,nhh] [--modes dynamic] [--blocks 1024] [--reps 50]
        [--per-output] [--cflags "..."]

A tiny smoke run: ``benchmarks/kernel_cost.py --systems nhh --modes kinematic --blocks 16 --reps 2 --per-output``.

For each configuration: derive the closed loop (paper gains, parameters and paths; exact model;
:func:`jaxmm.fields.closed_form_of`), take its C source (:attr:`jaxmm.fastpath.ClosedForm.c_source`, the
kernels ``Simulator()`` runs on its default backend, C), append a ``main`` that times the block functions
on ``--blocks`` blocks of 4 rollouts (states = the paper start + uniform noise of width 1e-2; the other
inputs at their paper values) and compile it after :data:`jaxmm.fastpath.c.PRELUDE_HEADER` with the flags
of :mod:`jaxmm.fastpath.c` (``_FLAGS``, ``-shared -fPIC`` dropped; not the scheduling flags
:func:`jaxmm.fastpath.c.build_tuned` may add for a loop, which do not show in this loop over independent blocks:
see ``steps_cost.py`` for the chain of one rollout's steps). Settings (cache directory, C compiler) come from
the environment (``jaxmm.Settings.from_env()``: ``JAXMM_CACHE_DIR``, ``JAXMM_CC``/``CC``). Reports the best
of ``--reps`` passes, us per rollout:

- ``all``: every output (xdot, torque, diagnostics, Lyapunov function, stiffness estimate): RK4 stage 1;
- ``first``: xdot alone: RK4 stages 2-4;
- ``step``: the fused RK4 step (``all`` + 3 ``first`` + the stage updates), one call per step;
- how many of xdot's components (over all blocks and lanes) ``all`` and ``first`` compute differently in the
  last bits: the single-rollout path of ``kernels/steps.c.in`` needs none (where it is compiled in, the two share
  one body, :func:`jaxmm.fastpath.c_print.pair_source`).

Each block is timed twice, round robin, and the better time kept (a single pass penalised whichever came first).
``--cflags``: compile with these flags instead of the kernels' own, e.g. without ``-fassociative-math`` and with
``-ffp-contract=off`` (``all`` and ``first`` then agree bit for bit, and are slower).

The difference to ``benchmarks/step_cost.py``'s ``integrate-fused`` is the handler's gather and scatter
and XLA's call; the difference to its ``rollout`` adds the summaries XLA computes per step.

``--per-output``: what each StepInfo field adds to stage 1. For every field F the closed form of
``x -> (xdot, info.F)`` is derived as well (:func:`jaxmm.fastpath.closed_form`, the same traced right-hand side;
cached like the product's) and its all-outputs block timed in the same program: ``+F`` = its cost minus
``first``'s. The fields share intermediates, so the sum of the ``+F`` can exceed ``all - first``.
"""

from __future__ import annotations

import argparse
import os
import string
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
import floor  # noqa: E402  (the paper loop, a C literal for a float64 input, the C clock)

MAIN = (
    floor.C_CLOCK
    + r"""
static const double base[$N_IN] = {$BASE};
typedef void (*block_fn)(const vd*, vd*);
static const block_fn BLOCKS[] = {$BLOCKS};
static const char* NAMES[] = {$NAMES};
enum { N_BLOCKS = sizeof(BLOCKS) / sizeof(BLOCKS[0]) };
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
  for (int w = 0; w < 2 * N_BLOCKS; w++) { /* every block twice, round robin: drift hits all alike */
    const int v = w % N_BLOCKS;
    double best = 1e30, chk = 0.0;
    for (int r = 0; r < reps; r++) {
      double t0 = now();
      for (int b = 0; b < nb; b++) BLOCKS[v](in + b * ($N_IN + 1), out + b * n_out);
      double dt = now() - t0;
      if (dt < best) best = dt;
    }
    for (int b = 0; b < nb; b++) chk += out[b * n_out][0];
    printf("%s %.4f %g\n", NAMES[v], best / (nb * BLK) * 1e6, chk);
  }
  /* do the two stage-1 forms of xdot agree bit for bit? (the single-rollout path of kernels/steps.c.in needs it) */
  vd* out2 = aligned_alloc(64, sizeof(vd) * n_out);
  long differ = 0;
  for (int b = 0; b < nb; b++) {
    ${ALL}(in + b * ($N_IN + 1), out);
    ${FIRST}(in + b * ($N_IN + 1), out2);
    for (int i = 0; i < nx; i++)
      for (int l = 0; l < BLK; l++) {
        double u = out[i][l], w = out2[i][l];
        differ += memcmp(&u, &w, sizeof u) != 0 && !(u != u && w != w);
      }
  }
  printf("differ %ld %d\n", differ, nb * nx * BLK);
  return 0;
}
"""
)


def _with_field(system, field, opts):
    """The closed loop's (xdot, info.<field>): its all-outputs block is stage 1 with that one diagnostic."""

    def fn(x, g, n, t):
        xdot, info = system.rhs(x, g, n, n, t, **opts)
        return xdot, getattr(info, field)

    return fn


def one(system_name, mode, blocks, reps, dt=1e-3, per_output=False, cflags=None):
    import dataclasses

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxmm import linalg
    from jaxmm.fastpath import c, closed_form

    loop = floor.paper_loop(system_name, mode)
    S, x0, (g, p, t), cf, vals, settings = loop
    if not cf.has_step:
        raise SystemExit(f"{system_name} {mode}: no C step kernel")
    source = cf.c_source
    blocks_ = {"all": f"{cf.name}_all_block", "first": f"{cf.name}_first_block", "step": f"{cf.name}_step_block"}
    if per_output:
        info = jax.eval_shape(lambda *a: cf(*a), x0, g, p, t)[1]
        opts = dict(mode=mode, coriolis="christoffel", correction=True)
        for field in (f.name for f in dataclasses.fields(info)):
            with linalg.lapack_primitives():  # as jaxmm.fields.closed_form_of traces the product's
                form = closed_form(_with_field(S, field, opts), x0, g, p, t, name=f"{cf.name}_with_{field}",
                                   cache_dir=settings.closed_form_dir)  # fmt: skip
            source += form.c_source
            blocks_[f"+{field}"] = f"{form.name}_all_block"
    main = string.Template(MAIN).substitute(
        N_IN=len(vals), BASE=", ".join(map(floor._c_double, vals)), NB=blocks, REPS=reps, NX=x0.size, DT=repr(dt),
        N_OUT=sum(int(np.prod(s)) for s in cf.out_shapes), BLOCKS=", ".join(blocks_.values()),
        NAMES=", ".join(f'"{k}"' for k in blocks_), ALL=blocks_["all"], FIRST=blocks_["first"],
    )  # fmt: skip
    cc = c.compiler(settings.cc)
    if cc is None:
        raise SystemExit("no C compiler (set JAXMM_CC or CC)")
    flags = cflags.split() if cflags else [f for f in c._FLAGS if f not in ("-fPIC", "-shared")]
    with tempfile.TemporaryDirectory() as d:
        src, exe = os.path.join(d, "k.c"), os.path.join(d, "k")
        with open(src, "w") as f:
            f.write(c.PRELUDE_HEADER + source + main)
        subprocess.run([*cc.split(), *flags, f"-I{jax.ffi.include_dir()}", src, "-o", exe, "-lm"], check=True)
        lines = subprocess.run([exe], check=True, capture_output=True, text=True).stdout.split("\n")
    r = {}
    for ln in filter(None, lines):  # each block twice: the better of the two
        k, v = ln.split()[0], float(ln.split()[1])
        r[k] = min(v, r.get(k, v))
        if k == "differ":
            r["n_xdot"] = int(ln.split()[2])
    for k in r:
        if k.startswith("+"):
            r[k] -= r["first"]  # what the field adds to the xdot-only block
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="nhnh,nhh")
    ap.add_argument("--modes", default="dynamic")
    ap.add_argument("--blocks", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--per-output", action="store_true", help="also time what each StepInfo field adds to stage 1")
    ap.add_argument("--cflags", help="compile with these flags instead of the kernels' own (experiments)")
    a = ap.parse_args()
    print(f"C kernels alone, {a.blocks} blocks of 4 rollouts, best of {a.reps}; load {os.getloadavg()[0]:.1f}",
          file=sys.stderr)  # fmt: skip
    print(f"flags: {a.cflags}" if a.cflags else "flags: the kernels' own (jaxmm.fastpath.c._FLAGS)", file=sys.stderr)
    print("| system | mode | all us | first us | step us | xdot: all vs first, components differing |")
    print("|---|---|---|---|---|---|")
    extra = []
    for s in a.systems.split(","):
        for m in a.modes.split(","):
            r = one(s, m, a.blocks, a.reps, per_output=a.per_output, cflags=a.cflags)
            print(f"| {s} | {m} | {r['all']:.4f} | {r['first']:.4f} | {r['step']:.4f} | "
                  f"{int(r['differ'])} of {r['n_xdot']} |", flush=True)  # fmt: skip
            extra.append((s, m, {k: v for k, v in r.items() if k.startswith("+")}))
    if a.per_output:
        fields_ = list(extra[0][2])
        print("\nWhat each StepInfo field adds to the xdot-only block, us per rollout:\n")
        print("| system | mode | " + " | ".join(fields_) + " |\n|---|---|" + "---|" * len(fields_))
        for s, m, r in extra:
            print(f"| {s} | {m} | " + " | ".join(f"{r[k]:.4f}" for k in fields_) + " |")


if __name__ == "__main__":
    main()
