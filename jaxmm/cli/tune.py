"""``jaxmm tune``: gains tuned through differentiable rollouts, compared with a grid, validated on held-out starts."""

from __future__ import annotations

import math
from pathlib import Path

from ..choices import MODES, SYSTEM_NAMES
from ..errors import InputError
from ._common import PROG, add_command, check_out_dir, dt_value, number

TUNE_FILE = "tune.json"
OBJECTIVES = ("ise", "ise_torque")  # jaxmm.studies.tune.OBJECTIVES (tests check they agree)


def add_parser(sub):
    p = add_command(
        sub,
        "tune",
        help="tune gains by gradient descent through differentiable rollouts",
        description="Tune gains (Adam in log space) through differentiable RK4 rollouts; compare with a grid "
        "and validate on held-out initial conditions. Writes DIR/tune.json and PNG figures.",
    )
    p.add_argument("--system", required=True, choices=SYSTEM_NAMES, help="the system whose gains are tuned")
    p.add_argument("--mode", default="kinematic", choices=MODES, help="closed-loop mode")
    p.add_argument("--gains", required=True, help="comma-separated gain keys, e.g. gains.k3,gains.K2")
    p.add_argument(
        "--objective",
        default="ise",
        choices=OBJECTIVES,
        help="ise: time-weighted squared errors; ise_torque: plus a penalty on |tau| above --tau-max",
    )
    p.add_argument("--tau-max", type=number(float), default=10.0, help="torque threshold of ise_torque")
    p.add_argument("--torque-weight", type=number(float), default=1.0, help="weight of the torque penalty")
    p.add_argument("--iters", type=number(int), default=30, help="optimiser iterations")
    p.add_argument("--lr", type=number(float), default=0.1, help="Adam's step size in log-gain space")
    p.add_argument("--t-final", type=number(float), default=10.0, help="horizon of each rollout, s")
    p.add_argument(
        "--dt",
        type=dt_value,
        default=0.01,
        help="largest RK4 step, s, or auto: the smallest step class (--dt-max / 2^k) that the stiffness at the "
        "starts needs at the base gains and at the grid's largest (10x base), one step for the whole study",
    )
    p.add_argument("--dt-max", type=number(float), default=0.01, help="with --dt auto: the largest step, s")
    p.add_argument("--n-init", type=number(int), default=4, help="training (and validation) initial states")
    p.add_argument("--spread", type=number(float), default=0.1, help="std of the q perturbation of x0")
    p.add_argument("--seed", type=number(int), default=0, help="seed of the initial states")
    p.add_argument("--grid", type=number(int), default=5, help="grid points per gain (over base/10..base*10)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)
    return p


def _check_args(args):
    if args.iters <= 0:
        raise InputError(f"--iters must be a positive integer, got {args.iters}")
    for name in ("lr", "dt", "t_final", "dt_max"):
        val = getattr(args, name)
        if val == "auto":
            continue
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


def run(args, ctx) -> int:
    """Validate, tune, grid, validate, write DIR/tune.json and figures."""
    import warnings

    import jax
    import jax.numpy as jnp

    from ..errors import NumericsWarning
    from ..io import write_json_atomic
    from ..report.studies import tune_figures
    from ..studies.tune import RolloutObjective, auto_dt, check_keys, grid_search, initial_states, tune, validate
    from ..systems import get_system

    _check_args(args)
    keys = check_keys(args.system, args.gains.split(","))
    system = get_system(args.system)
    dt = args.dt
    if dt == "auto":
        starts = [initial_states(system, args.n_init, s, args.spread) for s in (args.seed, args.seed + 1_000_003)]
        dt = auto_dt(system, keys, jnp.concatenate(starts), mode=args.mode, t_final=args.t_final,
                     dt_max=args.dt_max, backend=ctx.settings.backend, settings=ctx.settings, log=ctx.log)  # fmt: skip
        ctx.say(f"--dt auto: dt = {dt:.4g} s (from the stiffness at the starts, base and 10x gains)")
    obj = RolloutObjective(
        args.system,
        keys,
        mode=args.mode,
        t_final=args.t_final,
        dt=dt,
        objective=args.objective,
        tau_max=args.tau_max,
        torque_weight=args.torque_weight,
        backend=ctx.settings.backend,
        settings=ctx.settings,
        log=ctx.log,
    )
    out = Path(args.out)
    check_out_dir(out)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    x_train = initial_states(obj.system, args.n_init, args.seed, args.spread).astype(dtype)
    x_val = initial_states(obj.system, args.n_init, args.seed + 1_000_003, args.spread).astype(dtype)
    ctx.say(f"tuning {list(keys)} ({args.iters} iterations, right-hand side {obj.field.kind}) ...")
    res = tune(obj, x_train, iters=args.iters, lr=args.lr)
    ctx.say(f"grid {args.grid}^{len(keys)} ...")
    grid = grid_search(obj, x_train, n=args.grid)
    ctx.say("validation rollouts ...")
    sets = {"paper": res.initial, "tuned": res.tuned, "grid_best": grid["best"]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NumericsWarning)
        table, traces = validate(obj, sets, x_val)
    notes = [str(w.message) for w in caught if issubclass(w.category, NumericsWarning)]
    if res.skipped:
        notes.insert(0, f"{res.skipped} of {args.iters} tuning iterations met a non-finite objective or gradient "
                        "(numerically unresolved or diverging rollouts; no step was taken there): a smaller --dt "
                        "or --dt auto may help")  # fmt: skip
    for note in notes:
        ctx.warn(note)
    out.mkdir(parents=True, exist_ok=True)  # only now: nothing is written for refused input or before the results
    figs = tune_figures(out, res, traces)
    record = dict(
        command=[PROG, *ctx.argv],
        system=obj.system.name,
        mode=obj.mode,
        keys=list(keys),
        objective=obj.objective,
        tau_max=obj.tau_max,
        torque_weight=obj.torque_weight,
        t_final=obj.t_final,
        dt_requested=args.dt,
        dt=obj.dt,
        n_steps=obj.n_steps,
        warnings=notes,
        rhs=obj.field.kind,
        checkpoint_block=obj.block,
        n_init=args.n_init,
        seed=args.seed,
        validation_seed=args.seed + 1_000_003,
        spread=args.spread,
        iters=args.iters,
        lr=args.lr,
        history=res.history,
        grad_norms=res.grad_norms,
        log_gains=res.log_gains,
        initial_gains=res.initial,
        tuned_gains=res.tuned,
        skipped_iterations=res.skipped,
        tune_seconds=res.seconds,
        grid=dict(
            values=grid["values"], objective=grid["objective"], best=grid["best"], best_objective=grid["best_objective"]
        ),
        validation=table,
        figures=[p.name for p in figs],
    )
    write_json_atomic(out / TUNE_FILE, record)
    print(f"wrote {out / TUNE_FILE}")
    for p in figs:
        print(f"wrote {p}")
    print(f"J: {res.history[0]:.6g} (paper) -> {min(res.history):.6g} (tuned); grid best {grid['best_objective']:.6g}")
    return 0
