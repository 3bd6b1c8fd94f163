"""``jaxmm tune``: a grid, then L-BFGS (or Adam) from its best points through differentiable rollouts;
validation on held-out starts and under model mismatch; ``DIR/tune.json`` and the report
(``DIR/report.html``, ``DIR/report.md`` and their figures)."""

from __future__ import annotations

import math
from pathlib import Path

from ..choices import MODES, SYSTEM_NAMES
from ..errors import InputError
from ._common import PROG, add_command, check_out_dir, dt_value, number

TUNE_FILE = "tune.json"
# jaxmm.studies.tune.OBJECTIVES and OPTIMIZERS (tests check they agree; the parser imports no JAX)
OBJECTIVES = ("ise", "ise_torque", "settling", "rate")
OPTIMIZERS = ("lbfgs", "adam")

EPILOG = """\
objectives (per rollout, averaged over the training starts; e = (platform, arm) error norms, w = --weights):
  ise         int (1 + a t) sum_i w_i e_i^2 dt                (a = --time-weight)
  ise_torque  ise plus the torque penalty with --torque-weight 1 unless given
  settling    sum_i w_i int sigmoid(ln(e_i / tol)): the soft time above --tol, in seconds
  rate        -sum_i w_i r_i, r_i the exponential convergence rate over the last half of the horizon
  any of them + rho int sum_j relu(|tau_j| - tau_max_j)^2 dt  (rho = --torque-weight, tau_max = --tau-max)

stopping rule: an optimiser run stops, converged, when ||dJ/du|| <= gtol |J| or when the best J improved by
at most rtol |J| over the last 2 (L-BFGS) / 10 (Adam) iterations; --iters is a cap, and a run stopped by it
is reported as not converged (output, tune.json, report).

example:
  jaxmm tune --system nhh --mode kinematic --gains gains.k3,gains.k2 --t-final 8 --dt 0.05 --n-init 3 \\
             --out out/tune_samson
"""


