"""Closed forms as compiled C kernels that XLA calls (the CPU fast path's inner loop).

Why: XLA's CPU backend fuses a large elementwise graph with several outputs
into one loop *per output*, each recomputing every shared intermediate
(measured on the (nh,nh) dynamic closed form: 5.8x the graph's operations,
and the per-step torque made it 2-3x worse again; making the shared values
materialise instead costs as much in memory traffic and kernel launches).
A C function computes every intermediate once, in registers, for ``BLK``
rollouts at a time (one SIMD vector of float64 per value).

What is emitted, from the same SymPy expressions as the Python closed form (printed by
:mod:`jaxmm.fastpath.c_print`, the C side of :mod:`jaxmm.fastpath.emit`):

- a block function: straight-line code on GCC/Clang vector-extension types
  (``vd``: BLK doubles; ``vl``: a lane mask), one statement per temporary of
  :func:`jaxmm.fastpath.emit.schedule`. Explicit vectors, because gcc 12's
  auto-vectoriser gave up on the same code written as a loop over lanes
  (mixed mask precisions after if-conversion), leaving it scalar. A closed
  form's all-outputs and first-output blocks share one body
  (:func:`jaxmm.fastpath.c_print.pair_source`), so that both compute the first output alike, bit for bit;
- an XLA FFI handler (the C API of ``xla/ffi/api/c_api.h``; no C++): it
  gathers ``BLK`` rollouts' inputs (an unbatched argument, e.g. shared gains,
  is read with stride 0 and broadcast into its vector once per call), calls
  the block function and scatters the outputs. Any number of leading batch
  dimensions is accepted (``vmap_method="expand_dims"``);
- for a rate of a state (the first output leaf shaped like the first
  argument), a fused classical RK4 step (:func:`step_source`): the
  all-outputs block at the step's start and the first-output block for
  stages 2-4, with the stage updates in C. One call per step instead of
  four: measured 0.39 -> 0.34 us per (nh,h) rollout-step on one core;
- the multi-step kernel (:func:`steps_source`, ``kernels/steps.c.in``): many
  such steps per call with the summaries' update folded in after each step's
  first stage, itself generated from :func:`jaxmm.summaries.update` (integer
  flags and step indices held exactly as doubles, bit operations on them), the
  state and accumulators kept in locals for the whole call, the decimated
  trajectory written once per save point. XLA's per-step loops (the summaries
  were about 24 small elementwise loops per step) and per-call costs vanish.
  One rollout (a batch of 1) fills the lanes with consecutive steps instead of
  copies where that pays (:func:`time_lanes_pay`): exact, as the two blocks
  agree by construction (and a bit-for-bit check guards it).

sin, cos and atan2 are ports of :mod:`jaxmm.fastpath.fastmath` (same coefficients,
same reduction; within a few ulp of libm), so they vectorise too; log (fdlibm's
polynomial) and acos, asin, atan (through atan2) have vector forms as well, and
the flags' bit operations work on the mantissa (no int64 conversion, which AVX2
lacks): the summaries and diagnostics call no libm function per lane
(``kernels/prelude.h``, tests/test_prelude_math.py). Compiled
with ``-O2 -march=native -fno-math-errno -fno-trapping-math
-fassociative-math -fno-signed-zeros`` (see ``_FLAGS``: reassociation is
measured and harmless) and no ``-ffinite-math-only``: NaN and infinity keep
their IEEE meaning (the diagnostics rely on them). The vector width (BLK) is
chosen for the CPU at run time (:func:`lane_widths`), with extra scheduling flags, per
closed loop and path, a single rollout or a batch (:func:`build_tuned`: the multi-step
kernel itself timed on a rollout's inputs, a flag kept only where it pays; none
changes a result bit; :func:`choose_lanes` for libraries without one). Shared
libraries are cached next to the generated Python
(``Settings.closed_form_dir``), keyed by the source, the compiler command
and the CPU, so a different machine never loads a library built for another
instruction set.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.resources
import json
import math
import os
import platform
import re
import shutil
import string
import subprocess
import tempfile
import threading
from pathlib import Path

BLK = 4  # default rollouts per block (one AVX2 float64 vector); lane_widths() picks per CPU
# Bump when what c_print.pair_source emits changes (the block functions and handlers are cached with
# the Python source); 7-11 were local experiments. (The prelude is not part of it: it is prepended at build time, keyed
# there.)
C_VERSION = 12


def _kernel_file(name: str) -> str:
    """A C source shipped with the package (``jaxmm/fastpath/kernels/``)."""
    return importlib.resources.files(__package__).joinpath("kernels", name).read_text()


# GCC/Clang vector extensions (kernels/prelude.h): vd holds one value of BLK rollouts, vl a lane mask (-1 true,
# 0 false). Explicit vectors rather than a lane loop for the auto-vectoriser, which gives up on these kernels (mixed
# mask precisions after if-conversion, gcc 12). sin, cos, atan2 there are jaxmm.fastpath.fastmath's float64
# algorithms (same constants and steps; that module cites them).
PRELUDE = _kernel_file("prelude.h")
PRELUDE_HEADER = f"#define BLK {BLK}\n{PRELUDE}\n"


def prelude_header(blk: int = BLK) -> str:
    """The prelude for ``blk`` rollouts per vector."""
    return f"#define BLK {int(blk)}\n{PRELUDE}\n"


_HANDLER = string.Template(_kernel_file("handler.c.in"))
_STEP = string.Template(_kernel_file("step.c.in"))
_STEPS = string.Template(_kernel_file("steps.c.in"))


def _braced(rows):
    return ", ".join("{" + ", ".join(str(v) for v in (list(r) or [0])) + "}" for r in rows)


def _size(shape) -> int:
    return int(math.prod(shape))


def _offsets(shapes):
    """First flat scalar index of each leaf."""
    offs, n = [], 0
    for s in shapes:
        offs.append(n)
        n += _size(s)
    return offs


def ffi_handler(name: str, n_in: int, n_out: int, in_shapes, out_shapes) -> str:
    """The FFI handler ``{name}_ffi`` around the block function ``{name}_block``."""
    return _HANDLER.substitute(
        handler=f"{name}_ffi", block=f"{name}_block", name=name, n_in=n_in, n_out=n_out,
        n_in_leaves=len(in_shapes), n_out_leaves=len(out_shapes),
        in_ranks=", ".join(str(len(s)) for s in in_shapes), in_dims=_braced(in_shapes),
        in_sizes=", ".join(str(_size(s)) for s in in_shapes),
        out_ranks=", ".join(str(len(s)) for s in out_shapes), out_dims=_braced(out_shapes),
        out_sizes=", ".join(str(_size(s)) for s in out_shapes),
        in_offs=", ".join(str(v) for v in _offsets(in_shapes)),
        out_offs=", ".join(str(v) for v in _offsets(out_shapes)),
    )  # fmt: skip


def step_source(name: str, n_in: int, n_out: int, in_shapes, out_shapes) -> str:
    """C source of ``{name}_step_ffi``: one RK4 step in one call, from the block functions of
    ``{name}_all`` (every output) and ``{name}_first`` (the first output leaf, the rate of the first
    argument leaf; both of :func:`~jaxmm.fastpath.c_print.pair_source`). Its arguments are those of ``{name}_all`` and a
    scalar dt last; its results those of ``{name}_all``, the first leaf replaced by the stepped state.
    Saves three calls, their gathers and scatters and XLA's three stage updates per step.
    """
    n_x = _size(out_shapes[0])
    block = _STEP.substitute(name=name, n_in=n_in, n_x=n_x, all=f"{name}_all", first=f"{name}_first")
    return block + ffi_handler(f"{name}_step", n_in + 1, n_out, [*in_shapes, ()], out_shapes)


LANES_PAY = 1.45  # see time_lanes_pay


def time_lanes_pay(source: str, rhs: str) -> bool:
    """Whether the single-rollout path of kernels/steps.c.in pays for the closed loop ``rhs`` of ``source`` (of
    :func:`~.c_print.pair_source`, which then gives its two blocks one body): it trades BLK - 1 all-outputs
    calls per BLK steps for BLK - 1 xdot-only ones, and the one body costs every xdot-only call a few per cent.
    Judged by operation counts (LANES_PAY = 1.45). Measured on one rollout with the path's first form (which took
    one xdot-only call more per BLK steps, so paid only above about 4/3): (nh,h) kinematic (ratio 1.9) 0.59 ->
    0.54 us per step; (nh,nh) kinematic (1.2) 1.03 -> 1.06 with the path, so left out (with the present form its
    saving, 3 x 0.2 of ~17 xdot-only calls per 4 steps, about matches the one body's cost: not measured); the
    dynamic loops (2.6 (nh,h), 1.5 (nh,nh)) since their blocks share a body: BENCHMARKS.md."""
    m = re.search(rf"^/\* {re.escape(rhs)}: operations: first (\d+), all (\d+) \*/$", source, re.M)
    if m is None:
        raise ValueError(f"{rhs}: no operation counts in the generated source (not of pair_source?)")
    return int(m.group(2)) > LANES_PAY * int(m.group(1))


def steps_source(name: str, rhs: str, upd: str, rhs_in_shapes, rhs_out_shapes, upd_in_shapes, upd_out_shapes,
                 m_rows: int, time_lanes: bool = False) -> str:  # fmt: skip
    """C source of ``{name}_ffi``: many RK4 steps per call with the summaries folded in after each step's first
    stage, over up to ``m_rows`` save intervals (``kernels/steps.c.in``), from the block functions of ``{rhs}``
    (the closed loop: ``{rhs}_all`` and ``{rhs}_first`` of :func:`~.c_print.pair_source`, arguments (x, *args), outputs
    (xdot, info leaves...)) and ``{upd}`` (the summaries' update: arguments (acc leaves..., step, x, info
    leaves..., dt, t_tail), outputs the acc leaves).

    The kernel's arguments are (x, acc (n_acc,): the acc leaves packed, step, args leaves..., dt, t_tail, n,
    n_intervals); its results (x after the intervals, acc (n_acc,), xs (m_rows, n_x), taus (m_rows, n_tau)).
    ``info``'s first leaf must be the applied torque. ``time_lanes``: compile the single-rollout path that
    carries consecutive steps in the lanes (:func:`time_lanes_pay`).
    """
    n_x = _size(rhs_in_shapes[0])
    n_args = sum(_size(sh) for sh in rhs_in_shapes[1:])
    n_rhs_out = sum(_size(sh) for sh in rhs_out_shapes)
    n_info = n_rhs_out - n_x
    n_acc = sum(_size(sh) for sh in upd_out_shapes)
    if sum(_size(sh) for sh in upd_in_shapes) != n_acc + 1 + n_x + n_info + 2:
        raise ValueError(f"{upd}: its arguments are not (acc, step, x, info, dt, t_tail) of {rhs}")
    n_tau = _size(rhs_out_shapes[1])
    block = _STEPS.substitute(name=name, n_x=n_x, n_acc=n_acc, n_args=n_args, n_rhs_out=n_rhs_out, n_info=n_info,
                              tau_offset=n_x, n_tau=n_tau, m_rows=m_rows, rhs=rhs, upd=upd,
                              time_lanes=int(time_lanes))  # fmt: skip
    # The accumulator travels as ONE operand of n_acc doubles (its leaves packed in order: the same layout in the
    # kernel's input vector as leaf by leaf), so that a loop of calls carries one buffer for it, not one per leaf.
    in_shapes = [rhs_in_shapes[0], (n_acc,), (), *rhs_in_shapes[1:], (), (), (), ()]
    out_shapes = [rhs_in_shapes[0], (n_acc,), (m_rows, n_x), (m_rows, n_tau)]
    n_in = n_x + n_acc + 1 + n_args + 4
    return block + ffi_handler(name, n_in, n_x + n_acc + m_rows * (n_x + n_tau), in_shapes, out_shapes)


def block_function(name: str, arg_names: list[str], body: list[str], signature="const vd* in, vd* out",
                   attrs="") -> list:  # fmt: skip
    """A block function ``{attrs}static void {name}({signature})``: the inputs read from ``in``, then ``body``."""
    return [f"{attrs}static void {name}({signature}) {{",
            *[f"  const vd {n} = in[{i}];" for i, n in enumerate(arg_names)], *body, "}"]  # fmt: skip


# --- building and loading ---------------------------------------------------------------------------------------

# No -ffast-math: its -ffinite-math-only would let the compiler assume away the NaN and infinity the diagnostics
# detect. Of its parts, reassociation (-fassociative-math, which needs -fno-signed-zeros and -fno-trapping-math) is
# what makes long expression chains fast: measured 0.70 -> 0.54 us per (nh,nh) dynamic rollout-step on one core
# (BENCHMARKS.md), results within rounding of the reference (tests/test_fast.py, 1e-12). Its one semantic change is
# the sign of a zero result, which decides atan2 only on the exact negative real axis (y = +-0, x < 0).
_FLAGS = ("-O2", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fassociative-math", "-fno-signed-zeros",
          "-fPIC", "-shared", "-std=gnu11")  # fmt: skip
_LOCK = threading.Lock()  # one build and one registration at a time (a sweep runs a thread per device)
_REGISTERED: dict[str, tuple] = {}  # FFI target name -> (library path, the loaded ctypes.CDLL: kept loaded)


def compiler(cc: str | None = None) -> str | None:
    """The C compiler command: ``cc`` (``Settings.cc``) if given and on PATH, else cc, gcc or clang on PATH;
    None if there is none."""
    for cand in (cc, "cc", "gcc", "clang"):
        if cand and shutil.which(cand.split()[0]):
            return cand
    return None


def cpu_flags() -> str:
    """The CPU's feature flags as /proc/cpuinfo lists them (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _cpu_tag() -> str:
    """What -march=native depends on: the machine and its CPU feature flags."""
    return hashlib.sha256(f"{platform.machine()}|{cpu_flags()}".encode()).hexdigest()[:12]


