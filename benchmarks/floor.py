"""The machine's floor: the generated closed-loop formulas in a plain C program, RK4, no summaries.

    .venv/bin/python benchmarks/floor.py --systems nhh,nhnh --modes dynamic,kinematic --steps 2000 \
        --batch 4096 --threads 2 [--reps 3] [--floor-steps 20000] [--order blocks] [--blk 4] [--json PATH]

A tiny smoke run: ``benchmarks/floor.py --systems nhh --modes kinematic --steps 10 --batch 8 --threads 2 --reps 1
--floor-steps 10 --check-steps 10``.

What the performance issue calls the floor: "the same formulas in plain C, RK4, -O3 -ffast-math, vector
sin/cos, 2 OpenMP threads, no summaries". For each system and mode this takes the generated C block
function that computes xdot alone (exact model, christoffel Coriolis factorisation, correction on: the
configuration ``Simulator()`` runs by default; see :func:`generated_c`, the one place that touches jaxmm's
generated path, :func:`jaxmm.fields.closed_form_of` and :mod:`jaxmm.fastpath.c`), appends a ``main`` of
its own (:data:`MAIN`) and compiles it with
``cc -O3 -ffast-math -march=native -fopenmp``. The program fills the lane-invariant inputs (paper gains,
parameters and paths) once, starts ``--batch`` rollouts at the paper state plus a deterministic
perturbation (uniform, width 1e-2; in kinematic mode the velocities then set to zeta_r, as a rollout does)
and runs classical RK4 steps x <- x + dt/6 (k1 + 2 k2 + 2 k3 + k4) in blocks of BLK rollouts (one vector
of the generated code), the blocks split over OpenMP threads. ``--order blocks`` (default) runs all steps
of a block before the next, its state in registers and L1 (``schedule(dynamic)``: a thread that loses its
core to another process leaves its blocks to the others); ``--order steps`` steps the whole batch once per
step (as a scan over the batch does; ``schedule(static)``, a barrier per step).

Reported per configuration (the best and the median of ``--reps`` timed runs after a warm-up, each
restarting from the same states):

- us per rollout-step at ``--batch`` on ``--threads`` threads and on 1 thread;
- the batch-1 floor: us per RK4 step of one BLK-rollout vector on one thread (batch BLK, ``--floor-steps``
  steps): what one rollout costs at least when nothing else can fill the vector;
- a correctness check: the end state after ``--check-steps`` steps at dt = 1e-3 of the first BLK
  rollouts against ``jaxmm.Simulator(...)`` (the generated right-hand side, backend ``auto``) from the same
  initial states (its C kernels where a compiler works, -O2 without -ffast-math): max abs difference and
  max over rollouts of max|diff| / max|reference| (rounding only: measured 1e-17 to 2e-15).

jaxmm's settings (the closed-form cache directory, the kernels' compiler) come from the environment
(``jaxmm.Settings.from_env()``: ``JAXMM_CACHE_DIR``, ``JAXMM_CC``/``CC``); the floor program itself is
compiled with ``$CC`` (else ``cc``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import string
import subprocess
import sys
import tempfile
import time
from typing import NamedTuple

import numpy as np


class Generated(NamedTuple):
    """What the floor program needs from jaxmm's code generator."""

    source: str  # C source of the xdot-only block function, ``static void {block}(const vd* in, vd* out)``
    prelude: str  # what it is compiled after: #define BLK, the vd type, vsincos, vatan2, ...
    block: str  # the block function's name
    include_dirs: list  # -I directories the prelude needs (it includes XLA's FFI header)
    n_x: int  # state size; the state is in[0:n_x]
    in_values: np.ndarray  # every input at the paper values: the state, then gains, parameters, task leaves
    start: object  # start(x0s (B, n_x)) -> the states rollouts start from (kinematic: velocities = zeta_r)
    n_temporaries: int
    cflags: tuple = ()  # compiler flags of this vector width (jaxmm.fastpath.c.vector_flags)

    @property
    def blk(self) -> int:
        """Rollouts per vector (the prelude's BLK)."""
        return int(re.search(r"#define BLK (\d+)", self.prelude).group(1))


