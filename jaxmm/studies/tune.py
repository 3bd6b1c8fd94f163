"""Gain tuning by gradient descent through differentiable closed-loop rollouts.

:class:`RolloutObjective`, :func:`tune`, :func:`grid_search` and :func:`validate`
compute; ``jaxmm tune`` (:mod:`jaxmm.cli.tune`) writes ``DIR/tune.json`` and the
figures (:mod:`jaxmm.report.studies`).

The objective is a pure function of the log of the tuned gains (named by
their override keys, ``"gains.k3"``, ``"gains.K2"``, ``"gains.Lambda_1"``),
so the gains stay positive, and of a batch of initial states. Each rollout
integrates the closed loop with the project's RK4 step in ``lax.scan``; the
cost integrand is carried as an extra state of the same RK4 integration (so
the cost is integrated to the same order as the motion):

    J = mean over x0 of  int_0^T (1 + a t) sum_i w_i e_i(t)^2 dt
                       + rho int_0^T sum_j relu(|tau_j| - tau_max)^2 dt   (``ise_torque`` only)

with e = StepInfo.errors = (platform ||(l, theta~)||, arm error norm).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..fields import build_field
from ..integrate import rk4_step
from ..keys import parse_key
from ..outcomes import outcome_name
from ..runtime import Settings
from ..scenarios import get_value, scenario, set_gains
from ..simulate import Simulator, same_values, step_plan
from ..systems import MODES, get_system

OBJECTIVES = ("ise", "ise_torque")


# --- gain parameterisation ----------------------------------------------------------------
def check_keys(system, keys) -> tuple[str, ...]:
    """Validate tuned-gain override keys for ``system`` (scalar gains, or one diagonal entry of Lambda);
    returns them as a tuple (InputError naming a bad one)."""
    system = get_system(system)
    base = scenario(system)
    keys = tuple(k.strip() for k in keys)
    if not keys:
        raise InputError("--gains: expected at least one gain key, e.g. gains.k3,gains.K2")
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


# --- the differentiable objective ---------------------------------------------------------
def _block_len(n_steps: int) -> int:
    return max(1, int(round(math.sqrt(n_steps))))


class RolloutObjective:
    """``J(log_gains, x0s)``: the rollout cost averaged over a batch of initial states.

    Args:
      system: "nhh" / "nhnh" (or a System); keys: tuned gain keys (see :func:`check_keys`).
      mode: "kinematic" or "dynamic"; t_final, dt: horizon and largest RK4 step
        (the step used is t_final / ceil(t_final / dt)).
      objective: "ise" or "ise_torque"; tau_max, torque_weight: the torque
        penalty rho int sum relu(|tau| - tau_max)^2 dt (zero in kinematic mode,
        where tau = 0); error_weights: (w_platform, w_arm); time_weight: a in
        the weight (1 + a t).
      block: steps per checkpointed block (default ~sqrt(n_steps)).
      base: a Scenario supplying the untuned gains, plant, nominal and task (default: paper).
      rhs, backend, settings: the right-hand side (default: the generated closed form; gradients
        through its C kernel are those of its generated JAX form), as for :class:`jaxmm.Simulator`.

    Memory. The rollout is a scan over ``n_blocks`` blocks, each a
    ``jax.checkpoint``-ed inner scan of ``block`` steps. Reverse mode stores
    only the state at each block boundary (n_blocks states) and, while
    differentiating one block, recomputes and stores its ``block`` steps'
    residuals: memory scales with (n_blocks + block) * (per-step residuals) *
    (number of initial states), i.e. ~2 sqrt(n_steps) per rollout with the
    default block, instead of n_steps; the price is one extra forward pass.
    Steps past ``n_steps`` in the last block are masked out (the horizon is exact).
    """

    def __init__(self, system, keys, *, mode="kinematic", t_final=10.0, dt=0.01, objective="ise", tau_max=10.0,
                 torque_weight=1.0, error_weights=(1.0, 1.0), time_weight=0.0, block=None, base=None,
                 rhs="generated", backend="auto", settings=None, log=None):  # fmt: skip
        self.system = get_system(system)
        self.keys = check_keys(self.system, keys)
        if mode not in MODES:
            raise InputError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
        if objective not in OBJECTIVES:
            raise InputError(f"unknown objective {objective!r}; expected one of {list(OBJECTIVES)}")
        for name, val in (("t_final", t_final), ("dt", dt)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"{name} must be a positive number, got {val!r}")
        if objective == "ise_torque" and not (math.isfinite(tau_max) and tau_max >= 0):
            raise InputError(f"tau_max must be a non-negative number, got {tau_max!r}")
        self.mode, self.objective = mode, objective
        self.tau_max, self.torque_weight = float(tau_max), float(torque_weight)
        self.error_weights, self.time_weight = tuple(float(w) for w in error_weights), float(time_weight)
        self.t_final = float(t_final)
        self.n_steps, self.dt, _ = step_plan(self.t_final, dt, None)  # InputError beyond int32 steps
        self.block = int(block) if block else _block_len(self.n_steps)
        self.n_blocks = -(-self.n_steps // self.block)
        self.base = base if base is not None else scenario(self.system)
        self.rhs, self.backend, self.settings = rhs, backend, settings or Settings()
        sc = self.base
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
        cast = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
        self.field = build_field(self.system, rhs, mode=mode, coriolis="christoffel", correction=True,
                                 exact_model=same_values(sc.plant, sc.nominal),
                                 example=cast((sc.x0, (sc.gains, sc.plant, sc.nominal, sc.task))),
                                 backend=backend, settings=self.settings, log=log)  # fmt: skip

    # parameterisation
    def log_gains0(self):
        """log of the base scenario's values of the tuned gains."""
        return jnp.log(jnp.array([get_value(self.base, self.system, k) for k in self.keys]))

    def gains(self, log_gains):
        return set_gains(self.base.gains, self.keys, jnp.exp(jnp.asarray(log_gains)))

    def gains_dict(self, log_gains) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.keys, np.exp(np.asarray(log_gains)), strict=True)}

    # cost
    def _integrand(self, t, info):
        w = jnp.asarray(self.error_weights, info.errors.dtype)
        c = (1.0 + self.time_weight * t) * jnp.sum(w * info.errors**2)
        if self.objective == "ise_torque":
            c = c + self.torque_weight * jnp.sum(jax.nn.relu(jnp.abs(info.tau) - self.tau_max) ** 2)
        return c

    def single(self, log_gains, x0):
        """The cost of one rollout from x0 (n_x,)."""
        sys_, sc, mode = self.system, self.base, self.mode
        g = self.gains(log_gains)
        dt = jnp.asarray(self.dt, x0.dtype)
        n = sys_.n_x

        def f(z):  # z = (x, t, J): state, time, accumulated cost
            xdot, info = self.field(z[:n], (g, sc.plant, sc.nominal, sc.task))
            one = jnp.ones((1,), z.dtype)
            return jnp.concatenate([xdot, one, self._integrand(z[n], info)[None]]), info

        def step(carry, _):
            z, k = carry
            z_new, _ = rk4_step(f, z, dt)
            z = jnp.where(k < self.n_steps, z_new, z)
            return (z, k + 1), None

        @jax.checkpoint
        def block(carry, _):
            carry, _ = jax.lax.scan(step, carry, None, length=self.block)
            return carry, None

        x = sys_.initial_state(x0, g, sc.nominal, sc.task, mode)
        z0 = jnp.concatenate([x, jnp.zeros((2,), x.dtype)])
        (zT, _), _ = jax.lax.scan(block, (z0, jnp.array(0, jnp.int32)), None, length=self.n_blocks)
        return zT[-1]

    def per_init(self, log_gains, x0s):
        return jax.vmap(self.single, in_axes=(None, 0))(log_gains, x0s)

    def __call__(self, log_gains, x0s):
        """Mean rollout cost over x0s (K, n_x)."""
        return jnp.mean(self.per_init(log_gains, x0s))


