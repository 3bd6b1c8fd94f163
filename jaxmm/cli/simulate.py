"""``jaxmm simulate``: one rollout of a scenario; its trajectory, figures and run.json.

Writes, in DIR: ``trajectory.npz`` (``t``, ``state``, ``tau``, ``state_names``,
``tau_names`` and every error signal of ``Simulator.signals`` under its own name),
PNG figures after the paper's Figs. 6-14 (:mod:`jaxmm.report.figures`) and
``run.json`` (the inputs, the step plan, what evaluated the right-hand side, the
diagnostics, the in-scan summary with its outcome class and the versions; written
last, so its presence marks a complete run). Every file is written atomically.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from ..choices import CORIOLIS_FACTORIZATIONS, MODES, SCENARIOS, SYSTEM_DESCRIPTIONS, SYSTEM_KINDS, SYSTEM_NAMES
from ._common import PROG, add_command, check_out_dir, number, positive

TRAJECTORY_FILE = "trajectory.npz"
RUN_FILE = "run.json"
_RESERVED = ("t", "state", "tau", "state_names", "tau_names")
# The matrix whose conditioning and norm the diagnostics track, per system.
_COND_MATRIX = {"nhh": "J", "nhnh": "K_l"}


def add_parser(sub):
    p = add_command(
        sub,
        "simulate",
        help="run one rollout; write its trajectory, figures and run.json",
        description="Run one closed-loop rollout of a paper scenario and write trajectory.npz, PNG figures "
        "(after the paper's Figs. 6-14) and run.json into --out.",
        epilog="--set keys: gains.NAME (gains.Lambda takes 1, 2 or 4 numbers), x0.NAME (a state entry), "
        "plant.NAME, nominal.NAME, params.NAME (plant and nominal), init.l / init.theta_err / init.s (the "
        "platform's start in Frenet coordinates), path.PART.PARAM (a number of the path --path chose, "
        "path.platform.radius=3, path.platform.center=0,4, path.platform.direction=cw), plant.tau_max (actuator "
        "limits: one number or one per input) / plant.tau_max.NAME, noise.sigma.NAME / noise.bias.NAME (measurement "
        "noise on one coordinate of q or zeta), noise.sigma_q, noise.sigma_zeta, noise.seed. Example: --set "
        "gains.K2=10 --set x0.th1=0.2; --path platform=circle --set path.platform.radius=4 --set init.l=0.5",
    )
    p.add_argument(
        "--system",
        required=True,
        choices=SYSTEM_NAMES,
        help="; ".join(f"{k}: {v}" for k, v in SYSTEM_DESCRIPTIONS.items()),
    )
    p.add_argument("--scenario", default="paper", choices=SCENARIOS, help="named scenario")
    p.add_argument(
        "--mode",
        default="dynamic",
        choices=MODES,
        help="dynamic: plant + dynamic controller; kinematic: ideal, zeta = zeta_r",
    )
    p.add_argument("--t-final", type=number(float), default=20.0, metavar="T", help="horizon in seconds")
    p.add_argument(
        "--dt",
        type=number(float),
        default=1e-3,
        metavar="DT",
        help="largest RK4 step in seconds; the step used divides the horizon",
    )
    p.add_argument(
        "--save-dt", type=number(float), default=0.01, metavar="S", help="interval of the saved trajectory in seconds"
    )
    p.add_argument("--coriolis", default="christoffel", choices=CORIOLIS_FACTORIZATIONS, help="Coriolis factorization")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value; repeatable"
    )
    p.add_argument(
        "--path",
        action="append",
        default=[],
        metavar="PART=KIND",
        help="choose a desired path's kind, with its default numbers (then --set path.PART.PARAM=...): "
        "platform=line|circle|ellipse|sinusoid; arm: the same for nhnh (in the X_b Z_b plane), line|circle "
        "(in space) for nhh; repeatable",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="evaluate the autodiff reference right-hand side instead of its generated closed form "
        "(same function, tested to 1e-12; 30-100x slower)",
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (created if needed)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=run)
    return p


def _diagnostics_dict(res, system) -> dict:
    from ..io import json_safe
    from ..outcomes import FLAG_NAMES, describe_flags

    d = res.diagnostics
    flags = int(d.flags)
    first = int(d.first_flag_step)
    first_each = [int(k) for k in d.first_step]  # per flag, in bit order
    return json_safe(
        {
            "flags": describe_flags(flags),
            "flags_code": flags,
            "first_flag_step": first if first >= 0 else None,
            "first_flag_time": first * res.dt if first >= 0 else None,
            "first_flag_times": {w: k * res.dt for w, k in zip(FLAG_NAMES.values(), first_each, strict=True) if k >= 0},
            "peak_tau": dict(zip(system.tau_names, d.peak_tau.tolist(), strict=True)),
            "min_margin_platform": d.min_margin_platform,
            "min_margin_arm": d.min_margin_arm,  # null for nhh: its arm has no Frenet frame
            "min_rcond": d.min_rcond,
            "max_kl_norm": d.max_kl_norm,
            "matrix": _COND_MATRIX.get(system.name),
        }
    )


def _summary_dict(res) -> dict:
    """The in-scan summary metrics (Result.summary) without the diagnostics' own fields; per-subsystem
    metrics ((2,) arrays) become {"platform": ..., "arm": ...}; the outcome code gets its word."""
    from ..io import json_safe
    from ..outcomes import outcome_name
    from ..summaries import METRICS, SUBSYSTEMS

    skip = {f.name for f in dataclasses.fields(res.diagnostics)}
    out = {}
    for key, value in res.summary.items():
        if key in skip:
            continue
        if METRICS[key].dims == ("subsystem",):
            out[key] = dict(zip(SUBSYSTEMS, json_safe(value), strict=True))
        elif METRICS[key].dims == ("tau",):
            out[key] = dict(zip(res.system.tau_names, json_safe(value), strict=True))
        else:
            out[key] = json_safe(value)
    out["outcome_code"] = out["outcome"]
    out["outcome"] = outcome_name(out["outcome_code"])
    return out


def _fmt(v, spec=".4g"):
    return "n/a" if v is None else format(v, spec)


def summary_line(diag: dict, summary: dict | None = None) -> str:
    """One line: flags (and the outcome class), peak torques, margins, conditioning."""
    if diag["flags"]:
        head = "FLAGGED: " + "; ".join(diag["flags"])
        if diag["first_flag_time"] is not None:
            head += f" (first at t = {diag['first_flag_time']:.4g} s)"
    else:
        head = "no flags"
    if summary and isinstance(summary.get("outcome"), str):
        head += f"; outcome: {summary['outcome']}"
    peaks = ", ".join(f"{n} {_fmt(v, '.3g')}" for n, v in diag["peak_tau"].items())
    m = diag["matrix"] or "matrix"
    arm = f", arm {_fmt(diag['min_margin_arm'])}" if diag["min_margin_arm"] is not None else ""
    return (
        f"diagnostics: {head} | peak |tau|: {peaks} | min 1 - c l: platform {_fmt(diag['min_margin_platform'])}{arm}"
        f" | min rcond({m}) {_fmt(diag['min_rcond'])} | max ||{m}|| {_fmt(diag['max_kl_norm'])}"
    )


def _desired_platform_xy(path, s_values):
    """(200, 2) points of the desired platform path over the arc lengths met, plus a margin."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    s = np.asarray(s_values, dtype=float)
    s = s[np.isfinite(s)]
    lo, hi = (float(s.min()), float(s.max())) if s.size else (0.0, 1.0)
    pad = 0.1 * max(hi - lo, 0.5)
    grid = jnp.linspace(lo - pad, hi + pad, 200)
    return np.asarray(jax.vmap(path.position)(grid))


