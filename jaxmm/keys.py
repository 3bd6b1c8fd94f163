"""Override keys (``gains.K2``, ``x0.th1``, ``init.l``, ...): the one parser of their syntax.

The CLI's ``--set``, sweep axes, ``[set]`` tables, Monte-Carlo boxes, the tuner's
``--gains`` and the report's labels all name values this way:

- ``gains.NAME``: a gain (``gains.K2``); ``gains.Lambda_1`` / ``gains.Lambda_2`` one
  diagonal entry of the 2x2 gain Lambda ((nh,nh));
- ``x0.NAME``: an initial-state entry by its name in the state layout;
- ``plant.NAME`` / ``nominal.NAME``: a plant or controller-nominal parameter;
  ``params.NAME`` sets both;
- ``init.l``, ``init.theta_err``, ``init.s``: the platform's initial pose in
  Frenet coordinates of its path;
- ``plant.tau_max``: the actuators' saturation limits (one number: every input; one
  per input, comma-separated), ``plant.tau_max.NAME`` one input's limit by its name
  (``plant.tau_max.tau_R``; several joined by ``+``: ``plant.tau_max.tau_R+tau_L``);
  ``params.tau_max`` is the same (the controller never knows the limits, so
  ``nominal.tau_max`` is refused);
- ``path.PART.PARAM``: a parameter of the platform's (PART ``platform``) or the arm's
  (``arm``) desired path (``path.platform.radius``); a vector parameter's component by
  a 1-based suffix (``path.platform.center_2``);
- ``noise.seed``, ``noise.sigma.NAME`` / ``noise.bias.NAME`` (one coordinate of q or
  zeta by its layout name: ``noise.sigma.th3``), ``noise.sigma_q``, ``noise.sigma_zeta``,
  ``noise.bias_q``, ``noise.bias_zeta`` (a block: one number for all, or one each):
  measurement noise on what the controller sees.

Only the syntax is checked here (no system needed, no JAX imported); whether a
name exists for a system is checked by :func:`jaxmm.scenarios.apply_overrides`.
"""

from __future__ import annotations

import dataclasses

from .errors import InputError

GROUPS = ("gains", "x0", "plant", "nominal", "params", "init", "path", "noise")
INIT_NAMES = ("l", "theta_err", "s")
PATH_PARTS = ("platform", "arm")
NOISE_NAMES = ("seed", "sigma_q", "sigma_zeta", "bias_q", "bias_zeta")  # plus sigma.NAME, bias.NAME
NOISE_ITEMS = ("sigma", "bias")
# Parameter groups whose NAME may carry a named entry (``plant.tau_max.tau_R``): name -> what the entry names.
NAMED_ENTRIES = {"tau_max": "input"}
# Entries of a matrix gain addressed one by one: key name -> (gain, diagonal index).
MATRIX_ENTRIES = {"Lambda_1": ("Lambda", 0), "Lambda_2": ("Lambda", 1)}


@dataclasses.dataclass(frozen=True)
class Key:
    """A parsed key: ``group`` (one of GROUPS), ``name`` (the field or state entry; for
    ``gains.Lambda_1`` the matrix ``Lambda``), ``entry`` (the diagonal index of Lambda, or the
    0-based component of a vector path parameter; else None), ``part`` (``path.PART.*``: "platform"
    or "arm") and ``item`` (a named entry: ``plant.tau_max.tau_R`` -> "tau_R",
    ``noise.sigma.th3`` -> "th3")."""

    text: str
    group: str
    name: str
    entry: int | None = None
    part: str | None = None
    item: str | None = None

    @property
    def is_gain(self) -> bool:
        return self.group == "gains"


