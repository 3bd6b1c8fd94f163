"""Override keys (``gains.K2``, ``x0.th1``, ``init.l``, ...): the one parser of their syntax.

The CLI's ``--set``, sweep axes, ``[set]`` tables, Monte-Carlo boxes, the tuner's
``--gains`` and the report's labels all name values this way:

- ``gains.NAME``: a gain (``gains.K2``); ``gains.Lambda_1`` / ``gains.Lambda_2`` one
  diagonal entry of the 2x2 gain Lambda ((nh,nh));
- ``x0.NAME``: an initial-state entry by its name in the state layout;
- ``plant.NAME`` / ``nominal.NAME``: a plant or controller-nominal parameter;
  ``params.NAME`` sets both;
- ``init.l``, ``init.theta_err``, ``init.s``: the platform's initial pose in
  Frenet coordinates of its path.

Only the syntax is checked here (no system needed, no JAX imported); whether a
name exists for a system is checked by :func:`jaxmm.scenarios.apply_overrides`.
"""

from __future__ import annotations

import dataclasses

from .errors import InputError

GROUPS = ("gains", "x0", "plant", "nominal", "params", "init")
INIT_NAMES = ("l", "theta_err", "s")
# Entries of a matrix gain addressed one by one: key name -> (gain, diagonal index).
MATRIX_ENTRIES = {"Lambda_1": ("Lambda", 0), "Lambda_2": ("Lambda", 1)}


@dataclasses.dataclass(frozen=True)
class Key:
    """A parsed key: ``group`` (one of GROUPS), ``name`` (the field or state entry; for
    ``gains.Lambda_1`` the matrix ``Lambda``) and ``entry`` (the diagonal index, else None)."""

    text: str
    group: str
    name: str
    entry: int | None = None

    @property
    def is_gain(self) -> bool:
        return self.group == "gains"


def parse_key(text: str) -> Key:
    """``"gains.Lambda_1"`` -> Key(group="gains", name="Lambda", entry=0); InputError naming the key."""
    if not isinstance(text, str):
        raise InputError(f"key {text!r}: expected a string such as 'gains.K2'")
    group, _, name = text.strip().partition(".")
    if group not in GROUPS or not name:
        raise InputError(f"unknown key {text!r}: expected GROUP.NAME with GROUP one of {list(GROUPS)}")
    if group == "init" and name not in INIT_NAMES:
        raise InputError(f"unknown key {text!r}: expected init.NAME with NAME one of {list(INIT_NAMES)}")
    if group == "gains" and name in MATRIX_ENTRIES:
        matrix, i = MATRIX_ENTRIES[name]
        return Key(text=text.strip(), group=group, name=matrix, entry=i)
    return Key(text=text.strip(), group=group, name=name)


def key_units(key: str, system: str = "") -> str:
    """Unit of an override key's value ("" for gains, whose units vary, and for unknown keys).

    ``system`` matters for ``x0.th2``: the (nh,h) RTR arm's second joint is prismatic (m), the (nh,nh)
    pendulum's revolute (rad)."""
    try:
        k = parse_key(key)
    except InputError:
        return ""
    group, name = k.group, k.name
    if group == "init":
        return {"l": "m", "s": "m", "theta_err": "rad"}.get(name, "")
    if group == "x0":
        if name in ("x", "y", "s"):
            return "m"
        if name == "th2":
            return "m" if system == "nhh" else "rad"
        if name in ("theta", "th1", "th3", "psi"):
            return "rad"
        if name in ("v", "sdot"):
            return "m/s"
        if name == "th2dot":
            return "m/s" if system == "nhh" else "rad/s"
        if name.endswith("dot") or name in ("omega", "u1", "u2"):
            return "rad/s"
        return ""
    if group in ("plant", "nominal", "params"):
        if name.startswith("m"):
            return "kg"
        if name.startswith("I"):
            return "kg m^2"
        if name.startswith(("l", "r", "b", "d")):
            return "m"
    return ""