# A C clock for the benchmarks' programs (floor, kernel_cost, steps_cost): the headers and now() in seconds.
C_CLOCK = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}
"""


class PaperLoop(NamedTuple):
    """A closed loop at the paper's values, as ``Simulator()`` derives it by default (exact model, christoffel
    Coriolis factorisation, correction on)."""

    system: object
    x0: object  # the paper start (jax array), or the state a rollout starts from (``initial=True``)
    args: tuple  # (gains, nominal, task): the exact model's arguments after the state
    form: object  # jaxmm.fastpath.ClosedForm
    in_values: np.ndarray  # every input at those values: the state, then the leaves of args
    settings: object  # jaxmm.Settings.from_env()


def paper_loop(system_name: str, mode: str, initial: bool = False) -> PaperLoop:
    """The adapter's one place that derives a loop (:func:`jaxmm.fields.closed_form_of`)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxmm
    from jaxmm import fields

    settings = jaxmm.Settings.from_env()
    S = jaxmm.get_system(system_name)
    g, p, t = jax.tree_util.tree_map(jnp.asarray, (S.paper_gains(), S.Params(), S.paper_task()))
    x0 = jnp.asarray(S.paper_state())
    if initial:
        x0 = jnp.asarray(S.initial_state(x0, g, p, t, mode))
    cf = fields.closed_form_of(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                               example=(x0, (g, p, p, t)), settings=settings)  # fmt: skip
    # exact model: the kernel's inputs are the leaves of (x, gains, nominal, task)
    vals = np.concatenate([np.ravel(np.asarray(v, float)) for v in jax.tree_util.tree_leaves((x0, g, p, t))])
    assert len(vals) == sum(int(np.prod(s)) for s in cf.in_shapes), (len(vals), cf.in_shapes)
    return PaperLoop(system=S, x0=x0, args=(g, p, t), form=cf, in_values=vals, settings=settings)


def generated_c(system_name: str, mode: str, blk: int | None = None) -> Generated:
    """The adapter: every use of jaxmm's internals (closed form, C printer, prelude) is here, so that a
    change to the generated path's API is fixed in one place. ``blk``: rollouts per vector (None: the
    prelude's default, 4)."""
    import jax
    import jax.numpy as jnp

    from jaxmm.fastpath import c

    loop = paper_loop(system_name, mode)
    S, x0, (g, p, t), cf, vals = loop.system, loop.x0, loop.args, loop.form, loop.in_values
    if cf.c_source is None:
        raise SystemExit(f"{system_name} {mode}: no C kernel")
    block = f"{cf.name}_first_block"  # xdot only (the "all" block adds torque, diagnostics, stiffness)
    m = re.search(rf"^static void {block}\(const vd\* in, vd\* out\) \{{\n.*?^\}}\n", cf.c_source, re.S | re.M)
    # or the part of the two blocks' shared body (jaxmm.fastpath.c_print.pair_source) before the xdot-only call returns
    shared = re.search(rf"^JM_ONE_BODY static void {cf.name}_eval\(const vd\* in, vd\* out, int all\) \{{\n(.*?)"
                       rf"^  if \(!all\) return;\n", cf.c_source, re.S | re.M)  # fmt: skip
    if shared is not None:
        source = f"static void {block}(const vd* in, vd* out) {{\n{shared.group(1)}}}\n"
    elif m is not None and "_eval(in, out" not in m.group(0):
        source = m.group(0)
    else:
        raise SystemExit(f"{system_name} {mode}: {block} not found in the generated C source")
    init = jax.jit(jax.vmap(lambda x: S.initial_state(x, g, p, t, mode)))
    blk = c.BLK if blk is None else int(blk)
    return Generated(source=source, prelude=c.prelude_header(blk), block=block, include_dirs=[jax.ffi.include_dir()],
                     n_x=int(x0.size), in_values=vals, start=lambda xs: np.asarray(init(jnp.asarray(xs))),
                     n_temporaries=cf.n_temporaries, cflags=tuple(c.vector_flags(blk)))  # fmt: skip


