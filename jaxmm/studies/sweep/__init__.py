"""Declarative sweeps: TOML specs, chunked batched execution, labelled result stores.

An edge package: the numerical core never imports it.
"""

from .spec import Axis, MonteCarlo, SweepSpec, load_spec, parse_spec

__all__ = ["Axis", "MonteCarlo", "SweepSpec", "load_spec", "parse_spec"]
