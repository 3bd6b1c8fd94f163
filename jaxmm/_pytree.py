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
