"""The public entry point: validated, jitted, batched rollouts.

    sim = Simulator("nhnh", t_final=20.0, dt=1e-3, save_dt=0.01)
    res = sim.run()                       # the paper scenario, one rollout
    res = sim.run(x0=x0s)                 # x0s (B, 11): a batch over initial states
    res = sim.run(gains=stack_gains(...)) # a batch over gains; any combination zips

Batching is inferred per argument: a leaf with one more leading axis than the
system's template (``system.paper_state()``, ``system.Gains()``,
``system.Params()``, ``system.paper_task()``) is batched along it; all batched
arguments must share the batch size B (use :func:`grid` for outer products).
One ``jit`` per (which arguments are batched); new values of states, gains or
parameters reuse the compiled code.

The right-hand side is a :class:`~jaxmm.integrate.VectorField` built before jit
(:mod:`jaxmm.fields`): by default the generated closed form (compiled C kernels on
CPU in float64, else generated XLA code), ``rhs="reference"`` for the autodiff
reference it is derived from. Its first use on a machine derives it (about 10 s
for the (nh,nh) dynamic loop, then cached on disk) and says so.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _pytree
from .diagnostics import Diagnostics
from .errors import InputError, NumericsWarning
from .fields import RHS_CHOICES, build_field, resolve_backend
from .integrate import rollout
from .models.lagrange import CORIOLIS_FACTORIZATIONS
from .outcomes import DIVERGED, FLAG_NONFINITE, SINGULAR, UNRESOLVED
from .resources import available_memory, fmt_bytes
from .runtime import BACKENDS, Settings
from .summaries import RK4_STABILITY_BOUND, SummaryConfig
from .systems import MODES, System, get_system
from .systems.base import measurement_error

_ARGS = ("x0", "gains", "plant", "nominal", "task")
# A rollout counts its steps in int32 (the scan's step index, the diagnostics' first steps): at most this many.
MAX_STEPS = 2**31 - 1
# With dt = "auto", a result still numerically unresolved at its step is rerun at half the step, at most this many
# times (sweeps: per rollout; Simulator: the whole batch).
AUTO_REFINEMENTS = 3
# Bytes of working memory per rollout besides its saved trajectory (state, RK4 stages, accumulators, inputs,
# outputs): a generous estimate, used only to refuse batches that cannot fit.
ROLLOUT_WORKING_BYTES = 16 * 1024


def _stderr(msg: str):
    """The default progress sink: one line on stderr."""
    print(f"jaxmm: {msg}", file=sys.stderr, flush=True)


def step_plan(t_final: float, dt: float, save_dt: float | None):
    """(n_steps, dt_used, save_every): the horizon is kept exactly.

    ``dt`` is an upper bound: the step used is t_final / ceil(t_final / dt);
    ``save_every`` is the whole number of steps nearest to save_dt / dt_used
    that divides n_steps (``save_dt=None``: only the start and end states).
    InputError for a non-positive or non-finite value, and for more than
    :data:`MAX_STEPS` steps (the step index is int32), naming the step that fits.
    """
    for key, val in (("t_final", t_final), ("dt", dt)):
        if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val) or val <= 0:
            raise InputError(f"{key} must be a positive finite number of seconds, got {val!r}")
    ratio = t_final / dt  # may be inf (dt = 1e-320)
    if not ratio - 1e-9 <= MAX_STEPS:
        raise InputError(f"t_final / dt = {t_final:g} s / {dt:g} s = {ratio:.4g} RK4 steps: more than the "
                         f"{MAX_STEPS} a rollout can count (its step index is int32); use dt >= "
                         f"{t_final / MAX_STEPS:.4g} s or a shorter t_final")  # fmt: skip
    n_steps = max(1, math.ceil(ratio - 1e-9))
    dt_used = t_final / n_steps
    if save_dt is None:
        return n_steps, dt_used, n_steps
    if not isinstance(save_dt, (int, float)) or not math.isfinite(save_dt) or save_dt <= 0:
        raise InputError(f"save_dt must be a positive finite number of seconds, got {save_dt!r}")
    want = max(1, min(n_steps, round(save_dt / dt_used)))
    return n_steps, dt_used, min(_divisors(n_steps), key=lambda k: (abs(k - want), k))


def _divisors(n: int) -> list[int]:
    """The divisors of n, ascending (O(sqrt n): 46341 trials at n = 2**31)."""
    small, large, k = [], [], 1
    while k * k <= n:
        if n % k == 0:
            small.append(k)
            if k * k != n:
                large.append(n // k)
        k += 1
    return small + large[::-1]


def finest_class(t_final: float, dt_max: float) -> int:
    """The largest k for which a step of dt_max / 2**k keeps the step count within :data:`MAX_STEPS` (>= 0)."""
    k = max(0, int(math.floor(math.log2(MAX_STEPS * dt_max / t_final))))
    while k > 0 and math.ceil(t_final / (dt_max / 2**k) - 1e-9) > MAX_STEPS:
        k -= 1
    return k


def _treedef(tree):
    return jax.tree_util.tree_structure(tree)


def _leaf_info(name, value, template):
    """(batch size or None, value with leaves as arrays); checks shapes against the template."""
    try:
        leaves, treedef = jax.tree_util.tree_flatten(value)
        t_leaves, t_treedef = jax.tree_util.tree_flatten(template)
    except Exception as exc:  # pragma: no cover - defensive
        raise InputError(f"{name}: cannot read {value!r}: {exc}") from None
    if treedef != t_treedef:
        raise InputError(f"{name} must be a {type(template).__name__}, got {type(value).__name__}")
    sizes, out = set(), []
    for leaf, t_leaf in zip(leaves, t_leaves, strict=False):
        # NumPy, not jnp: a host conversion costs microseconds, a jnp.asarray a dispatch per leaf (1.8 ms for the
        # 195 leaves of a (nh,h) scenario: a tenth of a 20 s batch-1 rollout)
        arr, t_shape = np.asarray(leaf), np.shape(t_leaf)
        if arr.shape == t_shape:
            pass
        elif arr.ndim == len(t_shape) + 1 and arr.shape[1:] == t_shape:
            sizes.add(arr.shape[0])
        else:
            raise InputError(f"{name}: a leaf has shape {arr.shape}; expected {t_shape} or (batch, *{t_shape})")
        out.append(arr)
    if len(sizes) > 1:
        raise InputError(f"{name}: batched leaves have different batch sizes {sorted(sizes)}")
    if not sizes:
        return None, jax.tree_util.tree_unflatten(treedef, out)
    # Partly batched (e.g. only K2 given per rollout): broadcast the shared leaves,
    # so the whole argument is mapped along axis 0.
    B = sizes.pop()
    out = [
        a if a.shape != np.shape(t) else np.broadcast_to(a, (B, *a.shape)) for a, t in zip(out, t_leaves, strict=True)
    ]
    return B, jax.tree_util.tree_unflatten(treedef, out)


@dataclasses.dataclass(frozen=True)
class Result:
    """A (possibly batched) rollout. Arrays carry a leading batch axis when ``batch_size`` is not None.

    ``t`` (n_save + 1,); ``state`` (..., n_save + 1, n_x); ``tau`` (..., n_save + 1, n_tau);
    ``diagnostics``: a Diagnostics of (...,)-shaped arrays; ``summary``: the
    in-scan metrics of :func:`jaxmm.summaries.finalize` (final/peak errors,
    settling time, convergence rate, outcome code, ...). ``inputs`` holds the
    x0, gains, plant, nominal and task the rollouts used; ``field_kind`` what
    evaluated the right-hand side (:attr:`Simulator.rhs_kind`, or a fallback).
    """

    system: System
    mode: str
    t: np.ndarray
    state: np.ndarray
    tau: np.ndarray
    diagnostics: Diagnostics
    summary: dict
    inputs: dict
    batch_size: int | None
    dt: float
    field_kind: str = "reference"
    n_steps: int = 0  # RK4 steps of size dt to the horizon
    save_every: int = 0  # steps between saved states

    def column(self, name: str) -> np.ndarray:
        """A state entry by its layout name, shape (..., n_save + 1)."""
        return self.state[..., self.system.state_names.index(name)]


class Simulator:
    """Jitted (batched) rollouts of one system in one mode with one step plan.

    Args:
      system: "nhh" or "nhnh" (or a System).
      t_final: horizon in seconds (> 0).
      dt: largest RK4 step in seconds (> 0; see :func:`step_plan`), or "auto": each :meth:`run` picks one step
        for its whole batch from the closed loop's stiffness at the start (:meth:`stiffness`): the largest
        dt_max / 2**k with |lambda dt| <= dt_safety * 2.78 for every rollout (:func:`dt_classes`; the
        batch's saved trajectories then share their save times), and reruns the batch at half the step,
        up to :data:`AUTO_REFINEMENTS` times, while a rollout is still numerically unresolved along the
        motion (:func:`needs_smaller_step`). The step used is the result's ``dt``.
      dt_max, dt_safety: with dt = "auto", the largest step and the target fraction of RK4's bound.
      warn_numerics: warn when a result is numerically unresolved or non-finite (sweeps, which class
        every rollout's outcome, turn it off).
      mode: "dynamic" (plant + dynamic controller) or "kinematic" (zeta = zeta_r).
      save_dt: interval of the saved trajectory (None: start and end only).
      coriolis: "christoffel" (default; C_K = 0) or "alternative".
      correction: whether the dynamic controller adds C_K (paper (32), (38)).
      singular_tol: rcond of K_l or J below which the SINGULAR flag is raised.
      frenet_tol: 1 - c l at or below which Frenet validity counts as lost.
      summary: settings of the in-scan summaries (a SummaryConfig; default SummaryConfig()).
      dtype: "float64" (default; needs ``jax.config.update("jax_enable_x64", True)``)
        or "float32".
      rhs: "generated" (default): the closed form derived from the reference
        (:mod:`jaxmm.fields`; agreement with it tested to 1e-12; its first use on a
        machine derives it, about 10 s for the (nh,nh) dynamic loop, then it is
        cached on disk); "reference": the autodiff right-hand side itself.
      backend: how the generated form runs: "auto" (default: the compiled C kernel
        on CPU in float64 where a C compiler works, else generated XLA code), "c"
        or "xla". ``self.rhs_kind`` says what runs ("generated (c)", ...).
      shard: split batches over the CPU host devices (:func:`jaxmm.use_host_devices`)
        when the batch divides evenly. Results agree with one device to
        rounding (1e-16 to 1e-15), not always bit for bit.
      settings: a :class:`jaxmm.Settings` (cache directory, C compiler; default
        Settings(): nothing read from the environment).
      log: called with a message before long work (a derivation); default: a line
        on stderr; None: silent.

    :meth:`run` refuses (InputError) a batch whose saved trajectory cannot fit in
    this machine's available memory, and warns (:class:`jaxmm.errors.NumericsWarning`,
    once per run) when a result is numerically unresolved or non-finite
    (:func:`numerics_message`).
    """

    def __init__(self, system, *, t_final, dt, mode="dynamic", save_dt=None, coriolis="christoffel",
                 correction=True, singular_tol=1e-6, frenet_tol=0.0, summary=None, dtype="float64",
                 rhs="generated", backend="auto", shard=True, settings=None, log=_stderr, dt_max=1e-2,
                 dt_safety=0.7, warn_numerics=True):  # fmt: skip
        self._init_args = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        self.system = get_system(system)
        if mode not in MODES:
            raise InputError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
        if coriolis not in CORIOLIS_FACTORIZATIONS:
            raise InputError(
                f"unknown Coriolis factorization {coriolis!r}; expected one of {list(CORIOLIS_FACTORIZATIONS)}"
            )
        if dtype not in ("float64", "float32"):
            raise InputError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
        if dtype == "float64" and not jax.config.jax_enable_x64:
            raise InputError(
                "float64 needs JAX's x64 mode: call jax.config.update('jax_enable_x64', True) "
                "before using jaxmm (or pass dtype='float32')"
            )
        if rhs not in RHS_CHOICES:
            raise InputError(f"rhs must be one of {list(RHS_CHOICES)}, got {rhs!r}")
        if backend not in BACKENDS:
            raise InputError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
        self.mode, self.coriolis, self.correction = mode, coriolis, bool(correction)
        self.shard = bool(shard)
        self.dtype = jnp.dtype(dtype)
        self.settings = settings if settings is not None else Settings()
        self.log = log
        self.rhs = rhs
        try:
            self.backend = resolve_backend(backend, self.dtype, self.settings) if rhs == "generated" else None
        except ValueError as e:
            raise InputError(str(e)) from None
        self.t_final = float(t_final) if isinstance(t_final, (int, float)) else t_final
        self.auto = isinstance(dt, str) and dt == "auto"
        if isinstance(dt, str) and not self.auto:
            raise InputError(f'dt must be a positive number of seconds or "auto", got {dt!r}')
        self.dt_max, self.dt_safety = dt_max, dt_safety
        if self.auto:
            for key, val in (("dt_max", dt_max), ("dt_safety", dt_safety)):
                if not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                    raise InputError(f"{key} must be a positive finite number, got {val!r}")
            if dt_safety > 1:
                raise InputError(f"dt_safety must be in (0, 1], got {dt_safety!r}")
        self.save_dt = save_dt
        self.warn_numerics = bool(warn_numerics)
        # With dt = "auto" the plan below is that of the largest step (class 0); each run picks its class.
        self.n_steps, self.dt, self.save_every = step_plan(self.t_final, dt_max if self.auto else dt, save_dt)
        self._classes: dict[int, Simulator] = {}
        self.n_save = self.n_steps // self.save_every
        self._opts = dict(singular_tol=float(singular_tol), frenet_tol=float(frenet_tol),
                          summary=summary if summary is not None else SummaryConfig())  # fmt: skip
        self._fields: dict = {}
        self.n_traces = 0  # incremented each time the rollout is traced (compiled)
        self._jitted = jax.jit(self._batched, static_argnames=("field", "in_axes", "mesh"))
        self._signals_jitted = jax.jit(self._signals_batched, static_argnames="axes")
        self._stiffness_jitted = jax.jit(self._stiffness_batched, static_argnames=("field", "in_axes"))

    @property
    def rhs_kind(self) -> str:
        """What evaluates the right-hand side: "reference", "generated (c)" or "generated (xla)" (a
        result's ``field_kind`` also tells a fallback to the reference)."""
        return "reference" if self.rhs == "reference" else f"generated ({self.backend})"

    # --- defaults and validation -----------------------------------------------
    def templates(self):
        """The paper scenario's values (also the shape templates batching is inferred from); cached."""
        if not hasattr(self, "_templates"):
            s = self.system
            t = dict(x0=s.paper_state(), gains=s.Gains(), plant=s.Params(), nominal=s.Params(), task=s.paper_task())
            self._templates = jax.tree_util.tree_map(np.asarray, t)
        return self._templates

    def prepare(self, x0=None, gains=None, plant=None, nominal=None, task=None):
        """Fill defaults (paper scenario; nominal defaults to plant), check shapes, cast dtypes.

        The nominal parameters' ``tau_max`` is set to the plant's: the controller never reads the actuator limits,
        and so an exact model with limits stays one model (one reduction). Limits (``tau_max`` not None) are part
        of the compiled configuration: the loop clips only where some are given. A task's sensor whose standard
        deviations and biases are all zero (in every rollout) is dropped: that run is the noise-free one, bit for
        bit. A task of another structure than the paper's (other path kinds, a sensor) is batched where its leaves
        carry one axis more than their declared ranks (:func:`jaxmm._pytree.template`).

        Returns (args dict, in_axes tuple, batch size or None).
        """
        tmpl = self.templates()
        nominal = nominal if nominal is not None else plant
        if nominal is not None and hasattr(nominal, "tau_max"):
            nominal = dataclasses.replace(nominal, tau_max=(plant if plant is not None else tmpl["plant"]).tau_max)
        given = dict(x0=x0, gains=gains, plant=plant, nominal=nominal, task=_without_silent_sensor(task))
        args, axes, sizes = {}, [], {}
        for name in _ARGS:
            val = given[name] if given[name] is not None else tmpl[name]
            if name == "x0":
                arr = np.asarray(val)
                n = self.system.n_x
                if arr.ndim not in (1, 2) or arr.shape[-1] != n:
                    raise InputError(
                        f"x0 has shape {arr.shape}; system {self.system.name} expects ({n},) or (batch, {n}): "
                        f"({', '.join(self.system.state_names)})"
                    )
                size, val = (arr.shape[0] if arr.ndim == 2 else None), arr
            else:
                template = tmpl[name]
                if name in ("plant", "nominal") and getattr(val, "tau_max", None) is not None:
                    # actuator limits: the parameters carry a (n_tau,) leaf more than the default (None: none)
                    template = dataclasses.replace(template, tau_max=np.zeros(self.system.mechanism.n_tau))
                if name == "task" and _treedef(val) != _treedef(template) and type(val) is type(template):
                    # another kind of path (a circle, a parametric curve) or a sensor: its pytree structure is part
                    # of the compiled configuration; its leaves' declared ranks tell whether it is batched (a user
                    # curve without declared ranks is shared by every rollout)
                    try:
                        template = _pytree.template(val)
                    except ValueError:
                        template = jax.tree_util.tree_map(np.asarray, val)
                size, val = _leaf_info(name, val, template)
            # NumPy, not jnp: converting on the host costs microseconds instead of a dispatch per leaf.
            args[name] = jax.tree_util.tree_map(lambda a: np.asarray(a, self.dtype), val)
            axes.append(None if size is None else 0)
            if size is not None:
                sizes[name] = size
        if len(set(sizes.values())) > 1:
            raise InputError(
                f"batched arguments disagree on the batch size: {sizes}; use jaxmm.grid for outer products"
            )
        return args, tuple(axes), (next(iter(sizes.values())) if sizes else None)

    # --- the vector field (built here, before jit) -------------------------------------------------------
    def field(self, args: dict, in_axes: tuple):
        """The VectorField for prepared arguments (cached per exact/mismatched model, argument structure and
        whether they are one rollout): derived and compiled now if needed, never inside a trace."""
        exact = same_values(args["plant"], args["nominal"])
        one = {n: v if ax is None else jax.tree_util.tree_map(lambda a: a[0], v)
               for (n, v), ax in zip(args.items(), in_axes, strict=True)}  # fmt: skip
        single = _one_rollout(args, in_axes)
        leaves, tree = jax.tree_util.tree_flatten(one)
        key = (exact, tree, tuple(np.shape(v) for v in leaves), single)
        if key not in self._fields:
            example = (one["x0"], (one["gains"], one["plant"], one["nominal"], one["task"]))
            self._fields[key] = build_field(self.system, self.rhs, mode=self.mode, coriolis=self.coriolis,
                                            correction=self.correction, exact_model=exact, example=example,
                                            backend=self.backend or "auto", settings=self.settings,
                                            log=self.log, summary=self._summary_spec(), single=single)  # fmt: skip
        return self._fields[key]

    def _summary_spec(self) -> tuple:
        """(SummaryConfig, singular_tol, frenet_tol): the summaries the rollouts fold in (static)."""
        o = self._opts
        return (o["summary"], o["singular_tol"], o["frenet_tol"])

    # --- compiled core -------------------------------------------------------------
    def _single(self, field, x0, gains, plant, nominal, task):
        x = self.system.initial_state(x0, gains, nominal, task, self.mode)
        noisy = getattr(task, "sensor", None) is not None
        return rollout(field, x, (gains, plant, nominal, task), dt=jnp.asarray(self.dt, self.dtype),
                       n_save=self.n_save, save_every=self.save_every,
                       perturb=with_measurement_error if noisy else None, **self._opts)  # fmt: skip

    def _batched(self, x0, gains, plant, nominal, task, field, in_axes, mesh=None):
        self.n_traces += 1

        def single(*a):
            return self._single(field, *a)

        fn = single if all(a is None for a in in_axes) else jax.vmap(single, in_axes=in_axes)
        if mesh is not None:
            # Each host device runs the rollouts of its slice of the batch. Explicit (shard_map), not left
            # to XLA's partitioner: that cannot split the C kernel's custom call and would run the whole
            # batch on every device.
            spec = jax.sharding.PartitionSpec(*mesh.axis_names)
            in_specs = tuple(spec if a == 0 else jax.sharding.PartitionSpec() for a in in_axes)
            fn = jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=spec, check_vma=False)
        return fn(x0, gains, plant, nominal, task)

    def run(self, x0=None, gains=None, plant=None, nominal=None, task=None) -> Result:
        """Run the rollout(s); omitted arguments take the paper scenario's values.

        Warns (:class:`~jaxmm.errors.NumericsWarning`, once) when the result is numerically unresolved or
        non-finite; InputError, before computing, when its saved trajectory cannot fit in memory."""
        kw = dict(x0=x0, gains=gains, plant=plant, nominal=nominal, task=task)
        res = self._run_auto(kw) if self.auto else self._run(kw)
        msg = numerics_message(res, self.dt_safety) if self.warn_numerics else None
        if msg is not None:
            warnings.warn(NumericsWarning(msg), stacklevel=2)
        return res

    def _class(self, k: int) -> Simulator:
        """The fixed-step simulator of step class k (dt_max / 2**k) of a dt = "auto" simulator (cached; it
        shares this simulator's built vector fields, which do not depend on the step)."""
        if k not in self._classes:
            sim = Simulator(**dict(self._init_args, dt=self.dt_max / 2**k))
            sim._fields = self._fields
            self._classes[k] = sim
        return self._classes[k]

    def _run_auto(self, kw: dict) -> Result:
        k_cap = finest_class(self.t_final, self.dt_max)
        stiff = np.atleast_1d(self.stiffness(**kw))
        k = min(int(np.max(dt_classes(stiff, self.dt_max, self.dt_safety))), k_cap)
        for attempt in range(AUTO_REFINEMENTS + 1):
            res = self._class(k)._run(kw)
            unresolved = np.any(needs_smaller_step(res.summary, self._opts["singular_tol"]))
            if not unresolved or attempt == AUTO_REFINEMENTS or k >= k_cap:
                break
            k += 1
        self.n_traces = sum(c.n_traces for c in self._classes.values())
        return res

    def trajectory_bytes(self, batch_size: int | None) -> int:
        """Memory a run of ``batch_size`` rollouts needs (bytes, an estimate): its saved states and torques
        twice (XLA's buffers and the result's arrays) plus :data:`ROLLOUT_WORKING_BYTES` per rollout."""
        b = max(1, batch_size or 1)
        saved = (self.n_save + 1) * (self.system.n_x + len(self.system.tau_names)) * self.dtype.itemsize
        return b * (2 * saved + ROLLOUT_WORKING_BYTES)

    def check_memory(self, batch_size: int | None):
        """InputError, naming the sizes and what to change, when :meth:`trajectory_bytes` exceeds the memory
        available on this machine (:func:`jaxmm.resources.available_memory`)."""
        need, have = self.trajectory_bytes(batch_size), available_memory()
        if have is None or need <= have:
            return
        b = max(1, batch_size or 1)
        raise InputError(
            f"{b} rollout{'s' if b > 1 else ''} x {self.n_save + 1} saved states x "
            f"({self.system.n_x} + {len(self.system.tau_names)}) values x {self.dtype.itemsize} bytes needs about "
            f"{fmt_bytes(need)}, more than the {fmt_bytes(have)} of memory available here; save less often "
            f"(a larger save_dt, --save-dt), shorten t_final or run fewer rollouts at once"
        )

    def _run(self, kw: dict) -> Result:
        args, in_axes, size = self.prepare(**kw)
        self.check_memory(size)
        field = self.field(args, in_axes)
        sharding = batch_sharding(size) if self.shard else None
        placed = args
        if sharding is not None:  # batched arguments split over the host devices (jaxmm.use_host_devices)
            placed = {name: (jax.device_put(v, sharding) if ax == 0 else v)
                      for (name, v), ax in zip(args.items(), in_axes, strict=True)}  # fmt: skip
        xs, taus, diag, metrics = self._jitted(**placed, field=field, in_axes=in_axes,
                                               mesh=None if sharding is None else sharding.mesh)  # fmt: skip
        t = np.arange(self.n_save + 1) * self.save_every * self.dt
        return Result(
            system=self.system, mode=self.mode, t=t, state=np.asarray(xs), tau=np.asarray(taus),
            diagnostics=jax.tree_util.tree_map(np.asarray, diag),
            summary={k: np.asarray(v) for k, v in metrics.items()}, inputs=args, batch_size=size, dt=self.dt,
            field_kind=field.kind, n_steps=self.n_steps, save_every=self.save_every,
        )  # fmt: skip

    def stiffness(self, x0=None, gains=None, plant=None, nominal=None, task=None) -> np.ndarray:
        """The closed loop's stiffness estimate (StepInfo.stiffness, 1/s) at the rollouts' initial states.

        stiffness * dt is the |lambda dt| RK4 meets at t = 0; shape (B,) or ().
        """
        args, in_axes, _ = self.prepare(x0, gains, plant, nominal, task)
        field = self.field(args, in_axes)
        return np.asarray(self._stiffness_jitted(**args, field=field, in_axes=in_axes))

    def _stiffness_batched(self, x0, gains, plant, nominal, task, field, in_axes):
        def one(x0, g, p, n, tk):
            x = self.system.initial_state(x0, g, n, tk, self.mode)
            return field(x, (g, p, n, tk))[1].stiffness

        fn = one if all(a is None for a in in_axes) else jax.vmap(one, in_axes=in_axes)
        return fn(x0, gains, plant, nominal, task)

    def signals(self, result: Result) -> dict[str, np.ndarray]:
        """The system's error signals and Lyapunov functions along a result's saved states.

        Each entry has shape (..., n_save + 1[, k]) like ``result.state``.
        """
        a = result.inputs
        axes = None
        if result.batch_size is not None:
            _, in_axes, _ = self.prepare(a["x0"], a["gains"], a["plant"], a["nominal"], a["task"])
            axes = (0, in_axes[1], in_axes[3], in_axes[4])
        out = self._signals_jitted(jnp.asarray(result.state), a["gains"], a["nominal"], a["task"], axes=axes)
        return {k: np.asarray(v) for k, v in out.items()}

    def _signals_batched(self, xs, gains, nominal, task, axes):
        sig = lambda x, g, n, tk: self.system.signals(x, g, n, tk, self.coriolis)  # noqa: E731
        fn = jax.vmap(sig, in_axes=(0, None, None, None))  # over time
        return (fn if axes is None else jax.vmap(fn, in_axes=axes))(xs, gains, nominal, task)


def with_measurement_error(args, step):
    """The rollout's arguments for RK4 step ``step`` (:func:`jaxmm.integrate.rollout`'s ``perturb``): the task's
    sensor carries that step's measurement error (:func:`jaxmm.systems.base.measurement_error`)."""
    gains, plant, nominal, task = args
    sensor = dataclasses.replace(task.sensor, sample=measurement_error(task.sensor, step))
    return gains, plant, nominal, dataclasses.replace(task, sensor=sensor)


def _without_silent_sensor(task):
    """``task`` without its sensor where that adds nothing (every standard deviation and bias zero)."""
    sensor = getattr(task, "sensor", None)
    if sensor is None or np.any(np.asarray(sensor.sigma) != 0) or np.any(np.asarray(sensor.bias) != 0):
        return task
    return dataclasses.replace(task, sensor=None)


def _one_rollout(args: dict, in_axes: tuple) -> bool:
    """Whether prepared arguments are one rollout: none batched, or a batch of 1 (which the C kernels run on their
    single-rollout path too: the handler fills every lane with it)."""
    sizes = {
        np.shape(jax.tree_util.tree_leaves(v)[0])[0] for v, ax in zip(args.values(), in_axes, strict=True) if ax == 0
    }
    return sizes <= {1}


def batch_sharding(batch_size: int | None):
    """A NamedSharding splitting axis 0 over the CPU devices, or None (one device, no batch, or a batch
    that does not divide evenly: then one device runs it, with identical results)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    if batch_size is None or len(devices) < 2 or devices[0].platform != "cpu" or batch_size % len(devices):
        return None
    mesh = Mesh(devices, ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def needs_smaller_step(summary: dict, singular_tol: float) -> np.ndarray:
    """Which rollouts of a result (its ``summary``) dt = "auto" reruns at half the step: the numerically
    unresolved ones, and those classed "singular" only by a sign change of det K_l / det J between two steps
    (rcond never below ``singular_tol``) after which RK4 met a step beyond its bound or the state blew up:
    the step may have jumped across an approach to the singularity it could not resolve, so the answer may
    be the integrator's rather than the closed loop's. A genuine fast crossing (the (nh,h) arm through
    sin th3 = 0) stays resolved and is not rerun."""
    outcome = np.atleast_1d(summary["outcome"])
    blown = (np.atleast_1d(summary["max_lam_dt"]) > RK4_STABILITY_BOUND) | (
        (np.atleast_1d(summary["flags"]) & FLAG_NONFINITE) != 0
    )
    jumped = (outcome == SINGULAR) & (np.atleast_1d(summary["min_rcond"]) >= singular_tol) & blown
    return (outcome == UNRESOLVED) | jumped


def dt_classes(stiffness, dt_max: float, safety: float, k_max: int = 12) -> np.ndarray:
    """Step classes for ``dt = "auto"``: k >= 0 per rollout, the step being dt_max / 2**k.

    k is the smallest with stiffness * dt <= safety * RK4_STABILITY_BOUND
    (the bound is |lambda dt| ~ 2.78 on the real axis); a non-finite
    stiffness gets k_max. Halving keeps the classes few, so rollouts whose
    gains differ by orders of magnitude run in a handful of groups instead of
    all at the smallest step.
    """
    lam = np.asarray(stiffness, dtype=float)
    need = safety * RK4_STABILITY_BOUND / np.maximum(lam, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.ceil(np.log2(dt_max / need))
    k = np.where(np.isfinite(lam) & np.isfinite(k), np.clip(k, 0, k_max), k_max)
    return k.astype(int)


def numerics_message(res: Result, safety: float = 0.7, limit: int = 5) -> str | None:
    """What is numerically wrong with a result, in one line (None: nothing).

    A rollout is numerically unresolved when its outcome is "numerically unresolved", or RK4 met |lambda dt|
    > 2.78 (summary ``max_lam_dt``) in a rollout that did not diverge first; the step that would resolve it is
    dt * 2.78 * ``safety`` / |lambda dt|, with the |lambda dt| of the first step beyond the bound
    (``unresolved_lam_dt``: before the failure spoiled the state, whose blown-up stiffness would suggest an
    absurdly small step; ``max_lam_dt`` where that is not recorded). A rollout that diverged (its errors blew up
    before RK4 met a step beyond its bound) or became non-finite without being unresolved is named with when,
    and said not to be a step-size problem.
    """
    s, d = res.summary, res.diagnostics
    outcome, lam = np.atleast_1d(s["outcome"]), np.atleast_1d(s["max_lam_dt"]).astype(float)
    first_lam = np.atleast_1d(s.get("unresolved_lam_dt", np.zeros_like(lam))).astype(float)
    nonfinite = (np.atleast_1d(d.flags) & FLAG_NONFINITE) != 0
    first_bad = np.atleast_2d(d.first_step)[:, 0]
    beyond = lam > RK4_STABILITY_BOUND
    unresolved = (outcome == UNRESOLVED) | (beyond & (outcome != DIVERGED))
    failed = (nonfinite | beyond) & ~unresolved  # diverged (or went non-finite) by itself
    if not (unresolved.any() or failed.any()):
        return None
    n = len(outcome)
    batched = res.batch_size is not None

    def who(idx):
        if not batched:
            return "the rollout"
        shown = ", ".join(str(i) for i in idx[:limit]) + (f", ... ({len(idx)} in all)" if len(idx) > limit else "")
        return f"rollout{'s' if len(idx) > 1 else ''} {shown}"

    parts = []
    if unresolved.any():
        idx = np.flatnonzero(unresolved)
        met = np.where(first_lam[idx] > RK4_STABILITY_BOUND, first_lam[idx], lam[idx])
        need = res.dt * RK4_STABILITY_BOUND * safety / met
        shown = zip(idx[:limit], met[:limit], need[:limit], strict=False)
        each = ", ".join(f"{i}: |lambda dt| {m:.3g}, dt <= {v:.3g} s" for i, m, v in shown)
        nf = int(np.sum(nonfinite[idx]))
        them = "them" if len(idx) > 1 else "it"
        became = f"; {nf} of them became non-finite after it" if batched else "; it became non-finite after it"
        t_final = res.n_steps * res.dt if res.n_steps else math.inf
        if t_final / np.min(need) > MAX_STEPS:  # a singular or blown-up state: no step resolves that stiffness
            advice = (f"; no usable step resolves {them} (dt <= {np.min(need):.3g} s would take more than "
                      f"{MAX_STEPS} steps): the stiffness is unbounded there, a singularity or a blow-up")  # fmt: skip
        else:
            advice = f'; a step dt <= {np.min(need):.3g} s would resolve {them} (or dt = "auto")'
        parts.append(f"{who(idx)} of {n} numerically unresolved at dt = {res.dt:.4g} s (RK4 met |lambda dt| = "
                     f"{np.max(met):.3g}, beyond its stability bound {RK4_STABILITY_BOUND})"
                     + (became if nf else "") + (f" [{each}]" if batched else "") + advice)  # fmt: skip
    only = np.flatnonzero(failed)
    if len(only):

        def when(i):
            return f"non-finite from t = {first_bad[i] * res.dt:.4g} s" if nonfinite[i] else "diverged, finite"

        said = ", ".join(f"{i}: {when(i)}" for i in only[:limit]) if batched else when(only[0])
        parts.append(f"{who(only)} of {n} blew up ({said}; non-finite: a state or torque NaN or inf) before RK4 "
                     f"met a step beyond its bound {RK4_STABILITY_BOUND}: the closed loop's answer, not a step-size "
                     "problem as far as the stiffness estimate tells")  # fmt: skip
    return "; ".join(parts)


def same_values(a, b) -> bool:
    """Whether two parameter pytrees hold identical values (then the model is exact)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    if len(la) != len(lb):
        return False
    return all(np.shape(x) == np.shape(y) and np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def stack(objs):
    """Stack a list of same-kind pytrees (gains, params) into one batched pytree."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *objs)


def grid(**axes):
    """Outer product of per-argument batches: ``grid(x0=x0s, gains=gain_list)``.

    Each value is a list of single instances (or an array of states, one per
    row). Returns a dict of batched arguments for :meth:`Simulator.run` whose
    batch enumerates the product in C order (last argument fastest).
    """
    names = list(axes)
    lists = [list(v) for v in axes.values()]
    combos = list(itertools.product(*lists))
    return {n: stack([c[i] for c in combos]) for i, n in enumerate(names)}
