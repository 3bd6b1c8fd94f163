"""The two closed loops: state layouts, modes, paper scenarios, right-hand sides."""

from __future__ import annotations

from ..errors import InputError
from .base import MODES, System
from .nhh import NHH
from .nhnh import NHNH

SYSTEMS: dict[str, System] = {"nhh": NHH, "nhnh": NHNH}


def get_system(name: str | System) -> System:
    """The system named ``name`` ("nhh" or "nhnh"); raises InputError otherwise."""
    if isinstance(name, System):
        return name
    try:
        return SYSTEMS[name]
    except (KeyError, TypeError):
        raise InputError(f"unknown system {name!r}; expected one of {sorted(SYSTEMS)}") from None


__all__ = ["System", "SYSTEMS", "MODES", "NHH", "NHNH", "get_system"]
