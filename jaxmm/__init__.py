"""jaxmm: JAX-vectorised batch simulator for path following of nonholonomic mobile manipulators.

Implements MODEL.md (the project's normative spec) for the two mobile
manipulators of Mazur & Szakiel: a unicycle with a holonomic RTR arm, type
(nh,h) (system ``"nhh"``), and a unicycle with a nonholonomic 3-pendulum,
type (nh,nh) (system ``"nhnh"``).

The package never changes ``jax.config``: float64 (the default for
correctness) needs ``jax.config.update("jax_enable_x64", True)`` first.
Importing it does ask XLA for one CPU host device per core (before JAX's
backend starts; ``JAXMM_HOST_DEVICES=1`` opts out), so batches use every
core: see :mod:`jaxmm.host_devices`.
"""

import warnings as _warnings

from . import host_devices as _host_devices

try:
    _host_devices.configure()
except ValueError as _e:  # a bad $JAXMM_HOST_DEVICES must not make the package unimportable
    _warnings.warn(f"jaxmm: {_e}; using XLA's default (one CPU device)", stacklevel=2)

from . import diagnostics, paths  # noqa: E402
from .errors import InputError  # noqa: E402
from .integrate import rk4_step, rollout  # noqa: E402
from .scenario import Scenario, apply_overrides, scenario  # noqa: E402
from .simulate import Result, Simulator, grid, stack, step_plan  # noqa: E402
from .systems import NHH, NHNH, SYSTEMS, get_system  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "InputError", "Result", "Scenario", "apply_overrides", "scenario", "Simulator", "grid", "stack", "step_plan",
    "rk4_step", "rollout",
    "NHH", "NHNH", "SYSTEMS", "get_system", "diagnostics", "paths",
]  # fmt: skip
