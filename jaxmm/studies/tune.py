"""Gain tuning through differentiable closed-loop rollouts: a grid first, then L-BFGS (or Adam) from its best points.

Computation only (no argparse, no plotting): ``jaxmm tune`` (:mod:`jaxmm.cli.tune`) orchestrates, writes
``DIR/tune.json`` and has :mod:`jaxmm.report.tuning` draw the report.

**Coordinates.** The objective is a function of theta = log(gains) for the tuned gains (named by their
override keys, ``"gains.k3"``, ``"gains.K2"``, ``"gains.Lambda_1"``), so gains stay positive and a step means
the same relative change at any scale. Optional box bounds per gain (:class:`Bounds`) are imposed by a
smooth change of coordinates (:class:`Chart`): theta = lo + (hi - lo) sigmoid(u) for a two-sided bound,
lo + softplus(u - lo) or hi - softplus(hi - u) for one side, theta = u without one; the optimisers work on u
(unconstrained) and every point they visit respects the bounds.

**The objective** (:class:`RolloutObjective`), per rollout, averaged over a batch of initial states, with
e = (platform ||(l, theta~)||, arm error norm) = ``StepInfo.errors`` and weights w = ``error_weights``:

- ``ise``: int_0^T (1 + a t) sum_i w_i e_i(t)^2 dt (a = ``time_weight``);
- ``settling``: sum_i w_i int_0^T sigmoid(ln(e_i(t) / tol) / s) dt, s = ``soft_width``: the (soft) time
  each error spends above ``tol``, in seconds; equal to the settling time for a monotone decay as s -> 0;
- ``rate``: -sum_i w_i r_i, r_i = -(least-squares slope of ln e_i over t >= tail_start * T), the
  exponential convergence rate of :mod:`jaxmm.summaries` (1/s): minimising it maximises the decay rate;
- plus, for any of them, the torque penalty rho int_0^T sum_j relu(|tau_j| - tau_max_j)^2 dt
  (rho = ``torque_weight``; ``ise_torque`` is ``ise`` with rho = 1 by default; zero in kinematic mode).

Integrals are carried as extra states of the same RK4 integration as the motion (so they are integrated to
the same order); ``rate`` accumulates its least-squares sums at the step points, like the summaries.

**Never worse than the grid** (:func:`tune`): the grid (:func:`grid_search`, one batched call per chunk) is
evaluated first and widened where its best point lies on an edge; the optimiser starts from the grid's best
few points; the result is the best point met anywhere (grid or iterate).

**Stopping** (:class:`StopRule`): an optimiser run stops when the relative gradient ||dJ/du|| / |J| falls to
``gtol`` (converged), when the best objective improved by less than ``rtol`` (relative) over the last
``patience`` iterations (converged), when the line search finds no acceptable step (not converged), or at the
iteration cap (not converged: the result says so).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError, NumericsWarning
from ..fields import build_field
from ..keys import parse_key
from ..outcomes import FLAG_NAMES, outcome_name
from ..runtime import Settings, standard_dtype_promotion
from ..scenarios import get_value, scenario, set_gains
from ..simulate import Simulator, numerics_message, same_values, stack, step_plan
from ..summaries import SUBSYSTEMS, SummaryConfig
from ..systems import MODES, get_system
from ..systems.theory import conditions as theory_conditions

OBJECTIVES = ("ise", "ise_torque", "settling", "rate")
OPTIMIZERS = ("lbfgs", "adam")
OPTIMIZER_NAMES = {"lbfgs": "L-BFGS", "adam": "Adam"}
# What each objective is, in words (tune.json, the report, the CLI's help).
OBJECTIVE_TEXT = {
    "ise": "integrated time-weighted squared error, int (1 + a t) sum_i w_i e_i^2 dt",
    "ise_torque": "integrated time-weighted squared error plus the torque penalty",
    "settling": "soft settling time, sum_i w_i int sigmoid(ln(e_i / tol) / s) dt (seconds above tol)",
    "rate": "minus the weighted exponential convergence rate, -sum_i w_i r_i (r_i: 1/s, tail fit of ln e_i)",
}
_LOG_FLOOR = 1e-12  # errors below this are round-off: ln(e^2 + floor^2) / 2 keeps ln e smooth and finite


# --- gain keys and bounds ---------------------------------------------------------------------
def check_keys(system, keys) -> tuple[str, ...]:
    """Validate tuned-gain override keys for ``system`` (scalar gains, or one diagonal entry of Lambda);
    returns them as a tuple (InputError naming a bad one)."""
    system = get_system(system)
    base = scenario(system)
    keys = tuple(k.strip() for k in keys)
    if not keys or not all(keys):
        raise InputError("--gains: expected comma-separated gain keys, e.g. gains.k3,gains.K2")
    for k in keys:
        try:
            if parse_key(k).group != "gains":
                raise InputError("not a gain key")
            get_value(base, system, k)
        except InputError as e:
            raise InputError(f"--gains: {k!r} is not a tunable gain of system {system.name} ({e})") from None
    if len(set(keys)) != len(keys):
        raise InputError(f"--gains: repeated key in {list(keys)}")
    return keys


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Box bounds on the tuned gains, in gain units: ``lo[i] <= gain i <= hi[i]`` (0 / inf: that side open).

    ``keys``: the tuned keys, in order. :func:`parse_bounds` builds one from ``KEY=LO:HI`` strings.
    """

    keys: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    @classmethod
    def none(cls, keys) -> Bounds:
        keys = tuple(keys)
        return cls(keys, (0.0,) * len(keys), (math.inf,) * len(keys))

    @property
    def log_lo(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(np.asarray(self.lo, float))

    @property
    def log_hi(self) -> np.ndarray:
        return np.log(np.asarray(self.hi, float))

    def any(self) -> bool:
        return any(lo > 0 for lo in self.lo) or any(math.isfinite(h) for h in self.hi)

    def text(self, i: int) -> str:
        lo, hi = self.lo[i], self.hi[i]
        if lo <= 0 and not math.isfinite(hi):
            return "none"
        return f"{_g(lo) if lo > 0 else '0'} .. {_g(hi) if math.isfinite(hi) else 'inf'}"

    def contains_log(self, theta) -> np.ndarray:
        th = np.asarray(theta, float)
        return (th >= self.log_lo - 1e-12) & (th <= self.log_hi + 1e-12)


def parse_bounds(specs, keys) -> Bounds:
    """Bounds from ``["gains.k3=0.1:10", "gains.k2=:5", ...]`` (a side may be empty: open) or a mapping
    ``{key: (lo, hi)}`` (None: open). Every key must be a tuned key; InputError names ``--bounds``."""
    keys = tuple(keys)
    lo, hi = dict.fromkeys(keys, 0.0), dict.fromkeys(keys, math.inf)
    items = specs.items() if isinstance(specs, dict) else [_split_bound(s) for s in (specs or ())]
    seen = set()
    for key, (a, b) in items:
        key = key.strip()
        if key not in lo:
            raise InputError(f"--bounds: {key!r} is not one of the tuned gains {list(keys)}")
        if key in seen:
            raise InputError(f"--bounds: {key!r} is bounded twice")
        seen.add(key)
        a = 0.0 if a is None else float(a)
        b = math.inf if b is None else float(b)
        if not (math.isfinite(a) and a >= 0) or math.isnan(b) or b <= 0:
            raise InputError(f"--bounds {key}: bounds must be positive numbers (gains are positive), got {a:g}:{b:g}")
        if not a < b:
            raise InputError(f"--bounds {key}: expected LO < HI, got {a:g}:{b:g}")
        if math.isfinite(b) and a > 0 and b / a < 1.01:
            raise InputError(f"--bounds {key}: the interval {a:g}:{b:g} is too narrow to tune in (HI/LO < 1.01)")
        lo[key], hi[key] = a, b
    return Bounds(keys, tuple(lo[k] for k in keys), tuple(hi[k] for k in keys))


def _split_bound(spec: str):
    text = str(spec)
    if "=" not in text or ":" not in text.split("=", 1)[1]:
        raise InputError(f"--bounds {text!r}: expected KEY=LO:HI, e.g. gains.k3=0.1:10 (LO or HI may be empty)")
    key, rng = text.split("=", 1)
    a, b = rng.split(":", 1)
    try:
        return key, (float(a) if a.strip() else None, float(b) if b.strip() else None)
    except ValueError:
        raise InputError(f"--bounds {text!r}: LO and HI must be numbers, e.g. gains.k3=0.1:10") from None


@dataclasses.dataclass(frozen=True)
class Chart:
    """The optimiser's coordinates u for log-gains theta inside :class:`Bounds` (componentwise, smooth).

    Two-sided [a, b] (in log units): theta = a + (b - a) sigmoid(u); lower only: a + softplus(u - a);
    upper only: b - softplus(b - u); none: theta = u. ``margin``: how far inside a bound (log units, at most
    a thousandth of a two-sided interval) a start on the bound is moved, where u would be infinite.
    """

    lo: np.ndarray  # (k,) log lower bounds (-inf: open)
    hi: np.ndarray  # (k,) log upper bounds (+inf: open)
    margin: float = 1e-3

    @classmethod
    def of(cls, bounds: Bounds | None, k: int) -> Chart:
        if bounds is None:
            return cls(np.full(k, -np.inf), np.full(k, np.inf))
        return cls(bounds.log_lo, bounds.log_hi)

    def theta(self, u):
        """log gains (k,) from u (k,); traceable (jnp)."""
        u = jnp.asarray(u)
        lo, hi = jnp.asarray(self.lo, u.dtype), jnp.asarray(self.hi, u.dtype)
        both = jnp.isfinite(lo) & jnp.isfinite(hi)
        lo_f, hi_f = jnp.where(jnp.isfinite(lo), lo, 0.0), jnp.where(jnp.isfinite(hi), hi, 0.0)
        two = lo_f + (hi_f - lo_f) * jax.nn.sigmoid(u)
        low = lo_f + jax.nn.softplus(u - lo_f)
        high = hi_f - jax.nn.softplus(hi_f - u)
        th = jnp.where(both, two, jnp.where(jnp.isfinite(lo), low, jnp.where(jnp.isfinite(hi), high, u)))
        return jnp.clip(th, lo, hi)  # a saturated sigmoid rounds to one ulp beyond the bound

    def dtheta_du(self, u) -> np.ndarray:
        """The chart's (diagonal) Jacobian at u, (k,)."""
        u = np.asarray(u, float)
        s = 1.0 / (1.0 + np.exp(-u))
        out = np.ones_like(u)
        for i in range(u.size):
            lo, hi = self.lo[i], self.hi[i]
            if np.isfinite(lo) and np.isfinite(hi):
                out[i] = (hi - lo) * s[i] * (1.0 - s[i])
            elif np.isfinite(lo):
                out[i] = 1.0 / (1.0 + np.exp(-(u[i] - lo)))
            elif np.isfinite(hi):
                out[i] = 1.0 / (1.0 + np.exp(-(hi - u[i])))
        return out

    def inside(self, theta) -> np.ndarray:
        """theta moved strictly inside the bounds (by ``margin``, less for narrow intervals)."""
        th = np.array(theta, float)
        width = np.where(np.isfinite(self.lo) & np.isfinite(self.hi), self.hi - self.lo, np.inf)
        m = np.minimum(self.margin, 1e-3 * width)
        return np.clip(th, self.lo + m, self.hi - m)

    def u(self, theta) -> np.ndarray:
        """u for theta (numpy; theta is first moved inside the bounds)."""
        th = self.inside(theta)
        out = th.copy()
        for i in range(th.size):
            lo, hi, t = self.lo[i], self.hi[i], th[i]
            if np.isfinite(lo) and np.isfinite(hi):
                p = (t - lo) / (hi - lo)
                out[i] = math.log(p / (1.0 - p))
            elif np.isfinite(lo):
                out[i] = lo + _log_expm1(t - lo)
            elif np.isfinite(hi):
                out[i] = hi - _log_expm1(hi - t)
        return out


def _log_expm1(x: float) -> float:
    """log(exp(x) - 1) for x > 0, stable at both ends (the inverse of softplus)."""
    return x + math.log(-math.expm1(-x)) if x > 20 else math.log(math.expm1(x))


def _g(v) -> str:
    return f"{v:.4g}"


# --- the differentiable objective -------------------------------------------------------------
def _block_len(n_steps: int) -> int:
    return max(1, int(round(math.sqrt(n_steps))))


_RK4_C = (0.0, 0.5, 0.5, 1.0)
_RK4_B = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


class RolloutObjective:
    """``J(log_gains, x0s)``: the rollout cost averaged over a batch of initial states.

    Args:
      system: "nhh" / "nhnh" (or a System); keys: tuned gain keys (see :func:`check_keys`).
      mode: "kinematic" or "dynamic"; t_final, dt: horizon and largest RK4 step
        (the step used is t_final / ceil(t_final / dt)).
      objective: one of :data:`OBJECTIVES` (see the module docstring).
      error_weights: (w_platform, w_arm), >= 0, not both 0; time_weight: a in ``ise``'s (1 + a t).
      tol, soft_width: ``settling``'s threshold (default: the summaries' tol, 1e-3) and the width s of its
        sigmoid in ln units; tail_start: ``rate``'s fit window starts at tail_start * t_final.
      torque_weight: rho of the torque penalty (default: 1 for ``ise_torque``, else 0: off);
      tau_max: its threshold, one number or one per input (``system.tau_names``), N m / N. Hook for the
        scenarios' torque limits: pass the scenario's limit vector here (the penalty is already per input).
      block: steps per checkpointed block (default ~sqrt(n_steps)).
      base: a Scenario supplying the untuned gains, plant, nominal and task (default: paper). Its plant and
        nominal may differ (model mismatch); :meth:`__call__` also takes another ``plant`` pytree.
      exact_model: whether the field may assume plant == nominal (default: whether the base's are equal);
        False to evaluate other plants through ``plant=``.
      rhs, backend, settings: the right-hand side (default: the generated closed form; gradients through its
        C kernel are those of its generated JAX form), as for :class:`jaxmm.Simulator`.

    Memory. The rollout is a scan over ``n_blocks`` blocks, each a ``jax.checkpoint``-ed inner scan of
    ``block`` steps. Reverse mode stores only the state at each block boundary and, while differentiating one
    block, recomputes and stores its ``block`` steps' residuals: memory ~2 sqrt(n_steps) states per rollout
    instead of n_steps; the price is one extra forward pass. Steps past ``n_steps`` in the last block are
    masked out (the horizon is exact). The four RK4 stages are one ``lax.scan`` over the stage coefficients,
    so the (large) generated field appears once in the compiled program, not four times: the gradient's
    compilation is 2-3x faster (measured; the evaluation about 25 % slower).
    """

    def __init__(self, system, keys, *, mode="kinematic", t_final=10.0, dt=0.01, objective="ise",
                 error_weights=(1.0, 1.0), time_weight=0.0, tol=None, soft_width=1.0, tail_start=0.5,
                 torque_weight=None, tau_max=10.0, block=None, base=None, exact_model=None, rhs="generated",
                 backend="auto", settings=None, log=None):  # fmt: skip
        self.system = get_system(system)
        self.keys = check_keys(self.system, keys)
        if mode not in MODES:
            raise InputError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
        if objective not in OBJECTIVES:
            raise InputError(f"unknown objective {objective!r}; expected one of {list(OBJECTIVES)}")
        for name, val in (("t_final", t_final), ("dt", dt)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"{name} must be a positive number, got {val!r}")
        w = tuple(float(v) for v in error_weights)
        if len(w) != 2 or not all(math.isfinite(v) and v >= 0 for v in w) or not any(w):
            raise InputError(f"error weights: expected two non-negative numbers (platform, arm), not both 0; got "
                             f"{error_weights!r}")  # fmt: skip
        tol = SummaryConfig().tol if tol is None else float(tol)
        if not (math.isfinite(tol) and tol > 0):
            raise InputError(f"tol must be a positive number, got {tol!r}")
        if not (math.isfinite(soft_width) and soft_width > 0):
            raise InputError(f"soft_width must be a positive number, got {soft_width!r}")
        if not (0.0 <= tail_start < 1.0):
            raise InputError(f"tail_start must lie in [0, 1), got {tail_start!r}")
        if not math.isfinite(time_weight) or time_weight < 0:
            raise InputError(f"time_weight must be a non-negative number, got {time_weight!r}")
        rho = (1.0 if objective == "ise_torque" else 0.0) if torque_weight is None else float(torque_weight)
        if not (math.isfinite(rho) and rho >= 0):
            raise InputError(f"torque weight must be a non-negative number, got {torque_weight!r}")
        n_tau = len(self.system.tau_names)
        tmax = np.broadcast_to(np.asarray(tau_max, float), (n_tau,)) if np.size(tau_max) in (1, n_tau) else None
        if tmax is None or not np.all(np.isfinite(tmax) & (tmax >= 0)):
            raise InputError(f"tau_max: expected one non-negative number or {n_tau} (one per input "
                             f"{list(self.system.tau_names)}), got {tau_max!r}")  # fmt: skip
        self.mode, self.objective = mode, objective
        self.error_weights, self.time_weight = w, float(time_weight)
        self.tol, self.soft_width, self.tail_start = tol, float(soft_width), float(tail_start)
        self.torque_weight, self.tau_max = rho, tuple(float(v) for v in tmax)
        self.t_final = float(t_final)
        self.n_steps, self.dt, _ = step_plan(self.t_final, dt, None)  # InputError beyond int32 steps
        self.block = int(block) if block else _block_len(self.n_steps)
        self.n_blocks = -(-self.n_steps // self.block)
        self.tail_step = int(math.ceil(self.tail_start * self.n_steps - 1e-9))
        self.base = base if base is not None else scenario(self.system)
        self.rhs, self.backend, self.settings, self.log = rhs, backend, settings or Settings(), log
        sc = self.base
        self.dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
        cast = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, self.dtype), t)  # noqa: E731
        # An exact model (plant == nominal) lets the field compute the reduced model once; a plant passed to
        # __call__ that differs from the nominal needs exact_model=False.
        self.exact_model = same_values(sc.plant, sc.nominal) if exact_model is None else bool(exact_model)
        self.field = build_field(self.system, rhs, mode=mode, coriolis="christoffel", correction=True,
                                 exact_model=self.exact_model,
                                 example=cast((sc.x0, (sc.gains, sc.plant, sc.nominal, sc.task))),
                                 backend=backend, settings=self.settings, log=log)  # fmt: skip
        self._jitted: dict[str, Callable] = {}

    def describe(self) -> dict:
        """The objective's definition (JSON-ready)."""
        return dict(name=self.objective, text=OBJECTIVE_TEXT[self.objective], error_weights=list(self.error_weights),
                    subsystems=list(SUBSYSTEMS), time_weight=self.time_weight, tol=self.tol,
                    soft_width=self.soft_width, tail_start=self.tail_start, torque_weight=self.torque_weight,
                    tau_max=dict(zip(self.system.tau_names, self.tau_max, strict=True)),
                    torque_penalty_active=self.torque_weight > 0 and self.mode == "dynamic",
                    units={"ise": "m^2 s (mixed m, rad)", "ise_torque": "m^2 s + (N m)^2 s", "settling": "s",
                           "rate": "1/s"}[self.objective])  # fmt: skip

    def with_base(self, base, exact_model=None) -> RolloutObjective:
        """The same objective on another base scenario (its own field: e.g. a mismatched plant)."""
        return RolloutObjective(self.system, self.keys, mode=self.mode, t_final=self.t_final, dt=self.dt,
                                objective=self.objective, error_weights=self.error_weights,
                                time_weight=self.time_weight, tol=self.tol, soft_width=self.soft_width,
                                tail_start=self.tail_start, torque_weight=self.torque_weight, tau_max=self.tau_max,
                                block=self.block, base=base, exact_model=exact_model, rhs=self.rhs,
                                backend=self.backend, settings=self.settings, log=self.log)  # fmt: skip

    # parameterisation
    def log_gains0(self):
        """log of the base scenario's values of the tuned gains, (k,)."""
        return jnp.log(jnp.array([get_value(self.base, self.system, k) for k in self.keys], self.dtype))

    def gains(self, log_gains):
        return set_gains(self.base.gains, self.keys, jnp.exp(jnp.asarray(log_gains)))

    def gains_dict(self, log_gains) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.keys, np.exp(np.asarray(log_gains, float)), strict=True)}

    # cost
    def _integrand(self, t, info):
        e = info.errors
        w = jnp.asarray(self.error_weights, e.dtype)
        if self.objective in ("ise", "ise_torque"):
            c = (1.0 + self.time_weight * t) * jnp.sum(w * e**2)
        elif self.objective == "settling":
            ln_ratio = 0.5 * jnp.log(e**2 + _LOG_FLOOR**2) - math.log(self.tol)
            c = jnp.sum(w * jax.nn.sigmoid(ln_ratio / self.soft_width))
        else:  # rate: least-squares sums at the step points instead
            c = jnp.zeros((), e.dtype)
        if self.torque_weight > 0 and self.mode == "dynamic":
            over = jax.nn.relu(jnp.abs(info.tau) - jnp.asarray(self.tau_max, e.dtype))
            c = c + self.torque_weight * jnp.sum(over**2)
        return c

    def single(self, log_gains, x0, plant=None):
        """The cost of one rollout from x0 (n_x,) (``plant``: the plant's parameters, default the base's)."""
        sys_, sc, mode = self.system, self.base, self.mode
        g = self.gains(log_gains)
        plant = sc.plant if plant is None else plant
        args = (g, plant, sc.nominal, sc.task)
        dt = jnp.asarray(self.dt, x0.dtype)
        n = sys_.n_x
        rate = self.objective == "rate"

        def f(z):  # z = (x, t, J): state, time, accumulated cost
            xdot, info = self.field(z[:n], args)
            one = jnp.ones((1,), z.dtype)
            return jnp.concatenate([xdot, one, self._integrand(z[n], info)[None]]), info.errors

        coef = jnp.asarray([_RK4_C, _RK4_B], x0.dtype).T  # (4, 2): stage node c, weight b

        def stage(carry, cb):  # one RK4 stage; the field is traced once for all four
            z, k, acc = carry
            k, err = f(z + cb[0] * dt * k)
            return (z, k, acc + cb[1] * k), err

        def step(carry, _):
            z, ls, k = carry
            (_, _, acc), errs = jax.lax.scan(stage, (z, jnp.zeros_like(z), jnp.zeros_like(z)), coef)
            live = k < self.n_steps
            if rate:  # the least-squares sums of ln e over the tail, at the step's start (errs[0]: stage 1)
                y = 0.5 * jnp.log(errs[0] ** 2 + _LOG_FLOOR**2)
                tt = (k - self.tail_step).astype(z.dtype) * dt
                wk = (live & (k >= self.tail_step)).astype(z.dtype)
                ls = ls + wk * jnp.stack([jnp.ones_like(y), tt * jnp.ones_like(y), tt**2 * jnp.ones_like(y), y,
                                          tt * y])  # fmt: skip
            z = jnp.where(live, z + dt * acc, z)
            return (z, ls, k + 1), None

        @jax.checkpoint
        def block(carry, _):
            carry, _ = jax.lax.scan(step, carry, None, length=self.block)
            return carry, None

        x = sys_.initial_state(x0, g, sc.nominal, sc.task, mode)
        z0 = jnp.concatenate([x, jnp.zeros((2,), x.dtype)])
        ls0 = jnp.zeros((5, 2), x.dtype)
        (zT, ls, _), _ = jax.lax.scan(block, (z0, ls0, jnp.array(0, jnp.int32)), None, length=self.n_blocks)
        J = zT[-1]
        if rate:
            cnt, st, stt, sy, sty = ls
            slope = (cnt * sty - st * sy) / (cnt * stt - st**2)  # d ln e / dt over the tail, per subsystem
            J = J + jnp.sum(jnp.asarray(self.error_weights, x.dtype) * slope)  # = -sum w_i r_i (+ penalty)
        return J

    def per_init(self, log_gains, x0s, plant=None):
        """Costs (K,) of the rollouts from x0s (K, n_x)."""
        return jax.vmap(self.single, in_axes=(None, 0, None))(log_gains, x0s, plant)

    def __call__(self, log_gains, x0s, plant=None):
        """Mean rollout cost over x0s (K, n_x)."""
        return jnp.mean(self.per_init(log_gains, x0s, plant))

    # compiled evaluations (each compiled once per objective; new values reuse it)
    def _value_and_jvp(self, log_gains, x0s):
        eye = jnp.eye(log_gains.shape[0], dtype=log_gains.dtype)
        Js, dJ = jax.vmap(lambda v: jax.jvp(lambda th: self(th, x0s), (log_gains,), (v,)))(eye)
        return Js[0], dJ

    def value_and_grad(self, log_gains, x0s) -> tuple[float, np.ndarray]:
        """(J, dJ/dlog_gains (k,)) at one point, through the differentiable rollout.

        Forward mode: the k tangent directions (one per tuned gain) ride along one rollout (vmapped JVPs; the
        primal is computed once). For the few gains tuned here it compiles faster than reverse mode (15 s
        against 26 s, nhh kinematic, 2 gains, measured on a loaded 2-core machine), stores no trajectory and
        runs as fast; ``jax.grad(objective)`` (reverse mode, checkpointed as above) gives the same gradient.
        """
        fn = self._jitted.get("vg")
        if fn is None:
            fn = self._jitted["vg"] = jax.jit(self._value_and_jvp)
        J, g = fn(jnp.asarray(log_gains, self.dtype), jnp.asarray(x0s, self.dtype))
        return float(J), np.asarray(g, float)

    CHUNK = 16  # gain points per batched forward call: one compilation for grids, profiles and tables

    def values(self, log_gains, x0s, plant=None) -> np.ndarray:
        """J at each of the points log_gains (M, k), forward only, in fixed chunks (NaN stays NaN)."""
        pts = np.atleast_2d(np.asarray(log_gains, float))
        key = "values" if plant is None else "values_plant"
        fn = self._jitted.get(key)
        if fn is None:
            fn = self._jitted[key] = jax.jit(jax.vmap(self.__call__, in_axes=(0, None, None)))
        out = []
        for i in range(0, len(pts), self.CHUNK):
            chunk = pts[i : i + self.CHUNK]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], self.CHUNK - len(chunk), axis=0)])
            res = fn(jnp.asarray(pad, self.dtype), jnp.asarray(x0s, self.dtype), plant)
            out.append(np.asarray(res, float)[: len(chunk)])
        return np.concatenate(out) if out else np.zeros(0)


