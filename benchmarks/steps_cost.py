"""Cost of the multi-step C kernel alone, without XLA: one rollout and one block of distinct rollouts.

    .venv/bin/python benchmarks/steps_cost.py [--systems nhh,nhnh] [--modes dynamic,kinematic] [--rounds 12]
        [--compare-tree PATH] [--cflags=FLAGS ...]

A tiny smoke run: ``benchmarks/steps_cost.py --systems nhh --modes kinematic --rounds 1``.

For each configuration: derive the closed loop and the summaries' update as ``Simulator()`` does (paper gains,
parameters and paths; exact model; :func:`jaxmm.fields.closed_form_of`, :func:`jaxmm.fields.summary_update_form`),
generate the multi-step kernel (:func:`jaxmm.fastpath.c.steps_source`, 64 save intervals per call, the
single-rollout path where :func:`jaxmm.fastpath.c.time_lanes_pay` says it pays) and append a ``main`` that calls
it 32 times for 64 intervals of 10 steps at dt = 1e-3 (20 480 RK4 steps from the paper start, the state carried
from call to call), best of 7, compiled with the flags of the product's library of that loop
(``jaxmm.fastpath.c._FLAGS``, ``-shared -fPIC`` dropped, plus those :func:`jaxmm.fastpath.c.build_tuned` chose
here for that path, at the lane width (BLK) it chose: the product's library for a single rollout and its library
for a batch may differ). Two programs:
``one``, one rollout in every lane (a batch of 1 as the handler pads it), and ``block``, BLK rollouts that differ
in the last digits (the standard path, as in a large batch). Reported: us per RK4 step of the whole block.

The programs run ``--rounds`` times, round robin (host noise hits all alike): min and median. ``--compare-tree
PATH``: build the same programs from the jaxmm source tree at PATH too (another commit, e.g. from ``git worktree
add /tmp/old <commit>``; it is imported with ``PYTHONPATH=PATH``, so it must have the same
``fields``/``fastpath.c`` entry points) and interleave them with this tree's; the ratio of the minima is the A/B,
and "same bits" says whether both trees' programs end in the same outputs (this script builds both, from each
tree's jaxmm). ``--cflags FLAGS`` (repeatable): also build each program with FLAGS appended to the product's,
interleaved the same way; reported with its ratio to the product's build and whether its outputs (every byte,
after the 20 480 steps) are the same bits: a flag that changes them changes results, not only speed (e.g.
``--cflags=-O3 --cflags="-fschedule-insns -fsched-pressure"``: the ``=`` keeps argparse from reading the flags as
its own).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import string
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
import floor  # noqa: E402  (the paper loop, a C literal for a float64 input, the C clock)

MAIN = (
    floor.C_CLOCK
    + r"""
