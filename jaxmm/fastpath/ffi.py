"""A closed form's compiled C kernels, called from XLA (the CPU fast path's inner loop).

:func:`build_kernels` compiles (or loads from the cache) a :class:`ClosedForm`'s C
source and registers its FFI targets: do it before tracing, so that a compiler
error surfaces there, not inside XLA. The returned :class:`Kernels` only builds
``jax.ffi.ffi_call`` nodes when traced. Every call is differentiable: its JVP is
that of the generated JAX form on :data:`jaxmm.fastpath.namespaces.FAST_JAX` (the
same function; C and JAX agree to rounding).
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import c, namespaces
from .closed_form import ClosedForm

_VMAP_METHOD = "expand_dims"


@dataclasses.dataclass(frozen=True, eq=False)
class Kernels:
    """The FFI targets of one closed form: ``targets`` maps "all", "first" (and "step" when
    ``form.has_step``) to registered target names; ``flags``: the compiler flags its library took beyond
    ``jaxmm.fastpath.c._FLAGS`` and ``lanes`` its rollouts per vector (BLK) (:func:`jaxmm.fastpath.c.build_tuned`).
    """

    form: ClosedForm
    targets: dict
    flags: tuple = ()
    lanes: int = c.BLK

    def __call__(self, *args):
        """Every output of the closed form (its output pytree), evaluated by the C kernel. Arguments are
        float64 with any leading batch dimensions under ``vmap``."""
        return jax.tree_util.tree_unflatten(self.form.out_tree, list(self._outputs("all", args)))

    def first(self, *args):
        """Only the first output leaf (its own kernel, so nothing else is computed)."""
        return self._outputs("first", args)[0]

    def step(self, dt, *args, reference):
        """One classical RK4 step of x' = f(x, ...)[first leaf] through one C call (``form.has_step``).

        ``args`` are the traced function's arguments, the state first; ``dt`` a scalar (or batched under
        ``vmap``). Returns the output pytree at the step's start with its first leaf replaced by the
        stepped state: what ``jaxmm.integrate.rk4_step`` returns for this function. ``reference(dt,
        *args)`` computes the same in JAX; its JVP is this function's (the C block does the same
        operations in the same order).
        """

        def jax_leaves(*ls):  # the argument leaves, then dt (the kernel's order)
            *rest, dt_ = ls
            out = reference(dt_, *jax.tree_util.tree_unflatten(self.form.in_tree, rest))
            return tuple(jax.tree_util.tree_leaves(out))

        outs = self._call("step", args, (jnp.asarray(dt, jnp.float64),), self.form.out_shapes, jax_leaves)
        return jax.tree_util.tree_unflatten(self.form.out_tree, list(outs))

    def _outputs(self, kind, args):
        first = kind == "first"

        def jax_leaves(*ls):
            args_ = jax.tree_util.tree_unflatten(self.form.in_tree, ls)
            out = jax.tree_util.tree_leaves(self.form(*args_, ops=namespaces.FAST_JAX))
            return tuple(out[:1] if first else out)

        shapes = self.form.out_shapes[:1] if first else self.form.out_shapes
        return self._call(kind, args, (), shapes, jax_leaves)

    def _call(self, kind, args, extra, shapes, jax_leaves):
        """The FFI call of target ``kind`` on the leaves of ``args`` followed by the ``extra`` leaves,
        differentiable through ``jax_leaves`` (same leaves, same order)."""
        leaves, tree = jax.tree_util.tree_flatten(args)
        if tree != self.form.in_tree:
            raise ValueError(f"{self.form.name}: argument structure {tree} differs from the traced {self.form.in_tree}")
        out_types = [jax.ShapeDtypeStruct(s, jnp.float64) for s in shapes]
        # expand_dims: an unbatched argument gets a size-1 batch axis, which the kernel reads with stride 0
        call = jax.ffi.ffi_call(self.targets[kind], out_types, vmap_method=_VMAP_METHOD)

        @jax.custom_jvp
        def f(*ls):
            return tuple(call(*ls))

        def jvp(primals, tangents):
            # The primal from the kernel itself; the tangent from the JAX form (the same function).
            return f(*primals), jax.jvp(jax_leaves, primals, tangents)[1]

        f.defjvp(jvp)
        return f(*[jnp.asarray(leaf, jnp.float64) for leaf in leaves], *extra)


def _n_scalars(form: ClosedForm) -> tuple[int, int]:
    """(input scalars, output scalars) of ``form``'s block functions."""
    return sum(map(c._size, form.in_shapes)), sum(map(c._size, form.out_shapes))