def initial_states(system, n: int, seed: int, spread: float = 0.1, base=None):
    """(n, n_x) initial states: the base x0 with N(0, spread^2) added to every coordinate q."""
    system = get_system(system)
    x0 = np.asarray((base if base is not None else scenario(system)).x0, dtype=float)
    rng = np.random.default_rng(seed)
    xs = np.repeat(x0[None], n, axis=0)
    nq = len(system.q_names)
    xs[:, :nq] += spread * rng.standard_normal((n, nq))
    return jnp.asarray(xs)


def auto_dt(system, keys, x0s, *, mode="kinematic", t_final=10.0, dt_max=1e-2, safety=0.7, span=10.0,
            bounds: Bounds | None = None, base=None, rhs="generated", backend="auto", settings=None,
            log=None) -> float:  # fmt: skip
    """``jaxmm tune --dt auto``: one step for the whole study, the smallest step class
    (:func:`jaxmm.simulate.dt_classes`) that the closed loop's stiffness at the starts ``x0s`` (K, n_x) needs,
    at the base gains and at the first grid's upper corner: every tuned gain at ``span`` (``--grid-span``)
    times its base value, within ``bounds`` as :func:`grid_search` places its axes (the stiffest gains the
    grid explores before widening; the optimiser rarely goes further).

    The objective is differentiated through one fixed step, so it cannot change the step per rollout as
    sweeps do; :func:`validate` warns if a validated gain set is still unresolved at it, and :func:`step_check`
    says how much the objective still moves when the step is halved.
    """
    from ..simulate import dt_classes, finest_class

    system = get_system(system)
    base = base if base is not None else scenario(system)
    keys = tuple(keys)
    bounds = bounds or Bounds.none(keys)
    sim = Simulator(system, t_final=t_final, dt=dt_max, mode=mode, rhs=rhs, backend=backend, settings=settings,
                    log=log)  # fmt: skip
    c = np.log([get_value(base, system, k) for k in keys])
    top = [_axis(float(c[i]), math.log(span), 2, float(bounds.log_lo[i]), float(bounds.log_hi[i]))[-1]
           for i in range(len(keys))]  # fmt: skip
    corner = set_gains(base.gains, keys, np.exp(top).tolist())
    k = 0
    for g in (base.gains, corner):
        lam = sim.stiffness(x0=np.asarray(x0s), gains=g, plant=base.plant, nominal=base.nominal, task=base.task)
        k = max(k, int(np.max(dt_classes(np.atleast_1d(lam), dt_max, safety))))
    return dt_max / 2 ** min(k, finest_class(t_final, dt_max))


