"""jaxmm: JAX-vectorised batch simulator for path following of nonholonomic mobile manipulators.

Implements the model of ``docs/model.md`` for the two mobile manipulators of
Mazur & Szakiel: a unicycle with a holonomic RTR arm, type (nh,h) (system
``"nhh"``), and a unicycle with a nonholonomic 3-pendulum, type (nh,nh) (system
``"nhnh"``).

Importing the package changes nothing and loads nothing heavy: the names below
are loaded on first use. It never changes ``jax.config`` by itself; what a
program should call first, before any JAX computation::

    import jax, jaxmm
    jax.config.update("jax_enable_x64", True)  # float64, the default for correctness
    jaxmm.use_host_devices()                   # one XLA CPU device per core (batches use every core)

Layout (each layer imports only those before it): the physics and control laws
(``models``, ``paths``, ``controllers``, ``systems``), the integrator and its
summaries (``integrate``, ``summaries``, ``diagnostics``), the generated fast path
(``fastpath``), the vector fields and the simulator (``fields``, ``simulate``,
``scenarios``), then the edges: ``studies`` (sweeps, condition studies, tuning),
``report`` (figures, maps, HTML) and ``cli``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it (loaded on first access, PEP 562)
_EXPORTS = {
    "InputError": "errors", "NumericsWarning": "errors",
    "Settings": "runtime", "use_host_devices": "runtime",
    "Result": "simulate", "Simulator": "simulate", "grid": "simulate", "stack": "simulate", "step_plan": "simulate",
    "VectorField": "integrate", "rk4_step": "integrate", "rollout": "integrate",
    "Scenario": "scenarios", "apply_overrides": "scenarios", "scenario": "scenarios",
    "NHH": "systems", "NHNH": "systems", "SYSTEMS": "systems", "get_system": "systems",
    "reference_field": "fields", "generated_field": "fields",
}  # fmt: skip

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxmm' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
