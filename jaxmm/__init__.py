"""jaxmm: JAX-vectorised batch simulator for path following of nonholonomic mobile manipulators.

Implements MODEL.md (the project's normative spec) for the two mobile
manipulators of Mazur & Szakiel: a unicycle with a holonomic RTR arm, type
(nh,h) (system ``"nhh"``), and a unicycle with a nonholonomic 3-pendulum,
type (nh,nh) (system ``"nhnh"``).

The package never changes ``jax.config``: float64 (the default for
correctness) needs ``jax.config.update("jax_enable_x64", True)`` first.
"""

from . import diagnostics, paths
from .errors import InputError
from .integrate import rk4_step, rollout
from .scenario import Scenario, apply_overrides, scenario
from .simulate import Result, Simulator, grid, stack, step_plan
from .systems import NHH, NHNH, SYSTEMS, get_system

__version__ = "0.1.0"

__all__ = [
    "InputError", "Result", "Scenario", "apply_overrides", "scenario", "Simulator", "grid", "stack", "step_plan",
    "rk4_step", "rollout",
    "NHH", "NHNH", "SYSTEMS", "get_system", "diagnostics", "paths",
]  # fmt: skip