# --- stopping rule and one optimiser run --------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StopRule:
    """When an optimiser run stops.

    ``max_iters``: the cap (not the plan). ``rtol``: converged when the best objective improved by at most
    rtol * |J| over the last ``patience`` iterations. ``gtol``: converged when ||dJ/du||_2 <= gtol * |J|
    (the gradient in the optimiser's coordinates u: the log gains, for a bounded gain its chart coordinate,
    so a gain pressed against its bound counts as stationary). ``patience``: None picks 2 for L-BFGS
    (monotone) and 10 for Adam (whose iterates oscillate).
    """

    max_iters: int = 100
    rtol: float = 1e-6
    gtol: float = 1e-5
    patience: int | None = None

    def __post_init__(self):
        if not (isinstance(self.max_iters, int) and self.max_iters > 0):
            raise InputError(f"--iters must be a positive integer, got {self.max_iters!r}")
        for name in ("rtol", "gtol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"--{name} must be a non-negative number, got {v!r}")
        if self.patience is not None and not (isinstance(self.patience, int) and self.patience > 0):
            raise InputError(f"patience must be a positive integer, got {self.patience!r}")

    def patience_for(self, optimizer: str) -> int:
        return self.patience or (2 if optimizer == "lbfgs" else 10)

    def text(self, optimizer: str) -> str:
        p = self.patience_for(optimizer)
        return (f"stop when ||dJ/du|| <= {self.gtol:g} |J| (converged), when the best J improved by at most "
                f"{self.rtol:g} |J| over {p} iterations (converged), when the line search finds no acceptable "
                f"step, or after {self.max_iters} iterations (the cap: not converged)")  # fmt: skip


STATUS_TEXT = {
    "gtol": "converged: the relative gradient ||dJ/du|| / |J| fell to gtol",
    "rtol": "converged: the relative improvement of J over the last iterations fell to rtol",
    "max_iters": "not converged: stopped by the iteration cap (--iters)",
    "linesearch": "not converged: the line search found no step with sufficient decrease",
    "nonfinite": "not converged: the objective or its gradient is not finite",
}
CONVERGED = ("gtol", "rtol")


@dataclasses.dataclass(frozen=True)
class Run:
    """One optimiser run from one start.

    ``log_gains`` (n + 1, k): theta at each iterate (row 0: the start); ``history`` (n + 1,): J there;
    ``grad_norms`` (n + 1,): ||dJ/du||; ``rel_improvement`` (n + 1,): (best J p iterations before - best J)
    / |best J| (NaN where undefined); ``evaluations``: value-and-gradient evaluations (line searches
    included); ``status``: a key of :data:`STATUS_TEXT`; ``message``: the reason in words, with numbers.
    """

    optimizer: str
    start_label: str
    log_gains: np.ndarray
    history: np.ndarray
    grad_norms: np.ndarray
    rel_improvement: np.ndarray
    evaluations: int
    status: str
    message: str
    seconds: float

    @property
    def iterations(self) -> int:
        return len(self.history) - 1

    @property
    def converged(self) -> bool:
        return self.status in CONVERGED

    @property
    def best_index(self) -> int:
        h = np.where(np.isfinite(self.history), self.history, np.inf)
        return int(np.argmin(h))

    @property
    def best_objective(self) -> float:
        return float(self.history[self.best_index])

    def record(self, keys) -> dict:
        return dict(optimizer=self.optimizer, start=self.start_label,
                    start_gains=dict(zip(keys, np.exp(self.log_gains[0]).tolist(), strict=True)),
                    final_gains=dict(zip(keys, np.exp(self.log_gains[self.best_index]).tolist(), strict=True)),
                    iterations=self.iterations, evaluations=self.evaluations, converged=self.converged,
                    status=self.status, stop_reason=self.message, history=self.history,
                    grad_norms=self.grad_norms, rel_improvement=self.rel_improvement, log_gains=self.log_gains,
                    seconds=self.seconds)  # fmt: skip


class _Tracker:
    """The stopping rule applied iterate by iterate (shared by both optimisers)."""

    def __init__(self, stop: StopRule, optimizer: str, scale_floor: float):
        self.stop, self.p = stop, stop.patience_for(optimizer)
        self.floor = scale_floor  # |J| below this counts as this (an objective near 0, e.g. a rate near 0)
        self.hist, self.gn, self.path, self.rel = [], [], [], []
        self.best = []

    def add(self, theta, J, gnorm):
        self.hist.append(J), self.gn.append(gnorm), self.path.append(np.asarray(theta, float))
        b = min(J if math.isfinite(J) else math.inf, self.best[-1] if self.best else math.inf)
        self.best.append(b)
        k = len(self.best) - 1
        if k >= self.p and math.isfinite(b) and math.isfinite(self.best[k - self.p]):
            self.rel.append((self.best[k - self.p] - b) / max(abs(b), self.floor))
        else:
            self.rel.append(math.nan)

    def check(self) -> str | None:
        """The status if the run should stop at the last iterate (the cap is checked by the caller)."""
        J, g = self.hist[-1], self.gn[-1]
        scale = max(abs(J), self.floor)
        if not (math.isfinite(J) and math.isfinite(g)):
            return "nonfinite"
        if g <= self.stop.gtol * scale:
            return "gtol"
        r = self.rel[-1]
        if math.isfinite(r) and r <= self.stop.rtol:
            return "rtol"
        return None

    def message(self, status: str) -> str:
        J, g, r = self.hist[-1], self.gn[-1], self.rel[-1]
        scale = max(abs(J), self.floor) if math.isfinite(J) else math.nan
        n = len(self.hist) - 1
        rel_g = g / scale if scale else math.nan
        nums = (f"after {n} iterations: relative gradient {rel_g:.3g} (gtol {self.stop.gtol:g}), relative "
                f"improvement over the last {self.p} iterations "
                f"{'n/a' if not math.isfinite(r) else f'{r:.3g}'} (rtol {self.stop.rtol:g})")  # fmt: skip
        return f"{STATUS_TEXT[status]} ({nums})"

    def run(self, optimizer, label, status, evaluations, t0) -> Run:
        return Run(optimizer=optimizer, start_label=label, log_gains=np.stack(self.path), history=np.array(self.hist),
                   grad_norms=np.array(self.gn), rel_improvement=np.array(self.rel), evaluations=evaluations,
                   status=status, message=self.message(status), seconds=time.perf_counter() - t0)  # fmt: skip


def minimize(obj: RolloutObjective, x0s, log_gains0, *, optimizer="lbfgs", stop: StopRule | None = None,
             bounds: Bounds | None = None, lr=0.1, lr_halflife=25, max_step=3.0, label="start") -> Run:  # fmt: skip
    """One optimiser run on ``obj`` from ``log_gains0`` (k,), in the chart's coordinates of ``bounds``.

    ``optimizer="lbfgs"``: optax's L-BFGS direction (:func:`optax.scale_by_lbfgs`: memory 10, the first
    step scaled to at most unit length) with a strong-Wolfe line search (c1 = 1e-4, c2 = 0.9: Nocedal &
    Wright's zoom, Algorithms 3.5-3.6, here :func:`scipy.optimize.line_search`), steps capped at
    ``max_step`` in u (a factor e^3 ~ 20 in a gain). ``"adam"``: :func:`optax.adam` with the step size
    ``lr * 2^(-i / lr_halflife)`` (:func:`optax.exponential_decay`); a non-finite objective takes no step,
    returns to the best iterate and halves the step size. Both evaluate J and its gradient with one compiled
    function (:meth:`RolloutObjective.value_and_grad`).

    Why not ``optax.lbfgs`` with its jitted zoom line search: jitting the line search puts the rollout's
    gradient into the compiled step three times (both branches of the line search's ``cond`` and the
    ``value_and_grad_from_state`` cond), which made the compilation 4.4x that of one value-and-gradient (nhh
    kinematic, measured), and a callback may not call back into JAX. The line search here runs in Python on
    the one compiled gradient; it is the algorithm ``optax.scale_by_zoom_linesearch`` implements.
    """
    import optax
    from scipy.optimize import line_search

    stop = stop or StopRule()
    if optimizer not in OPTIMIZERS:
        raise InputError(f"--optimizer: unknown optimizer {optimizer!r}; expected one of {list(OPTIMIZERS)}")
    if not (math.isfinite(lr) and lr > 0):
        raise InputError(f"--lr must be a positive number, got {lr!r}")
    t0 = time.perf_counter()
    k = len(obj.keys)
    chart = Chart.of(bounds, k)
    x0s = jnp.asarray(x0s, obj.dtype)
    cache: dict[bytes, tuple[float, np.ndarray]] = {}
    n_eval = [0]

    def vg_u(u):  # J and dJ/du at u (memoised: the line search asks for f and f' separately)
        u = np.asarray(u, float)
        key = u.tobytes()
        if key not in cache:
            n_eval[0] += 1
            th = np.asarray(chart.theta(u), float)
            J, g = obj.value_and_grad(th, x0s)
            if not (math.isfinite(J) and np.all(np.isfinite(g))):
                J, g = math.inf, np.full(k, np.nan)  # the line search then backtracks (inf fails sufficient decrease)
            cache.clear() if len(cache) > 64 else None
            cache[key] = (J, g * chart.dtheta_du(u))
        return cache[key]

    u = chart.u(np.asarray(log_gains0, float))
    J, g = vg_u(u)
    scale_floor = 1e-12 if not math.isfinite(J) else max(1e-12, 1e-9 * abs(J))
    tr = _Tracker(stop, optimizer, scale_floor)
    tr.add(np.asarray(chart.theta(u)), J, float(np.linalg.norm(g)))
    status = tr.check()
    if optimizer == "lbfgs":
        lb = optax.scale_by_lbfgs(memory_size=10)
        direction = jax.jit(lb.update)
        state = jax.tree.map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), lb.init(jnp.asarray(u)))
    else:
        sched = optax.exponential_decay(lr, transition_steps=lr_halflife, decay_rate=0.5)
        opt = optax.adam(sched)
        update = jax.jit(opt.update)
        state = jax.tree.map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), opt.init(jnp.asarray(u)))
        lr_scale, best_u = 1.0, u
    it = 0
    while status is None and it < stop.max_iters:
        it += 1
        if optimizer == "lbfgs":
            with standard_dtype_promotion():  # optax mixes int32 and int64 indices
                d, state = direction(jnp.asarray(g), state, jnp.asarray(u))
            p = -np.asarray(d, float)
            if not np.all(np.isfinite(p)) or p @ g >= 0:  # not a descent direction: restart from steepest descent
                state = jax.tree.map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), lb.init(jnp.asarray(u)))
                with standard_dtype_promotion():
                    d, state = direction(jnp.asarray(g), state, jnp.asarray(u))
                p = -np.asarray(d, float)
            amax = max_step / max(float(np.max(np.abs(p))), 1e-300)
            with warnings.catch_warnings():  # a failed search is reported as the run's status, not as a warning
                warnings.simplefilter("ignore", RuntimeWarning)  # scipy's LineSearchWarning is one
                alpha, *_ = line_search(lambda v: vg_u(v)[0], lambda v: vg_u(v)[1], u, p, gfk=g, old_fval=J,
                                        c1=1e-4, c2=0.9, amax=amax, maxiter=20)  # fmt: skip
            if alpha is None:
                status = "linesearch"
                it -= 1
                break
            u = u + alpha * p
            J, g = vg_u(u)
        else:
            with standard_dtype_promotion():
                upd, state = update(jnp.asarray(g), state, jnp.asarray(u))
            u_new = u + lr_scale * np.asarray(upd, float)
            J_new, g_new = vg_u(u_new)
            if not math.isfinite(J_new):  # no step: back to the best iterate with half the step size
                lr_scale *= 0.5
                u = best_u
                J, g = vg_u(u)
            else:
                u, J, g = u_new, J_new, g_new
                if J <= min(tr.best):
                    best_u = u
        tr.add(np.asarray(chart.theta(u)), J, float(np.linalg.norm(g)))
        status = tr.check()
        if status == "nonfinite" and optimizer == "adam":
            status = None  # Adam recovers (above); L-BFGS never accepts a non-finite point
    if status is None:
        status = "max_iters"
    return tr.run(optimizer, label, status, n_eval[0], t0)


