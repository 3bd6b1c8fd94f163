"""Scenarios (everything one rollout needs) and ``KEY=VALUE`` overrides.

A :class:`Scenario` bundles x0, gains, plant and nominal parameters and the
task (desired paths). :func:`apply_overrides` edits one by dotted keys (the
syntax of :mod:`jaxmm.keys`: the CLI's ``--set``, sweep axes and ``[set]``
tables, Monte-Carlo boxes). ``gains.Lambda`` takes one number (times I), two
(the diagonal, ``gains.Lambda=2,3``) or four (row-major 2x2, must be
symmetric); ``init.*`` keys place the platform in Frenet coordinates of its path
after the ``x0.*`` and ``path.*`` keys (the unset ones keep the values of the current
x0), and record the requested start's 1 - c l as ``task.start_margin``.
``path.PART.PARAM`` sets a number of a desired path (its kind is chosen by
:func:`set_path`), ``plant.tau_max`` the actuator limits and ``noise.*`` the
measurement noise (``task.sensor``). :func:`get_value` reads the scalar a key names.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import frozen, leaf_names
from .choices import SCENARIOS
from .errors import InputError
from .keys import PATH_PARTS, Key, parse_key
from .models.mobile_manipulator import POSITIVE_PARAMS
from .paths import frenet, kind_of
from .systems import System, get_system
from .systems.base import SEED_LIMIT, Sensor


@frozen
class Scenario:
    """x0 (n_x,), gains, plant and nominal parameters, task."""

    x0: object
    gains: object
    plant: object
    nominal: object
    task: object


def scenario(system: str | System, name: str = "paper") -> Scenario:
    """A named scenario (docs/model.md section 7): only "paper" (its paths, limits and noise are changed with
    :func:`apply_overrides` and :func:`set_path`)."""
    system = get_system(system)
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; expected one of {list(SCENARIOS)}")
    return Scenario(
        x0=system.paper_state(), gains=system.paper_gains(), plant=system.Params(), nominal=system.Params(),
        task=system.paper_task(),
    )  # fmt: skip


def _numbers(key: str, value, allow_inf: bool = False) -> list[float]:
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",")]
    else:
        parts = list(np.ravel(value))
    try:
        out = [float(p) for p in parts]
    except (TypeError, ValueError):
        raise InputError(f"{key}: expected a number or comma-separated numbers, got {value!r}") from None
    if not out or not all(math.isfinite(v) or (allow_inf and v == math.inf) for v in out):
        raise InputError(f"{key}: expected finite numbers{' (or inf)' if allow_inf else ''}, got {value!r}")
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
    """(x0 with (x, y, theta) placed at Frenet coordinates (s, l, theta~) of the platform path, and 1 - c(s) l of
    that request: at or below 0 the request lies outside the Frenet chart (a circle's l beyond its radius on the
    inner side), and the pose it gives has other Frenet coordinates of its own).

    One run is a batch of one of :func:`_platform_from_frenet_batch`: the same compiled programs, so a sweep's
    runs equal their one-scenario counterparts bit for bit by construction."""
    rows = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], path)
    asked = {k: np.array([init[k]], dtype=float) for k in ("s", "l", "theta_err") if k in init}
    out, margin = _platform_from_frenet_batch(np.asarray(x0, dtype=float)[None], rows, asked)
    return out[0], float(margin[0])


# --- paths -------------------------------------------------------------------------------------------------
def path_kinds(system: System, part: str) -> dict:
    """The path kinds the task's ``part`` ("platform" or "arm") may take, by name (InputError for another part)."""
    if part not in system.path_kinds:
        raise InputError(f"unknown path part {part!r}: system {system.name} has paths {list(system.path_kinds)}")
    return system.path_kinds[part]


def _path_field(part: str) -> str:
    return f"{part}_path"


def path_of(sc: Scenario, part: str):
    return getattr(sc.task, _path_field(part))


def path_summary(system: str | System, task) -> dict:
    """{part: {"kind": ..., "direction": ..., PARAM: value, ...}} of a task's paths (a user curve: {"kind": its
    class name}); JSON-ready numbers (the store keeps it as an attribute, the report reads it)."""
    system = get_system(system)
    out = {}
    for part in system.path_kinds:
        path = getattr(task, _path_field(part))
        kind = kind_of(path, path_kinds(system, part))
        if kind is None:
            out[part] = {"kind": type(path).__name__}
            continue
        entry = {"kind": kind.name}
        if kind.directed:
            entry["direction"] = kind.direction(path)
        entry.update({k: (list(v) if isinstance(v, tuple) else v) for k, v in kind.values(path).items()})
        out[part] = entry
    return out


