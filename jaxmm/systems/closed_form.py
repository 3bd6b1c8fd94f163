"""The closed-loop right-hand side in closed form: the fast path.

:meth:`jaxmm.systems.base.System.rhs` (autodiff through the generic
Lagrangian reduction, the controllers' Jacobians and linearised references)
is the reference. :func:`closed_loop_rhs` derives, once per system and static
configuration, the same function as straight-line scalar code
(:mod:`jaxmm.codegen`: the rhs's own jaxpr evaluated in SymPy, common
subexpressions shared), so nothing is typed by hand and a new mechanism or
controller gets its fast path by being traceable. Agreement with the
reference is tested at random states and along rollouts (tests/test_fast.py).

The derivation runs at trace time (a few seconds for the (nh,nh) dynamic
loop, then cached on disk, see :func:`jaxmm.codegen.cache_dir`) from the
argument shapes only; values stay traced, so gains, parameters and paths
are batched and swept exactly as on the reference path.
"""

from __future__ import annotations

import functools
import threading
import warnings

import jax
import jax.numpy as jnp

from ..codegen import ClosedForm, Unsupported, closed_form, namespaces

_CACHE: dict = {}
_LOCK = threading.RLock()


def _struct(tree):
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), tree)


def derive(system, *, mode, coriolis, correction, exact_model, example) -> ClosedForm:
    """The ClosedForm of ``system.rhs`` for this configuration; ``example`` = (x, gains, plant, nominal, task)
    fixes structure, shapes and dtypes. With ``exact_model`` the plant argument is dropped (one model)."""
    x, gains, plant, nominal, task = _struct(example)
    leaves, tree = jax.tree_util.tree_flatten((x, gains, plant, nominal, task))
    key = (system.name, mode, coriolis, correction, exact_model, tree, tuple((v.shape, v.dtype) for v in leaves))
    with _LOCK:  # sweeps trace on one thread per host device: derive once, not once per thread
        if key not in _CACHE:
            opts = dict(mode=mode, coriolis=coriolis, correction=correction)
            tag = f"{system.name}_{mode}_{coriolis}{'' if correction else '_nock'}{'_exact' if exact_model else ''}"
            if exact_model:
                fn = lambda x, g, n, t: system.rhs(x, g, n, n, t, **opts)  # noqa: E731
                _CACHE[key] = closed_form(fn, x, gains, nominal, task, name=tag)
            else:
                fn = lambda x, g, p, n, t: system.rhs(x, g, p, n, t, **opts)  # noqa: E731
                _CACHE[key] = closed_form(fn, x, gains, plant, nominal, task, name=tag)
        return _CACHE[key]


def default_ops():
    """The namespace the generated code runs on: polynomial sin/cos/atan2 on CPU (XLA calls libm per element
    there, which also breaks vectorisation), the native functions on accelerators."""
    return namespaces.FAST_JAX if jax.default_backend() == "cpu" else namespaces.JAX


def closed_loop_rhs(system, *, mode, coriolis, correction, exact_model, example, ops=None):
    """f(x, gains, plant, nominal, task) -> (xdot, StepInfo), like ``system.rhs``, in closed form.

    ``ops``: a :mod:`jaxmm.codegen.namespaces` namespace (default :func:`default_ops`).
    Where the loop has no closed form (a primitive without a symbolic rule),
    warns and returns the reference ``system.rhs``.
    """
    try:
        cf = derive(system, mode=mode, coriolis=coriolis, correction=correction, exact_model=exact_model,
                    example=example)  # fmt: skip
    except Unsupported as e:
        # e.g. a ParametricCurve path (its projection searches a grid): keep the reference path
        warnings.warn(f"jaxmm: no closed form for this {system.name} loop ({e}); using the autodiff path",
                      stacklevel=3)  # fmt: skip
        return functools.partial(system.rhs, mode=mode, coriolis=coriolis, correction=correction)
    ops = ops or default_ops()
    if exact_model:
        return lambda x, g, p, n, t: cf(x, g, n, t, ops=ops)
    return lambda x, g, p, n, t: cf(x, g, p, n, t, ops=ops)