def lane_widths(flags: str | None = None) -> tuple[int, ...]:
    """The rollouts-per-vector (BLK) worth trying on this CPU, by its widest float64 SIMD registers: AVX-512 (8
    lanes) tries 4 and 8 (a value in one zmm register, or in one ymm; timed per loop and path, :func:`build_tuned`:
    on an AVX-512 AMD EPYC a batch ran 1.6-1.7x faster per rollout at 8, a single rollout up to 1.28x faster at 4;
    4 was faster on an AVX-512 Xeon in session 4, before the 8-lane builds got :func:`vector_flags`); AVX/AVX2 (4
    lanes) uses 4 (8, two registers per value, measured 3x slower: spills; 2 measured 1.8x slower); 128-bit SIMD
    (SSE2, NEON) tries 2 and 4."""
    words = set((flags if flags is not None else cpu_flags()).replace(":", " ").split())
    if "avx512f" in words:
        return (4, 8)
    if "avx" in words or "avx2" in words:
        return (4,)
    return (2, 4)


class BuildError(RuntimeError):
    """No C compiler, or it failed (the message carries its output)."""


def vector_flags(blk: int) -> tuple[str, ...]:
    """Compiler flags for vectors of ``blk`` doubles. On x86, 512-bit ones (8 lanes, an AVX-512 CPU's second choice)
    get ``-mprefer-vector-width=512``: GCC's tuning for AVX-512 CPUs prefers 256 bits and then splits much of the
    vector extensions' arithmetic and mask logic into halves (the (nh,nh) dynamic block function built for
    ``-march=icelake-server`` at 8 lanes: 6518 instructions, 3274 with the flag, 3303 at 4 lanes; (nh,h) kinematic
    for ``skylake-avx512``: 1725, 737 and 746, tests/test_fast.py; run on an AVX-512 AMD EPYC, the 8-lane multi-step
    kernels of a batch took 1.16-2.39x as long without it, ``benchmarks/steps_cost.py
    --cflags=-mprefer-vector-width=256``, and computed other bits in three loops of four: fewer multiply-adds
    contracted). Where there are no 512-bit registers the flag changes nothing (the same machine code on AVX2)."""
    if blk * 8 > 32 and platform.machine().lower() in ("x86_64", "amd64", "i386", "i686"):
        return ("-mprefer-vector-width=512",)
    return ()