def lanes_for(form: ClosedForm, directory: Path, cc: str | None = None) -> int:
    """The rollouts per vector for ``form``'s kernels on this CPU (:func:`jaxmm.fastpath.c.choose_lanes`)."""
    n_in, n_out = _n_scalars(form)
    return c.choose_lanes(form.c_source, f"{form.name}_all_block", n_in, n_out, directory, cc)


def _build(form: ClosedForm, source: str, name: str, directory: Path, cc: str | None, bench: str | None = None,
           paths=("chain",), inputs=None) -> dict:  # fmt: skip
    """{path: (library, extra flags, lanes)} of ``source`` (``form``'s kernels and any built on them), with the
    compiler flags, and for a ``bench`` of its own (a multi-step kernel's entries) the lane width, that run each
    path's timing entry fastest here (:func:`jaxmm.fastpath.c.build_tuned`). Without one: at ``form``'s lane width
    (:func:`lanes_for`), the flags timed on the chain of ``form``'s fused RK4 step where it has one (a chain of one
    block measures latency, not a batch's throughput: no judge of widths), else no tuning."""
    if bench is None:
        blk = lanes_for(form, directory, cc)
        if not form.has_step:
            lib = c.build(source, name, directory, cc, blk)
            return {p: (lib, (), blk) for p in paths}
        n_in, n_out = _n_scalars(form)
        bench = c.chain_bench(f"{form.name}_step_block", n_in + 1, n_out, c._size(form.out_shapes[0]))
        return c.build_tuned(source, name, directory, cc, (blk,), bench, paths, inputs)
    return c.build_tuned(source, name, directory, cc, c.lane_widths(), bench, paths, inputs)


def _registered(form: ClosedForm, lib: Path, flags: tuple, lanes: int) -> Kernels:
    """``form``'s Kernels from its block functions' FFI handlers in ``lib`` (built with the extra ``flags`` at
    ``lanes`` rollouts per vector)."""
    kinds = ("all", "first", "step") if form.has_step else ("all", "first")
    return Kernels(form=form, targets={v: c.register(lib, f"{form.name}_{v}_ffi") for v in kinds}, flags=flags,
                   lanes=lanes)  # fmt: skip


def build_kernels(form: ClosedForm, directory: Path, cc: str | None = None) -> Kernels:
    """Build (or load) ``form``'s kernel library in ``directory`` and register its FFI targets.

    Raises :class:`jaxmm.fastpath.c.BuildError` without a working C compiler, or when ``form`` has no C
    kernel (an input or output is not float64).
    """
    if not form.has_c:
        raise c.BuildError(f"{form.name}: no C kernel (an input or output is not float64)")
    return _registered(form, *_build(form, form.c_source, form.name, directory, cc)["chain"])