MAIN = r"""
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define NX $NX
#define NIN $NIN
static const double base[NIN] = {$BASE};

/* steps classical RK4 steps of one block of BLK rollouts; x: its NX state vectors. The same stage order as
   jaxmm.integrate.rk4_step; only xdot is computed. */
static void rk4_block(vd* restrict x, double dt_, long steps) {
  vd y[NIN], k[NX], acc[NX], s[NX];
  const vd dt = VD(dt_), h = 0.5 * dt, d6 = dt / 6.0;
  for (int i = NX; i < NIN; i++) y[i] = VD(base[i]);  /* lane-invariant: gains, parameters, task */
  for (int i = 0; i < NX; i++) s[i] = x[i];
  for (long n = 0; n < steps; n++) {
    for (int i = 0; i < NX; i++) y[i] = s[i];
    $BLOCK(y, k);
    for (int i = 0; i < NX; i++) { acc[i] = k[i]; y[i] = s[i] + h * k[i]; }
    $BLOCK(y, k);
    for (int i = 0; i < NX; i++) { acc[i] += 2.0 * k[i]; y[i] = s[i] + h * k[i]; }
    $BLOCK(y, k);
    for (int i = 0; i < NX; i++) { acc[i] += 2.0 * k[i]; y[i] = s[i] + dt * k[i]; }
    $BLOCK(y, k);
    for (int i = 0; i < NX; i++) s[i] = s[i] + d6 * (acc[i] + k[i]);
  }
  for (int i = 0; i < NX; i++) x[i] = s[i];
}

static double thread_cpu_s(void) {  /* CPU time of the calling thread */
  struct timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* steps RK4 steps of all nb blocks; returns the CPU seconds the threads spent on them (in blocks order each
   thread's own share, before it waits for the others; in steps order the barriers' spinning included). */
static double run(vd* x, long nb, long steps, double dt, int by_steps) {
  double cpu = 0.0;
#pragma omp parallel reduction(+ : cpu)
  {
    double c0 = thread_cpu_s();
    if (!by_steps) {
      /* dynamic: a block is ms of work, and a thread whose core is taken by another process leaves its
         blocks to the others instead of holding up the end */
#pragma omp for schedule(dynamic, 1) nowait
      for (long b = 0; b < nb; b++) rk4_block(x + b * NX, dt, steps);
    } else {
      for (long n = 0; n < steps; n++) {
#pragma omp for schedule(static)
        for (long b = 0; b < nb; b++) rk4_block(x + b * NX, dt, 1);
      }
    }
    cpu += thread_cpu_s() - c0;
  }
  return cpu;
}

static int cmp(const void* a, const void* b) {
  double u = *(const double*)a, v = *(const double*)b;
  return (u > v) - (u < v);
}

/* floor THREADS BATCH STEPS REPS DT BY_STEPS X0_FILE [END_FILE]: X0_FILE holds BATCH x NX doubles (row-major).
   Prints "best_s median_s cpu_s checksum" (cpu_s: CPU seconds of all threads in the best run); END_FILE gets
   the end states of the last run, BATCH x NX. */
int main(int argc, char** argv) {
  if (argc < 8) {
    fprintf(stderr, "usage: %s threads batch steps reps dt by_steps x0_file [end_file]\n", argv[0]);
    return 2;
  }
  int threads = atoi(argv[1]), reps = atoi(argv[4]), by_steps = atoi(argv[6]);
  long batch = atol(argv[2]), steps = atol(argv[3]);
  double dt = atof(argv[5]);
  if (batch % BLK) { fprintf(stderr, "batch must be a multiple of %d\n", BLK); return 2; }
  long nb = batch / BLK;
  double* x0 = malloc(sizeof(double) * batch * NX);
  FILE* f = fopen(argv[7], "rb");
  if (!f || fread(x0, sizeof(double), batch * NX, f) != (size_t)(batch * NX)) {
    fprintf(stderr, "bad x0 file\n");
    return 2;
  }
  fclose(f);
  vd* x = aligned_alloc(64, sizeof(vd) * nb * NX);
  omp_set_num_threads(threads);
  double* times = malloc(sizeof(double) * (reps > 0 ? reps : 1));
  double best = 1e300, best_cpu = 0.0;
  /* r = -1: the warm-up (threads started, pages touched), a fifth of the steps; with reps = 0 the only run */
  for (int r = -1; r < reps; r++) {
    for (long b = 0; b < nb; b++)
      for (int i = 0; i < NX; i++)
        for (int l = 0; l < BLK; l++) x[b * NX + i][l] = x0[(b * BLK + l) * NX + i];
    long n = r < 0 && reps > 0 ? (steps + 4) / 5 : steps;
    double t0 = omp_get_wtime();
    double cpu = run(x, nb, n, dt, by_steps);
    double t1 = omp_get_wtime();
    if (r >= 0) times[r] = t1 - t0;
    if (r >= 0 && t1 - t0 < best) { best = t1 - t0; best_cpu = cpu; }
  }
  double chk = 0.0;
  for (long b = 0; b < nb; b++) for (int i = 0; i < NX; i++) for (int l = 0; l < BLK; l++) chk += x[b * NX + i][l];
  if (reps > 0) {
    qsort(times, reps, sizeof(double), cmp);
    double median = reps % 2 ? times[reps / 2] : 0.5 * (times[reps / 2 - 1] + times[reps / 2]);
    printf("%.9g %.9g %.9g %.17g\n", times[0], median, best_cpu, chk);
  } else {
    printf("0 0 0 %.17g\n", chk);
  }
  if (argc > 8) {
    FILE* g = fopen(argv[8], "wb");
    for (long b = 0; b < nb; b++)
      for (int l = 0; l < BLK; l++)
        for (int i = 0; i < NX; i++) fwrite(&x[b * NX + i][l], sizeof(double), 1, g);
    fclose(g);
  }
  return 0;
}
"""