def _target(kernels: str, name: str, directory: Path, cc: str | None, blk: int, extra=()) -> tuple[list, str, Path]:
    """(compiler command, full source, library path) of :func:`build`."""
    import jax.ffi

    source = prelude_header(blk) + kernels
    cc = compiler(cc)
    if cc is None:
        raise BuildError("no C compiler found (set JAXMM_CC or CC)")
    cmd = [*cc.split(), *_FLAGS, *vector_flags(blk), *extra, f"-I{jax.ffi.include_dir()}"]
    key = hashlib.sha256(f"{source}\n{cmd}\n{_cpu_tag()}".encode()).hexdigest()[:16]
    return cmd, source, directory / f"{name}_{key}.so"


def build(kernels: str, name: str, directory: Path, cc: str | None = None, blk: int = BLK, extra=()) -> Path:
    """Compile the prelude for ``blk`` lanes + ``kernels`` (of :mod:`jaxmm.fastpath.c_print`) into a shared library in
    ``directory`` with the compiler :func:`compiler` finds for ``cc`` (``_FLAGS`` and ``extra``), cached by the
    source, the compiler command and the CPU."""
    return _build_all(kernels, name, directory, cc, [(blk, extra)])[0]


def _build_all(kernels: str, name: str, directory: Path, cc, variants) -> list[Path]:
    """:func:`build` for each (lanes, extra flags) of ``variants``, the missing libraries compiled at once (in
    parallel)."""
    targets = [_target(kernels, name, directory, cc, blk, tuple(e)) for blk, e in variants]
    with _LOCK:
        missing = list({out: (cmd, text, out) for cmd, text, out in targets if not out.exists()}.values())
        if missing:
            directory.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                jobs = []
                for i, (cmd, source, out) in enumerate(missing):
                    src, lib = Path(tmp) / f"{name}_{i}.c", Path(tmp) / f"lib_{i}.so"
                    src.write_text(source)
                    proc = subprocess.Popen([*cmd, str(src), "-o", str(lib), "-lm"], stdout=subprocess.DEVNULL,
                                            stderr=subprocess.PIPE, text=True)  # fmt: skip
                    jobs.append((cmd, proc, lib, out))
                errors = [(cmd, proc.communicate()[1]) for cmd, proc, _, _ in jobs]
                for (cmd, err), (_, proc, lib, out) in zip(errors, jobs, strict=True):
                    if proc.returncode != 0:
                        raise BuildError(f"{' '.join(cmd)} failed:\n{err[-4000:]}")
                    os.replace(lib, out)  # atomic: a concurrent process sees the whole library or none
    return [t[2] for t in targets]


