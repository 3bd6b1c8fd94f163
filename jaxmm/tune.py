"""Gain tuning by gradient descent through differentiable closed-loop rollouts.

The numerical core (:class:`RolloutObjective`, :func:`tune`, :func:`grid_search`,
:func:`validate`) is plotting-free; :func:`add_parser` / :func:`cmd_tune` are
the CLI edge (``jaxmm tune``), which writes ``DIR/tune.json`` and PNG figures.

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

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .integrate import rk4_step
from .scenario import scenario
from .systems import MODES, SYSTEMS, get_system

OBJECTIVES = ("ise", "ise_torque")
TUNE_FILE = "tune.json"
_LAMBDA = {"Lambda_1": 0, "Lambda_2": 1}


# --- gain parameterisation ----------------------------------------------------------------
def check_keys(system, keys) -> tuple[str, ...]:
    """Validate tuned-gain override keys for ``system``; returns them as a tuple (InputError naming a bad one)."""
    system = get_system(system)
    gains = system.paper_gains()
    scalar = [f.name for f in dataclasses.fields(gains) if np.ndim(getattr(gains, f.name)) == 0]
    allowed = [f"gains.{n}" for n in scalar] + ([f"gains.{n}" for n in _LAMBDA] if hasattr(gains, "Lambda") else [])
    keys = tuple(k.strip() for k in keys)
    if not keys:
        raise InputError("--gains: expected at least one gain key, e.g. gains.k3,gains.K2")
    for k in keys:
        if k not in allowed:
            raise InputError(f"unknown gain key {k!r} for system {system.name}; expected one of {allowed}")
    if len(set(keys)) != len(keys):
        raise InputError(f"--gains: repeated key in {list(keys)}")
    return keys


def get_gain(gains, key):
    name = key.split(".", 1)[1]
    if name in _LAMBDA:
        i = _LAMBDA[name]
        return gains.Lambda[i, i]
    return getattr(gains, name)


def set_gains(gains, keys, values):
    """A copy of ``gains`` with the gains named by ``keys`` set to ``values`` (traceable)."""
    changes, lam = {}, None
    for k, v in zip(keys, values, strict=True):
        name = k.split(".", 1)[1]
        if name in _LAMBDA:
            lam = jnp.asarray(gains.Lambda if lam is None else lam)
            i = _LAMBDA[name]
            lam = lam.at[i, i].set(v)
            changes["Lambda"] = lam
        else:
            changes[name] = v
    return dataclasses.replace(gains, **changes)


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
                 torque_weight=1.0, error_weights=(1.0, 1.0), time_weight=0.0, block=None, base=None):  # fmt: skip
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
        self.n_steps = int(math.ceil(self.t_final / dt - 1e-9))
        self.dt = self.t_final / self.n_steps
        self.block = int(block) if block else _block_len(self.n_steps)
        self.n_blocks = -(-self.n_steps // self.block)
        self.base = base if base is not None else scenario(self.system)

    # parameterisation
    def log_gains0(self):
        """log of the base scenario's values of the tuned gains."""
        return jnp.log(jnp.array([float(get_gain(self.base.gains, k)) for k in self.keys]))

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
            xdot, info = sys_.rhs(z[:n], g, sc.plant, sc.nominal, sc.task, mode=mode)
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
    mean/max final error, settling time and peak torque over the batch (and
    outcome counts); ``traces[name]`` = (t, errors (K, n_t, 2)).
    """
    from .simulate import Simulator
    from .summaries import OUTCOMES

    sim = Simulator(obj.system, t_final=obj.t_final, dt=obj.dt, mode=obj.mode,
                    save_dt=save_dt or obj.t_final / 200)  # fmt: skip
    sc = obj.base
    f_obj = jax.jit(obj)

    @jax.jit
    def errs(xs, g):
        def one(x):
            return obj.system.rhs(x, g, sc.plant, sc.nominal, sc.task, mode=obj.mode)[1].errors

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
            outcomes={OUTCOMES[int(c)] if int(c) < len(OUTCOMES) else str(int(c)): int(np.sum(codes == c))
                      for c in np.unique(codes)},
        )  # fmt: skip
        traces[name] = (res.t, np.asarray(errs(jnp.asarray(res.state), g)))
    return table, traces


# --- CLI edge --------------------------------------------------------------------------------
def _number(kind):
    def conv(s):
        try:
            return kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {s!r}") from None

    return conv


def add_parser(subparsers):
    """Register ``jaxmm tune`` on an argparse subparsers object; returns the parser."""
    p = subparsers.add_parser(
        "tune", help="tune gains by gradient descent through differentiable rollouts",
        description="Tune gains (Adam in log space) through differentiable RK4 rollouts; compare with a grid "
                    "and validate on held-out initial conditions. Writes DIR/tune.json and PNG figures.",
    )  # fmt: skip
    p.add_argument("--system", required=True, choices=sorted(SYSTEMS))
    p.add_argument("--mode", default="kinematic", choices=list(MODES))
    p.add_argument("--gains", required=True, help="comma-separated gain keys, e.g. gains.k3,gains.K2")
    p.add_argument("--objective", default="ise", choices=list(OBJECTIVES))
    p.add_argument("--tau-max", type=_number(float), default=10.0)
    p.add_argument("--torque-weight", type=_number(float), default=1.0)
    p.add_argument("--iters", type=_number(int), default=30)
    p.add_argument("--lr", type=_number(float), default=0.1)
    p.add_argument("--t-final", type=_number(float), default=10.0)
    p.add_argument("--dt", type=_number(float), default=0.01)
    p.add_argument("--n-init", type=_number(int), default=4)
    p.add_argument("--spread", type=_number(float), default=0.1, help="std of the q perturbation of x0")
    p.add_argument("--seed", type=_number(int), default=0)
    p.add_argument("--grid", type=_number(int), default=5, help="grid points per gain (over base/10..base*10)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_tune)
    return p


def _check_args(args):
    if args.iters <= 0:
        raise InputError(f"--iters must be a positive integer, got {args.iters}")
    for name in ("lr", "dt", "t_final"):
        val = getattr(args, name)
        if not (math.isfinite(val) and val > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {val}")
    if args.n_init <= 0:
        raise InputError(f"--n-init must be a positive integer, got {args.n_init}")
    if args.grid < 2:
        raise InputError(f"--grid must be an integer >= 2, got {args.grid}")
    if not (math.isfinite(args.tau_max) and args.tau_max >= 0):
        raise InputError(f"--tau-max must be a non-negative number, got {args.tau_max}")
    if not (math.isfinite(args.spread) and args.spread >= 0):
        raise InputError(f"--spread must be a non-negative number, got {args.spread}")


def _figures(out: Path, res: TuneResult, traces: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(res.history, marker=".")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective J")
    ax.set_title("gradient-descent objective history")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    paths.append(out / "objective_history.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    colors = {"paper": "C0", "tuned": "C1", "grid_best": "C2"}
    for name, (t, e) in traces.items():
        for j, ax in enumerate(axes):
            for k in range(e.shape[0]):
                ax.semilogy(t, np.maximum(e[k, :, j], 1e-16), color=colors.get(name, "k"), alpha=0.6,
                            label=name if k == 0 else None)  # fmt: skip
    for j, ax in enumerate(axes):
        ax.set_xlabel("t [s]")
        ax.set_title(("platform ||(l, theta~)||", "arm error norm")[j])
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    paths.append(out / "validation_errors.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def cmd_tune(args, argv=None) -> int:
    """Handler of ``jaxmm tune``: validate, tune, grid, validate, write DIR/tune.json and figures."""
    _check_args(args)
    keys = check_keys(args.system, args.gains.split(","))
    obj = RolloutObjective(
        args.system, keys, mode=args.mode, t_final=args.t_final, dt=args.dt, objective=args.objective,
        tau_max=args.tau_max, torque_weight=args.torque_weight,
    )  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    x_train = initial_states(obj.system, args.n_init, args.seed, args.spread).astype(dtype)
    x_val = initial_states(obj.system, args.n_init, args.seed + 1_000_003, args.spread).astype(dtype)
    print(f"jaxmm: tuning {list(keys)} ({args.iters} iterations) ...", file=sys.stderr, flush=True)
    res = tune(obj, x_train, iters=args.iters, lr=args.lr)
    print(f"jaxmm: grid {args.grid}^{len(keys)} ...", file=sys.stderr, flush=True)
    grid = grid_search(obj, x_train, n=args.grid)
    print("jaxmm: validation rollouts ...", file=sys.stderr, flush=True)
    sets = {"paper": res.initial, "tuned": res.tuned, "grid_best": grid["best"]}
    table, traces = validate(obj, sets, x_val)
    figs = _figures(out, res, traces)
    record = dict(
        command=["jaxmm", *(argv if argv is not None else sys.argv[1:])],
        system=obj.system.name, mode=obj.mode, keys=list(keys), objective=obj.objective, tau_max=obj.tau_max,
        torque_weight=obj.torque_weight, t_final=obj.t_final, dt=obj.dt, n_steps=obj.n_steps,
        checkpoint_block=obj.block, n_init=args.n_init, seed=args.seed, validation_seed=args.seed + 1_000_003,
        spread=args.spread, iters=args.iters, lr=args.lr, history=res.history.tolist(),
        grad_norms=res.grad_norms.tolist(), log_gains=res.log_gains.tolist(), initial_gains=res.initial,
        tuned_gains=res.tuned, skipped_iterations=res.skipped, tune_seconds=res.seconds,
        grid=dict(values={k: v.tolist() for k, v in grid["values"].items()}, objective=grid["objective"].tolist(),
                  best=grid["best"], best_objective=grid["best_objective"]),
        validation=table, figures=[p.name for p in figs],
    )  # fmt: skip
    tmp = out / (TUNE_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=2, allow_nan=True))
    tmp.replace(out / TUNE_FILE)
    print(f"wrote {out / TUNE_FILE}")
    for p in figs:
        print(f"wrote {p}")
    print(f"J: {res.history[0]:.6g} (paper) -> {min(res.history):.6g} (tuned); grid best {grid['best_objective']:.6g}")
    return 0