def initial_states(system, n: int, seed: int, spread: float = 0.1, base=None):
    """(n, n_x) initial states: the base x0 with N(0, spread^2) added to every coordinate q."""
    system = get_system(system)
    x0 = np.asarray((base if base is not None else scenario(system)).x0, dtype=float)
    rng = np.random.default_rng(seed)
    xs = np.repeat(x0[None], n, axis=0)
    nq = len(system.q_names)
    xs[:, :nq] += spread * rng.standard_normal((n, nq))
    return jnp.asarray(xs)


def auto_dt(system, keys, x0s, *, mode="kinematic", t_final=10.0, dt_max=1e-2, safety=0.7, span=10.0, base=None,
            rhs="generated", backend="auto", settings=None, log=None) -> float:  # fmt: skip
    """``jaxmm tune --dt auto``: one step for the whole study, the smallest step class
    (:func:`jaxmm.simulate.dt_classes`) that the closed loop's stiffness at the starts ``x0s`` (K, n_x) needs,
    at the base gains and at the grid's corner with every tuned gain at ``span`` times its base value (the
    stiffest gains the grid search explores; tuning from the base rarely goes further).

    The objective is differentiated through one fixed step, so it cannot change the step per rollout as
    sweeps do; :func:`validate` warns if a validated gain set is still unresolved at it.
    """
    from ..simulate import dt_classes, finest_class

    system = get_system(system)
    base = base if base is not None else scenario(system)
    sim = Simulator(system, t_final=t_final, dt=dt_max, mode=mode, rhs=rhs, backend=backend, settings=settings,
                    log=log)  # fmt: skip
    corner = set_gains(base.gains, keys, [span * get_value(base, system, k) for k in keys])
    k = 0
    for g in (base.gains, corner):
        lam = sim.stiffness(x0=np.asarray(x0s), gains=g, plant=base.plant, nominal=base.nominal, task=base.task)
        k = max(k, int(np.max(dt_classes(np.atleast_1d(lam), dt_max, safety))))
    return dt_max / 2 ** min(k, finest_class(t_final, dt_max))