CFLAGS = ("-O3", "-ffast-math", "-march=native", "-fopenmp", "-std=gnu11")
ISA = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512vl", "neon", "asimd", "sve")


def cpu_info() -> dict:
    """The CPU model, its SIMD feature flags (from /proc/cpuinfo) and what -march=native means to cc."""
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() == "model name" and not model:
                    model = val.strip()
                elif key.strip() in ("flags", "Features") and not flags:
                    flags = set(val.split())
    except OSError:
        pass
    march = ""
    try:
        out = subprocess.run([compiler(), "-march=native", "-Q", "--help=target"], capture_output=True, text=True)
        march = next((ln.split()[-1] for ln in out.stdout.splitlines() if ln.strip().startswith("-march=")), "")
    except OSError:
        pass
    return dict(
        model=model or platform.processor() or platform.machine(),
        isa=[f for f in ISA if f in flags],
        march_native=march,
        cores=os.cpu_count(),
    )


def compiler() -> str:
    return os.environ.get("CC", "cc")


def _c_double(v) -> str:
    """A C literal for a float64 input (paths may carry infinite numbers, e.g. an unbounded parameter range)."""
    v = float(v)
    if v != v:
        return '__builtin_nan("")'
    if v in (float("inf"), float("-inf")):
        return "__builtin_inf()" if v > 0 else "(-__builtin_inf())"
    return repr(v)