def add_parser(sub):
    p = add_command(
        sub,
        "tune",
        help="tune gains: a grid, then L-BFGS through differentiable rollouts; writes tune.json and a report",
        description="Tune gains in log space: evaluate a grid (widened where its best point is on an edge), run "
        "L-BFGS (or Adam) from its best points through differentiable RK4 rollouts until a stated stopping rule "
        "holds, keep the best point met, validate paper, grid-best and tuned gains on held-out starts and under "
        "plant mass mismatch, measure how flat the optimum is. Writes DIR/tune.json, DIR/report.html "
        "(self-contained), DIR/report.md and the figures.",
        epilog=EPILOG,
    )
    p.add_argument("--system", required=True, choices=SYSTEM_NAMES, help="the system whose gains are tuned")
    p.add_argument("--mode", default="kinematic", choices=MODES, help="closed-loop mode")
    p.add_argument("--gains", required=True, help="comma-separated gain keys, e.g. gains.k3,gains.K2")
    p.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                   help="box bound on a tuned gain, e.g. gains.k3=0.1:10 (LO or HI may be empty); repeatable",
                   )  # fmt: skip
    p.add_argument("--objective", default="ise", choices=OBJECTIVES, help="what is minimised (see below)")
    p.add_argument("--weights", default="1,1", metavar="W_PLATFORM,W_ARM", help="weights of the two subsystems")
    p.add_argument("--time-weight", type=number(float), default=0.0, help="a in ise's (1 + a t)")
    p.add_argument("--tol", type=number(float), default=1e-3, help="settling tolerance (settling objective, tables)")
    p.add_argument("--torque-weight", type=number(float), default=None,
                   help="rho of the torque penalty (default 1 for ise_torque, else 0: off)")  # fmt: skip
    p.add_argument("--tau-max", default="10", metavar="T or T1,...,Tn",
                   help="torque-penalty threshold, one number or one per input [N m, N]")  # fmt: skip
    p.add_argument("--optimizer", default="lbfgs", choices=OPTIMIZERS, help="gradient search")
    p.add_argument("--iters", type=number(int), default=100, help="iteration cap per optimiser run")
    p.add_argument("--rtol", type=number(float), default=1e-6, help="stop: relative improvement of J")
    p.add_argument("--gtol", type=number(float), default=1e-5, help="stop: relative gradient ||dJ/du|| / |J|")
    p.add_argument("--lr", type=number(float), default=0.1, help="Adam's initial step size in log-gain space")
    p.add_argument("--starts", type=number(int), default=3, help="optimiser runs, from the best grid points")
    p.add_argument("--grid", type=number(int), default=5, help="grid points per gain")
    p.add_argument("--grid-span", type=number(float), default=10.0, help="the grid spans paper / S .. paper * S")
    p.add_argument("--widen", type=number(int), default=3, help="times the grid may widen past an edge")
    p.add_argument("--t-final", type=number(float), default=10.0, help="horizon of each rollout, s")
    p.add_argument("--dt", type=dt_value, default=0.01,
                   help="largest RK4 step, s, or auto: the smallest step class (--dt-max / 2^k) that the stiffness at "
                   "the starts needs at the paper gains and at the grid's upper corner (--grid-span x paper, within "
                   "--bounds), one step for the whole study")  # fmt: skip
    p.add_argument("--dt-max", type=number(float), default=0.01, help="with --dt auto: the largest step, s")
    p.add_argument("--n-init", type=number(int), default=4, help="training (and validation) initial states")
    p.add_argument("--spread", type=number(float), default=0.1, help="std of the q perturbation of x0")
    p.add_argument("--seed", type=number(int), default=0, help="seed of the initial states")
    p.add_argument("--mismatch", default="0.8,1.25", metavar="F1,F2,...|none",
                   help="factors on the plant's masses and inertias for the robustness check (dynamic mode)",
                   )  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of the base scenario (the paper's), as in simulate; e.g. --set "
                   "plant.tau_max=5 tunes under torque limits (the plant clips, the controller does not know); "
                   "repeatable; noise.* keys are refused (the differentiable rollout is noise-free)")  # fmt: skip
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)
    return p


def _floats(flag: str, text: str, *, allow_none=False) -> tuple[float, ...]:
    if allow_none and text.strip().lower() in ("none", ""):
        return ()
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{flag}: expected finite numbers, got {text!r}")
    return vals


