"""Frozen dataclass pytrees (the project's stand-in for ``equinox.Module``).

Every state, gain set, parameter set and path is a frozen dataclass registered
as a JAX pytree. Fields marked ``static(...)`` are metadata (hashable, part of
the treedef, never traced); every other field is a leaf that ``jit``/``vmap``
trace.
"""

from __future__ import annotations

import dataclasses

import jax


def static(default=dataclasses.MISSING, **kwargs):
    """A dataclass field that is pytree metadata, not a traced leaf."""
    metadata = dict(kwargs.pop("metadata", {}), static=True)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def frozen(cls):
    """Make ``cls`` a frozen dataclass and register it as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def leaf_names(obj) -> tuple[str, ...]:
    """Names of the traced (non-static) fields of a frozen pytree dataclass."""
    return tuple(f.name for f in dataclasses.fields(obj) if not f.metadata.get("static"))


def replace(obj, **changes):
    """``dataclasses.replace`` (re-exported so callers need not import it)."""
    return dataclasses.replace(obj, **changes)


def array(rank: int, default=dataclasses.MISSING, **kwargs):
    """A traced array field of declared ``rank`` (0: scalar, 1: vector, ...), so that a batch of such objects
    (every leaf with one leading axis more) can be told from one object (:func:`template`)."""
    metadata = dict(kwargs.pop("metadata", {}), rank=rank)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def template(tree):
    """``tree`` with every leaf replaced by zeros of its unbatched shape, read from the fields' declared ranks
    (:func:`array`); a tree of one object is its own template's shape. Raises ValueError for a leaf without a
    declared rank or with fewer dimensions than its rank."""
    import numpy as np

    if tree is None:
        return None
    if not dataclasses.is_dataclass(tree):
        raise ValueError(f"cannot tell the batch axis of {type(tree).__name__} (not a jaxmm dataclass)")
    changes = {}
    for f in dataclasses.fields(tree):
        if f.metadata.get("static"):
            continue
        v = getattr(tree, f.name)
        if v is None or dataclasses.is_dataclass(v):
            changes[f.name] = template(v)
            continue
        rank = f.metadata.get("rank")
        a = np.asarray(v)
        if rank is None or a.ndim < rank:
            raise ValueError(f"{type(tree).__name__}.{f.name}: no declared rank, or shape {a.shape} below it")
        changes[f.name] = np.zeros(a.shape[a.ndim - rank :], a.dtype)
    return dataclasses.replace(tree, **changes)
