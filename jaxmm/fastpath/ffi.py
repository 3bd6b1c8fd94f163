"""A closed form's compiled C kernels, called from XLA (the CPU fast path's inner loop).

:func:`build_kernels` compiles (or loads from the cache) a :class:`ClosedForm`'s C
source and registers its FFI targets: do it before tracing, so that a compiler
error surfaces there, not inside XLA. The returned :class:`Kernels` only builds
``jax.ffi.ffi_call`` nodes when traced. Every call is differentiable: its JVP is
that of the generated JAX form on :data:`jaxmm.fastpath.namespaces.FAST_JAX` (the
same function; C and JAX agree to rounding).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp

from . import c, namespaces
from .closed_form import ClosedForm

_VMAP_METHOD = "expand_dims"


@dataclasses.dataclass(frozen=True, eq=False)
class Kernels:
    """The FFI targets of one closed form: ``targets`` maps "all", "first" (and "step" when
    ``form.has_step``) to registered target names."""

    form: ClosedForm
    targets: dict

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


def build_kernels(form: ClosedForm, directory: Path, cc: str | None = None) -> Kernels:
    """Build (or load) ``form``'s kernel library in ``directory`` and register its FFI targets.

    Raises :class:`jaxmm.fastpath.c.BuildError` without a working C compiler, or when ``form`` has no C
    kernel (an input or output is not float64).
    """
    if not form.has_c:
        raise c.BuildError(f"{form.name}: no C kernel (an input or output is not float64)")
    lib = c.build(form.c_source, form.name, directory, cc)
    kinds = ("all", "first", "step") if form.has_step else ("all", "first")
    return Kernels(form=form, targets={v: c.register(lib, f"{form.name}_{v}_ffi") for v in kinds})