def set_path(sc: Scenario, system: str | System, part: str, table: dict, where: str = "") -> Scenario:
    """``sc`` with the path ``part`` set from ``table``: ``kind`` (a name of :func:`path_kinds`; given, the path
    starts from that kind's defaults, else from the current path's numbers), ``direction`` ("ccw"/"cw", for the
    kinds that have one) and any of the kind's parameters. InputError naming the entry (after ``where``)."""
    system = get_system(system)
    kinds = path_kinds(system, part)
    current = path_of(sc, part)
    table = dict(table)
    name = table.pop("kind", None)
    direction = table.pop("direction", None)
    if name is not None:
        if name not in kinds:
            raise InputError(f"{where}kind = {name!r}: the {part} path of {system.name} is one of {list(kinds)}")
        kind = kinds[name]
        values = dict(kind.defaults[part])
    else:
        kind = kind_of(current, kinds)
        if kind is None:
            raise InputError(f"{where}the {part} path is a {type(current).__name__}, which has no parameters by "
                             f"name; choose a kind ({list(kinds)})")  # fmt: skip
        values = kind.values(current)
        direction = direction if direction is not None else kind.direction(current)
    if direction is None and kind.directed and name is not None:
        direction = "ccw"
    for k, v in table.items():
        if kind.param(k) is None:
            raise InputError(f"{where}{k!r}: a {kind.name} path has parameters "
                             f"{[q.name for q in kind.params]}{' and direction' if kind.directed else ''}")  # fmt: skip
        values[k] = v
    path = kind.build(values, direction, where=f"{where}{kind.name} path: " if where else f"{part} {kind.name}: ")
    task = dataclasses.replace(sc.task, **{_path_field(part): path})
    return dataclasses.replace(sc, task=task)


def _apply_path_keys(sc: Scenario, system: System, changes: dict) -> Scenario:
    """Apply ``path.PART.PARAM`` overrides: {part: {param: value or {entry index: value}}}."""
    for part, items in changes.items():
        kind = kind_of(path_of(sc, part), path_kinds(system, part))
        table = {}
        for param, v in items.items():
            if param == "s_max":
                continue
            if isinstance(v, dict):  # components of a vector
                base = list(kind.values(path_of(sc, part))[param]) if kind and kind.param(param) else None
                if base is None:
                    raise InputError(f"path.{part}.{param}_N: {param!r} is not a vector parameter of the {part} path")
                for i, x in v.items():
                    if i >= len(base):
                        raise InputError(f"path.{part}.{param}_{i + 1}: {param} has {len(base)} components")
                    base[i] = x
                v = base
            table[param] = v
        if table:
            sc = set_path(sc, system, part, table, where=f"path.{part}: ")
        if "s_max" in items:
            if not hasattr(sc.task, "s_max") or part != "arm":
                raise InputError(f"path.{part}.s_max: only the (nh,h) arm path has an end s_max")
            sc = dataclasses.replace(sc, task=dataclasses.replace(sc.task, s_max=jnp.asarray(items["s_max"])))
    return sc


# --- measurement noise ----------------------------------------------------------------------------------
def _sensor_names(system: System) -> tuple[str, ...]:
    return system.q_names + system.zeta_names


def _measured_index(system, names, text: str, item: str) -> int:
    """Index of a noise key's coordinate among the measured ones (q and zeta); InputError naming the key."""
    if item not in names:
        extra = " (a controller state: never measured)" if item in system.ctrl_names else ""
        raise InputError(f"unknown key {text!r}: {item!r} is not a coordinate of q or zeta of "
                         f"{system.name}{extra}; expected one of {list(names)}")  # fmt: skip
    return names.index(item)