# Compiler flags tried on top of _FLAGS for each closed loop's library, the fastest on this CPU kept for each path
# it serves (:func:`build_tuned`): GCC's register-pressure-aware instruction scheduling before register allocation,
# which it leaves off on x86. Scheduling only, the same operations: the same bits (tests/test_fast.py). It depends
# on the loop and the path (`Simulator` A/B, AMD EPYC, gcc 12, BENCHMARKS.md session 12): (nh,h) kinematic 0.86 of
# the time at batch 1 and in a batch, (nh,h) dynamic 0.92 at batch 1 but 1.03 in a batch, (nh,nh) 1.01-1.10. So it
# is timed per kernel, path and CPU, not assumed. (Where the code falls matters on these kernels too: a block
# function is 10-25 KB of straight-line code, more than a Zen 3 micro-op cache holds, and the same source with its
# functions aligned otherwise ran 7 % faster or 17 % slower in a benchmark program; but no alignment paid in the
# product itself: 0.98-1.01.) GCC's flags: another compiler (clang ignores them with a warning) builds _FLAGS alone.
FLAG_CANDIDATES = ((), ("-fschedule-insns", "-fsched-pressure"))
# Another flag set is kept only where it runs in at most 0.95 of _FLAGS' time: the interleaved minima of the
# timing below repeat to about 1 % within a process and 2 % between processes, and a choice the noise flipped
# anyway would cost little (every candidate gives the same bits).
FLAGS_MARGIN = 0.95