@dataclasses.dataclass(frozen=True, eq=False)
class StepsKernel:
    """Many RK4 steps per call with the summaries folded in, over up to ``m_rows`` save intervals
    (:func:`jaxmm.fastpath.c.steps_source`).

    ``rhs``: the closed loop's closed form (arguments (x, *args)); ``upd``: the summaries update's (arguments
    (acc, step, x, info, dt, t_tail), outputs acc); ``target``: the registered FFI target.
    """

    rhs: ClosedForm
    upd: ClosedForm
    target: str
    m_rows: int
    name: str = ""  # the kernel's C name (its FFI symbol without "_ffi")
    time_lanes: bool = False  # compiled with the single-rollout path (jaxmm.fastpath.c.time_lanes_pay)

    def _global(self, ctype, suffix: str):
        """The kernel library's exported global ``{name}_{suffix}`` (kernels/steps.c.in)."""
        return ctype.in_dll(c._REGISTERED[self.target][1], f"{self.name}_{suffix}")

    def lanes_disagree(self) -> bool:
        """Whether the kernel's single-rollout path is off in this process: compiled without it or its two blocks
        seen to disagree (kernels/steps.c.in; they share one body, so only :meth:`inject_lane_fault` makes them)."""
        return bool(self._global(ctypes.c_int, "lanes_disagree").value)

    def retry_lanes(self):
        """Forget a mismatch seen, so that the next batch-1 call tries the lanes again (for tests: either path gives
        the same bits). No effect on a kernel compiled without the path."""
        if self.time_lanes:
            self._global(ctypes.c_int, "lanes_disagree").value = 0

    def inject_lane_fault(self, after: int | None):
        """For tests: the single-rollout path's bit check fails at the step it would carry ``after`` steps from
        now (0: the next), as if the two blocks disagreed there, so that the redo path runs; None: never."""
        self._global(ctypes.c_int64, "lanes_fault_at").value = -1 if after is None else self.lane_steps() + int(after)

    def lane_steps(self) -> int:
        """How many RK4 steps this process's calls took through the single-rollout path's lanes."""
        return int(self._global(ctypes.c_int64, "lane_steps").value)

    def pack(self, acc) -> jax.Array:
        """The update's accumulator pytree as the kernel takes it: one (n_acc,) float64 vector, the leaves raveled
        in order (int32 counters and step indices held exactly). Hand-written, not jax.flatten_util.ravel_pytree,
        which promotes the int32 leaves implicitly (an error under strict dtype promotion)."""
        leaves = jax.tree_util.tree_leaves(acc)
        return jnp.concatenate([jnp.ravel(jnp.asarray(v).astype(jnp.float64)) for v in leaves])

    def unpack(self, flat):
        """:meth:`pack`'s inverse: the accumulator pytree (structure and dtypes of the update form's outputs)."""
        leaves, tree = jax.tree_util.tree_flatten(self.upd.out_struct)
        out, i = [], 0
        for v in leaves:
            k = math.prod(v.shape)
            out.append(flat[i : i + k].reshape(v.shape).astype(v.dtype))
            i += k
        return jax.tree_util.tree_unflatten(tree, out)

    def __call__(self, x, acc, step, args, dt, t_tail, n: int, n_intervals, *, reference):
        """``n_intervals`` (<= m_rows, may be traced) save intervals of ``n`` (static) steps from ``x``.

        ``acc``: the update's accumulator packed (:meth:`pack`), so that a loop of calls carries it in one buffer
        (leaf by leaf, XLA's loop copied and converted each leaf around every call). Returns (x after them, acc
        (packed) after folding every step's start, xs (m_rows, n_x): x at each interval's start, taus (m_rows,
        n_tau): the torque there; rows past n_intervals are zero). ``args`` are the rhs form's arguments after the
        state. ``reference(x, acc, step, args, dt, t_tail, n_intervals)`` computes the same in JAX with the
        accumulator as a pytree: its JVP is this function's.
        """
        arg_leaves, args_tree = jax.tree_util.tree_flatten(args)
        n_args = len(arg_leaves)
        n_acc = sum(math.prod(sh) for sh in self.upd.out_shapes)
        n_x, n_tau = self.rhs.in_shapes[0][0], self.rhs.out_shapes[1][0]
        shapes = [(n_x,), (n_acc,), (self.m_rows, n_x), (self.m_rows, n_tau)]
        call = jax.ffi.ffi_call(self.target, [jax.ShapeDtypeStruct(s, jnp.float64) for s in shapes],
                                vmap_method="expand_dims")  # fmt: skip

        def jax_leaves(*ls):
            x_, a_, st_ = ls[0], ls[1], ls[2]
            ar_ = jax.tree_util.tree_unflatten(args_tree, ls[3 : 3 + n_args])
            dt_, tt_, ni_ = ls[3 + n_args :]
            xe, ae, xs, taus = reference(x_, self.unpack(a_), st_.astype(jnp.int32), ar_, dt_, tt_,
                                         ni_.astype(jnp.int32))  # fmt: skip
            return xe, self.pack(ae), xs, taus

        @jax.custom_jvp
        def f(*ls):
            *rest, ni_ = ls
            return tuple(call(*rest, jnp.asarray(float(n), jnp.float64), ni_))

        f.defjvp(lambda primals, tangents: (f(*primals), jax.jvp(jax_leaves, primals, tangents)[1]))
        f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
        ins = [f64(x), f64(acc), f64(step), *map(f64, arg_leaves), f64(dt), f64(t_tail), f64(n_intervals)]
        return tuple(f(*ins))