def _apply_noise(task, system: System, items: list) -> object:
    """``task`` with its sensor changed by ``items`` [(Key, text, numbers)] (a zero sensor if it had none)."""
    names = _sensor_names(system)
    nq = len(system.q_names)
    sensor = task.sensor
    sigma = np.zeros(len(names)) if sensor is None else np.array(sensor.sigma, dtype=float)
    bias = np.zeros(len(names)) if sensor is None else np.array(sensor.bias, dtype=float)
    seed = 0.0 if sensor is None else float(sensor.seed)
    blocks = {"q": slice(0, nq), "zeta": slice(nq, len(names))}
    for k, text, nums in items:
        if k.name == "seed":
            if len(nums) != 1 or nums[0] != int(nums[0]) or not 0 <= nums[0] < SEED_LIMIT:
                raise InputError(f"{text}: expected a whole number 0 <= seed < 2^24, got {nums}")
            seed = nums[0]
            continue
        target = sigma if k.name.startswith("sigma") else bias
        if k.item is not None:
            i = _measured_index(system, names, text, k.item)
            if len(nums) != 1:
                raise InputError(f"{text}: expected one number, got {nums}")
            target[i] = nums[0]
        else:
            sl = blocks[k.name.split("_")[1]]
            n = sl.stop - sl.start
            if len(nums) not in (1, n):
                raise InputError(f"{text}: expected one number (every coordinate) or {n}, got {len(nums)}")
            target[sl] = nums
        if k.name.startswith("sigma") and np.any(sigma < 0):
            raise InputError(f"{text}: standard deviations must be >= 0, got {nums}")
    sensor = Sensor(seed=jnp.asarray(seed), sigma=jnp.asarray(sigma), bias=jnp.asarray(bias),
                    sample=jnp.zeros(len(names)))  # fmt: skip
    return dataclasses.replace(task, sensor=sensor)