def parse_key(text: str) -> Key:
    """``"gains.Lambda_1"`` -> Key(group="gains", name="Lambda", entry=0); InputError naming the key."""
    if not isinstance(text, str):
        raise InputError(f"key {text!r}: expected a string such as 'gains.K2'")
    text = text.strip()
    group, _, name = text.partition(".")
    if group not in GROUPS or not name:
        raise InputError(f"unknown key {text!r}: expected GROUP.NAME with GROUP one of {list(GROUPS)}")
    if group == "path":
        part, _, param = name.partition(".")
        if part not in PATH_PARTS or not param or "." in param:
            raise InputError(f"unknown key {text!r}: expected path.PART.PARAM with PART one of {list(PATH_PARTS)} "
                             "(e.g. path.platform.radius)")  # fmt: skip
        base, sep, index = param.rpartition("_")
        if sep and base and index.isdigit() and int(index) >= 1:
            return Key(text=text, group=group, name=base, entry=int(index) - 1, part=part)
        return Key(text=text, group=group, name=param, part=part)
    if group == "noise":
        head, _, item = name.partition(".")
        if head in NOISE_ITEMS and item and "." not in item:
            return Key(text=text, group=group, name=head, item=item)
        if head not in NOISE_NAMES or item:
            raise InputError(
                f"unknown key {text!r}: expected noise.NAME with NAME one of {list(NOISE_NAMES)}, or "
                "noise.sigma.COORD / noise.bias.COORD (COORD a q or zeta name, e.g. noise.sigma.th3)"
            )
        return Key(text=text, group=group, name=head)
    head, dot, item = name.partition(".")
    if dot:
        if group in ("plant", "nominal", "params") and head in NAMED_ENTRIES and item and "." not in item:
            return Key(text=text, group=group, name=head, item=item)
        raise InputError(f"unknown key {text!r}: only {', '.join(f'plant.{n}.NAME' for n in NAMED_ENTRIES)} "
                         "take a third part")  # fmt: skip
    if group == "init" and name not in INIT_NAMES:
        raise InputError(f"unknown key {text!r}: expected init.NAME with NAME one of {list(INIT_NAMES)}")
    if group == "gains" and name in MATRIX_ENTRIES:
        matrix, i = MATRIX_ENTRIES[name]
        return Key(text=text, group=group, name=matrix, entry=i)
    return Key(text=text, group=group, name=name)


# Units of path parameters by name, the same in every kind that has the name (jaxmm.paths.PLANAR_KINDS,
# SPATIAL_KINDS; kept here since this module imports no JAX).
PATH_PARAM_UNITS = {"point": "m", "center": "m", "radius": "m", "a": "m", "b": "m", "amplitude": "m",
                    "wavelength": "m", "s_max": "m", "angle": "rad", "phase": "rad", "direction": "1", "u": "1",
                    "w": "1"}  # fmt: skip


def _state_units(name: str, system: str) -> str:
    """Unit of the state entry ``name`` (q or zeta by its layout name; "" if unknown)."""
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


def key_units(key: str, system: str = "") -> str:
    """Unit of an override key's value ("" for gains, whose units vary, and for unknown keys).

    ``system`` matters for ``x0.th2``: the (nh,h) RTR arm's second joint is prismatic (m), the (nh,nh)
    pendulum's revolute (rad); likewise for the input ``f_2`` (N) of ``plant.tau_max``."""
    try:
        k = parse_key(key)
    except InputError:
        return ""
    group, name = k.group, k.name
    if group == "init":
        return {"l": "m", "s": "m", "theta_err": "rad"}.get(name, "")
    if group == "x0":
        return _state_units(name, system)
    if group == "path":
        return PATH_PARAM_UNITS.get(name, "")
    if group == "noise":
        if name == "seed":
            return "1"
        if k.item is not None:  # noise.sigma.th3: the coordinate's unit
            return _state_units(k.item, system)
        return ""  # a block of mixed units
    if group in ("plant", "nominal", "params"):
        if name == "tau_max":
            items = k.item.split("+") if k.item else ([] if system == "nhnh" else ["f_2"])
            if "f_2" in items:
                return "N" if k.item == "f_2" else "N m or N"
            return "N m"
        if name.startswith("m"):
            return "kg"
        if name.startswith("I"):
            return "kg m^2"
        if name.startswith(("l", "r", "b", "d")):
            return "m"
    return ""