# The chain build_tuned times for a library without a multi-step kernel: RK4 steps of one block through the fused
# step block, each step's outputs fed back into its state inputs (x + 1e-300 * x_new keeps the values while every
# step waits for the last, as a rollout's steps do: the latency of the block's critical path counts, which the
# scheduling changes; a loop over independent blocks would hide it). Exported in every such library (a few bytes).
_CHAIN = r"""
double jm_bench_chain(int64_t iters) {
  vd in[${n_in}], out[${n_out}];
  for (int i = 0; i < ${n_in}; i++) in[i] = VD(0.3 + 0.01 * i);
  in[${n_in} - 1] = VD(1e-3);
  for (int64_t it = 0; it < iters; it++) {
    ${block}(in, out);
    for (int i = 0; i < ${n_x}; i++) in[i] = in[i] + 1e-300 * out[i];
  }
  jm_bench_hash = jm_lane0_hash(out, ${n_out});
  return out[0][0];
}
"""


# What every timing entry leaves behind: a hash of its last call's outputs in lane 0 (a rollout the same at every
# width), read by _bits: do two candidate builds compute the same bits?
_HASH = r"""
uint64_t jm_bench_hash = 0;
static uint64_t jm_lane0_hash(const vd* out, int n) { /* FNV-1a of lane 0's bytes */
  uint64_t h = 1469598103934665603ULL;
  for (int i = 0; i < n; i++) {
    unsigned char b[sizeof(double)];
    const double v = out[i][0];
    memcpy(b, &v, sizeof(b));
    for (size_t k = 0; k < sizeof(b); k++) h = (h ^ b[k]) * 1099511628211ULL;
  }
  return h;
}
"""


def chain_bench(step_block: str, n_in: int, n_out: int, n_x: int) -> str:
    """The timing entry ``jm_bench_chain`` of :data:`_CHAIN` on the fused step block ``step_block`` (``n_in``
    inputs, dt last; ``n_out`` outputs; the state the first ``n_x`` of both)."""
    return _HASH + string.Template(_CHAIN).substitute(n_in=n_in, n_out=n_out, n_x=n_x, block=step_block)


# The timing entries of a library with a multi-step kernel: the kernel itself (kernels/steps.c.in), one block, as a
# rollout runs it, from one rollout's inputs (jm_bench_inputs: x, then the closed loop's other arguments, filled
# by build_tuned) over its first STEPS x iters steps: jm_bench_one with the lanes alike (a batch of 1: the
# single-rollout path), jm_bench_block with the state's lanes apart in the last digits (a batch: the standard
# path). The code in the places where the product runs it, on the data it meets (the block functions' speed
# depends on both). Under flush-to-zero, as XLA's CPU runtime runs the kernels (a subnormal costs a microcode
# assist that a rollout under XLA never pays). The kernel's count of lane steps grows (tests count differences).
_STEPS_BENCH = r"""
double jm_bench_inputs[${n_x} + ${n_args}] = {0};
static double jm_bench_run(int64_t iters, double distinct) {
  enum { NX = ${n_x}, NACC = ${n_acc}, NARGS = ${n_args}, STEPS = 64, NIN = NX + NACC + 1 + NARGS + 4,
         NOUT = NX + NACC + ${m_rows} * (NX + ${n_tau}) };
  vd in[NIN], out[NOUT];
#if defined(__x86_64__) || defined(__i386__)
  const unsigned csr = __builtin_ia32_stmxcsr();
  __builtin_ia32_ldmxcsr(csr | 0x8040); /* FTZ | DAZ */
#endif
  for (int i = 0; i < NX; i++)
    for (int l = 0; l < BLK; l++) in[i][l] = jm_bench_inputs[i] * (1.0 + distinct * 1e-9 * l);
  for (int i = 0; i < NACC; i++) in[NX + i] = VD(0.0);
  in[NX + NACC] = VD(0.0);
  for (int i = 0; i < NARGS; i++) in[NX + NACC + 1 + i] = VD(jm_bench_inputs[NX + i]);
  in[NIN - 4] = VD(1e-3); in[NIN - 3] = VD(0.0); in[NIN - 2] = VD((double)STEPS); in[NIN - 1] = VD(1.0);
  for (int64_t it = 0; it < iters; it++) {
    ${kernel}_block(in, out);
    memcpy(in, out, (NX + NACC) * sizeof(vd));
    in[NX + NACC] = VD((double)(STEPS * (it + 1)));
  }
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_ldmxcsr(csr);
#endif
  jm_bench_hash = jm_lane0_hash(out, NOUT);
  return out[0][0];
}
double jm_bench_one(int64_t iters) { return jm_bench_run(iters, 0.0); }
double jm_bench_block(int64_t iters) { return jm_bench_run(iters, 1.0); }
"""
STEPS_BENCH_PATHS = ("one", "block")  # the paths a multi-step library is tuned for (batch 1, a batch)
# The timing entries that advance BLK distinct rollouts per call: across lane widths their times compare per rollout
# (the others carry one rollout, or one chain, whatever the width).
PER_ROLLOUT_PATHS = ("block",)