def _check_name(k: Key, system: System, sc: Scenario):
    """InputError unless ``k`` names something of ``system``."""
    if k.group == "x0" and k.name not in system.state_names:
        raise InputError(f"unknown key {k.text!r}: system {system.name} has no state entry {k.name!r}; "
                         f"state layout: {', '.join(system.state_names)}")  # fmt: skip
    if k.group == "path":
        path_kinds(system, k.part)  # the part exists
        return
    if k.group in ("plant", "nominal", "params") and k.name == "tau_max":
        if k.group == "nominal":
            raise InputError(f"{k.text!r}: the actuator limits are the plant's; the controller does not know them "
                             "(use plant.tau_max)")  # fmt: skip
        bad = [n for n in (k.item or "").split("+") if k.item is not None and n not in system.tau_names]
        if bad:
            raise InputError(f"unknown key {k.text!r}: system {system.name} has inputs {list(system.tau_names)} "
                             "(several joined by +: plant.tau_max.tau_R+tau_L)")  # fmt: skip
        return
    if k.group in ("gains", "plant", "nominal", "params"):
        target = sc.gains if k.group == "gains" else sc.plant
        allowed = leaf_names(target)
        if (
            k.item is not None
            or k.name not in allowed
            or (k.entry is not None and np.ndim(getattr(target, k.name)) != 2)
        ):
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
    Lambda must be symmetric, but may be indefinite. Order: ``path.*``, then
    ``x0.*``, then ``init.*`` (placed on the new path), the rest in any order.
    """
    system = get_system(system)
    x0 = np.array(sc.x0, dtype=float)
    parts = {"gains": {}, "plant": {}, "nominal": {}}
    init, lam = {}, np.array(sc.gains.Lambda, dtype=float) if hasattr(sc.gains, "Lambda") else None
    n_tau = len(system.tau_names)
    tau_max = np.full(n_tau, np.inf) if sc.plant.tau_max is None else np.array(sc.plant.tau_max, dtype=float)
    paths: dict = {}
    noise = []
    pose_set = False
    for text, value in _pairs(overrides).items():
        k = parse_key(text)
        _check_name(k, system, sc)
        if k.group == "path" and k.name == "direction":
            paths.setdefault(k.part, {})["direction"] = str(value).strip()
            continue
        nums = _numbers(text, value, allow_inf=k.name == "tau_max")  # a limit of inf: none
        if k.group == "path":
            if k.entry is not None:
                if len(nums) != 1:
                    raise InputError(f"{text}: expected one number, got {value!r}")
                paths.setdefault(k.part, {}).setdefault(k.name, {})[k.entry] = nums[0]
            else:
                paths.setdefault(k.part, {})[k.name] = nums[0] if len(nums) == 1 else nums
            continue
        if k.group == "noise":
            noise.append((k, text, nums))
            continue
        if k.name == "tau_max":
            if k.item is not None:
                if len(nums) != 1:
                    raise InputError(f"{text}: expected one number, got {value!r}")
                for name in k.item.split("+"):  # tau_R+tau_L: both wheels
                    tau_max[system.tau_names.index(name)] = nums[0]
            elif len(nums) in (1, len(system.tau_names)):
                tau_max[:] = nums
            else:
                raise InputError(f"{text}: expected one number (every input) or {len(system.tau_names)} "
                                 f"({', '.join(system.tau_names)}), got {len(nums)}")  # fmt: skip
            if not np.all(tau_max > 0):
                raise InputError(f"{text}: torque limits must be positive (inf: none), got {value!r}")
            parts["plant"]["tau_max"] = parts["nominal"]["tau_max"] = jnp.asarray(tau_max)  # nominal mirrors it
            continue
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
            pose_set = pose_set or k.name in system.state_names[:3]
        else:
            if k.name in POSITIVE_PARAMS and not v > 0:
                raise InputError(f"{text} = {value}: {POSITIVE_PARAMS[k.name]} must be positive")
            for g in ("plant", "nominal") if k.group == "params" else (k.group,):
                parts[g][k.name] = v
    if paths:
        sc = _apply_path_keys(sc, system, {p: paths[p] for p in PATH_PARTS if p in paths})
    task = sc.task
    if init:
        x0, margin = _platform_from_frenet(x0, task.platform_path, init)
        task = dataclasses.replace(task, start_margin=jnp.asarray(margin))
    elif pose_set:  # the start is a pose again, not a Frenet request
        task = dataclasses.replace(task, start_margin=jnp.asarray(np.inf))
    if noise:
        task = _apply_noise(task, system, noise)
    return Scenario(
        x0=jnp.asarray(x0),
        gains=dataclasses.replace(sc.gains, **parts["gains"]),
        plant=dataclasses.replace(sc.plant, **parts["plant"]),
        nominal=dataclasses.replace(sc.nominal, **parts["nominal"]),
        task=task,
    )


def get_value(sc: Scenario, system: str | System, key: str) -> float:
    """The scalar ``key`` names in ``sc`` (a gain, a diagonal entry of Lambda, a state entry, a parameter,
    a Frenet coordinate of the platform, a path number, an actuator limit, a noise level). InputError for an
    unknown key or a matrix or vector (``gains.Lambda``, ``path.platform.center``: name one entry)."""
    system = get_system(system)
    k = parse_key(key)
    _check_name(k, system, sc)
    if k.group == "x0":
        return float(sc.x0[system.state_names.index(k.name)])
    if k.group == "init":
        fr = frenet(sc.task.platform_path, jnp.asarray(sc.x0[:2]), jnp.asarray(sc.x0[2]))
        return float({"l": fr.l, "theta_err": fr.theta, "s": fr.s}[k.name])
    if k.group == "path":
        path = path_of(sc, k.part)
        obj = sc.task if k.name == "s_max" and k.part == "arm" else path
        if k.name == "direction" or not hasattr(obj, k.name) or k.name == "clockwise":
            raise InputError(f"{key}: not a number of the {k.part} path ({type(path).__name__})")
        v = np.asarray(getattr(obj, k.name), dtype=float)
    elif k.group == "noise":
        sensor = sc.task.sensor
        names = _sensor_names(system)
        if k.item is None and k.name != "seed":
            raise InputError(f"{key} is a block; name one coordinate (noise.sigma.NAME / noise.bias.NAME)")
        if sensor is None:
            return 0.0
        if k.name == "seed":
            return float(sensor.seed)
        if k.item not in names:
            raise InputError(f"unknown key {key!r}: expected one of {list(names)} after noise.{k.name}.")
        return float(np.asarray(getattr(sensor, k.name))[names.index(k.item)])
    else:
        obj = sc.gains if k.group == "gains" else sc.nominal if k.group == "nominal" else sc.plant
        v = getattr(obj, k.name)
        v = np.full(len(system.tau_names), np.inf) if v is None else np.asarray(v, dtype=float)  # no limits
        if k.item is not None:
            vals = {float(v[system.tau_names.index(n)]) for n in k.item.split("+")}
            if len(vals) > 1:
                raise InputError(f"{key}: the inputs it names have different limits {sorted(vals)}")
            return vals.pop()
    if k.entry is not None:
        return float(v[k.entry, k.entry] if v.ndim == 2 else v[k.entry])
    if v.ndim != 0:
        raise InputError(f"{key} is a {'matrix' if v.ndim == 2 else 'vector'}; name one entry (gains.Lambda_1, "
                         "plant.tau_max.NAME, path.PART.PARAM_1, ...)")  # fmt: skip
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


def task_keys(keys) -> bool:
    """Whether overrides by ``keys`` can change the task from run to run (a path number, the noise, a start
    requested in Frenet coordinates (its ``start_margin``) or a pose replacing one): then each run has its own."""
    for key in keys:
        k = parse_key(key) if isinstance(key, str) else key
        if k.group in ("path", "noise", "init") or (k.group == "x0" and k.name in ("x", "y", "theta")):
            return True
    return False


def _by_loop(system: System, cols: dict) -> bool:
    """Whether :func:`batch_overrides` builds these columns run by run (apply_overrides per run, stacked).

    Kept for the cases whose checks couple several numbers of one run, which the array form does not repeat: a
    path that is no registered kind (a user curve: apply_overrides names the error) and the unit vectors u, w of
    a spatial circle (they must stay orthonormal together)."""
    for k in cols:
        if k.group == "path" and k.name in ("u", "w"):
            return True
    return False


def batch_overrides(sc: Scenario, system: str | System, columns: dict) -> dict:
    """Batched Simulator.run arguments: ``sc`` with ``columns`` = {key: (B,) values} applied run by run.

    The same values :func:`apply_overrides` gives each run, bit for bit (scalar keys only: ``gains.Lambda``
    takes one number per run, times I; ``plant.tau_max`` one limit for every input), built as arrays at once: a
    sweep's chunk of a few hundred runs costs milliseconds, not the seconds of one scenario per run. Returns
    dict(x0 (B, n_x), gains, plant, nominal (leaves (B, ...)), task): the task is ``sc.task``, shared, unless a
    key can change it (:func:`task_keys`: ``path.*``, ``noise.*``, ``init.*``, a pose ``x0.x/y/theta``); then
    every leaf carries the batch axis, as the stacked tasks of one scenario per run would.
    """
    system = get_system(system)
    cols = {parse_key(k): np.asarray(v, dtype=float).reshape(-1) for k, v in columns.items()}
    sizes = {v.shape[0] for v in cols.values()}
    if len(sizes) > 1:
        raise InputError(f"batch_overrides: columns of different lengths {sorted(sizes)}")
    B = sizes.pop() if sizes else 1
    for k in cols:
        _check_name(k, system, sc)
    paths = {k.part for k in cols if k.group == "path"}
    if _by_loop(system, cols) or any(kind_of(path_of(sc, p), path_kinds(system, p)) is None for p in paths):
        texts = [k.text for k in cols]
        scs = [apply_overrides(sc, system, {t: float(v[i]) for t, v in zip(texts, cols.values(), strict=True)})
               for i in range(B)]  # fmt: skip
        varies = task_keys(cols)
        return dict(x0=np.stack([np.asarray(s.x0) for s in scs]), gains=_stack([s.gains for s in scs]),
                    plant=_stack([s.plant for s in scs]), nominal=_stack([s.nominal for s in scs]),
                    task=_stack([s.task for s in scs]) if varies else sc.task)  # fmt: skip

    def tile(obj):
        return {f: np.broadcast_to(np.asarray(getattr(obj, f), dtype=float), (B, *np.shape(getattr(obj, f)))).copy()
                for f in leaf_names(obj) if getattr(obj, f) is not None}  # fmt: skip

    x0 = np.broadcast_to(np.asarray(sc.x0, dtype=float), (B, system.n_x)).copy()
    parts = {"gains": tile(sc.gains), "plant": tile(sc.plant), "nominal": tile(sc.nominal)}
    init, noise, path_cols = {}, [], {}
    pose_set = False
    tau_max = None
    for k, v in cols.items():
        if k.group == "init":
            init[k.name] = v
        elif k.group == "x0":
            x0[:, system.state_names.index(k.name)] = v
            pose_set = pose_set or k.name in system.state_names[:3]
        elif k.group == "gains" and k.name == "Lambda" and k.entry is None:
            parts["gains"]["Lambda"] = v[:, None, None] * np.eye(2)
        elif k.group == "noise":
            noise.append((k, v))
        elif k.group == "path":
            path_cols.setdefault(k.part, []).append((k, v))
        elif k.name == "tau_max":
            if tau_max is None:
                base = np.full(len(system.tau_names), np.inf) if sc.plant.tau_max is None else sc.plant.tau_max
                tau_max = np.broadcast_to(np.asarray(base, dtype=float), (B, len(system.tau_names))).copy()
            names = k.item.split("+") if k.item is not None else system.tau_names
            for name in names:
                tau_max[:, system.tau_names.index(name)] = v
            if not np.all(tau_max > 0):
                raise InputError(f"{k.text}: torque limits must be positive (inf: none), got {v[~(v > 0)][0]}")
    for k, v in cols.items():  # diagonal entries after whole matrices, as apply_overrides
        if k.group == "gains" and k.entry is not None:
            parts["gains"][k.name][:, k.entry, k.entry] = v
        elif k.group in ("gains", "plant", "nominal", "params") and k.name == "tau_max":
            continue
        elif k.group in ("gains", "plant", "nominal", "params") and not (k.group == "gains" and k.name == "Lambda"):
            if k.group != "gains" and k.name in POSITIVE_PARAMS and not np.all(v > 0):
                raise InputError(f"{k.text} = {v[~(v > 0)][0]}: {POSITIVE_PARAMS[k.name]} must be positive")
            for g in ("plant", "nominal") if k.group == "params" else (k.group,):
                parts[g][k.name] = v.copy()
    if tau_max is not None:  # the nominal parameters mirror the plant's limits (the controller never reads them)
        parts["plant"]["tau_max"], parts["nominal"]["tau_max"] = tau_max, tau_max.copy()
    out = {g: dataclasses.replace(getattr(sc, g), **parts[g]) for g in parts}
    if not task_keys(cols):
        return dict(x0=x0, **out, task=sc.task)
    task = _tile_tree(sc.task, B)
    for part, items in path_cols.items():
        task = _batch_path_keys(task, system, part, items, B)
    if init:
        x0, margin = _platform_from_frenet_batch(x0, task.platform_path, init)
        task = dataclasses.replace(task, start_margin=margin)
    elif pose_set:  # the start is a pose again, not a Frenet request
        task = dataclasses.replace(task, start_margin=np.full(B, np.inf))
    if noise:
        task = dataclasses.replace(task, sensor=_batch_noise(task.sensor, system, noise, B))
    return dict(x0=x0, **out, task=task)


def _stack(objs):
    """Stack same-kind pytrees into one batched pytree (:func:`jaxmm.simulate.stack`, which is a layer above)."""
    import jax

    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *objs)


def _tile_tree(tree, B: int):
    """Every leaf of ``tree`` as a float64 NumPy array with a leading axis of ``B`` copies."""
    import jax

    return jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a, dtype=float), (B, *np.shape(a))).copy(),
                                  tree)  # fmt: skip


def _batch_path_keys(task, system: System, part: str, items: list, B: int):
    """``task`` (leaves (B, ...)) with the ``path.PART.*`` columns ``items`` [(Key, (B,) values)] applied, checked
    as :meth:`jaxmm.paths.PathKind.build` checks one run's path."""
    path = getattr(task, _path_field(part))
    kind = kind_of(path, path_kinds(system, part))
    changes, s_max = {}, None
    for k, v in items:
        if k.name == "s_max":
            if not hasattr(task, "s_max") or part != "arm":
                raise InputError(f"path.{part}.s_max: only the (nh,h) arm path has an end s_max")
            s_max = v
            continue
        p = kind.param(k.name)
        if p is None:
            raise InputError(f"path.{part}: {k.name!r}: a {kind.name} path has parameters "
                             f"{[q.name for q in kind.params]}{' and direction' if kind.directed else ''}")  # fmt: skip
        if k.entry is not None and p.size == 0:
            raise InputError(f"path.{part}.{k.name}_N: {k.name!r} is not a vector parameter of the {part} path")
        if k.entry is None and p.size != 0:
            raise InputError(f"path.{part}: {k.name}: expected {p.size} numbers, got one")
        if k.entry is not None and k.entry >= p.size:
            raise InputError(f"path.{part}.{k.name}_{k.entry + 1}: {k.name} has {p.size} components")
        arr = changes.get(k.name, np.array(getattr(path, k.name), dtype=float))
        if k.entry is None:
            arr = v.copy()
        else:
            arr[:, k.entry] = v
        if not np.all(np.isfinite(arr)):
            raise InputError(f"path.{part}: {kind.name} path: {k.name}: expected finite numbers")
        if p.positive and not np.all(arr > 0):
            raise InputError(f"path.{part}: {kind.name} path: {k.name} must be positive, got {arr[~(arr > 0)][0]!r}")
        changes[k.name] = arr
    if changes:
        task = dataclasses.replace(task, **{_path_field(part): dataclasses.replace(path, **changes)})
    if s_max is not None:
        task = dataclasses.replace(task, s_max=s_max.copy())
    return task


