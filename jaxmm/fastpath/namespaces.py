"""Array namespaces the generated code runs on (the ``_m`` argument of a generated function).

- :data:`JAX`: jax.numpy (XLA's sin/cos/atan2, which on CPU are scalar libm calls per element);
- :data:`FAST_JAX`: jax.numpy with :mod:`jaxmm.fastpath.fastmath`'s polynomial sin, cos and atan2 (within
  2-3 ulp of libm, see that module; they vectorise and fuse with the code around them);
- :data:`NUMPY`: NumPy, for a vectorised NumPy right-hand side (a baseline and a cross-check).
"""

from __future__ import annotations

import types

import jax.numpy as jnp
import numpy as np

from . import fastmath

_NAMES = ("sin", "cos", "tan", "exp", "log", "tanh", "abs", "sign", "floor", "arccos", "arcsin", "arctan",
          "arctan2", "maximum", "minimum", "where", "logical_and", "logical_or", "logical_not", "isfinite",
          "sqrt", "power")  # fmt: skip


def _bit(xp, op):
    """A bit operation on integer-valued inputs (flag masks; the generated code may hold them as floats)."""
    return lambda a, b: op(xp.asarray(a).astype(xp.int32), xp.asarray(b).astype(xp.int32))


# fmod is C fmod (lax.rem's sign convention); jnp.fmod also takes a Python float against a float32 array
JAX = types.SimpleNamespace(**{n: getattr(jnp, n) for n in _NAMES}, fmod=jnp.fmod, nan=np.nan, inf=np.inf,
                            bitor=_bit(jnp, jnp.bitwise_or), bitand=_bit(jnp, jnp.bitwise_and))  # fmt: skip

FAST_JAX = types.SimpleNamespace(**vars(JAX))
FAST_JAX.sin, FAST_JAX.cos, FAST_JAX.arctan2 = fastmath.sin, fastmath.cos, fastmath.atan2

NUMPY = types.SimpleNamespace(**{n: getattr(np, n) for n in _NAMES}, fmod=np.fmod, nan=np.nan, inf=np.inf,
                              bitor=_bit(np, np.bitwise_or), bitand=_bit(np, np.bitwise_and))  # fmt: skip