# --- optimisers ------------------------------------------------------------------------------
@dataclasses.dataclass
class TuneResult:
    """History of one tuning run: ``history[i]`` = J at iterate i (iters + 1 entries, the last at the result)."""

    keys: tuple
    history: np.ndarray
    grad_norms: np.ndarray
    log_gains: np.ndarray  # (iters + 1, n_keys)
    tuned: dict
    initial: dict
    skipped: int  # iterations whose objective or gradient was not finite (no step taken)
    seconds: float


def tune(obj: RolloutObjective, x0s, *, iters=50, lr=0.1, log_gains0=None, betas=(0.9, 0.999), eps=1e-8):
    """Adam in log-gain space for ``iters`` iterations from ``log_gains0`` (default: the base gains).

    A non-finite objective or gradient takes no step and halves the step size.
    Returns a :class:`TuneResult` (the tuned gains are the best iterate met).
    """
    if not (isinstance(iters, int) and iters > 0):
        raise InputError(f"iters must be a positive integer, got {iters!r}")
    if not (math.isfinite(lr) and lr > 0):
        raise InputError(f"lr must be a positive number, got {lr!r}")
    t0 = time.perf_counter()
    vg = jax.jit(jax.value_and_grad(obj))
    th = jnp.asarray(obj.log_gains0() if log_gains0 is None else log_gains0, x0s.dtype)
    m, v = jnp.zeros_like(th), jnp.zeros_like(th)
    b1, b2 = betas
    hist, gn, path, skipped = [], [], [], 0
    for i in range(iters + 1):
        J, g = vg(th, x0s)
        J, gnorm = float(J), float(jnp.linalg.norm(g))
        hist.append(J), gn.append(gnorm), path.append(np.asarray(th))
        if i == iters:
            break
        if not (math.isfinite(J) and math.isfinite(gnorm)):
            skipped += 1  # no step: go back to the best finite iterate with half the step size
            lr *= 0.5
            finite = np.where(np.isfinite(hist), hist, np.inf)
            if np.isfinite(finite.min()):
                th = jnp.asarray(path[int(np.argmin(finite))])
            continue
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g**2
        mh, vh = m / (1 - b1 ** (i + 1)), v / (1 - b2 ** (i + 1))
        th = th - lr * mh / (jnp.sqrt(vh) + eps)
    hist = np.array(hist)
    finite = np.where(np.isfinite(hist), hist, np.inf)
    best = int(np.argmin(finite))
    path = np.stack(path)
    return TuneResult(keys=obj.keys, history=hist, grad_norms=np.array(gn), log_gains=path,
                      tuned=obj.gains_dict(path[best]), initial=obj.gains_dict(path[0]), skipped=skipped,
                      seconds=time.perf_counter() - t0)  # fmt: skip