def steps_bench(kernel: str, n_x: int, n_args: int, n_acc: int, n_tau: int, m_rows: int) -> str:
    """The timing entries ``jm_bench_one`` and ``jm_bench_block`` (:data:`_STEPS_BENCH`) of the multi-step kernel
    ``kernel`` (:func:`steps_source`: ``n_x`` state, ``n_args`` other closed-loop scalars, ``n_acc`` accumulator
    scalars, ``n_tau`` torques, ``m_rows`` save intervals per call) and the array ``jm_bench_inputs`` they read."""
    return _HASH + string.Template(_STEPS_BENCH).substitute(kernel=kernel, n_x=n_x, n_args=n_args, n_acc=n_acc,
                                                            n_tau=n_tau, m_rows=m_rows)  # fmt: skip


_IS_GCC: dict = {}


def is_gcc(cc: str | None) -> bool:
    """Whether the compiler :func:`compiler` finds for ``cc`` is GCC (it defines __GNUC__ and not __clang__;
    asked once per process)."""
    cmd = compiler(cc)
    if cmd is None:
        return False
    if cmd not in _IS_GCC:
        try:
            macros = subprocess.run([*cmd.split(), "-dM", "-E", "-x", "c", os.devnull], capture_output=True,
                                    text=True, timeout=60).stdout  # fmt: skip
        except (OSError, subprocess.SubprocessError):
            macros = ""
        _IS_GCC[cmd] = "__GNUC__" in macros and "__clang__" not in macros
    return _IS_GCC[cmd]


def _bench(lib: Path, symbol: str):
    """The timing entry ``double symbol(int64_t iters)`` of the built library ``lib``, callable from Python."""
    fn = getattr(ctypes.CDLL(str(lib)), symbol)
    fn.argtypes, fn.restype = [ctypes.c_int64], ctypes.c_double
    return fn


def pick_build(times, candidates, per_rollout: bool = False, among=None) -> int:
    """Which of ``candidates`` ((lanes, extra flags) pairs, each width's _FLAGS alone among them; only those of
    the indices ``among`` if given) to keep, from their times on one path (seconds per call; ``per_rollout``: a
    call advances one rollout per lane, so the time is divided by the lanes): the fastest candidate's width, and
    its flags if it takes at most FLAGS_MARGIN of that width's plain build's time (host noise must not flip a flag
    that is remembered), else the plain build. The width itself is kept without a margin: the widths a CPU offers
    are its natural ones, and a near tie costs little either way."""
    if len(times) != len(candidates):
        raise ValueError(f"{len(times)} times for {len(candidates)} candidates")
    cost = {i: times[i] / (candidates[i][0] if per_rollout else 1) for i in (among or range(len(candidates)))}
    best = min(cost, key=cost.get)
    plain = candidates.index((candidates[best][0], ()))
    return best if plain not in cost or cost[best] <= FLAGS_MARGIN * cost[plain] else plain


