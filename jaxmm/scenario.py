"""Scenarios (everything one rollout needs) and ``KEY=VALUE`` overrides.

A :class:`Scenario` bundles x0, gains, plant and nominal parameters and the
task (desired paths). :func:`apply_overrides` edits one by dotted keys, the
same keys the CLI's ``--set`` and (later) sweep axes use:

- ``gains.NAME``: any gain of the system (``gains.K2=10``); ``gains.Lambda``
  takes one number (times I), two (the diagonal, ``gains.Lambda=2,3``) or four
  (row-major 2x2, must be symmetric);
- ``x0.NAME``: an initial-state entry by its name in the state layout
  (``x0.th1=0.2``, ``x0.theta=2.5``);
- ``plant.NAME`` / ``nominal.NAME``: a plant or controller-nominal parameter;
  ``params.NAME`` sets both (an exact model with other values);
- ``gains.Lambda_1``, ``gains.Lambda_2``: one diagonal entry of Lambda;
- ``init.l``, ``init.theta_err``, ``init.s``: the platform's initial pose in
  Frenet coordinates of its path (applied after the ``x0.*`` keys; the
  unset ones keep the values of the current x0).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ._pytree import frozen, leaf_names
from .errors import InputError
from .paths import frenet
from .systems import System, get_system

SCENARIOS = ("paper",)
GROUPS = ("gains", "x0", "plant", "nominal", "params", "init")
INIT_NAMES = ("l", "theta_err", "s")
LAMBDA_ENTRIES = ("Lambda_1", "Lambda_2")


@frozen
class Scenario:
    """x0 (n_x,), gains, plant and nominal parameters, task."""

    x0: object
    gains: object
    plant: object
    nominal: object
    task: object


def scenario(system: str | System, name: str = "paper") -> Scenario:
    """A named scenario (MODEL.md section 7); only "paper" exists."""
    system = get_system(system)
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}")
    return Scenario(
        x0=system.paper_state(), gains=system.paper_gains(), plant=system.Params(), nominal=system.Params(),
        task=system.paper_task(),
    )  # fmt: skip


def _numbers(key: str, value) -> list[float]:
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",")]
    else:
        parts = list(np.ravel(value))
    try:
        out = [float(p) for p in parts]
    except (TypeError, ValueError):
        raise InputError(f"{key}: expected a number or comma-separated numbers, got {value!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise InputError(f"{key}: expected finite numbers, got {value!r}")
    return out


def _lambda_matrix(key, nums):
    if len(nums) == 1:
        M = np.eye(2) * nums[0]
    elif len(nums) == 2:
        M = np.diag(nums)
    elif len(nums) == 4:
        M = np.array(nums).reshape(2, 2)
        if not np.allclose(M, M.T):
            raise InputError(f"{key}: Lambda must be symmetric, got {nums}")
    else:
        raise InputError(f"{key}: Lambda takes 1 (times I), 2 (diagonal) or 4 (2x2) numbers, got {len(nums)}")
    return jnp.asarray(M)


def _platform_from_frenet(x0, path, init):
    """x0 with (x, y, theta) placed at Frenet coordinates (s, l, theta~) of the platform path."""
    fr = frenet(path, jnp.asarray(x0[:2]), jnp.asarray(x0[2]))
    s = init.get("s", float(fr.s))
    l = init.get("l", float(fr.l))
    th = init.get("theta_err", float(fr.theta))
    th_r = float(path.tangent_angle(jnp.asarray(s)))
    p = np.asarray(path.position(jnp.asarray(s))) + l * np.array([-np.sin(th_r), np.cos(th_r)])
    out = np.array(x0, dtype=float)
    out[:3] = [p[0], p[1], th_r + th]
    return out


def apply_overrides(sc: Scenario, system: str | System, overrides) -> Scenario:
    """A copy of ``sc`` with ``overrides`` applied.

    ``overrides``: a mapping ``{"gains.K2": "10", ...}`` or a list of
    ``"KEY=VALUE"`` strings. Raises InputError naming the key for an unknown
    group, name, or a malformed value.
    """
    system = get_system(system)
    if not isinstance(overrides, dict):
        pairs = {}
        for item in overrides:
            if "=" not in item:
                raise InputError(f"--set {item!r}: expected KEY=VALUE, e.g. gains.K2=10")
            k, v = item.split("=", 1)
            pairs[k.strip()] = v.strip()
        overrides = pairs
    x0 = np.array(sc.x0, dtype=float)
    parts = {"gains": {}, "plant": {}, "nominal": {}}
    init, lam = {}, np.array(sc.gains.Lambda, dtype=float) if hasattr(sc.gains, "Lambda") else None
    for key, value in overrides.items():
        group, _, name = key.partition(".")
        if group not in GROUPS or not name:
            raise InputError(f"unknown key {key!r}: expected GROUP.NAME with GROUP one of {list(GROUPS)}")
        if group == "init" or (group == "gains" and name in LAMBDA_ENTRIES and lam is not None):
            if group == "init" and name not in INIT_NAMES:
                raise InputError(f"unknown key {key!r}: expected init.NAME with NAME one of {list(INIT_NAMES)}")
            nums = _numbers(key, value)
            if len(nums) != 1:
                raise InputError(f"{key}: expected one number, got {value!r}")
            if group == "init":
                init[name] = nums[0]
            else:
                i = LAMBDA_ENTRIES.index(name)
                lam[i, i] = nums[0]
                parts["gains"]["Lambda"] = jnp.asarray(lam)
            continue
        if group == "x0":
            if name not in system.state_names:
                raise InputError(
                    f"unknown key {key!r}: system {system.name} has no state entry {name!r}; "
                    f"state layout: {', '.join(system.state_names)}"
                )
            nums = _numbers(key, value)
            if len(nums) != 1:
                raise InputError(f"{key}: expected one number, got {value!r}")
            x0[system.state_names.index(name)] = nums[0]
            continue
        target = sc.gains if group == "gains" else sc.plant
        allowed = leaf_names(target)
        if name not in allowed:
            what = "gain" if group == "gains" else "parameter"
            raise InputError(
                f"unknown key {key!r}: system {system.name} has no {what} {name!r}; expected one of {list(allowed)}"
            )
        nums = _numbers(key, value)
        if group == "gains" and name == "Lambda":
            parts["gains"][name] = _lambda_matrix(key, nums)
            continue
        if len(nums) != 1:
            raise InputError(f"{key}: expected one number, got {value!r}")
        for g in ("plant", "nominal") if group == "params" else (group,):
            parts[g][name] = nums[0]
    if init:
        x0 = _platform_from_frenet(x0, sc.task.platform_path, init)
    return Scenario(
        x0=jnp.asarray(x0),
        gains=dataclasses.replace(sc.gains, **parts["gains"]),
        plant=dataclasses.replace(sc.plant, **parts["plant"]),
        nominal=dataclasses.replace(sc.nominal, **parts["nominal"]),
        task=sc.task,
    )