def grid_search(obj: RolloutObjective, x0s, *, n=7, span=10.0, center=None):
    """Evaluate J on a log-spaced grid (n points per gain over [c / span, c * span], c = base or ``center``).

    Returns dict(values: {key: (n,)}, objective: array (n,)*n_keys, best: {key: value}, best_objective).
    """
    if not (isinstance(n, int) and n >= 2):
        raise InputError(f"grid points per gain must be an integer >= 2, got {n!r}")
    c = np.asarray(obj.log_gains0() if center is None else center)
    axes = [np.linspace(ci - math.log(span), ci + math.log(span), n) for ci in c]
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(c))
    f = jax.jit(jax.vmap(obj, in_axes=(0, None)))
    J = np.asarray(f(jnp.asarray(mesh, x0s.dtype), x0s)).reshape((n,) * len(c))
    finite = np.where(np.isfinite(J), J, np.inf)
    idx = np.unravel_index(int(np.argmin(finite)), J.shape)
    best = {k: float(np.exp(axes[i][idx[i]])) for i, k in enumerate(obj.keys)}
    return dict(values={k: np.exp(a) for k, a in zip(obj.keys, axes, strict=True)}, objective=J, best=best,
                best_objective=float(J[idx]))  # fmt: skip


def validate(obj: RolloutObjective, gain_sets: dict, x0s, *, save_dt=None):
    """Simulator rollouts of each named gain set (``{name: {key: value}}``) from held-out x0s (K, n_x).

    Returns (table, traces): ``table[name]`` holds the objective on x0s and the
    mean/max final error, settling time and peak torque over the batch, outcome
    counts and ``numerics`` (:func:`jaxmm.simulate.numerics_message`: None, or what is
    numerically unresolved or non-finite, also warned as a NumericsWarning);
    ``traces[name]`` = (t, errors (K, n_t, 2)).
    """
    from ..errors import NumericsWarning
    from ..simulate import numerics_message

    sim = Simulator(obj.system, t_final=obj.t_final, dt=obj.dt, mode=obj.mode, save_dt=save_dt or obj.t_final / 200,
                    rhs=obj.rhs, backend=obj.backend, settings=obj.settings, log=None,
                    warn_numerics=False)  # fmt: skip
    sc = obj.base
    f_obj = jax.jit(obj)

    @jax.jit
    def errs(xs, g):
        def one(x):
            return obj.field(x, (g, sc.plant, sc.nominal, sc.task))[1].errors

        return jax.vmap(jax.vmap(one))(xs)

    table, traces = {}, {}
    for name, vals in gain_sets.items():
        g = set_gains(sc.gains, obj.keys, [vals[k] for k in obj.keys])
        res = sim.run(x0=np.asarray(x0s), gains=g, plant=sc.plant, nominal=sc.nominal, task=sc.task)
        s = res.summary
        lg = jnp.log(jnp.array([vals[k] for k in obj.keys], x0s.dtype))
        codes = np.asarray(s["outcome"]).ravel()
        table[name] = dict(
            gains=dict(vals), objective=float(f_obj(lg, x0s)),
            final_error_mean=np.mean(s["final_error"], axis=0).tolist(),
            final_error_max=np.max(s["final_error"], axis=0).tolist(),
            settling_time_mean=np.mean(s["settling_time"], axis=0).tolist(),
            settling_time_max=np.max(s["settling_time"], axis=0).tolist(),
            peak_tau_max=np.max(s["peak_tau"], axis=0).tolist(),
            outcomes={outcome_name(c): int(np.sum(codes == c)) for c in np.unique(codes)},
            numerics=numerics_message(res),
        )  # fmt: skip
        if table[name]["numerics"]:  # once per gain set, naming it
            warnings.warn(NumericsWarning(f"{name} gains: {table[name]['numerics']}"), stacklevel=2)
        traces[name] = (res.t, np.asarray(errs(jnp.asarray(res.state), g)))
    return table, traces