def _batch_noise(sensor, system: System, items: list, B: int):
    """:func:`_apply_noise` for every run: a Sensor of leaves (B, ...) from ``sensor`` (batched, or None: zero
    noise, seed 0) and the ``noise.*`` columns ``items`` [(Key, (B,) values)], in order."""
    names = _sensor_names(system)
    nq, n = len(system.q_names), len(names)
    if sensor is None:
        seed, sigma, bias = np.zeros(B), np.zeros((B, n)), np.zeros((B, n))
    else:
        seed, sigma, bias = (np.array(a, dtype=float) for a in (sensor.seed, sensor.sigma, sensor.bias))
    blocks = {"q": slice(0, nq), "zeta": slice(nq, n)}
    for k, v in items:
        if k.name == "seed":
            bad = (v != np.floor(v)) | ~((v >= 0) & (v < SEED_LIMIT))
            if np.any(bad):
                raise InputError(f"{k.text}: expected a whole number 0 <= seed < 2^24, got {[v[bad][0]]}")
            seed = v.copy()
            continue
        target = sigma if k.name.startswith("sigma") else bias
        if k.item is not None:
            target[:, _measured_index(system, names, k.text, k.item)] = v
        else:
            target[:, blocks[k.name.split("_")[1]]] = v[:, None]
        if k.name.startswith("sigma") and np.any(sigma < 0):
            raise InputError(f"{k.text}: standard deviations must be >= 0, got {[v[v < 0][0]]}")
    return Sensor(seed=seed, sigma=sigma, bias=bias, sample=np.zeros((B, n)))


