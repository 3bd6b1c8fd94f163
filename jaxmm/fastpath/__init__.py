"""The generated fast path: closed forms of traced functions as straight-line JAX and compiled C.

- :mod:`~jaxmm.fastpath.closed_form`: :func:`closed_form` derives a function's closed form
  (jaxpr -> SymPy -> common subexpressions) and caches the generated sources on disk;
- :mod:`~jaxmm.fastpath.symbolic`: the jaxpr evaluator on SymPy expressions;
- :mod:`~jaxmm.fastpath.emit`: SymPy -> Python source over an array namespace
  (:mod:`~jaxmm.fastpath.namespaces`, with :mod:`~jaxmm.fastpath.fastmath`'s sin/cos/atan2);
- :mod:`~jaxmm.fastpath.c`: C on vector types, compiled at first use (sources in
  ``kernels/``, package data); :mod:`~jaxmm.fastpath.ffi`: those kernels called from XLA;
- :mod:`~jaxmm.fastpath.c_print`: the C printer (SymPy -> the block functions).

Generic: nothing here knows the mechanisms; :mod:`jaxmm.fields` builds a system's
generated vector field from it, before any jit (and imports this package only then).
SymPy is imported only where a closed form is derived (:mod:`~jaxmm.fastpath.symbolic`,
:mod:`~jaxmm.fastpath.emit`, :mod:`~jaxmm.fastpath.c_print`): loading a cached form and
building or calling its kernels need none of it.
"""

from .closed_form import ClosedForm, closed_form
from .unsupported import Unsupported

__all__ = ["ClosedForm", "closed_form", "Unsupported"]
