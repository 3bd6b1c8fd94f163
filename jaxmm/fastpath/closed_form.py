"""Closed forms of traced JAX functions: jaxpr -> SymPy -> CSE -> straight-line source.

:func:`closed_form` traces a function of one instance (its arguments are pytrees
of small arrays), evaluates the jaxpr symbolically (:mod:`jaxmm.fastpath.symbolic`),
shares common subexpressions (:func:`jaxmm.fastpath.emit.schedule`) and emits one
Python function of scalars (:mod:`jaxmm.fastpath.emit`) and, for float64
functions, the same expressions as C kernels (:mod:`jaxmm.fastpath.c`, called from
XLA through :class:`jaxmm.fastpath.ffi.Kernels`). The result has the traced
function's signature and output pytree. It is derived from the very function the
autodiff path runs, so a model or controller is written once; the closed form is
only a faster way to evaluate it, and tests compare the two.

Call it outside any trace (the Simulator does, before jit): deriving takes seconds
and writes files. Generated sources (``.py``, ``.c``) are cached in a directory
(``Settings.closed_form_dir``) under a hash of the jaxpr, so a given model,
controller and configuration is derived once per machine; the sources stay
readable there for whoever wants to see what is computed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path

import jax
import numpy as np

from . import namespaces
from .c import C_VERSION, write_text_replacing

# Bump when the emitted code would change for the same jaxpr (invalidates the disk cache).
CODEGEN_VERSION = 7


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedForm:
    """A generated closed form of a function of pytrees.

    Call it like the traced function. Each argument leaf may carry extra
    leading batch dimensions (NumPy use: leaves (batch, *shape)); the outputs
    then carry the broadcast batch shape. ``ops`` picks the array namespace
    (:data:`jaxmm.fastpath.namespaces.JAX` by default). ``c_source``: the C block
    functions and FFI handlers (None where an input or output is not float64, or
    the C printer lacks a function); ``key``: the hash it is cached under.
    """

    name: str
    key: str
    source: str
    n_temporaries: int
    in_tree: object
    in_shapes: tuple
    out_tree: object
    out_shapes: tuple
    out_dtypes: tuple
    func: object = dataclasses.field(repr=False)
    c_source: str | None = dataclasses.field(default=None, repr=False)

    def __call__(self, *args, ops=None):
        ops = ops or namespaces.JAX
        xp = np if ops is namespaces.NUMPY else jax.numpy
        leaves, tree = jax.tree_util.tree_flatten(args)
        if tree != self.in_tree:
            raise ValueError(f"{self.name}: argument structure {tree} differs from the traced {self.in_tree}")
        scalars = []
        for leaf, shape in zip(leaves, self.in_shapes, strict=True):
            leaf = xp.asarray(leaf)
            batch = leaf.shape[: leaf.ndim - len(shape)]
            flat = leaf.reshape(*batch, -1)
            scalars += [flat[..., i] for i in range(flat.shape[-1])]
        outs = self.func(ops, *scalars)
        outs = xp.broadcast_arrays(*[xp.asarray(o) for o in outs])
        batch = outs[0].shape if outs else ()
        res, k = [], 0
        for shape, dtype in zip(self.out_shapes, self.out_dtypes, strict=True):
            size = int(np.prod(shape))
            part = outs[k : k + size]
            k += size
            arr = xp.stack(part, axis=-1) if part else xp.zeros((*batch, 0))
            res.append(arr.reshape((*batch, *shape)).astype(dtype))
        return jax.tree_util.tree_unflatten(self.out_tree, res)

    @property
    def out_struct(self):
        """The outputs' pytree of jax.ShapeDtypeStruct for unbatched arguments (what jax.eval_shape of the call
        gives, without tracing the generated expressions)."""
        leaves = [jax.ShapeDtypeStruct(s, d) for s, d in zip(self.out_shapes, self.out_dtypes, strict=True)]
        return jax.tree_util.tree_unflatten(self.out_tree, leaves)

    @property
    def has_c(self) -> bool:
        """Whether a C kernel exists: every input and output is float64 (or int32, held as doubles; no C compiler is
        needed to know)."""
        return self.c_source is not None

    @property
    def has_step(self) -> bool:
        """Whether the C source holds a fused RK4 step: the first output leaf has the first argument
        leaf's shape (a rate of a state)."""
        return self.c_source is not None and f"{self.name}_step_ffi" in self.c_source


def _arg_names(args) -> list[str]:
    names = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(args)[0]:
        base = re.sub(r"\W+", "_", jax.tree_util.keystr(path)).strip("_") or "a"
        size = int(np.prod(np.shape(leaf)))
        names += [f"{base}_{i}" if size > 1 else base for i in range(size)]
    # keystr names are unique per leaf; guard against collisions after sanitising anyway
    seen: dict[str, int] = {}
    out = []
    for n in names:
        n = n if not n[0].isdigit() else f"a_{n}"
        seen[n] = seen.get(n, -1) + 1
        out.append(n if not seen[n] else f"{n}__{seen[n]}")
    return out


