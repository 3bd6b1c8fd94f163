"""Scenarios (everything one rollout needs) and ``KEY=VALUE`` overrides.

A :class:`Scenario` bundles x0, gains, plant and nominal parameters and the
task (desired paths). :func:`apply_overrides` edits one by dotted keys (the
syntax of :mod:`jaxmm.keys`: the CLI's ``--set``, sweep axes and ``[set]``
tables, Monte-Carlo boxes). ``gains.Lambda`` takes one number (times I), two
(the diagonal, ``gains.Lambda=2,3``) or four (row-major 2x2, must be
symmetric); ``init.*`` keys place the platform in Frenet coordinates of its path
after the ``x0.*`` keys (the unset ones keep the values of the current x0).
:func:`get_value` reads the scalar a key names.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from ._pytree import frozen, leaf_names
from .choices import SCENARIOS
from .errors import InputError
from .keys import Key, parse_key
from .models.mobile_manipulator import POSITIVE_PARAMS
from .paths import frenet
from .systems import System, get_system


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
        if M[0, 1] != M[1, 0]:  # exactly: the theory (Lambda > I/2) is about a symmetric Lambda
            raise InputError(f"{key}: Lambda must be symmetric (entries 2 and 3 equal), got {nums}")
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


def _check_name(k: Key, system: System, sc: Scenario):
    """InputError unless ``k`` names something of ``system``."""
    if k.group == "x0" and k.name not in system.state_names:
        raise InputError(f"unknown key {k.text!r}: system {system.name} has no state entry {k.name!r}; "
                         f"state layout: {', '.join(system.state_names)}")  # fmt: skip
    if k.group in ("gains", "plant", "nominal", "params"):
        target = sc.gains if k.group == "gains" else sc.plant
        allowed = leaf_names(target)
        if k.name not in allowed or (k.entry is not None and np.ndim(getattr(target, k.name)) != 2):
            what = "gain" if k.group == "gains" else "parameter"
            raise InputError(f"unknown key {k.text!r}: system {system.name} has no {what} {k.text.split('.', 1)[1]!r};"
                             f" expected one of {list(allowed)}")  # fmt: skip


def _pairs(overrides) -> dict:
    if isinstance(overrides, dict):
        return overrides
    pairs = {}
    for item in overrides:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected KEY=VALUE, e.g. gains.K2=10")
        k, v = item.split("=", 1)
        pairs[k.strip()] = v.strip()
    return pairs


def apply_overrides(sc: Scenario, system: str | System, overrides) -> Scenario:
    """A copy of ``sc`` with ``overrides`` applied.

    ``overrides``: a mapping ``{"gains.K2": "10", ...}`` or a list of
    ``"KEY=VALUE"`` strings. Raises InputError naming the key for an unknown
    group, name, or a malformed value, and for a physical parameter that must be
    positive (masses, inertias, lengths, wheel radius, half track:
    :data:`jaxmm.models.mobile_manipulator.POSITIVE_PARAMS`) set to zero or less.
    Gains are not judged: gains outside the theorems' sufficient conditions are
    allowed (:func:`jaxmm.systems.theory.violated` says which they violate);
    Lambda must be symmetric, but may be indefinite.
    """
    system = get_system(system)
    x0 = np.array(sc.x0, dtype=float)
    parts = {"gains": {}, "plant": {}, "nominal": {}}
    init, lam = {}, np.array(sc.gains.Lambda, dtype=float) if hasattr(sc.gains, "Lambda") else None
    for text, value in _pairs(overrides).items():
        k = parse_key(text)
        _check_name(k, system, sc)
        nums = _numbers(text, value)
        if k.group == "gains" and k.name == "Lambda" and k.entry is None:
            parts["gains"]["Lambda"] = _lambda_matrix(text, nums)
            lam = np.array(parts["gains"]["Lambda"], dtype=float)
            continue
        if len(nums) != 1:
            raise InputError(f"{text}: expected one number, got {value!r}")
        v = nums[0]
        if k.group == "init":
            init[k.name] = v
        elif k.entry is not None:  # one diagonal entry of Lambda
            lam[k.entry, k.entry] = v
            parts["gains"][k.name] = jnp.asarray(lam)
        elif k.group == "x0":
            x0[system.state_names.index(k.name)] = v
        else:
            if k.name in POSITIVE_PARAMS and not v > 0:
                raise InputError(f"{text} = {value}: {POSITIVE_PARAMS[k.name]} must be positive")
            for g in ("plant", "nominal") if k.group == "params" else (k.group,):
                parts[g][k.name] = v
    if init:
        x0 = _platform_from_frenet(x0, sc.task.platform_path, init)
    return Scenario(
        x0=jnp.asarray(x0),
        gains=dataclasses.replace(sc.gains, **parts["gains"]),
        plant=dataclasses.replace(sc.plant, **parts["plant"]),
        nominal=dataclasses.replace(sc.nominal, **parts["nominal"]),
        task=sc.task,
    )


def get_value(sc: Scenario, system: str | System, key: str) -> float:
    """The scalar ``key`` names in ``sc`` (a gain, a diagonal entry of Lambda, a state entry, a parameter,
    a Frenet coordinate of the platform). InputError for an unknown key or a matrix (``gains.Lambda``)."""
    system = get_system(system)
    k = parse_key(key)
    _check_name(k, system, sc)
    if k.group == "x0":
        return float(sc.x0[system.state_names.index(k.name)])
    if k.group == "init":
        fr = frenet(sc.task.platform_path, jnp.asarray(sc.x0[:2]), jnp.asarray(sc.x0[2]))
        return float({"l": fr.l, "theta_err": fr.theta, "s": fr.s}[k.name])
    obj = sc.gains if k.group == "gains" else sc.nominal if k.group == "nominal" else sc.plant
    v = np.asarray(getattr(obj, k.name), dtype=float)
    if k.entry is not None:
        return float(v[k.entry, k.entry])
    if v.ndim != 0:
        raise InputError(f"{key} is a matrix; name one entry (gains.Lambda_1 / gains.Lambda_2)")
    return float(v)


def set_gains(gains, keys, values):
    """A copy of ``gains`` with the scalar gains named by ``keys`` (``gains.k3``, ``gains.Lambda_1``, ...) set
    to ``values`` (traceable: values may be traced arrays)."""
    changes = {}
    for text, v in zip(keys, values, strict=True):
        k = parse_key(text)
        if k.group != "gains":
            raise InputError(f"{text}: not a gain key")
        if k.entry is not None:
            lam = jnp.asarray(changes.get(k.name, getattr(gains, k.name)))
            changes[k.name] = lam.at[k.entry, k.entry].set(v)
        else:
            changes[k.name] = v
    return dataclasses.replace(gains, **changes)


def batch_overrides(sc: Scenario, system: str | System, columns: dict) -> dict:
    """Batched Simulator.run arguments: ``sc`` with ``columns`` = {key: (B,) values} applied run by run.

    The same values :func:`apply_overrides` gives each run (scalar keys only: ``gains.Lambda`` takes one number
    per run, times I), built as arrays at once: a sweep's chunk of a few hundred runs costs milliseconds, not
    the seconds of one scenario per run. Returns dict(x0 (B, n_x), gains, plant, nominal (leaves (B, ...)),
    task (shared)).
    """
    system = get_system(system)
    cols = {parse_key(k): np.asarray(v, dtype=float).reshape(-1) for k, v in columns.items()}
    sizes = {v.shape[0] for v in cols.values()}
    if len(sizes) > 1:
        raise InputError(f"batch_overrides: columns of different lengths {sorted(sizes)}")
    B = sizes.pop() if sizes else 1
    for k in cols:
        _check_name(k, system, sc)

    def tile(obj):
        return {f: np.broadcast_to(np.asarray(getattr(obj, f), dtype=float), (B, *np.shape(getattr(obj, f)))).copy()
                for f in leaf_names(obj)}  # fmt: skip

    x0 = np.broadcast_to(np.asarray(sc.x0, dtype=float), (B, system.n_x)).copy()
    parts = {"gains": tile(sc.gains), "plant": tile(sc.plant), "nominal": tile(sc.nominal)}
    init = {}
    for k, v in cols.items():
        if k.group == "init":
            init[k.name] = v
        elif k.group == "x0":
            x0[:, system.state_names.index(k.name)] = v
        elif k.group == "gains" and k.name == "Lambda" and k.entry is None:
            parts["gains"]["Lambda"] = v[:, None, None] * np.eye(2)
    for k, v in cols.items():  # diagonal entries after whole matrices, as apply_overrides
        if k.group == "gains" and k.entry is not None:
            parts["gains"][k.name][:, k.entry, k.entry] = v
        elif k.group in ("gains", "plant", "nominal") and not (k.group == "gains" and k.name == "Lambda"):
            parts[k.group][k.name] = v
        elif k.group == "params":
            parts["plant"][k.name] = v.copy()
            parts["nominal"][k.name] = v.copy()
    if init:
        x0 = _platform_from_frenet_batch(x0, sc.task.platform_path, init)
    out = {g: dataclasses.replace(getattr(sc, g), **parts[g]) for g in parts}
    return dict(x0=x0, **out, task=sc.task)


def _platform_from_frenet_batch(x0, path, init: dict):
    """:func:`_platform_from_frenet` for every row of ``x0`` (B, n_x), ``init`` = {name: (B,) values}."""
    import jax

    fr = jax.vmap(lambda p, th: frenet(path, p, th))(jnp.asarray(x0[:, :2]), jnp.asarray(x0[:, 2]))
    s = init.get("s", np.asarray(fr.s, dtype=float))
    l = init.get("l", np.asarray(fr.l, dtype=float))
    th = init.get("theta_err", np.asarray(fr.theta, dtype=float))
    th_r = np.asarray(jax.vmap(path.tangent_angle)(jnp.asarray(s)), dtype=float)
    p = np.asarray(jax.vmap(path.position)(jnp.asarray(s)), dtype=float)
    p = p + l[:, None] * np.stack([-np.sin(th_r), np.cos(th_r)], axis=1)
    out = np.array(x0, dtype=float)
    out[:, 0], out[:, 1], out[:, 2] = p[:, 0], p[:, 1], th_r + th
    return out