def _title(args) -> str:
    text = f"{SYSTEM_KINDS.get(args.system, args.system)} {args.system}, {args.mode}, scenario {args.scenario}"
    given = [*args.path, *args.set]
    if given:
        sets = ", ".join(given)
        text += f" + {sets}" if len(sets) <= 60 else f" + {len(given)} overrides"
    return text


def run(args, ctx) -> int:
    import numpy as np

    from ..errors import InputError
    from ..io import json_safe, provenance, write_atomic, write_json_atomic
    from ..scenarios import apply_overrides, path_summary, scenario, set_path
    from ..simulate import Simulator
    from ..systems import get_system

    # 1. Validate everything (no computation, nothing written).
    positive("--t-final", args.t_final)
    positive("--dt", args.dt)
    positive("--save-dt", args.save_dt)
    system = get_system(args.system)
    sc = scenario(system, args.scenario)
    for item in args.path:
        part, eq, kind = (t.strip() for t in item.partition("="))
        if not eq or not kind:
            raise InputError(f"--path {item!r}: expected PART=KIND, e.g. platform=circle")
        sc = set_path(sc, system, part, {"kind": kind}, where=f"--path {item}: ")
    sc = apply_overrides(sc, system, args.set)
    sim = Simulator(
        system,
        t_final=args.t_final,
        dt=args.dt,
        mode=args.mode,
        save_dt=args.save_dt,
        coriolis=args.coriolis,
        rhs="reference" if args.reference else "generated",
        backend=ctx.settings.backend,
        settings=ctx.settings,
        log=ctx.log,
    )
    out = Path(args.out)
    check_out_dir(out)

    ctx.say(
        f"{system.name} ({system.description}), {args.mode} mode, scenario {args.scenario}"
        + (f" with {', '.join(args.path + args.set)}" if args.set or args.path else "")
        + f"; {sim.n_steps} RK4 steps of {sim.dt:.6g} s to t = {sim.t_final:g} s, saving every "
        f"{sim.save_every * sim.dt:.6g} s; Coriolis {args.coriolis}; right-hand side {sim.rhs_kind}"
    )
    out.mkdir(parents=True, exist_ok=True)

    # 2. Compute.
    with ctx.step("rollout", "compiling and running the rollout"):
        res = sim.run(x0=sc.x0, gains=sc.gains, plant=sc.plant, nominal=sc.nominal, task=sc.task)
    with ctx.step("signals", "computing the error signals along the trajectory"):
        signals = sim.signals(res)
        desired_xy = _desired_platform_xy(sc.task.platform_path, signals["s_platform"])

    # 3. Write: the trajectory, the figures, then run.json (its presence marks a complete run).
    clash = sorted(set(signals) & set(_RESERVED))
    if clash:  # pragma: no cover - guards against a future signal name
        raise RuntimeError(f"error signal names {clash} clash with the trajectory's own arrays")
    arrays = dict(
        t=res.t,
        state=res.state,
        tau=res.tau,
        state_names=np.array(system.state_names),
        tau_names=np.array(system.tau_names),
        **signals,
    )
    traj_path = out / TRAJECTORY_FILE
    with ctx.step("write_trajectory", f"writing {traj_path}"):
        write_atomic(traj_path, lambda f: np.savez(f, **arrays))

    from ..report import figures  # matplotlib only here, at the edge

    view = figures.TrajectoryView(
        system=system.name,
        mode=args.mode,
        t=res.t,
        state=res.state,
        state_names=tuple(system.state_names),
        tau=res.tau,
        tau_names=tuple(system.tau_names),
        signals=signals,
        desired_xy=desired_xy,
        title=_title(args),
    )
    fig_paths = []
    names = figures.figure_names(system.name)
    with ctx.step("figures", f"drawing {len(names)} figures"):
        for name, fig in figures.simulate_figures(view).items():
            fig_paths.append(figures.save_png(fig, out / name))

    diag = _diagnostics_dict(res, system)
    summ = _summary_dict(res)
    info = {
        "command": [PROG, *ctx.argv],
        "system": system.name,
        "system_description": system.description,
        "mode": args.mode,
        "scenario": args.scenario,
        "overrides": list(args.set),
        "paths": path_summary(system, sc.task),
        "start_margin": json_safe(sc.task.start_margin),  # 1 - c l of a start requested with init.* (null: a pose)
        "sensor": json_safe(sc.task.sensor),  # measurement noise (null: none)
        "coriolis": args.coriolis,
        "rhs": res.field_kind,  # what evaluated the right-hand side: "generated (c)", "reference", ...
        "t_final": sim.t_final,
        "dt_requested": args.dt,
        "dt_used": res.dt,
        "n_steps": sim.n_steps,
        "save_dt_requested": args.save_dt,
        "save_interval": sim.save_every * res.dt,
        "n_saved": int(res.t.shape[0]),
        "state_names": list(system.state_names),
        "tau_names": list(system.tau_names),
        "x0": dict(zip(system.state_names, json_safe(sc.x0), strict=True)),
        "gains": json_safe(res.inputs["gains"]),
        "plant": json_safe(res.inputs["plant"]),
        "nominal": json_safe(res.inputs["nominal"]),
        "diagnostics": diag,
        "summary": summ,
        "files": {"trajectory": TRAJECTORY_FILE, "figures": [p.name for p in fig_paths]},
        "timings_s": ctx.timings,
        "versions": provenance(),
    }
    write_json_atomic(out / RUN_FILE, info)
    ctx.say(f"finished in {time.perf_counter() - ctx.t0:.1f} s")

    print(f"trajectory: {traj_path}")
    print(f"run info:   {out / RUN_FILE}")
    for k, p in enumerate(fig_paths):
        print(f"{'figures:' if k == 0 else '':<12}{p}")
    print(summary_line(diag, summ))
    return 0


__all__ = ["add_parser", "run", "summary_line"]