# --- the grid ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class GridResult:
    """J on a log-spaced grid over the tuned gains.

    ``axes``: per key the log-gain values (increasing; lengths may differ after widening);
    ``objective``: J, shape (len(axes[0]), ..., len(axes[k-1])) (NaN: not finite); ``best_index``;
    ``widened``: [(key, "lower"/"upper", points added)] in order; ``edges``: per key where the best point
    still lies on the grid's edge after widening: "" (inside), "lower", "upper", "lower bound", "upper bound"
    (a bound the user set); ``notes``: what that means, in words.
    """

    keys: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    objective: np.ndarray
    best_index: tuple[int, ...]
    widened: tuple[tuple[str, str, int], ...]
    edges: tuple[str, ...]
    notes: tuple[str, ...]
    evaluations: int

    @property
    def best_log_gains(self) -> np.ndarray:
        return np.array([a[i] for a, i in zip(self.axes, self.best_index, strict=True)])

    @property
    def best(self) -> dict[str, float]:
        return dict(zip(self.keys, np.exp(self.best_log_gains).tolist(), strict=True))

    @property
    def best_objective(self) -> float:
        return float(self.objective[self.best_index])

    @property
    def shape_text(self) -> str:
        return " x ".join(str(len(a)) for a in self.axes)

    def ranked(self, n: int) -> list[tuple[tuple[int, ...], float]]:
        """The n best finite grid points (index, J), best first."""
        flat = np.where(np.isfinite(self.objective), self.objective, np.inf).ravel()
        order = np.argsort(flat, kind="stable")
        out = []
        for i in order[:n]:
            if not math.isfinite(flat[i]):
                break
            out.append((tuple(int(v) for v in np.unravel_index(int(i), self.objective.shape)), float(flat[i])))
        return out

    def point(self, index) -> np.ndarray:
        return np.array([a[i] for a, i in zip(self.axes, index, strict=True)])

    def record(self) -> dict:
        return dict(keys=list(self.keys), values={k: np.exp(a) for k, a in zip(self.keys, self.axes, strict=True)},
                    objective=self.objective, best=self.best, best_objective=self.best_objective,
                    shape=[len(a) for a in self.axes], widened=[list(w) for w in self.widened],
                    edges=dict(zip(self.keys, self.edges, strict=True)), notes=list(self.notes),
                    evaluations=self.evaluations)  # fmt: skip