def jaxpr_key(fn, example_args, name: str):
    """(key, out_shape): the cache key of ``fn``'s closed form, a hash of its jaxpr (traced with every inner jit
    inlined: how a jaxpr names and shares sub-jaxprs depends on what the process traced before), constants and
    versions; and ``fn``'s output as a pytree of ShapeDtypeStructs, from the same trace (a form found in the cache
    costs this one trace of ``fn``, about a second for a closed loop)."""
    with jax.disable_jit():
        flat_jaxpr, out_shape = jax.make_jaxpr(fn, return_shape=True)(*example_args)
    consts = [np.asarray(c).tobytes().hex() for c in flat_jaxpr.consts]
    key = hashlib.sha256(f"{CODEGEN_VERSION}.{C_VERSION}\n{name}\n{flat_jaxpr}\n{consts}".encode()).hexdigest()[:20]
    return key, out_shape


def closed_form(fn, *example_args, name: str = "f", cache_dir: Path | None = None, on_derive=None) -> ClosedForm:
    """Derive the closed form of ``fn(*example_args)`` (see the module docstring).

    ``example_args`` fix the pytree structure, shapes and dtypes (their values do
    not matter). ``cache_dir``: where generated sources are read from and written
    to (None: derive, keep nothing). ``on_derive(name)`` is called before a
    derivation that the cache cannot spare (seconds of work). Raises
    :class:`jaxmm.fastpath.symbolic.Unsupported` if the jaxpr uses a primitive
    without a closed-form rule.
    """
    key, out_shape = jaxpr_key(fn, example_args, name)
    out_leaves, out_tree = jax.tree_util.tree_flatten(out_shape)
    leaves, in_tree = jax.tree_util.tree_flatten(example_args)
    in_shapes = tuple(tuple(np.shape(x)) for x in leaves)
    path = Path(cache_dir or ".") / f"{name}_{key}.py"
    arg_names = _arg_names(example_args)
    c_path = path.with_suffix(".c")
    # C kernels work on float64 lanes; int32 values (flags, step indices) are held exactly as doubles, but a function
    # of float32 values has none (its XLA form runs instead)
    kinds = [jax.numpy.result_type(v) for v in [*leaves, *out_leaves]]
    c_ok = bool(out_leaves) and all(k in (np.float64, np.int32) for k in kinds) and np.float64 in kinds
    cached = cache_dir is not None and path.exists() and (c_path.exists() or not c_ok)
    source = path.read_text() if cached else None
    c_source = c_path.read_text() if source is not None and c_ok else None
    if source is None:
        import sympy as sp  # here, not at the top: a form found in the cache needs no SymPy (0.8 s to import)

        from . import emit, symbolic

        if on_derive is not None:
            on_derive(name)
        closed = jax.make_jaxpr(fn)(*example_args)  # inner jits kept: what the symbolic evaluator was built on
        syms = [sp.Symbol(n) for n in arg_names]
        args, k = [], 0
        for shape in in_shapes:
            size = int(np.prod(shape))
            args.append(np.array(syms[k : k + size], dtype=object).reshape(shape))
            k += size
        # SymPy's global cache, part evicted by an earlier derivation in this process, makes it compare new
        # subexpressions with equal cached ones node by node, which is exponential on these DAGs (seen: a
        # second derivation in the test suite ran for minutes). Each derivation starts from an empty cache.
        sp.core.cache.clear_cache()
        outs = symbolic.evaluate(closed, *args)
        flat = [e for o in outs for e in np.asarray(o, dtype=object).reshape(-1)]
        doc = f"Generated by jaxmm.fastpath; key {key}."
        body, n_temps = emit.function_source(name, arg_names, syms, flat, doc=doc)
        source = f"# Generated by jaxmm.fastpath (version {CODEGEN_VERSION}) from a traced jaxpr; do not edit.\n"
        source += f"# temporaries: {n_temps}\n\n" + body
        if c_ok:
            from . import c, c_print

            n_first = int(np.prod(out_leaves[0].shape))  # c_ok: there is an output
            out_shapes = [tuple(o.shape) for o in out_leaves]
            try:
                c_source = c_print.pair_source(name, syms, arg_names, flat, n_first, in_shapes, out_shapes)
                if in_shapes and in_shapes[0] == out_shapes[0]:  # a rate of the state: a fused RK4 step too
                    c_source += c.step_source(name, len(syms), len(flat), in_shapes, out_shapes)
            except symbolic.Unsupported:  # a function the C printer lacks: the Python closed form still stands
                c_source = None
        if cache_dir is not None:
            _write_cache(((c_path, c_source), (path, source)))  # the .py last: it marks a complete entry
    n_temps = int(re.search(r"# temporaries: (\d+)", source).group(1))
    scope: dict = {}
    exec(compile(source, str(path), "exec"), scope)  # noqa: S102 - our own generated source
    return ClosedForm(name=name, key=key, source=source, n_temporaries=n_temps, in_tree=in_tree, in_shapes=in_shapes,
                      out_tree=out_tree, out_shapes=tuple(tuple(o.shape) for o in out_leaves),
                      out_dtypes=tuple(o.dtype for o in out_leaves), func=scope[name], c_source=c_source)  # fmt: skip


def _write_cache(files):
    try:
        for p, text in files:
            if text is not None:
                write_text_replacing(p, text)  # atomic: concurrent processes never read half a file
    except OSError:
        pass  # a read-only cache directory: derive again next time