def build_with_steps(rhs: ClosedForm, upd: ClosedForm, directory: Path, cc: str | None = None, rows=(1,),
                     single: bool = False, inputs=None):  # fmt: skip
    """``rhs``'s Kernels and its multi-step kernels with ``upd`` (its summaries' update) for each number of save
    intervals per call in ``rows``: one library, so the closed loop's block functions are compiled once (a
    compile of the (nh,nh) dynamic loop takes seconds). Returns (Kernels, {rows: StepsKernel}); raises
    :class:`jaxmm.fastpath.c.BuildError` as build_kernels.

    The library is tuned for two paths (:func:`jaxmm.fastpath.c.build_tuned` on the first kernel of ``rows``,
    :func:`jaxmm.fastpath.c.steps_bench`): a single rollout (``single``: the runs of a batch of 1) and a batch;
    each gets the lane width and flags that run it fastest here, maybe two builds of the same source (the same bits
    either way).
    ``inputs``: one rollout's closed-loop inputs (x, then the rhs form's other arguments, flattened, float64) to
    time on; default 0.3 + 0.01 i."""
    if not (rhs.has_c and upd.has_c):
        raise c.BuildError(f"{rhs.name}/{upd.name}: no C kernel (an input or output is not float64 or int32)")
    names = {m: f"{rhs.name}__{upd.name}_steps{m}" for m in rows}
    source = rhs.c_source + upd.c_source
    lanes = c.time_lanes_pay(rhs.c_source, rhs.name)
    for m, name in names.items():
        source += c.steps_source(name, rhs.name, upd.name, rhs.in_shapes, rhs.out_shapes, upd.in_shapes,
                                 upd.out_shapes, m, time_lanes=lanes)  # fmt: skip
    n_x, n_in = c._size(rhs.in_shapes[0]), _n_scalars(rhs)[0]
    n_acc, n_tau = sum(map(c._size, upd.out_shapes)), c._size(rhs.out_shapes[1])
    bench = c.steps_bench(names[rows[0]], n_x, n_in - n_x, n_acc, n_tau, rows[0])
    if inputs is None:
        inputs = 0.3 + 0.01 * np.arange(n_in)
    inputs = np.asarray(inputs, np.float64).ravel()
    if inputs.size != n_in:
        raise ValueError(f"{rhs.name}: {inputs.size} inputs to time on, its kernels take {n_in}")
    picks = _build(rhs, source, f"{rhs.name}__{upd.name}", directory, cc, bench, c.STEPS_BENCH_PATHS, inputs)
    lib, flags, blk = picks["one" if single else "block"]
    kern = _registered(rhs, lib, flags, blk)
    steps = {m: StepsKernel(rhs=rhs, upd=upd, target=c.register(lib, f"{name}_ffi"), m_rows=m, name=name,
                            time_lanes=lanes)
             for m, name in names.items()}  # fmt: skip
    return kern, steps
