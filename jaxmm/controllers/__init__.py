"""Kinematic controllers (Samson, Frenet arm, Galicki) and the dynamic controller."""

from .dynamic import computed_torque
from .frenet_arm import arm_frenet, frenet_arm_control
from .galicki import path_acceleration
from .samson import samson

__all__ = ["samson", "arm_frenet", "frenet_arm_control", "path_acceleration", "computed_torque"]