MAX_GRID_POINTS = 4096


def _axis(c: float, half: float, n: int, lo: float, hi: float) -> np.ndarray:
    """n log values spanning [c - half, c + half] intersected with [lo, hi] (moved inside when disjoint)."""
    a, b = max(c - half, lo), min(c + half, hi)
    if not a < b:  # the base value lies outside the bounds: a window of the same width at the nearer bound
        a, b = (lo, min(lo + 2 * half, hi)) if c < lo else (max(hi - 2 * half, lo), hi)
    return np.linspace(a, b, n)


def grid_search(obj: RolloutObjective, x0s, *, n=5, span=10.0, center=None, bounds: Bounds | None = None,
                widen=3, log=None) -> GridResult:  # fmt: skip
    """J on a grid of n log-spaced points per gain over [c / span, c * span] (c: the base value or ``center``,
    in gain units; intersected with ``bounds``), widened up to ``widen`` times where the best point is on an
    edge: each time the axis gains max(2, n // 2) points beyond that edge (same spacing, clipped to a bound),
    evaluated as one batch. Returns a :class:`GridResult`."""
    if not (isinstance(n, int) and n >= 2):
        raise InputError(f"--grid: points per gain must be an integer >= 2, got {n!r}")
    if not (isinstance(span, (int, float)) and math.isfinite(span) and span > 1):
        raise InputError(f"--grid-span must be a number > 1, got {span!r}")
    if not (isinstance(widen, int) and widen >= 0):
        raise InputError(f"--widen must be a non-negative integer, got {widen!r}")
    k = len(obj.keys)
    if n**k > MAX_GRID_POINTS:
        raise InputError(f"--grid {n} over {k} gains is {n**k} points (more than {MAX_GRID_POINTS}): use fewer grid "
                         "points per gain; the gradient search refines between them")  # fmt: skip
    bounds = bounds or Bounds.none(obj.keys)
    lo, hi = bounds.log_lo, bounds.log_hi
    c = np.asarray(obj.log_gains0() if center is None else np.log(np.asarray(center, float)), float)
    axes = [_axis(float(c[i]), math.log(span), n, float(lo[i]), float(hi[i])) for i in range(k)]

    def evaluate(ax):
        mesh = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, k)
        J = obj.values(mesh, x0s).reshape(tuple(len(a) for a in ax))
        return np.where(np.isfinite(J), J, np.nan)

    J = evaluate(axes)
    n_eval = J.size
    widened = []
    step_add = max(2, n // 2)

    def best_idx(J):
        f = np.where(np.isfinite(J), J, np.inf)
        return tuple(int(v) for v in np.unravel_index(int(np.argmin(f)), J.shape))

    for _ in range(widen):
        idx = best_idx(J)
        if not np.isfinite(J[idx]):
            break
        moved = False
        for i in range(k):
            a = axes[i]
            h = a[1] - a[0] if len(a) > 1 else math.log(span)
            side = "lower" if idx[i] == 0 else "upper" if idx[i] == len(a) - 1 else ""
            if not side or (side == "lower" and a[0] <= lo[i] + 1e-12) or (side == "upper" and a[-1] >= hi[i] - 1e-12):
                continue
            if side == "upper":
                new = np.minimum(a[-1] + h * np.arange(1, step_add + 1), hi[i])
            else:
                new = np.maximum(a[0] - h * np.arange(step_add, 0, -1), lo[i])
            new = np.unique(new)
            new = new[(new > a[-1] + 1e-12) | (new < a[0] - 1e-12)]
            if not new.size:
                continue
            slab_axes = [*axes[:i], new, *axes[i + 1 :]]
            slab = evaluate(slab_axes)
            n_eval += slab.size
            J = np.concatenate([slab, J] if side == "lower" else [J, slab], axis=i)
            axes[i] = np.concatenate([new, a] if side == "lower" else [a, new])
            widened.append((obj.keys[i], side, int(new.size)))
            if log:
                log(f"grid: best point on the {side} edge of {obj.keys[i]}: widened by {new.size} points to "
                    f"{np.exp(axes[i][0]):.4g} .. {np.exp(axes[i][-1]):.4g}")  # fmt: skip
            moved = True
            break  # re-locate the best point before widening another axis
        if not moved:
            break
    idx = best_idx(J)
    edges, notes = [], []
    for i, key in enumerate(obj.keys):
        a = axes[i]
        side = "lower" if idx[i] == 0 else "upper" if idx[i] == len(a) - 1 else ""
        if side == "lower" and a[0] <= lo[i] + 1e-12:
            side = "lower bound"
        elif side == "upper" and a[-1] >= hi[i] - 1e-12:
            side = "upper bound"
        edges.append(side)
        val = _g(float(np.exp(a[idx[i]])))
        if side.endswith("bound"):
            notes.append(f"the grid's best point has {key} = {val} on the {side} you set: the optimum may lie "
                         "beyond it")  # fmt: skip
        elif side:
            times = sum(1 for w in widened if w[0] == key)
            notes.append(f"the grid's best point has {key} = {val} on the grid's {side} edge, after widening it "
                         f"{times} time{'s' if times != 1 else ''} (--widen {widen}): the optimum may lie beyond; "
                         "the gradient search continues from there")  # fmt: skip
    for key, side, m in widened:
        notes.insert(0, f"widened {key} by {m} points at its {side} end (the best point was on that edge)")
    return GridResult(keys=obj.keys, axes=tuple(axes), objective=J, best_index=idx, widened=tuple(widened),
                      edges=tuple(edges), notes=tuple(notes), evaluations=int(n_eval))  # fmt: skip


# --- grid first, then the gradient search from its best points -------------------------------------
@dataclasses.dataclass(frozen=True)
class TuneResult:
    """A tuning run: the grid, the optimiser runs from its best points, and the best point met anywhere.

    ``source``: where ``tuned`` came from ("run i" or "grid"); ``converged`` / ``status`` / ``stop_reason``:
    those of the run whose result is best (of the run started at the best grid point when the grid wins).
    """

    keys: tuple[str, ...]
    optimizer: str
    stop: StopRule
    bounds: Bounds
    base_log_gains: np.ndarray
    base_objective: float
    grid: GridResult
    runs: tuple[Run, ...]
    log_gains: np.ndarray
    objective: float
    source: str
    winner: int
    seconds: float

    @property
    def tuned(self) -> dict[str, float]:
        return dict(zip(self.keys, np.exp(self.log_gains).tolist(), strict=True))

    @property
    def initial(self) -> dict[str, float]:
        return dict(zip(self.keys, np.exp(self.base_log_gains).tolist(), strict=True))

    @property
    def run(self) -> Run | None:
        return self.runs[self.winner] if self.runs else None

    @property
    def converged(self) -> bool:
        return bool(self.run and self.run.converged)

    @property
    def status(self) -> str:
        return self.run.status if self.run else "nonfinite"

    @property
    def stop_reason(self) -> str:
        if not self.run:
            return "no optimiser run: no grid point has a finite objective"
        r = self.run
        text = f"{r.message}; the {OPTIMIZER_NAMES[r.optimizer]} run from {r.start_label}"
        if self.source == "grid":
            text += "; no iterate improved on the grid's best point, which is the result"
        return text


def tune(obj: RolloutObjective, x0s, *, optimizer="lbfgs", starts=3, stop: StopRule | None = None,
         bounds: Bounds | None = None, grid_n=5, grid_span=10.0, widen=3, lr=0.1, log=None) -> TuneResult:  # fmt: skip
    """Grid first (:func:`grid_search`), then :func:`minimize` from the ``starts`` best grid points; the
    result is the best point met (grid point or iterate), so it is never worse than the grid."""
    if not (isinstance(starts, int) and starts >= 1):
        raise InputError(f"--starts must be a positive integer, got {starts!r}")
    stop = stop or StopRule()
    bounds = bounds or Bounds.none(obj.keys)
    t0 = time.perf_counter()
    say = log or (lambda m: None)
    base = np.asarray(obj.log_gains0(), float)
    g = grid_search(obj, x0s, n=grid_n, span=grid_span, bounds=bounds, widen=widen, log=log)
    say(f"grid {g.shape_text} ({g.evaluations} points): best J = {g.best_objective:.6g} at "
        + ", ".join(f"{k} = {v:.4g}" for k, v in g.best.items()))  # fmt: skip
    base_J = float(obj.values(base[None], x0s)[0])
    runs = []
    for rank, (idx, Jg) in enumerate(g.ranked(starts)):
        label = f"grid point #{rank + 1} (" + ", ".join(f"{k} = {np.exp(v):.4g}" for k, v in
                                                         zip(obj.keys, g.point(idx), strict=True)) + ")"  # fmt: skip
        r = minimize(obj, x0s, g.point(idx), optimizer=optimizer, stop=stop, bounds=bounds, lr=lr, label=label)
        say(f"{OPTIMIZER_NAMES[optimizer]} from {label}: J {Jg:.6g} -> {r.best_objective:.6g} in {r.iterations} it. "
            f"({r.evaluations} evaluations, {r.seconds:.1f} s); {STATUS_TEXT[r.status]}")  # fmt: skip
        runs.append(r)
    best_J, best_th, source, winner = g.best_objective, g.best_log_gains, "grid", 0
    for i, r in enumerate(runs):
        if r.best_objective < best_J:
            best_J, best_th, source, winner = r.best_objective, r.log_gains[r.best_index], f"run {i + 1}", i
    return TuneResult(keys=obj.keys, optimizer=optimizer, stop=stop, bounds=bounds, base_log_gains=base,
                      base_objective=base_J, grid=g, runs=tuple(runs), log_gains=np.asarray(best_th, float),
                      objective=float(best_J), source=source, winner=winner,
                      seconds=time.perf_counter() - t0)  # fmt: skip


# --- how flat the optimum is -----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Flatness:
    """The objective's local shape at ``log_gains`` in log-gain space.

    ``hessian`` (k, k): d^2 J / dtheta^2, central differences (step ``h``) of the exact gradient through the
    differentiable rollout; ``eigenvalues`` (ascending) and ``eigenvectors`` (columns); ``gradient`` (k,).
    ``worse``: the relative worsening the ranges refer to. ``quad_range`` (k, 2): per gain, the log-gain
    steps (down, up; down < 0) at which the local quadratic model J + g d + H_ii d^2 / 2 reaches
    J + worse |J|, the other gains fixed (NaN: never, e.g. non-positive curvature); ``profile`` per key
    (theta values, J values) through the point; ``measured_range`` (k, 2): the same steps read off the
    profile (NaN: not reached within it); ``eig_steps`` (k,): along each eigenvector, the step where the
    quadratic model reaches J + worse |J| (inf where the eigenvalue is <= 0).
    """

    keys: tuple[str, ...]
    log_gains: np.ndarray
    objective: float
    gradient: np.ndarray
    hessian: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    worse: float
    h: float
    quad_range: np.ndarray
    profile: tuple[tuple[np.ndarray, np.ndarray], ...]
    measured_range: np.ndarray
    eig_steps: np.ndarray
    profile_lower: tuple[bool, ...]  # the profile reaches a lower J than at the point (not a minimum along it)

    @property
    def positive_definite(self) -> bool:
        return bool(np.all(self.eigenvalues > 0))

    def sentences(self) -> list[str]:
        """The flatness in words a user can act on."""
        pct = int(round(100 * self.worse))
        out = []
        for i, key in enumerate(self.keys):
            name = key.removeprefix("gains.")
            v = float(np.exp(self.log_gains[i]))
            lo, hi = self.measured_range[i]
            qlo, qhi = self.quad_range[i]
            if self.profile_lower[i]:
                out.append(f"{name} = {v:.4g}: the objective is lower elsewhere along {name} (the point is not a "
                           f"minimum in this direction: a bound or the iteration cap stopped the search)")  # fmt: skip
                continue

            def side(d, word):
                return f"{word}{abs(math.expm1(d)) * 100:.0f} %" if math.isfinite(d) else f"{word}(beyond the profile)"

            q = ("" if not (math.isfinite(qlo) and math.isfinite(qhi)) else
                 f"; the Hessian's quadratic model says -{abs(math.expm1(qlo)) * 100:.0f} % / "
                 f"+{math.expm1(qhi) * 100:.0f} %")  # fmt: skip
            rng = (f" ({v * math.exp(lo):.4g} .. {v * math.exp(hi):.4g})"
                   if math.isfinite(lo) and math.isfinite(hi) else "")  # fmt: skip
            out.append(f"{name} can vary by {side(lo, '-')} / {side(hi, '+')}{rng} for a {pct} % worse objective, "
                       f"the other gains fixed (measured along the profile{q})")  # fmt: skip
        k = len(self.keys)
        if k >= 2 and self.positive_definite:
            lam, V = self.eigenvalues, self.eigenvectors

            def combo(v, t):
                parts = []
                for j, key in enumerate(self.keys):
                    f = math.exp(abs(v[j] * t))
                    if f >= 1.005:
                        parts.append(f"{key.removeprefix('gains.')} {'x' if v[j] * t > 0 else '/'} {f:.3g}")
                return " with ".join(parts) if parts else "no visible change"

            t_flat, t_stiff = self.eig_steps[0], self.eig_steps[-1]
            out.append(f"Flattest direction: {combo(V[:, 0], t_flat)} (or the inverse) costs {pct} %; stiffest: "
                       f"{combo(V[:, -1], t_stiff)} already costs {pct} %. The objective is "
                       f"{lam[-1] / lam[0]:.3g} times more curved along the stiffest direction than along the "
                       "flattest (Hessian eigenvalues in log-gain space "
                       + ", ".join(f"{x:.3g}" for x in lam) + ").")  # fmt: skip
        elif k >= 2:
            out.append("The Hessian in log-gain space is not positive definite (eigenvalues "
                       + ", ".join(f"{x:.3g}" for x in self.eigenvalues)
                       + "): the point is not a strict local minimum (a bound, the cap, or a flat valley)."
                       )  # fmt: skip
        return out

    def record(self) -> dict:
        gains = dict(zip(self.keys, np.exp(self.log_gains).tolist(), strict=True))
        return dict(log_gains=self.log_gains, gains=gains, objective=self.objective, gradient=self.gradient,
                    hessian_log_space=self.hessian, eigenvalues=self.eigenvalues, eigenvectors=self.eigenvectors,
                    positive_definite=self.positive_definite,
                    worse=self.worse, fd_step=self.h,
                    ranges={k: dict(quadratic_factor=np.exp(self.quad_range[i]).tolist(),
                                    measured_factor=np.exp(self.measured_range[i]).tolist(),
                                    not_a_minimum_along=self.profile_lower[i])
                            for i, k in enumerate(self.keys)},
                    profiles={k: dict(gain=np.exp(p[0]), objective=p[1]) for k, p in zip(self.keys, self.profile,
                                                                                        strict=True)},
                    eigen_steps=self.eig_steps, sentences=self.sentences())  # fmt: skip


def _crossing(t, J, level, side) -> float:
    """The log-step from 0 along the profile (t increasing, t = 0 at the point) where J first reaches level
    (linear interpolation); NaN if it does not within the profile."""
    i0 = int(np.argmin(np.abs(t)))
    rng = range(i0, len(t) - 1) if side > 0 else range(i0, 0, -1)
    for i in rng:
        j = i + 1 if side > 0 else i - 1
        if not np.isfinite(J[j]) or J[j] >= level:
            if not np.isfinite(J[j]) or not np.isfinite(J[i]) or J[j] == J[i]:
                return float(t[j])
            return float(t[i] + (level - J[i]) / (J[j] - J[i]) * (t[j] - t[i]))
    return math.nan


def _quad_step(g, H, target, side) -> float:
    """The step d (sign ``side``) where g d + H d^2 / 2 = target > 0 (NaN if none)."""
    if H <= 0:
        if g * side > 0:
            return target / (g * side) * side
        return math.nan
    disc = g * g + 2 * H * target
    return (-g + side * math.sqrt(disc)) / H


def flatness(obj: RolloutObjective, x0s, log_gains, *, worse=0.05, h=1e-3, profile_factor=4.0,
             profile_n=41) -> Flatness:  # fmt: skip
    """The Hessian of J in log-gain space at ``log_gains`` (central differences of the exact gradient, 2k
    gradient evaluations) and the objective along each gain through the point (``profile_n`` points from
    gain / profile_factor to gain * profile_factor, batched forward calls)."""
    profile_half = math.log(profile_factor)
    th = np.asarray(log_gains, float)
    k = th.size
    x0s = jnp.asarray(x0s, obj.dtype)
    J, g = obj.value_and_grad(th, x0s)
    H = np.zeros((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        H[:, i] = (obj.value_and_grad(th + e, x0s)[1] - obj.value_and_grad(th - e, x0s)[1]) / (2 * h)
    H = 0.5 * (H + H.T)
    lam, V = np.linalg.eigh(H)
    target = worse * abs(J)
    quad = np.array([[_quad_step(g[i], H[i, i], target, -1), _quad_step(g[i], H[i, i], target, +1)] for i in range(k)])
    t = np.linspace(-profile_half, profile_half, profile_n)
    t = np.unique(np.concatenate([t, [0.0]]))
    pts = np.concatenate([th[None] + np.outer(t, np.eye(k)[i]) for i in range(k)])
    vals = obj.values(pts, x0s).reshape(k, len(t))
    level = J + target
    meas, lower, prof = np.zeros((k, 2)), [], []
    for i in range(k):
        Ji = vals[i]
        prof.append((th[i] + t, Ji))
        meas[i] = (_crossing(t, Ji, level, -1), _crossing(t, Ji, level, +1))
        lower.append(bool(np.nanmin(Ji) < J - 1e-9 * abs(J)))
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.where(lam > 0, np.sqrt(2 * target / np.where(lam > 0, lam, 1.0)), np.inf)
    return Flatness(keys=obj.keys, log_gains=th, objective=J, gradient=g, hessian=H, eigenvalues=lam,
                    eigenvectors=V, worse=worse, h=h, quad_range=quad, profile=tuple(prof), measured_range=meas,
                    eig_steps=steps, profile_lower=tuple(lower))  # fmt: skip


# --- validation, model mismatch, trajectories ----------------------------------------------------------
def conditions_met(system, mode, gains, kmax: float | None) -> list[dict]:
    """Each sufficient condition of the paper that applies in ``mode``: its text and whether ``gains`` meet it
    (None: unknown, e.g. K2 without Kmax). ``kmax``: sup ||K_l|| along the runs (K2's bound)."""
    out = []
    for c in theory_conditions(get_system(system).name, mode).values():
        ok = c.holds(gains, kmax)
        text = c.text if not c.needs_kmax else f"{c.text} (Kmax^2/2 = {c.bound(kmax):.4g})"
        out.append(dict(condition=text, holds=ok, value=c.scalar(gains)))
    return out


def _simulator(obj: RolloutObjective, save_dt=None) -> Simulator:
    """A Simulator with the objective's step, mode and right-hand side. It does not warn about numerics itself:
    :func:`validate` and :func:`mismatch` warn once per gain set, naming it (the trajectories' flags are drawn)."""
    return Simulator(obj.system, t_final=obj.t_final, dt=obj.dt, mode=obj.mode,
                     save_dt=save_dt or obj.t_final / 200, summary=SummaryConfig(tol=obj.tol), rhs=obj.rhs,
                     backend=obj.backend, settings=obj.settings, log=None, warn_numerics=False)  # fmt: skip


def validate(obj: RolloutObjective, gain_sets: dict, x0s, *, x_train=None, save_dt=None):
    """Simulator rollouts of each named gain set (``{name: {key: value}}``) from held-out x0s (K, n_x).

    Returns (table, traces). ``table[name]``: the objective on x0s (and on ``x_train`` if given), per
    subsystem (platform, arm) the mean and max final error, the max peak error, the mean and max settling
    time (last time above tol), the smallest convergence rate, the peak torque per input (max over starts),
    the outcome counts, the largest |lambda dt| RK4 met, sup ||K_l|| (or ||J||) met, the paper's conditions met
    and ``numerics`` (:func:`jaxmm.simulate.numerics_message`: None, or what is numerically unresolved or
    non-finite, also warned as a NumericsWarning naming the gain set). ``traces[name]`` = (t, errors
    (K, n_t, 2)).
    """
    sim = _simulator(obj, save_dt)
    sc = obj.base
    names = list(gain_sets)
    pts = np.array([[np.log(gain_sets[n][k]) for k in obj.keys] for n in names])
    J_val = obj.values(pts, x0s)
    J_train = obj.values(pts, x_train) if x_train is not None else None

    @jax.jit
    def errs(xs, g):
        def one(x):
            return obj.field(x, (g, sc.plant, sc.nominal, sc.task))[1].errors

        return jax.vmap(jax.vmap(one))(xs)

    table, traces = {}, {}
    for i, name in enumerate(names):
        vals = gain_sets[name]
        g = set_gains(sc.gains, obj.keys, [vals[k] for k in obj.keys])
        res = sim.run(x0=np.asarray(x0s), gains=g, plant=sc.plant, nominal=sc.nominal, task=sc.task)
        s = res.summary
        codes = np.asarray(s["outcome"]).ravel()
        kl = np.asarray(s["max_kl_norm"], float)
        kmax = float(np.nanmax(kl)) if np.isfinite(kl).any() else None
        table[name] = dict(
            gains=dict(vals), objective=float(J_val[i]),
            objective_train=None if J_train is None else float(J_train[i]),
            final_error_mean=np.mean(s["final_error"], axis=0).tolist(),
            final_error_max=np.max(s["final_error"], axis=0).tolist(),
            peak_error_max=np.max(s["peak_error"], axis=0).tolist(),
            settling_time_mean=np.mean(s["settling_time"], axis=0).tolist(),
            settling_time_max=np.max(s["settling_time"], axis=0).tolist(),
            rate_min=np.min(s["rate"], axis=0).tolist(),
            peak_tau_max=np.max(s["peak_tau"], axis=0).tolist(),
            outcomes={outcome_name(c): int(np.sum(codes == c)) for c in np.unique(codes)},
            max_lam_dt=float(np.max(s["max_lam_dt"])),
            kmax=kmax, conditions=conditions_met(obj.system, obj.mode, g, kmax),
            numerics=numerics_message(res),
        )  # fmt: skip
        if table[name]["numerics"]:  # once per gain set, naming it
            warnings.warn(NumericsWarning(f"{name} gains: {table[name]['numerics']}"), stacklevel=2)
        traces[name] = (res.t, np.asarray(errs(jnp.asarray(res.state), g)))
    return table, traces


def stiffness_note(obj: RolloutObjective, gains: dict) -> str:
    """ " (|lambda dt| = X at these gains, beyond RK4's bound 2.78)" where the step is too coarse for ``gains``, else
    "" (why an objective came out NaN)."""
    from ..summaries import RK4_STABILITY_BOUND

    sc = obj.base
    g = set_gains(sc.gains, obj.keys, [gains[k] for k in obj.keys])
    lam = float(np.max(_simulator(obj).stiffness(x0=sc.x0, gains=g, plant=sc.plant, nominal=sc.nominal, task=sc.task)))
    if lam * obj.dt > RK4_STABILITY_BOUND:
        return (f" (|lambda dt| = {lam * obj.dt:.3g} at the paper gains, beyond RK4's stability bound "
                f"{RK4_STABILITY_BOUND}: dt <= {0.7 * RK4_STABILITY_BOUND / lam:.2g} resolves them)")  # fmt: skip
    return ""


STEP_CHANGE_WARN = 0.005  # relative change of J at dt / 2 above which the result depends on the step
LAM_DT_WARN = 1.0  # |lambda dt| above which RK4's error is no longer small (its stability bound is 2.78)


@dataclasses.dataclass(frozen=True)
class StepCheck:
    """The objective of each gain set at the tuning step dt and at dt / 2 (same starts): how much the
    result depends on the integration step. ``objective`` / ``half_step``: {name: J}."""

    dt: float
    objective: dict
    half_step: dict
    mode: str = "dynamic"

    def change(self, name) -> float:
        """(J(dt / 2) - J(dt)) / |J(dt)|."""
        return (self.half_step[name] - self.objective[name]) / abs(self.objective[name])

    def sentences(self, max_lam_dt: dict | None = None) -> list[str]:
        out = []
        for name in self.objective:
            lam = "" if not max_lam_dt or name not in max_lam_dt else f"; RK4 met |lambda dt| = {max_lam_dt[name]:.3g}"
            out.append(f"{name}: J changes by {100 * self.change(name):+.3g} % when the step is halved "
                       f"(dt = {self.dt:.4g} -> {self.dt / 2:.4g} s{lam})")  # fmt: skip
        out += self.warnings(max_lam_dt)
        return out

    def warnings(self, max_lam_dt: dict | None = None) -> list[str]:
        """What a user must know before trusting the tuned gains: the objective moves with the step by more
        than :data:`STEP_CHANGE_WARN`, or RK4 runs the tuned gains beyond |lambda dt| = :data:`LAM_DT_WARN`,
        where its error is no longer small (an optimum there may be set by the integrator, not the loop)."""
        out = []
        worst = max(abs(self.change(n)) for n in self.objective) if self.objective else 0.0
        lam = (max_lam_dt or {}).get("tuned", 0.0)
        if worst > STEP_CHANGE_WARN:
            out.append(f"The objective changes by up to {100 * worst:.3g} % when the step is halved: rerun with a "
                       "smaller --dt before relying on the tuned gains.")  # fmt: skip
        if lam > LAM_DT_WARN:
            why = ("in kinematic mode nothing penalises large gains; bound them (--bounds), tune in dynamic mode with "
                   "the torque penalty, or shorten --dt and compare" if self.mode == "kinematic" else
                   "bound the gains (--bounds), raise the torque penalty, or shorten --dt and compare")  # fmt: skip
            out.append(f"At the tuned gains RK4 meets |lambda dt| = {lam:.3g} (> {LAM_DT_WARN:g}; stable to 2.78, but "
                       f"no longer accurate): the optimum may be set by the integrator's error rather than by the "
                       f"loop; {why}.")  # fmt: skip
        return out

    def record(self, max_lam_dt: dict | None = None) -> dict:
        return dict(dt=self.dt, half_step_dt=self.dt / 2, objective=self.objective,
                    objective_half_step=self.half_step, change={n: self.change(n) for n in self.objective},
                    sentences=self.sentences(max_lam_dt), warnings=self.warnings(max_lam_dt))  # fmt: skip


def step_check(obj: RolloutObjective, gain_sets: dict, x0s) -> StepCheck:
    """J of each gain set at obj.dt and at obj.dt / 2 (a second objective with the same field definition)."""
    half = RolloutObjective(obj.system, obj.keys, mode=obj.mode, t_final=obj.t_final, dt=obj.dt / 2,
                            objective=obj.objective, error_weights=obj.error_weights, time_weight=obj.time_weight,
                            tol=obj.tol, soft_width=obj.soft_width, tail_start=obj.tail_start,
                            torque_weight=obj.torque_weight, tau_max=obj.tau_max, base=obj.base, rhs=obj.rhs,
                            backend=obj.backend, settings=obj.settings, log=obj.log)  # fmt: skip
    names = list(gain_sets)
    pts = np.array([[np.log(gain_sets[n][k]) for k in obj.keys] for n in names])
    a, b = obj.values(pts, x0s), half.values(pts, x0s)
    return StepCheck(obj.dt, {n: float(v) for n, v in zip(names, a, strict=True)},
                     {n: float(v) for n, v in zip(names, b, strict=True)}, obj.mode)  # fmt: skip


def mass_keys(system) -> tuple[str, ...]:
    """The plant's mass and inertia parameters (m_p, I_p, m1, ..., I1 / I_w): what a mismatch scales."""
    names = [f.name for f in dataclasses.fields(get_system(system).Params)]
    return tuple(n for n in names if n[0] in "mI" and (n[1:2] == "_" or n[1:2].isdigit()))


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """Gain sets under plant/nominal mismatch: the plant's ``keys`` scaled by each factor, the controller's
    nominal model kept. ``objective[name]`` (F,): J at each factor; ``nominal_objective[name]``: J without
    mismatch; ``outcomes[name]``: per factor the outcome counts; ``skipped``: why nothing was computed;
    ``numerics[name]``: :func:`jaxmm.simulate.numerics_message` of its mismatched rollouts (None: resolved)."""

    factors: tuple[float, ...]
    keys: tuple[str, ...]
    objective: dict
    nominal_objective: dict
    outcomes: dict
    skipped: str = ""
    numerics: dict = dataclasses.field(default_factory=dict)

    def degradation(self, name) -> np.ndarray:
        """(J_mismatch - J_nominal) / |J_nominal| per factor."""
        j0 = self.nominal_objective[name]
        return (np.asarray(self.objective[name]) - j0) / abs(j0)

    def sentences(self) -> list[str]:
        if self.skipped:
            return [self.skipped]
        out = []
        for name in self.objective:
            d = self.degradation(name)
            parts = [f"x{f:g}: {100 * v:+.1f} %" for f, v in zip(self.factors, d, strict=True)]
            out.append(f"{name}: the objective changes by " + ", ".join(parts) + " with the plant's masses and "
                       "inertias scaled (nominal model kept)")  # fmt: skip
        return out

    def record(self) -> dict:
        return dict(factors=list(self.factors), scaled_plant_parameters=list(self.keys), skipped=self.skipped,
                    objective=self.objective, nominal_objective=self.nominal_objective, outcomes=self.outcomes,
                    numerics=self.numerics,
                    degradation={n: self.degradation(n) for n in self.objective} if not self.skipped else {},
                    sentences=self.sentences())  # fmt: skip


def mismatch(obj: RolloutObjective, gain_sets: dict, x0s, factors=(0.8, 1.25)) -> Mismatch:
    """Each gain set under plant/nominal mismatch (the plant's masses and inertias times each factor, the
    controller's nominal model unchanged), on x0s: the objective (one mismatched field, plants batched) and
    the outcomes (Simulator rollouts; a NumericsWarning per gain set whose mismatched rollouts are numerically
    unresolved or non-finite)."""
    factors = tuple(float(f) for f in factors)
    keys = mass_keys(obj.system)
    if not factors:
        return Mismatch((), keys, {}, {}, {}, skipped="no mismatch factors given")
    if obj.mode == "kinematic":
        why = ("kinematic mode: the velocities are imposed, so the plant's masses and inertias do not enter; "
               "robustness to mass mismatch needs --mode dynamic")  # fmt: skip
        return Mismatch(factors, keys, {}, {}, {}, skipped=why)
    sc = obj.base
    plants = [dataclasses.replace(sc.plant, **{k: getattr(sc.plant, k) * f for k in keys}) for f in factors]
    mm = obj.with_base(sc, exact_model=False)  # one field for every plant, passed as an argument
    names = list(gain_sets)
    pts = np.array([[np.log(gain_sets[n][k]) for k in obj.keys] for n in names])
    J = np.stack([mm.values(pts, x0s, plant=jax.tree.map(lambda a: jnp.asarray(a, obj.dtype), p)) for p in plants],
                 axis=1)  # fmt: skip
    J0 = obj.values(pts, x0s)
    sim = _simulator(obj)
    outs, numerics = {}, {}
    for name in names:
        g = set_gains(sc.gains, obj.keys, [gain_sets[name][k] for k in obj.keys])
        res = sim.run(**_grid_args(x0s, plants), gains=g, nominal=sc.nominal, task=sc.task)
        codes = np.asarray(res.summary["outcome"]).reshape(len(plants), -1)
        outs[name] = [{outcome_name(c): int(np.sum(row == c)) for c in np.unique(row)} for row in codes]
        numerics[name] = numerics_message(res)
        if numerics[name]:  # once per gain set, naming it (rollout f K + k: factor f, start k)
            xs = ", x".join(f"{f:g}" for f in factors)
            warnings.warn(NumericsWarning(f"{name} gains under plant mismatch (x{xs}; rollout f * {len(x0s)} + k is "
                                          f"factor f, start k): {numerics[name]}"), stacklevel=2)  # fmt: skip
    return Mismatch(factors, keys, {n: J[i] for i, n in enumerate(names)}, {n: float(J0[i]) for i, n in
                                                                              enumerate(names)}, outs,
                    numerics=numerics)  # fmt: skip


def _grid_args(x0s, plants) -> dict:
    """x0 and plant batched as an outer product, plant-major: (F * K) rollouts."""
    xs = np.asarray(x0s)
    K = len(xs)
    return dict(x0=np.tile(xs, (len(plants), 1)), plant=stack([p for p in plants for _ in range(K)]))


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One saved rollout, as the simulate figures draw it: ``t`` (n,), ``state`` (n, n_x), ``tau`` (n, n_tau),
    ``signals`` (the system's error signals, each (n,) or (n, k)), ``desired_xy`` (m, 2) of the platform path;
    ``flags``: {flag words: first time raised, s}, as ``run.json``'s ``first_flag_times`` (the figures mark them).
    """

    gains: dict
    t: np.ndarray
    state: np.ndarray
    tau: np.ndarray
    signals: dict
    desired_xy: np.ndarray
    flags: dict = dataclasses.field(default_factory=dict)


def trajectories(obj: RolloutObjective, gain_sets: dict, x0=None, *, n_save=400) -> dict[str, Trajectory]:
    """Each named gain set from the same start ``x0`` (default: the base scenario's), ``n_save`` samples."""
    sim = _simulator(obj, obj.t_final / n_save)
    sc = obj.base
    x0 = np.asarray(sc.x0 if x0 is None else x0, float)
    out = {}
    for name, vals in gain_sets.items():
        g = set_gains(sc.gains, obj.keys, [vals[k] for k in obj.keys])
        res = sim.run(x0=x0, gains=g, plant=sc.plant, nominal=sc.nominal, task=sc.task)
        sig = sim.signals(res)
        s = np.asarray(sig["s_platform"], float)
        s = s[np.isfinite(s)]
        a, b = (float(s.min()), float(s.max())) if s.size else (0.0, 1.0)
        pad = 0.1 * max(b - a, 0.5)
        xy = np.asarray(jax.vmap(sc.task.platform_path.position)(jnp.linspace(a - pad, b + pad, 200)))
        first = np.asarray(res.diagnostics.first_step).ravel()  # per flag, in bit order; -1: never raised
        flags = {w: int(k) * res.dt for w, k in zip(FLAG_NAMES.values(), first, strict=True) if k >= 0}
        out[name] = Trajectory(dict(vals), np.asarray(res.t), np.asarray(res.state), np.asarray(res.tau), sig, xy,
                               flags)  # fmt: skip
    return out


@dataclasses.dataclass(frozen=True)
class Study:
    """Everything one tuning run produced, for ``tune.json`` and the report (:mod:`jaxmm.report.tuning`).

    ``config``: what was run (system, mode, keys, horizon, step, starts, seeds, command, right-hand side, ...);
    ``objective``: :meth:`RolloutObjective.describe`; ``result``: the :class:`TuneResult`; ``flatness``;
    ``validation`` / ``traces``: :func:`validate`'s; ``mismatch``; ``trajectories``: paper vs tuned from the
    base start (:func:`trajectories`); ``gain_sets``: {name: {key: value}} of the compared gain sets;
    ``step_check``: :func:`step_check`'s; ``warnings``: what else the user must know (the numerics warnings of
    :func:`validate` and :func:`mismatch`, a paper objective that is not finite).
    """

    config: dict
    objective: dict
    result: TuneResult
    flatness: Flatness | None
    validation: dict
    traces: dict
    mismatch: Mismatch
    trajectories: dict
    gain_sets: dict
    step_check: StepCheck | None = None
    warnings: tuple[str, ...] = ()

    def max_lam_dt(self) -> dict:
        return {n: row["max_lam_dt"] for n, row in self.validation.items()}

    def all_warnings(self) -> list[str]:
        """Every warning of the study: :attr:`warnings`, then the step check's."""
        step = self.step_check.warnings(self.max_lam_dt()) if self.step_check is not None else []
        return list(self.warnings) + step

    def headline(self) -> str:
        """One line: the objective of the base (paper) gains, the tuned gains and the grid's best point."""
        r = self.result
        return (f"J: {r.base_objective:.6g} (paper) -> {r.objective:.6g} (tuned, from {r.source}); grid best "
                f"{r.grid.best_objective:.6g} ({r.grid.shape_text} points"
                + (f", widened {len(r.grid.widened)} times" if r.grid.widened else "") + ")")  # fmt: skip

    def stop_line(self) -> str:
        """Whether the search converged and why it stopped (starts with "converged" or "NOT CONVERGED")."""
        r = self.result
        return ("" if r.converged else "NOT CONVERGED: ") + r.stop_reason

    def record(self) -> dict:
        r = self.result
        return dict(
            **self.config,
            objective=self.objective,
            headline=self.headline(),
            converged=r.converged,
            status=r.status,
            stop_reason=r.stop_reason,
            stop_rule=dict(
                dataclasses.asdict(r.stop), patience=r.stop.patience_for(r.optimizer), text=r.stop.text(r.optimizer)
            ),  # fmt: skip
            optimizer=r.optimizer,
            bounds={
                k: [r.bounds.lo[i], r.bounds.hi[i] if math.isfinite(r.bounds.hi[i]) else None]
                for i, k in enumerate(r.keys)
            },  # fmt: skip
            initial_gains=r.initial,
            initial_objective=r.base_objective,
            tuned_gains=r.tuned,
            tuned_objective=r.objective,
            tuned_from=r.source,
            grid=r.grid.record(),
            runs=[run.record(r.keys) for run in r.runs],
            tune_seconds=r.seconds,
            flatness=None if self.flatness is None else self.flatness.record(),
            validation=self.validation,
            mismatch=self.mismatch.record(),
            step_check=None if self.step_check is None else self.step_check.record(self.max_lam_dt()),
            warnings=self.all_warnings(),
        )


__all__ = [
    "OBJECTIVES", "OPTIMIZERS", "Bounds", "Chart", "Flatness", "GridResult", "Mismatch", "RolloutObjective", "Run",
    "StepCheck", "StopRule", "Study", "Trajectory", "TuneResult", "auto_dt", "check_keys", "conditions_met",
    "flatness", "grid_search", "initial_states", "mass_keys", "minimize", "mismatch", "parse_bounds", "step_check",
    "trajectories", "tune", "validate",
]  # fmt: skip