def build(gen: Generated, directory: str) -> tuple[str, float]:
    """Write and compile the floor program; returns (executable, compile seconds)."""
    main = string.Template(MAIN).substitute(
        NX=gen.n_x, NIN=len(gen.in_values), BASE=", ".join(map(_c_double, gen.in_values)), BLOCK=gen.block
    )
    src, exe = os.path.join(directory, f"{gen.block}_{gen.blk}.c"), os.path.join(directory, f"{gen.block}_{gen.blk}")
    with open(src, "w") as f:
        f.write(gen.prelude + gen.source + main)
    t0 = time.perf_counter()
    cmd = [*compiler().split(), *CFLAGS, *gen.cflags, *(f"-I{d}" for d in gen.include_dirs), src, "-o", exe, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return exe, time.perf_counter() - t0


def run_floor(exe, x0s, *, threads, steps, reps, dt, by_steps=False, end=False):
    """Run the program on the initial states x0s (B, n_x); returns (best s, median s, CPU share of the best run
    (CPU seconds / (wall seconds x threads): below 1 where the threads waited for cores), end states or None)."""
    with tempfile.TemporaryDirectory() as d:
        x0_path, end_path = os.path.join(d, "x0.bin"), os.path.join(d, "end.bin")
        np.ascontiguousarray(x0s, np.float64).tofile(x0_path)
        args = [exe, str(threads), str(len(x0s)), str(steps), str(reps), repr(dt), str(int(by_steps)), x0_path]
        out = subprocess.run([*args, *([end_path] if end else [])], check=True, capture_output=True, text=True)
        best, median, cpu, _ = (float(v) for v in out.stdout.split())
        ends = np.fromfile(end_path, np.float64).reshape(x0s.shape) if end else None
    return best, median, cpu / (best * threads) if best > 0 else float("nan"), ends


def initial_states(gen: Generated, batch: int) -> np.ndarray:
    """(batch, n_x): the paper state plus a deterministic uniform perturbation of width 1e-2 per rollout (the
    first rows equal a smaller batch's); :attr:`Generated.start` maps them to the states rollouts start from."""
    x0 = gen.in_values[: gen.n_x]
    return x0 + 1e-2 * (np.random.default_rng(0).random((batch, gen.n_x)) - 0.5)


def reference_end(system_name, mode, x0s, steps, dt):
    """End states of ``jaxmm.Simulator(...)`` (public API; the generated rhs on backend auto: the C kernels,
    -O2, no -ffast-math, where a compiler works), its step and what ran (``Result.field_kind``)."""
    import jaxmm

    sim = jaxmm.Simulator(system_name, t_final=steps * dt, dt=dt, mode=mode, rhs="generated", backend="auto",
                          settings=jaxmm.Settings.from_env())  # fmt: skip
    assert sim.n_steps == steps, (sim.n_steps, steps)
    res = sim.run(x0=x0s)
    return np.asarray(res.state)[:, -1, :], sim.dt, res.field_kind


def one(system_name, mode, a, directory):
    t0 = time.perf_counter()
    gen = generated_c(system_name, mode, a.blk)
    t_derive = time.perf_counter() - t0
    blk = gen.blk
    if a.batch % blk:
        raise SystemExit(f"--batch must be a multiple of BLK = {blk}")
    exe, t_cc = build(gen, directory)
    raw = initial_states(gen, a.batch)
    xs = gen.start(raw)
    kw = dict(reps=a.reps, dt=a.dt, by_steps=a.order == "steps")
    r = dict(system=system_name, mode=mode, blk=blk, n_x=gen.n_x, n_temporaries=gen.n_temporaries,
             derive_s=t_derive, compile_s=t_cc, batch=a.batch, steps=a.steps, order=a.order)  # fmt: skip
    for threads in sorted({a.threads, 1}, reverse=True):
        best, med, share, _ = run_floor(exe, xs, threads=threads, steps=a.steps, **kw)
        r[f"us_per_rollout_step_{threads}t"] = 1e6 * best / (a.batch * a.steps)
        r[f"us_per_rollout_step_{threads}t_median"] = 1e6 * med / (a.batch * a.steps)
        r[f"cpu_share_{threads}t"] = share
    best, med, _, _ = run_floor(exe, xs[:blk], threads=1, steps=a.floor_steps, **{**kw, "reps": max(a.reps, 5)})
    r["us_per_vector_step_batch1"] = 1e6 * best / a.floor_steps
    r["us_per_vector_step_batch1_median"] = 1e6 * med / a.floor_steps
    if a.check_steps:
        ref, dt_ref, backend = reference_end(system_name, mode, raw[:blk], a.check_steps, 1e-3)
        *_, end = run_floor(exe, xs[:blk], threads=1, steps=a.check_steps, reps=0, dt=dt_ref, end=True)
        err = np.abs(end - ref)
        r.update(check_steps=a.check_steps, check_backend=backend, check_max_abs=float(err.max()),
                 check_max_rel=float((err.max(axis=1) / np.abs(ref).max(axis=1)).max()),
                 check_rollout0_rel=float(err[0].max() / np.abs(ref[0]).max()))  # fmt: skip
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="nhh,nhnh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--steps", type=int, default=2000, help="RK4 steps of the batch runs")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3, help="timed runs after the warm-up (best and median)")
    ap.add_argument("--floor-steps", type=int, default=20000, help="RK4 steps of the batch-1 floor (one vector)")
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--blk", type=int, help="rollouts per vector (default 4; an AVX-512 CPU: try 8 too)")
    ap.add_argument(
        "--order",
        choices=("blocks", "steps"),
        default="blocks",
        help="blocks: all steps of a block, then the next; steps: the whole batch once per step",
    )
    ap.add_argument("--check-steps", type=int, default=100, help="steps of the correctness check (0: none)")
    ap.add_argument("--json", help="write the results (and the CPU) here")
    a = ap.parse_args()
    cpu = cpu_info()
    print(f"CPU: {cpu['model']}, {cpu['cores']} cores, ISA {' '.join(cpu['isa']) or '?'}; "
          f"-march=native = {cpu['march_native'] or '?'}; {compiler()} {' '.join(CFLAGS)}; "
          f"load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)  # fmt: skip
    t1 = f"{a.threads}t"
    print(
        f"batch {a.batch} x {a.steps} steps (order {a.order}), best of {a.reps} (median in brackets); "
        f"batch-1 floor: {a.floor_steps} steps of one vector on 1 thread\n"
    )
    print(
        f"| system | mode | us/rollout-step {t1} | us/rollout-step 1t | speed-up | CPU share {t1} / 1t "
        f"| batch-1 floor us/vector-step | us/rollout-step at batch 1 | check max rel (abs) | closed form s | cc s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    results = []
    with tempfile.TemporaryDirectory() as d:
        for s in a.systems.split(","):
            for m in a.modes.split(","):
                r = one(s, m, a, d)
                r["load"] = os.getloadavg()[0]
                results.append(r)
                u2, u1 = r[f"us_per_rollout_step_{t1}"], r["us_per_rollout_step_1t"]
                chk = f"{r['check_max_rel']:.1e} ({r['check_max_abs']:.1e})" if a.check_steps else "-"
                print(f"| {s} | {m} | {u2:.4f} ({r[f'us_per_rollout_step_{t1}_median']:.4f}) "
                      f"| {u1:.4f} ({r['us_per_rollout_step_1t_median']:.4f}) | {u1 / u2:.2f}x "
                      f"| {r[f'cpu_share_{t1}']:.2f} / {r['cpu_share_1t']:.2f} "
                      f"| {r['us_per_vector_step_batch1']:.3f} ({r['us_per_vector_step_batch1_median']:.3f}) "
                      f"| {r['us_per_vector_step_batch1'] / r['blk']:.4f} | {chk} "
                      f"| {r['derive_s']:.1f} | {r['compile_s']:.1f} |", flush=True)  # fmt: skip
    if a.check_steps:
        print(f"\ncheck: end states after {a.check_steps} steps at dt = 1e-3 of the first {results[0]['blk']} "
              f"rollouts vs jaxmm.Simulator() ({results[0]['check_backend']}); "
              "max over rollouts of max|diff| / max|reference|")  # fmt: skip
    print("closed form s: the adapter (derivation or disk-cache load; the first row includes importing jax)")
    print("CPU share: CPU seconds / (wall seconds x threads) of the best run (< 1: threads waited for a core)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(cpu=cpu, cflags=list(CFLAGS), args=vars(a), results=results), f, indent=1)


if __name__ == "__main__":
    main()