def _check_args(args):
    if args.iters <= 0:
        raise InputError(f"--iters must be a positive integer, got {args.iters}")
    for name in ("lr", "dt", "t_final", "tol", "dt_max"):
        val = getattr(args, name)
        if val == "auto":
            continue
        if not (math.isfinite(val) and val > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {val}")
    for name in ("rtol", "gtol", "time_weight", "spread"):
        val = getattr(args, name)
        if not (math.isfinite(val) and val >= 0):
            raise InputError(f"--{name.replace('_', '-')} must be a non-negative number, got {val}")
    if args.torque_weight is not None and not (math.isfinite(args.torque_weight) and args.torque_weight >= 0):
        raise InputError(f"--torque-weight must be a non-negative number, got {args.torque_weight}")
    for name, least in (("n_init", 1), ("starts", 1), ("grid", 2), ("widen", 0)):
        if getattr(args, name) < least:
            raise InputError(f"--{name.replace('_', '-')} must be an integer >= {least}, got {getattr(args, name)}")
    if not (math.isfinite(args.grid_span) and args.grid_span > 1):
        raise InputError(f"--grid-span must be a number > 1, got {args.grid_span}")
    w = _floats("--weights", args.weights)
    if len(w) != 2 or min(w) < 0 or not any(w):
        raise InputError(f"--weights: expected two non-negative numbers W_PLATFORM,W_ARM, not both 0; got "
                         f"{args.weights!r}")  # fmt: skip
    tau = _floats("--tau-max", args.tau_max)
    if min(tau) < 0:
        raise InputError(f"--tau-max: expected non-negative numbers, got {args.tau_max!r}")
    mm = _floats("--mismatch", args.mismatch, allow_none=True)
    if any(f <= 0 for f in mm):
        raise InputError(f"--mismatch: factors must be positive, got {args.mismatch!r}")
    return w, tau, mm


def run(args, ctx) -> int:
    """Validate everything, then grid, optimiser runs, flatness, validation, mismatch, trajectories; write
    DIR/tune.json and the report."""
    import time
    import warnings

    import jax
    import jax.numpy as jnp

    from ..errors import NumericsWarning
    from ..io import provenance, write_json_atomic
    from ..scenarios import apply_overrides, scenario
    from ..studies import tune as T
    from ..systems import get_system

    # 1. Validate (nothing computed, nothing written).
    weights, tau_max, factors = _check_args(args)
    keys = T.check_keys(args.system, args.gains.split(","))
    system = get_system(args.system)
    base = apply_overrides(scenario(system), system, args.set)  # InputError naming a bad key or value
    if base.task.sensor is not None:
        raise InputError("--set noise.*: tune's rollouts are noise-free (no per-step draws in the differentiable "
                         "rollout); tune without noise, then check the tuned gains with `jaxmm simulate --set "
                         "noise...`")  # fmt: skip
    tau_names = system.tau_names
    if len(tau_max) not in (1, len(tau_names)):
        raise InputError(f"--tau-max: expected one number or {len(tau_names)} (one per input {', '.join(tau_names)}), "
                         f"got {args.tau_max!r}")  # fmt: skip
    bounds = T.parse_bounds(args.bounds, keys)
    if args.grid ** len(keys) > T.MAX_GRID_POINTS:
        raise InputError(f"--grid {args.grid} over {len(keys)} gains is {args.grid ** len(keys)} points (more than "
                         f"{T.MAX_GRID_POINTS}): use fewer grid points per gain")  # fmt: skip
    stop = T.StopRule(max_iters=args.iters, rtol=args.rtol, gtol=args.gtol)
    out = Path(args.out)
    check_out_dir(out)
    val_seed = args.seed + 1_000_003
    dt = args.dt
    if dt == "auto":  # one step for the study, from the stiffness at the training and validation starts
        starts = [T.initial_states(system, args.n_init, s, args.spread, base=base) for s in (args.seed, val_seed)]
        dt = T.auto_dt(system, keys, jnp.concatenate(starts), mode=args.mode, t_final=args.t_final, base=base,
                       dt_max=args.dt_max, span=args.grid_span, bounds=bounds, backend=ctx.settings.backend,
                       settings=ctx.settings, log=ctx.log)  # fmt: skip
        ctx.say(f"--dt auto: dt = {dt:.4g} s (from the stiffness at the starts, at the paper gains and at "
                f"{args.grid_span:g}x them)")  # fmt: skip
    obj = T.RolloutObjective(args.system, keys, mode=args.mode, t_final=args.t_final, dt=dt, base=base,
                             objective=args.objective, error_weights=weights, time_weight=args.time_weight,
                             tol=args.tol, torque_weight=args.torque_weight,
                             tau_max=tau_max if len(tau_max) > 1 else tau_max[0], backend=ctx.settings.backend,
                             settings=ctx.settings, log=ctx.log)  # fmt: skip
    t0 = time.perf_counter()
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    x_train = T.initial_states(obj.system, args.n_init, args.seed, args.spread, base=base).astype(dtype)
    x_val = T.initial_states(obj.system, args.n_init, val_seed, args.spread, base=base).astype(dtype)
    ctx.say(f"tuning {list(keys)} of {obj.system.name} ({args.mode}), objective {args.objective}, "
            f"{obj.n_steps} RK4 steps of {obj.dt:.6g} s, right-hand side {obj.field.kind}; the first gradient "
            "evaluation compiles the differentiable rollout (tens of seconds to minutes)")  # fmt: skip

    # 2. Compute.
    res = T.tune(obj, x_train, optimizer=args.optimizer, starts=args.starts, stop=stop, bounds=bounds,
                 grid_n=args.grid, grid_span=args.grid_span, widen=args.widen, lr=args.lr, log=ctx.log)  # fmt: skip
    if not math.isfinite(res.objective):
        stiff = T.stiffness_note(obj, res.initial)
        raise InputError(f"no grid point has a finite objective{stiff}: shorten --dt (or use --dt auto) or change "
                         "--grid-span/--bounds")  # fmt: skip
    notes = []
    if not math.isfinite(res.base_objective):
        notes.append(f"the paper gains' objective is not finite{T.stiffness_note(obj, res.initial)}; the tuned "
                     "gains come from the grid points that are")  # fmt: skip
    gain_sets = {"paper": res.initial, "grid best": res.grid.best, "tuned": res.tuned}
    ctx.say("Hessian and profiles at the tuned point ...")
    fl = T.flatness(obj, x_train, res.log_gains)
    with warnings.catch_warnings(record=True) as caught:  # numerics warnings: said once below, and in tune.json
        warnings.simplefilter("always", NumericsWarning)
        ctx.say("validation rollouts on held-out starts ...")
        table, traces = T.validate(obj, gain_sets, x_val, x_train=x_train)
        if factors and args.mode == "dynamic":
            ctx.say(f"model mismatch: plant masses and inertias x {', '.join(f'{f:g}' for f in factors)} ...")
        mm = T.mismatch(obj, gain_sets, x_val, factors)
    notes += [str(w.message) for w in caught if issubclass(w.category, NumericsWarning)]
    for w in caught:  # other warnings are not ours to swallow
        if not issubclass(w.category, NumericsWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    ctx.say("step check: the objective at dt / 2 ...")
    sc = T.step_check(obj, gain_sets, x_val)
    trajs = T.trajectories(obj, {"paper": res.initial, "tuned": res.tuned})
    config = dict(
        command=[PROG, *ctx.argv], system=obj.system.name, mode=obj.mode, keys=list(keys), t_final=obj.t_final,
        dt_requested=args.dt, dt_max=args.dt_max if args.dt == "auto" else None, dt=obj.dt, n_steps=obj.n_steps,
        rhs=obj.field.kind, checkpoint_block=obj.block, n_init=args.n_init, seed=args.seed, validation_seed=val_seed,
        spread=args.spread, overrides=list(args.set), grid_points=args.grid,
        grid_span=args.grid_span, widen=args.widen, starts=args.starts, lr=args.lr,
        state_names=list(obj.system.state_names), tau_names=list(obj.system.tau_names),
        provenance=provenance(),
    )  # fmt: skip
    study = T.Study(config=config, objective=obj.describe(), result=res, flatness=fl, validation=table,
                    traces=traces, mismatch=mm, trajectories=trajs, gain_sets=gain_sets, step_check=sc,
                    warnings=tuple(notes))  # fmt: skip

    # 3. Write: the report and its figures, then tune.json (its presence marks a complete run).
    from ..report.tuning import render_tuning_report  # matplotlib only here, at the edge

    ctx.say("drawing the report ...")
    out.mkdir(parents=True, exist_ok=True)
    rep = render_tuning_report(study, out)
    record = study.record()
    record.update(figures=[p.name for p in rep["figures"]], report=["report.html", "report.md"],
                  total_seconds=time.perf_counter() - t0)  # fmt: skip
    write_json_atomic(out / TUNE_FILE, record)
    print(study.headline())
    print(study.stop_line())
    for note in res.grid.notes:
        print(f"grid: {note}")
    for line in study.all_warnings():
        ctx.warn(line)
    print("tuned: " + ", ".join(f"{k} = {v:.6g}" for k, v in res.tuned.items()))
    print(f"report: {rep['html']}")
    print(f"wrote {out / TUNE_FILE}, {rep['markdown']} and {len(rep['figures'])} figures")
    return 0
