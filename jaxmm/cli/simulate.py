"""``jaxmm simulate``: one rollout of a scenario; its trajectory, figures and run.json.

Writes, in DIR: ``trajectory.npz`` (``t``, ``state``, ``tau``, ``state_names``,
``tau_names`` and every error signal of ``Simulator.signals`` under its own name),
PNG figures after the paper's Figs. 6-14 (:mod:`jaxmm.report.figures`) and
``run.json`` (the inputs, the step plan, what evaluated the right-hand side, the
diagnostics, the in-scan summary with its outcome class and the versions; written
last, so its presence marks a complete run). Every file is written atomically.

Nothing is written before the run has computed, and nothing at all for bad input
(exit 2): unknown keys, non-positive physical parameters, a step count beyond
int32, a trajectory larger than this machine's memory or free disk. A DIR that
holds an earlier run (its run.json) is refused unless ``--force``, which removes
exactly the files that run.json lists (trajectory, figures, run.json) and
nothing else; a DIR without run.json is used if no file of the new run would
replace one already there (``--force`` allows that too).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from ..choices import CORIOLIS_FACTORIZATIONS, MODES, SCENARIOS, SYSTEM_DESCRIPTIONS, SYSTEM_KINDS, SYSTEM_NAMES
from ..errors import InputError
from ._common import PROG, add_command, check_disk, check_out_dir, dt_value, number, positive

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
        type=dt_value,
        default=1e-3,
        metavar="DT",
        help="largest RK4 step in seconds (the step used divides the horizon), or auto: the largest "
        "--dt-max / 2^k that the closed loop's stiffness at the start allows (|lambda dt| <= 0.7 * 2.78), "
        "halved while the run is numerically unresolved",
    )
    p.add_argument("--dt-max", type=number(float), default=1e-2, metavar="DT", help="with --dt auto: the largest step")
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
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier run in DIR: remove the files its run.json lists (and nothing else)",
    )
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


def summary_line(diag: dict, summary: dict | None = None, mode: str = "dynamic") -> str:
    """One line: flags (and the outcome class), peak torques (n/a in kinematic mode, which computes none),
    margins, conditioning."""
    if diag["flags"]:
        head = "FLAGGED: " + "; ".join(diag["flags"])
        if diag["first_flag_time"] is not None:
            head += f" (first at t = {diag['first_flag_time']:.4g} s)"
    else:
        head = "no flags"
    if summary and isinstance(summary.get("outcome"), str):
        head += f"; outcome: {summary['outcome']}"
    peaks = ", ".join(f"{n} {_fmt(v, '.3g')}" for n, v in diag["peak_tau"].items())
    if mode == "kinematic":
        peaks = "n/a (kinematic mode: no torques computed)"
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


def earlier_run(out: Path, new_files: list[str], force: bool) -> list[Path]:
    """What of DIR a new run would replace: the files to remove first (InputError, exit 2, when refused).

    A DIR holding run.json holds an earlier run: refused without ``force``; with it, the files that run.json
    lists (its trajectory, its figures, run.json itself; plain files directly in DIR) are returned for removal,
    and nothing else is touched. A DIR without run.json is refused if one of ``new_files`` is already there
    (a run interrupted before its run.json, or someone else's file), unless ``force``.
    """
    import json

    if not out.is_dir():
        return []
    run_json = out / RUN_FILE
    if run_json.exists():
        try:
            info = json.loads(run_json.read_text())
            files = info.get("files", {}) if isinstance(info, dict) else {}
            listed = [files.get("trajectory"), *files.get("figures", [])] if isinstance(files, dict) else []
            what = f"a {info.get('system', '?')} {info.get('mode', '?')} run" if isinstance(info, dict) else "a run"
        except (OSError, ValueError, TypeError, AttributeError):
            listed, what = [], "a run (its run.json is unreadable)"
        own = [out / n for n in listed if isinstance(n, str) and n and Path(n).name == n and n not in ("..", ".")]
        own = [p for p in own if p.is_file() and not p.is_symlink()] + [run_json]
        if not force:
            names = ", ".join(p.name for p in own)
            raise InputError(f"--out {str(out)!r} holds an earlier run ({what}: {names}); pass --force to replace "
                             "it (removes exactly those files), or choose another directory")  # fmt: skip
        return own
    clash = sorted(n for n in new_files if (out / n).exists())
    if clash and not force:
        raise InputError(f"--out {str(out)!r} has no run.json but already holds {', '.join(clash)}, which this run "
                         "would replace; pass --force to replace them, or choose another directory")  # fmt: skip
    return [out / n for n in clash if (out / n).is_file()]


def _sizes(sim, system, sc, out: Path):
    """Refuse (InputError) a run whose trajectory and signals cannot fit in memory or on the disk of ``out``."""
    import jax
    import numpy as np

    from ..resources import available_memory, fmt_bytes

    shapes = jax.eval_shape(lambda x: system.signals(x, sc.gains, sc.nominal, sc.task, sim.coriolis), sc.x0)
    per_save = sum(int(np.prod(v.shape)) for v in jax.tree_util.tree_leaves(shapes))
    n_saved = sim.n_save + 1
    signals = n_saved * per_save * 8
    trajectory = n_saved * (system.n_x + len(system.tau_names)) * 8
    mem, have = sim.trajectory_bytes(None) + 2 * signals, available_memory()
    change = "save less often (a larger --save-dt) or shorten --t-final"
    if have is not None and mem > have:
        raise InputError(f"{n_saved} saved states x ({system.n_x} state + {len(system.tau_names)} inputs + "
                         f"{per_save} signal values) x 8 bytes need about {fmt_bytes(mem)} of memory, more than the "
                         f"{fmt_bytes(have)} available here; {change}")  # fmt: skip
    check_disk(out, trajectory + signals + (8 << 20), f"the trajectory ({n_saved} saved states) and figures", change)


def run(args, ctx) -> int:
    import warnings

    from ..errors import NumericsWarning
    from ..report.figures import figure_names
    from ..scenarios import apply_overrides, scenario, set_path
    from ..simulate import Simulator, numerics_message
    from ..systems import get_system
    from ..systems.theory import THEOREMS, violated

    # 1. Validate everything (no computation, nothing written).
    positive("--t-final", args.t_final)
    if args.dt != "auto":
        positive("--dt", args.dt)
    positive("--dt-max", args.dt_max)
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
        dt_max=args.dt_max,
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
    replaced = earlier_run(out, [TRAJECTORY_FILE, RUN_FILE, *figure_names(system.name, args.mode)], args.force)
    _sizes(sim, system, sc, out)
    before = violated(system.name, args.mode, sc.gains)  # K2 is judged after the run, against its Kmax

    step = (f"dt = auto (<= {args.dt_max:g} s, from the stiffness at the start)" if sim.auto else
            f"{sim.n_steps} RK4 steps of {sim.dt:.6g} s")  # fmt: skip
    ctx.say(
        f"{system.name} ({system.description}), {args.mode} mode, scenario {args.scenario}"
        + (f" with {', '.join(args.path + args.set)}" if args.set or args.path else "")
        + f"; {step} to t = {sim.t_final:g} s, saving every about {args.save_dt:.6g} s; Coriolis {args.coriolis}; "
        f"right-hand side {sim.rhs_kind}"
    )
    if before:
        ctx.warn(f"the gains violate the sufficient conditions of {THEOREMS[system.name]} ({', '.join(before)}): "
                 "allowed, but its convergence guarantee does not apply")  # fmt: skip

    # 2. Compute.
    with ctx.step("rollout", "compiling and running the rollout"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericsWarning)  # said below, once, as a warning line and in run.json
            res = sim.run(x0=sc.x0, gains=sc.gains, plant=sc.plant, nominal=sc.nominal, task=sc.task)
    numerics = numerics_message(res, sim.dt_safety)
    if numerics:
        ctx.warn(numerics)
    conditions = violated(system.name, args.mode, sc.gains, float(res.diagnostics.max_kl_norm))
    if [c for c in conditions if c not in before]:
        ctx.warn(f"the gains violate the sufficient conditions of {THEOREMS[system.name]} ({', '.join(conditions)}; "
                 "Kmax from this run): allowed, but its convergence guarantee does not apply")  # fmt: skip

    # 3. Write: the trajectory, the figures, then run.json (its presence marks a complete run).
    head = {
        "command": [PROG, *ctx.argv],
        "scenario": args.scenario,
        "paths_chosen": list(args.path),  # --path PART=KIND, before the --set overrides
        "overrides": list(args.set),
        "dt_requested": args.dt,
        "dt_max": args.dt_max if sim.auto else None,
        "save_dt_requested": args.save_dt,
        "conditions_violated": conditions,  # theory.violated: the sufficient conditions the gains violate
        "warnings": [numerics] if numerics else [],
    }
    written = write_run(out, sim=sim, res=res, sc=sc, title=_title(args), info=head, ctx=ctx, replaced=replaced)
    ctx.say(f"finished in {time.perf_counter() - ctx.t0:.1f} s")
    print_written(written)
    return 0


def write_run(out: Path, *, sim, res, sc, title: str, info: dict, ctx, only_figures=None, replaced=()) -> dict:
    """Write one rollout ``res`` (unbatched, of ``sim`` from scenario ``sc``) into ``out``: trajectory.npz, the
    figures (:mod:`jaxmm.report.figures`) and run.json (``info``'s entries first, then what every run records;
    written last, so its presence marks a complete run). Returns the paths, the diagnostics and the summary.
    ``jaxmm simulate`` and ``jaxmm inspect`` both write through here; ``only_figures``: draw only these;
    ``replaced``: an earlier run's files (:func:`earlier_run`), removed just before the new ones are written."""
    import numpy as np

    from ..io import json_safe, provenance, write_atomic, write_json_atomic
    from ..scenarios import path_summary

    system = sim.system
    with ctx.step("signals", "computing the error signals along the trajectory"):
        signals = sim.signals(res)
        desired_xy = _desired_platform_xy(sc.task.platform_path, signals["s_platform"])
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
    out.mkdir(parents=True, exist_ok=True)
    for p in replaced:  # --force: the earlier run's own files, listed in its run.json (run.json last)
        p.unlink(missing_ok=True)
    traj_path = out / TRAJECTORY_FILE
    with ctx.step("write_trajectory", f"writing {traj_path}"):
        write_atomic(traj_path, lambda f: np.savez(f, **arrays))

    from ..report import figures  # matplotlib only here, at the edge

    diag = _diagnostics_dict(res, system)
    summ = _summary_dict(res)
    view = figures.TrajectoryView(
        system=system.name,
        mode=sim.mode,
        t=res.t,
        state=res.state,
        state_names=tuple(system.state_names),
        tau=res.tau,
        tau_names=tuple(system.tau_names),
        signals=signals,
        desired_xy=desired_xy,
        title=title,
        flags=dict(diag["first_flag_times"]),
    )
    fig_paths = []
    names = [n for n in figures.figure_names(system.name, sim.mode) if only_figures is None or n in only_figures]
    with ctx.step("figures", f"drawing {len(names)} figures"):
        for name, fig in figures.simulate_figures(view, names).items():
            fig_paths.append(figures.save_png(fig, out / name))

    record = dict(info)
    record.update({
        "system": system.name,
        "system_description": system.description,
        "mode": sim.mode,
        "paths": path_summary(system, sc.task),
        "start_margin": json_safe(sc.task.start_margin),  # 1 - c l of a start requested with init.* (null: a pose)
        "sensor": json_safe(sc.task.sensor),  # measurement noise (null: none)
        "coriolis": sim.coriolis,
        "rhs": res.field_kind,  # what evaluated the right-hand side: "generated (c)", "reference", ...
        "t_final": sim.t_final,
        "dt_used": res.dt,
        "n_steps": res.n_steps,
        "save_interval": res.save_every * res.dt,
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
        "replaced": [p.name for p in replaced],
        "timings_s": ctx.timings,
        "versions": provenance(),
    })  # fmt: skip
    write_json_atomic(out / RUN_FILE, record)
    return dict(trajectory=traj_path, run=out / RUN_FILE, figures=fig_paths, diagnostics=diag, summary=summ,
                mode=sim.mode)  # fmt: skip


def print_written(written: dict):
    """The file locations and the one-line diagnostics of :func:`write_run`, on stdout."""
    print(f"trajectory: {written['trajectory']}")
    print(f"run info:   {written['run']}")
    for k, p in enumerate(written["figures"]):
        print(f"{'figures:' if k == 0 else '':<12}{p}")
    print(summary_line(written["diagnostics"], written["summary"], written["mode"]))


__all__ = ["add_parser", "earlier_run", "run", "summary_line", "write_run", "print_written"]
