"""Closed forms of traced JAX functions: jaxpr -> SymPy -> CSE -> straight-line source.

:func:`closed_form` traces a function of one instance (its arguments are
pytrees of small arrays), evaluates the jaxpr symbolically
(:mod:`jaxmm.codegen.symbolic`), eliminates common subexpressions with
``sympy.cse`` and emits one Python function of scalars
(:mod:`jaxmm.codegen.emit`). The result has the traced function's signature
and output pytree. It is derived from the very function the autodiff path
runs, so a model or controller is written once; the closed form is only a
faster way to evaluate it, and tests compare the two.

Generated sources are cached on disk (``$JAXMM_CACHE_DIR``, default
``~/.cache/jaxmm``) under a hash of the jaxpr, so a given model, controller
and configuration is derived once per machine; the source stays readable
there for whoever wants to see what is computed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from pathlib import Path

import jax
import numpy as np

from . import namespaces
from .symbolic import Unsupported

__all__ = ["ClosedForm", "closed_form", "Unsupported", "namespaces"]

# Bump when the emitted code would change for the same jaxpr (invalidates the disk cache).
CODEGEN_VERSION = 4


def cache_dir() -> Path:
    return Path(os.environ.get("JAXMM_CACHE_DIR") or Path.home() / ".cache" / "jaxmm") / "closed_form"


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedForm:
    """A generated closed form of a function of pytrees.

    Call it like the traced function. Each argument leaf may carry extra
    leading batch dimensions (NumPy use: leaves (batch, *shape)); the outputs
    then carry the broadcast batch shape. ``ops`` picks the array namespace
    (:data:`jaxmm.codegen.namespaces.JAX` by default).
    """

    name: str
    source: str
    n_temporaries: int
    in_tree: object
    in_shapes: tuple
    out_tree: object
    out_shapes: tuple
    out_dtypes: tuple
    func: object = dataclasses.field(repr=False)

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


def closed_form(fn, *example_args, name: str = "f", use_cache: bool = True) -> ClosedForm:
    """Derive the closed form of ``fn(*example_args)`` (see the module docstring).

    ``example_args`` fix the pytree structure, shapes and dtypes (their values
    do not matter). Raises :class:`Unsupported` if the jaxpr uses a primitive
    without a closed-form rule.
    """
    import sympy as sp

    from . import emit, symbolic

    closed = jax.make_jaxpr(fn)(*example_args)
    out_shape = jax.eval_shape(fn, *example_args)
    out_leaves, out_tree = jax.tree_util.tree_flatten(out_shape)
    leaves, in_tree = jax.tree_util.tree_flatten(example_args)
    in_shapes = tuple(tuple(np.shape(x)) for x in leaves)
    key = hashlib.sha256(
        f"{CODEGEN_VERSION}\n{name}\n{closed}\n{[np.asarray(c).tobytes().hex() for c in closed.consts]}".encode()
    ).hexdigest()[:20]
    path = cache_dir() / f"{name}_{key}.py"
    arg_names = _arg_names(example_args)
    source = path.read_text() if use_cache and path.exists() else None
    if source is None:
        syms = [sp.Symbol(n) for n in arg_names]
        args, k = [], 0
        for shape in in_shapes:
            size = int(np.prod(shape))
            args.append(np.array(syms[k : k + size], dtype=object).reshape(shape))
            k += size
        outs = symbolic.evaluate(closed, *args)
        flat = [e for o in outs for e in np.asarray(o, dtype=object).reshape(-1)]
        body, n_temps = emit.function_source(name, arg_names, syms, flat, doc=f"Generated by jaxmm.codegen; key {key}.")
        source = f"# Generated by jaxmm.codegen (version {CODEGEN_VERSION}) from a traced jaxpr; do not edit.\n"
        source += f"# temporaries: {n_temps}\n\n" + body
        if use_cache:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp{os.getpid()}")
                tmp.write_text(source)
                os.replace(tmp, path)  # atomic: concurrent processes never read half a file
            except OSError:
                pass  # a read-only home: derive again next time
    n_temps = int(re.search(r"# temporaries: (\d+)", source).group(1))
    scope: dict = {}
    exec(compile(source, str(path), "exec"), scope)  # noqa: S102 - our own generated source
    return ClosedForm(name=name, source=source, n_temporaries=n_temps, in_tree=in_tree, in_shapes=in_shapes,
                      out_tree=out_tree, out_shapes=tuple(tuple(o.shape) for o in out_leaves),
                      out_dtypes=tuple(o.dtype for o in out_leaves), func=scope[name])  # fmt: skip