static const double base[$NB] = {$BASE};
int main(void) {
  enum { NX = $NX, NACC = $NACC, NARGS = $NARGS, M = 64, NIN = NX + NACC + 1 + NARGS + 4,
         NOUT = NX + NACC + M * (NX + $NTAU) };
  static vd in[NIN], out[NOUT];
  double best = 1e30;
  for (int r = 0; r < 7; r++) {
    for (int i = 0; i < NX; i++)
      for (int l = 0; l < BLK; l++) in[i][l] = base[i] * (1.0 + $DISTINCT * 1e-9 * l);
    for (int i = 0; i < NACC; i++) in[NX + i] = VD(0.0);
    in[NX + NACC] = VD(0.0);
    for (int i = 0; i < NARGS; i++) in[NX + NACC + 1 + i] = VD(base[NX + i]);
    in[NIN - 4] = VD(1e-3); in[NIN - 3] = VD(10.0); in[NIN - 2] = VD(10.0); in[NIN - 1] = VD(64.0);
    double t0 = now();
    for (int call = 0; call < 32; call++) {
      ${NAME}_block(in, out);
      memcpy(in, out, sizeof(vd) * (NX + NACC));
      in[NX + NACC] = VD(640.0 * (call + 1));
    }
    double t = now() - t0;
    if (t < best) best = t;
  }
  uint64_t hash = 1469598103934665603ULL; /* FNV-1a of every output byte: do two builds compute the same bits? */
  for (size_t i = 0; i < sizeof(out); i++) hash = (hash ^ ((const unsigned char*)out)[i]) * 1099511628211ULL;
  printf("%.4f %g %016llx\n", best / (32 * 640) * 1e6, out[0][0], (unsigned long long)hash);
  return 0;
}
"""
)


def build(configs, directory, variants=()):
    """Compile the ``one`` and ``block`` programs of each (system, mode) into ``directory``; returns
    ``{label: {"system mode kind": path}}``, label "this" for the product's flags and ``+FLAGS`` for each of
    ``variants`` (extra flags appended to the product's)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxmm
    from jaxmm import fields
    from jaxmm import summaries as summ
    from jaxmm.fastpath import c, ffi

    settings = jaxmm.Settings.from_env()
    cc = c.compiler(settings.cc)
    if cc is None:
        raise SystemExit("no C compiler (set JAXMM_CC or CC)")
    flags = [f for f in c._FLAGS if f not in ("-fPIC", "-shared")]
    exes = {"this": {}, **{f"+{v}": {} for v in variants}}
    for system_name, mode in configs:
        _, x0, (g, p, t), cf, vals, _ = floor.paper_loop(system_name, mode, initial=True)
        info = jax.eval_shape(lambda *a, cf=cf: cf(*a), x0, g, p, t)[1]
        upd = fields.summary_update_form(int(x0.size), info, (summ.SummaryConfig(), 1e-6, 0.0), settings)
        lanes = c.time_lanes_pay(cf.c_source, cf.name)
        # the flags and lane width the product's libraries of this loop took here, for one rollout and for a batch
        # (chosen by timing per path; older trees: one library for both, or no flags at all, at 4 lanes)
        extra, lanes_of, where = {}, {}, (settings.closed_form_dir, settings.cc, (1, fields.STEPS_ROWS))
        for kind in ("one", "block"):
            try:
                product, _ = ffi.build_with_steps(cf, upd, *where, single=kind == "one", inputs=vals)
            except TypeError:
                product, _ = ffi.build_with_steps(cf, upd, *where)
            extra[kind] = list(getattr(product, "flags", ()))
            lanes_of[kind] = getattr(product, "lanes", c.BLK)
        kernel = c.steps_source("K", cf.name, upd.name, cf.in_shapes, cf.out_shapes, upd.in_shapes, upd.out_shapes,
                                64, time_lanes=lanes)  # fmt: skip
        src = cf.c_source + upd.c_source + kernel
        n_acc = sum(int(np.prod(s)) for s in upd.out_shapes)
        for kind, distinct in (("one", 0), ("block", 1)):
            main = string.Template(MAIN).substitute(
                NB=len(vals), BASE=", ".join(map(floor._c_double, vals)), NX=x0.size, NACC=n_acc,
                NARGS=len(vals) - x0.size, NTAU=int(info.tau.shape[0]), NAME="K", DISTINCT=distinct,
            )  # fmt: skip
            base = os.path.join(directory, f"{system_name}_{mode}_{kind}")
            with open(base + ".c", "w") as f:
                f.write(c.prelude_header(lanes_of[kind]) + src + main)
            builds = []
            for k, variant in enumerate(("", *variants)):
                exe = f"{base}_{k}"
                cmd = [*cc.split(), *flags, *c.vector_flags(lanes_of[kind]), *extra[kind], *variant.split(),
                       f"-I{jax.ffi.include_dir()}", base + ".c", "-o", exe, "-lm"]  # fmt: skip
                builds.append(subprocess.Popen(cmd))  # the variants compile in parallel
                exes["this" if not k else f"+{variant}"][f"{system_name} {mode} {kind}"] = exe
            if any(b.wait() for b in builds):
                raise SystemExit(f"{base}.c: a build failed")
    return exes


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="nhh,nhnh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--compare-tree", help="another jaxmm source tree to build the same programs from")
    ap.add_argument(
        "--cflags",
        action="append",
        default=[],
        metavar="FLAGS",
        help="also build with these flags appended to the product's (repeatable; experiments)",
    )
    ap.add_argument("--build-only", help=argparse.SUPPRESS)  # internal: build into this folder, print the paths
    a = ap.parse_args()
    configs = [(s, m) for s in a.systems.split(",") for m in a.modes.split(",")]
    if a.build_only:
        print(json.dumps(build(configs, a.build_only)["this"]))
        return
    with tempfile.TemporaryDirectory() as d:
        trees = build(configs, d, a.cflags)
        if a.compare_tree:
            other = os.path.join(d, "other")
            os.makedirs(other)
            env = dict(os.environ, PYTHONPATH=os.path.abspath(a.compare_tree))
            out = subprocess.run([sys.executable, __file__, "--systems", a.systems, "--modes", a.modes,
                                  "--build-only", other], env=env, cwd=a.compare_tree, check=True,
                                 capture_output=True, text=True).stdout  # fmt: skip
            trees["other"] = json.loads(out.strip().splitlines()[-1])
        times = {(t, k): [] for t in trees for k in trees["this"]}
        hashes = {}
        for r in range(a.rounds):
            for k in trees["this"]:
                for t in trees if r % 2 == 0 else list(trees)[::-1]:
                    run = subprocess.run([trees[t][k]], check=True, capture_output=True, text=True).stdout.split()
                    times[(t, k)].append(float(run[0]))
                    hashes[(t, k)] = run[2]
    print(f"multi-step C kernel alone, us per RK4 step of one block (BLK rollouts), {a.rounds} rounds; "
          f"load {os.getloadavg()[0]:.1f}", file=sys.stderr)  # fmt: skip
    # the change tried is faster where its ratio is below 1: this / the other tree, a variant's flags / the product's
    head = "| system | mode | rollouts | this: min (median) |"
    for t in list(trees)[1:]:
        if t == "other":
            head += f" {a.compare_tree}: min (median) | this / other (minima) | same bits |"
        else:
            head += f" {t}: min (median) | / this | same bits |"
    print(head + "\n|" + "---|" * (head.count("|") - 1))
    for k in trees["this"]:
        this = min(times[("this", k)])
        row = f"| {k.replace(' ', ' | ')} | {this:.4f} ({statistics.median(times[('this', k)]):.4f}) |"
        for t in trees:
            if t == "this":
                continue
            v = times[(t, k)]
            row += f" {min(v):.4f} ({statistics.median(v):.4f}) |"
            same = "yes" if hashes[(t, k)] == hashes[("this", k)] else "no"
            row += f" {this / min(v) if t == 'other' else min(v) / this:.3f} | {same} |"
        print(row, flush=True)


if __name__ == "__main__":
    main()