def _read_memo(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def write_text_replacing(path: Path, text: str):
    """Write ``text`` to ``path`` through a temporary file moved over it (atomic: a concurrent process reads the
    whole file or the old one, never half); raises OSError (a read-only cache directory)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_memo(path: Path, key: str, value):
    """Add ``key: value`` to the JSON memo at ``path`` (atomically; a read-only directory just forgets)."""
    known = _read_memo(path)
    known[key] = value
    try:
        write_text_replacing(path, json.dumps(known, indent=1))
    except OSError:
        pass


def _entries(libs, path: str, inputs) -> list:
    """The timing entry of ``path`` in each of ``libs``, ``inputs`` (if any) written to its ``jm_bench_inputs``
    first, each called once (the code's pages in)."""
    fns = []
    for lib in libs:
        if inputs is not None:
            (ctypes.c_double * len(inputs)).in_dll(ctypes.CDLL(str(lib)), "jm_bench_inputs")[:] = list(inputs)
        fn = _bench(lib, f"jm_bench_{path}")
        fn(1)
        fns.append(fn)
    return fns


def _bits(libs, paths, inputs) -> dict:
    """{path: [the hash of lane 0's outputs after 3 iterations of ``jm_bench_{path}``, for each of ``libs``]}: equal
    where two builds compute the same bits there."""
    out = {}
    for path in paths:
        out[path] = []
        for lib, fn in zip(libs, _entries(libs, path, inputs), strict=True):
            fn(3)
            out[path].append(ctypes.c_uint64.in_dll(ctypes.CDLL(str(lib)), "jm_bench_hash").value)
    return out


def _time_paths(libs, paths, inputs) -> dict:
    """{path: [seconds per iteration of ``jm_bench_{path}`` in each of ``libs``]}: in turns, minima, about 3 ms a
    sample and 10 rounds per path (so about 30 ms per candidate and path), ``inputs`` (if any) written to each
    library's ``jm_bench_inputs`` first."""
    import time

    times = {}
    for path in paths:
        fns = _entries(libs, path, inputs)
        iters = 1
        while True:  # as many iterations as take ~3 ms (a chain step: microseconds; a kernel call: 0.1 ms)
            t0 = time.perf_counter()
            fns[0](iters)
            took = time.perf_counter() - t0
            if took >= 1e-3 or iters >= 50_000:
                break
            iters *= 2
        iters = int(min(max(3e-3 * iters / max(took, 1e-9), 1), 50_000))
        best = [math.inf] * len(fns)
        # In turns, minima: the host's noise meets every candidate, and a just-finished XLA compile's worker
        # threads (which spin a while on the cores) have stopped by the later rounds (seen: a first process's
        # two chains both 50 % slow over its first 7 short rounds).
        for r in range(10):
            for i in range(len(fns)) if r % 2 == 0 else reversed(range(len(fns))):
                t0 = time.perf_counter()
                fns[i](iters)
                best[i] = min(best[i], (time.perf_counter() - t0) / iters)
        times[path] = best
    return times


# Part of flags.json's keys: bump when what is timed changes (1: the chain alone, one pick; 2: a pick of flags per
# path at one width)
TUNE_VERSION = 3


def build_tuned(kernels: str, name: str, directory: Path, cc: str | None, widths, bench: str, paths=("chain",),
                inputs=None) -> dict:  # fmt: skip
    """:func:`build` of ``kernels`` + ``bench`` (C exporting a timing entry ``double jm_bench_{path}(int64_t
    iters)`` for each of ``paths``, and, where ``inputs`` is given, the array ``double jm_bench_inputs[]`` they
    read, filled from ``inputs`` before timing: :func:`chain_bench`, :func:`steps_bench`) with, for each path, the
    lane width of ``widths`` (rollouts per vector) and the flags of FLAG_CANDIDATES that run its entry fastest here
    (:func:`pick_build`; PER_ROLLOUT_PATHS compared per rollout): every candidate compiled at once (the cores are
    otherwise idle during a build), each path timed about 30 ms per candidate, the choices remembered in
    ``directory/flags.json`` per CPU, compiler and source (with the times, us per iteration, for whoever wonders
    why; the inputs are not part of the key: the first build's decide). Returns {path: (library, extra flags,
    lanes)}; the paths' libraries compute the same bits (checked on the timing entries' outputs, :func:`_bits`: a
    path's pick is made among the builds that agree with the batch path's).

    Why the width is a path's choice (AMD EPYC with AVX-512, gcc 12, ``benchmarks/flags_ab.py --lanes``,
    BENCHMARKS.md session 13): the (nh,nh) dynamic loop's batch ran 0.108 us per rollout-step at 8 lanes and 0.188
    at 4, its single rollout 1.51 us per step at 8 and 1.32 at 4 (three of a step's four right-hand sides carry
    the one rollout in every lane, whatever the width)."""
    widths = tuple(widths)
    source = kernels + bench
    key = (f"v{TUNE_VERSION}:{_cpu_tag()}:{compiler(cc)}:{name}:{hashlib.sha256(source.encode()).hexdigest()[:16]}:"
           f"{','.join(map(str, widths))}")  # fmt: skip
    memo = directory / "flags.json"
    entry = _read_memo(memo).get(key)
    entry = entry if isinstance(entry, dict) else {}
    picks, lanes = entry.get("extra"), entry.get("lanes")
    if (
        isinstance(picks, dict)
        and isinstance(lanes, dict)
        and all(tuple(picks.get(p, ["?"])) in FLAG_CANDIDATES and lanes.get(p) in widths for p in paths)
    ):
        chosen = [(lanes[p], tuple(picks[p])) for p in paths]  # remembered
        return {p: (lib, e, w) for p, lib, (w, e) in zip(paths, _build_all(source, name, directory, cc, chosen),
                                                         chosen, strict=True)}  # fmt: skip
    plain = [(w, ()) for w in widths]  # _FLAGS alone: for another compiler (the candidates are GCC's flags)
    candidates = [(w, e) for w in widths for e in FLAG_CANDIDATES] if is_gcc(cc) else plain
    try:
        libs = _build_all(source, name, directory, cc, candidates)
    except BuildError:  # a compiler that rejects a candidate's flags: _FLAGS alone (which raises if that fails)
        if candidates == plain:
            raise
        candidates = plain
        libs = _build_all(source, name, directory, cc, candidates)
    if len(candidates) == 1:
        return {p: (libs[0], (), widths[0]) for p in paths}
    times, bits = _time_paths(libs, paths, inputs), _bits(libs, paths, inputs)
    # The paths must agree bit for bit (a rollout alone gives its row of a batch), which another width need not:
    # where GCC lowers a width to pairs of registers (AVX2 at 8 lanes) it contracts fewer multiply-adds. So the
    # batch's path picks first, from all, and the others from the builds that compute its bits on every path.
    ref = next((p for p in paths if p in PER_ROLLOUT_PATHS), paths[0])
    best = {ref: pick_build(times[ref], candidates, ref in PER_ROLLOUT_PATHS)}
    alike = [i for i in range(len(libs)) if all(bits[p][i] == bits[p][best[ref]] for p in paths)]
    for p in paths:
        best.setdefault(p, pick_build(times[p], candidates, p in PER_ROLLOUT_PATHS, alike))
    _write_memo(memo, key, {"lanes": {p: candidates[best[p]][0] for p in paths},
                            "extra": {p: list(candidates[best[p]][1]) for p in paths},
                            "us": {p: [t * 1e6 for t in times[p]] for p in paths},
                            "candidates": [[w, list(e)] for w, e in candidates],
                            "same_bits": [i in alike for i in range(len(libs))]})  # fmt: skip
    return {p: (libs[best[p]], candidates[best[p]][1], candidates[best[p]][0]) for p in paths}


_BENCH = r"""
double jm_bench_lanes(int64_t iters) {
  vd in[${n_in}], out[${n_out}];
  for (int i = 0; i < ${n_in}; i++) in[i] = VD(0.3 + 0.01 * i);
  for (int64_t it = 0; it < iters; it++) { ${block}(in, out); in[0] = in[0] + 1e-300 * out[0]; }
  return out[0][0];
}
"""


def choose_lanes(kernels: str, block: str, n_in: int, n_out: int, directory: Path, cc: str | None = None) -> int:
    """The rollouts per vector (BLK) for ``kernels`` on this CPU: the only candidate of :func:`lane_widths`, or
    the fastest of them on ``block`` (a block function of ``kernels`` with ``n_in`` inputs and ``n_out`` outputs),
    timed once per CPU and kernel and remembered in ``directory/lanes.json``."""
    import time

    widths = lane_widths()
    if len(widths) == 1:
        return widths[0]
    key = f"{_cpu_tag()}:{block}:{hashlib.sha256(kernels.encode()).hexdigest()[:12]}"
    memo = directory / "lanes.json"
    known = _read_memo(memo)
    if key in known:
        return int(known[key])
    bench = string.Template(_BENCH).substitute(n_in=n_in, n_out=n_out, block=block)
    cost = {}
    for w in widths:
        fn = _bench(build(kernels + bench, f"lanes_{block}", directory, cc, w), "jm_bench_lanes")
        fn(50)
        t0 = time.perf_counter()
        fn(2000)
        cost[w] = (time.perf_counter() - t0) / w  # per rollout
    best = min(cost, key=cost.get)
    _write_memo(memo, key, best)
    return best


_PROBE: dict = {}


def probe(directory: Path, cc: str | None = None) -> str | None:
    """Whether kernels can be built (by ``cc``, in ``directory``) and loaded here: None, or why not
    (checked once per process for each compiler and directory)."""
    key = (str(directory), cc)
    if key not in _PROBE:
        # Written out, not printed from SymPy: every process probes, and only a derivation needs SymPy.
        source = "\n".join(block_function("jaxmm_probe_block", ["x"], ["  out[0] = x + x;"])) + "\n"
        try:
            lib = build(source + ffi_handler("jaxmm_probe", 1, 1, [()], [()]), "probe", directory, cc)
            register(lib, "jaxmm_probe_ffi")
            _PROBE[key] = None
        except (BuildError, OSError) as e:
            _PROBE[key] = str(e)[:500] or type(e).__name__
    return _PROBE[key]


def register(library: Path, symbol: str) -> str:
    """Register ``symbol`` of ``library`` as an XLA FFI target on CPU; returns the target name."""
    import jax.ffi

    target = f"jaxmm_{symbol}_{library.stem.rsplit('_', 1)[-1]}"
    with _LOCK:
        if target not in _REGISTERED:
            lib = ctypes.CDLL(str(library))
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
            _REGISTERED[target] = (str(library), lib)
    return target