# Jitted, not run op by op: eagerly, each of these ~100 small operations is compiled on first use at every new batch
# size (0.9 s per size measured: a sweep paid it validating its file, at its first chunk and at a short last chunk);
# jitted, each function is one program per path kind and batch size. Same operations, so the same values.
@jax.jit
def _frenet_rows(path, xy, heading):
    """frenet() of every row: path leaves (B, ...), xy (B, 2), heading (B,)."""
    return jax.vmap(frenet)(path, xy, heading)


@jax.jit
def _frames_at(path, s):
    """(tangent angle, position (2,), curvature) of every row's path at its s: leaves (B, ...)."""
    return jax.vmap(lambda q, u: (q.tangent_angle(u), q.position(u), q.curvature(u)))(path, s)


def _platform_from_frenet_batch(x0, path, init: dict):
    """:func:`_platform_from_frenet` for every row of ``x0`` (B, n_x), ``init`` = {name: (B,) values}, ``path``
    with leaves (B, ...) (each run's own): (x0, the requests' 1 - c l (B,))."""
    fr = _frenet_rows(path, jnp.asarray(x0[:, :2]), jnp.asarray(x0[:, 2]))
    s = init.get("s", np.asarray(fr.s, dtype=float))
    l = init.get("l", np.asarray(fr.l, dtype=float))
    th = init.get("theta_err", np.asarray(fr.theta, dtype=float))
    th_r, p, curv = (np.asarray(a, dtype=float) for a in _frames_at(path, jnp.asarray(s)))
    p = p + l[:, None] * np.stack([-np.sin(th_r), np.cos(th_r)], axis=1)
    out = np.array(x0, dtype=float)
    out[:, 0], out[:, 1], out[:, 2] = p[:, 0], p[:, 1], th_r + th
    return out, 1.0 - curv * l
