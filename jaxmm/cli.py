"""The ``jaxmm`` command line.

    jaxmm simulate --system {nhh,nhnh} --scenario paper [--mode dynamic|kinematic]
                   [--t-final T] [--dt DT] [--save-dt S] [--coriolis christoffel|alternative]
                   [--set KEY=VALUE ...] --out DIR
    jaxmm sweep FILE.toml --out DIR [--resume] [--no-report] [--device auto|cpu|gpu]
                [--scheduler local:N|ADDRESS | --shard I/N]      (see jaxmm.sweep.dist, jaxmm.sweep.shard)
    jaxmm sweep --merge DIR [--no-report]
    jaxmm report DIR
    jaxmm tune --system S --gains gains.k3,... --out DIR      (see jaxmm.tune)
    jaxmm conditions --system S [--conditions k3,K1,...] --out DIR   (see jaxmm.conditions)

``simulate`` runs one rollout and writes, in DIR: ``trajectory.npz`` (``t``,
``state``, ``tau``, ``state_names``, ``tau_names`` and every error signal of
``Simulator.signals`` under its own name), PNG figures after the paper's
Figs. 6-14 (:mod:`jaxmm.report.figures`) and ``run.json`` (the inputs, the
step plan, the diagnostics, the in-scan summary with its outcome class and
the versions; written last, so its presence marks a complete run). Every file is
written atomically. Progress goes to stderr; the file locations and a
one-line diagnostics summary go to stdout.

Bad input (:class:`jaxmm.InputError`) is reported as one line
``jaxmm: error: ...`` with exit status 2, before any computation and before
anything is written; argparse's usage errors also exit with 2. ``jaxmm sweep
--merge DIR`` exits with 1 when chunks are missing (an unfinished sweep, not
bad input; the message names them and their shards).

The CLI turns on JAX's float64 mode (``jax_enable_x64``) before computing
anything; the library itself never changes ``jax.config``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .diagnostics import FLAG_NAMES, describe
from .errors import InputError
from .models.lagrange import CORIOLIS_FACTORIZATIONS
from .provenance import provenance
from .report import write_atomic, write_text_atomic
from .scenario import SCENARIOS, apply_overrides, scenario
from .simulate import Simulator
from .summaries import OUTCOMES, SUBSYSTEMS
from .sweep.device import DEVICES
from .systems import MODES, SYSTEMS, get_system

PROG = "jaxmm"
TRAJECTORY_FILE = "trajectory.npz"
RUN_FILE = "run.json"
_RESERVED = ("t", "state", "tau", "state_names", "tau_names")
# The matrix whose conditioning and norm the diagnostics track, per system.
_COND_MATRIX = {"nhh": "J", "nhnh": "K_l"}


# --- small helpers -------------------------------------------------------------------
class _Progress:
    """Progress lines on stderr, with elapsed seconds."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}

    def say(self, msg: str):
        if not self.quiet:
            print(f"{PROG}: {msg}", file=sys.stderr, flush=True)

    @contextlib.contextmanager
    def step(self, key: str, what: str):
        self.say(f"{what} ...")
        t = time.perf_counter()
        yield
        self.timings[key] = round(time.perf_counter() - t, 3)
        self.say(f"{what}: done in {self.timings[key]:.1f} s (total {time.perf_counter() - self.t0:.1f} s)")


def _number(value):
    """A JSON-safe float (None for inf/NaN, which strict JSON cannot hold)."""
    value = float(value)
    return value if math.isfinite(value) else None


def _jsonable(value):
    arr = np.asarray(value)
    if arr.ndim == 0:
        return int(arr) if np.issubdtype(arr.dtype, np.integer) else _number(arr)
    return [_jsonable(v) for v in arr]


def _pytree_dict(obj) -> dict:
    """The traced (non-static) fields of a frozen pytree dataclass, as JSON values."""
    return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not f.metadata.get("static")}


def _positive(flag: str, value: float):
    if not math.isfinite(value) or value <= 0:
        raise InputError(f"{flag} must be a positive finite number of seconds, got {value:g}")


def _check_out_dir(out: Path):
    """Refuse an --out that cannot become a directory, without creating anything."""
    if out.exists():
        if not out.is_dir():
            raise InputError(f"--out {str(out)!r} exists and is not a directory")
        if not os.access(out, os.W_OK | os.X_OK):
            raise InputError(f"--out {str(out)!r}: directory is not writable")
        return
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out {str(out)!r}: {str(parent)!r} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out {str(out)!r}: cannot create it inside {str(parent)!r} (not writable)")


# --- simulate ---------------------------------------------------------------------------
def _diagnostics_dict(res, system) -> dict:
    d = res.diagnostics
    flags = int(d.flags)
    first = int(d.first_flag_step)
    out = {
        "flags": describe(flags),
        "flags_code": flags,
        "first_flag_step": first if first >= 0 else None,
        "first_flag_time": _number(first * res.dt) if first >= 0 else None,
        "peak_tau": {name: _number(v) for name, v in zip(system.tau_names, np.asarray(d.peak_tau), strict=True)},
        "min_margin_platform": _number(d.min_margin_platform),
        "min_margin_arm": _number(d.min_margin_arm),  # null for nhh: its arm has no Frenet frame
        "min_rcond": _number(d.min_rcond),
        "max_kl_norm": _number(d.max_kl_norm),
        "matrix": _COND_MATRIX.get(system.name),
    }
    first_each = getattr(d, "first_step", None)  # per flag, in the order of FLAG_NAMES
    if first_each is not None:
        out["first_flag_times"] = {
            word: _number(int(k) * res.dt)
            for word, k in zip(FLAG_NAMES.values(), np.asarray(first_each), strict=True)
            if int(k) >= 0
        }
    return out


def _summary_dict(res) -> dict | None:
    """The in-scan summary metrics (Result.summary), without the diagnostics' own fields.

    Per-subsystem metrics ((2,) arrays) become {"platform": ..., "arm": ...};
    the outcome code gets its word.
    """
    summary = getattr(res, "summary", None)
    if not summary:
        return None
    skip = {f.name for f in dataclasses.fields(res.diagnostics)}
    out = {}
    for key, value in summary.items():
        if key in skip:
            continue
        arr = np.asarray(value)
        if arr.shape == (len(SUBSYSTEMS),):
            out[key] = dict(zip(SUBSYSTEMS, _jsonable(arr), strict=True))
        else:
            out[key] = _jsonable(arr)
    if isinstance(out.get("outcome"), int) and 0 <= out["outcome"] < len(OUTCOMES):
        out["outcome_code"] = out["outcome"]
        out["outcome"] = OUTCOMES[out["outcome_code"]]
    return out


def _fmt(v, spec=".4g"):
    return "n/a" if v is None else format(v, spec)


def _summary_line(diag: dict, system, summary: dict | None = None) -> str:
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


def _desired_platform_xy(path, s_values) -> np.ndarray:
    """(200, 2) points of the desired platform path over the arc lengths met, plus a margin."""
    s = np.asarray(s_values, dtype=float)
    s = s[np.isfinite(s)]
    lo, hi = (float(s.min()), float(s.max())) if s.size else (0.0, 1.0)
    pad = 0.1 * max(hi - lo, 0.5)
    grid = jnp.linspace(lo - pad, hi + pad, 200)
    return np.asarray(jax.vmap(path.position)(grid))


def _title(args, system) -> str:
    kind = {"nhh": "(nh,h)", "nhnh": "(nh,nh)"}.get(system.name, system.name)
    text = f"{kind} {system.name}, {args.mode}, scenario {args.scenario}"
    if args.set:
        sets = ", ".join(args.set)
        text += f" + {sets}" if len(sets) <= 60 else f" + {len(args.set)} overrides"
    return text


def cmd_simulate(args, argv) -> int:
    # 1. Validate everything (no computation, nothing written).
    _positive("--t-final", args.t_final)
    _positive("--dt", args.dt)
    _positive("--save-dt", args.save_dt)
    system = get_system(args.system)
    sc = apply_overrides(scenario(system, args.scenario), system, args.set)
    sim = Simulator(system, t_final=args.t_final, dt=args.dt, mode=args.mode, save_dt=args.save_dt,
                    coriolis=args.coriolis, fast=args.fast)  # fmt: skip
    out = Path(args.out)
    _check_out_dir(out)

    progress = _Progress(args.quiet)
    progress.say(
        f"{system.name} ({system.description}), {args.mode} mode, scenario {args.scenario}"
        + (f" with {', '.join(args.set)}" if args.set else "")
        + f"; {sim.n_steps} RK4 steps of {sim.dt:.6g} s to t = {sim.t_final:g} s, saving every "
        f"{sim.save_every * sim.dt:.6g} s; Coriolis {args.coriolis}"
    )
    out.mkdir(parents=True, exist_ok=True)

    # 2. Compute.
    with progress.step("rollout", "compiling and running the rollout"):
        res = sim.run(x0=sc.x0, gains=sc.gains, plant=sc.plant, nominal=sc.nominal, task=sc.task)
    with progress.step("signals", "computing the error signals along the trajectory"):
        signals = sim.signals(res)
        desired_xy = _desired_platform_xy(sc.task.platform_path, signals["s_platform"])

    # 3. Write: the trajectory, the figures, then run.json (its presence marks a complete run).
    clash = sorted(set(signals) & set(_RESERVED))
    if clash:  # pragma: no cover - guards against a future signal name
        raise RuntimeError(f"error signal names {clash} clash with the trajectory's own arrays")
    arrays = dict(t=res.t, state=res.state, tau=res.tau, state_names=np.array(system.state_names),
                  tau_names=np.array(system.tau_names), **signals)  # fmt: skip
    traj_path = out / TRAJECTORY_FILE
    with progress.step("write_trajectory", f"writing {traj_path}"):
        write_atomic(traj_path, lambda f: np.savez(f, **arrays))

    from .report import figures  # matplotlib only here, at the edge

    view = figures.TrajectoryView(
        system=system.name, mode=args.mode, t=res.t, state=res.state, state_names=tuple(system.state_names),
        tau=res.tau, tau_names=tuple(system.tau_names), signals=signals, desired_xy=desired_xy,
        title=_title(args, system),
    )  # fmt: skip
    fig_paths = []
    names = figures.figure_names(system.name)
    with progress.step("figures", f"drawing {len(names)} figures"):
        for name, fig in figures.simulate_figures(view).items():
            fig_paths.append(figures.save_png(fig, out / name))

    diag = _diagnostics_dict(res, system)
    summ = _summary_dict(res)
    info = {
        "command": [PROG, *argv],
        "system": system.name,
        "system_description": system.description,
        "mode": args.mode,
        "scenario": args.scenario,
        "overrides": list(args.set),
        "coriolis": args.coriolis,
        "fast": sim.fast,  # the backend that ran ("c" or "xla"), or false: the autodiff reference
        "t_final": sim.t_final,
        "dt_requested": args.dt,
        "dt_used": res.dt,
        "n_steps": sim.n_steps,
        "save_dt_requested": args.save_dt,
        "save_interval": sim.save_every * res.dt,
        "n_saved": int(res.t.shape[0]),
        "state_names": list(system.state_names),
        "tau_names": list(system.tau_names),
        "x0": dict(zip(system.state_names, _jsonable(sc.x0), strict=True)),
        "gains": _pytree_dict(res.inputs["gains"]),
        "plant": _pytree_dict(res.inputs["plant"]),
        "nominal": _pytree_dict(res.inputs["nominal"]),
        "diagnostics": diag,
        "summary": summ,
        "files": {"trajectory": TRAJECTORY_FILE, "figures": [p.name for p in fig_paths]},
        "timings_s": progress.timings,
        "versions": provenance(),
    }
    buf = io.StringIO()
    json.dump(info, buf, indent=2, allow_nan=False)
    buf.write("\n")
    write_text_atomic(out / RUN_FILE, buf.getvalue())
    progress.say(f"finished in {time.perf_counter() - progress.t0:.1f} s")

    print(f"trajectory: {traj_path}")
    print(f"run info:   {out / RUN_FILE}")
    for k, p in enumerate(fig_paths):
        print(f"{'figures:' if k == 0 else '':<12}{p}")
    print(_summary_line(diag, system, summ))
    return 0


# --- parser ---------------------------------------------------------------------------------
def _add_simulate(sub):
    p = sub.add_parser(
        "simulate",
        help="run one rollout; write its trajectory, figures and run.json",
        description="Run one closed-loop rollout of a paper scenario and write trajectory.npz, PNG figures "
        "(after the paper's Figs. 6-14) and run.json into --out.",
        epilog="--set keys: gains.NAME (gains.Lambda takes 1, 2 or 4 numbers), x0.NAME (a state entry), "
        "plant.NAME, nominal.NAME, params.NAME (plant and nominal). Example: --set gains.K2=10 --set x0.th1=0.2",
    )
    p.add_argument(
        "--system",
        required=True,
        choices=sorted(SYSTEMS),
        help="nhh: unicycle + RTR arm, type (nh,h); nhnh: unicycle + nonholonomic 3-pendulum",
    )
    p.add_argument("--scenario", default="paper", choices=SCENARIOS, help="named scenario (default: paper)")
    p.add_argument(
        "--mode",
        default="dynamic",
        choices=MODES,
        help="dynamic: plant + dynamic controller; kinematic: ideal, zeta = zeta_r (default: dynamic)",
    )
    p.add_argument("--t-final", type=float, default=20.0, metavar="T", help="horizon in seconds (default: 20)")
    p.add_argument(
        "--dt",
        type=float,
        default=1e-3,
        metavar="DT",
        help="largest RK4 step in seconds; the step used divides the horizon (default: 1e-3)",
    )
    p.add_argument(
        "--save-dt",
        type=float,
        default=0.01,
        metavar="S",
        help="interval of the saved trajectory in seconds (default: 0.01)",
    )
    p.add_argument(
        "--coriolis",
        default="christoffel",
        choices=CORIOLIS_FACTORIZATIONS,
        help="Coriolis factorization (default: christoffel)",
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value; repeatable"
    )
    p.add_argument("--fast", action="store_true",
                   help="use the generated closed-form right-hand side (same results to 1e-10; the C kernel where a "
                        "compiler exists, else XLA; $JAXMM_FAST_BACKEND=c|xla pins one)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (created if needed)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=cmd_simulate)  # fmt: skip
    return p


def _check_sweep_args(args):
    """The sweep's flags fit together (InputError naming them otherwise); returns the parsed --shard."""
    from .sweep.dist import parse_scheduler
    from .sweep.shard import parse_shard

    if args.merge is not None:
        given = [f for f, v in (("FILE.toml", args.file), ("--out", args.out), ("--resume", args.resume),
                                ("--scheduler", args.scheduler), ("--shard", args.shard)) if v]  # fmt: skip
        if given:
            raise InputError(f"--merge DIR takes no {', '.join(given)}: it only checks and completes the store in DIR")
        return None
    if args.file is None:
        raise InputError("sweep needs FILE.toml and --out DIR (or --merge DIR)")
    if args.out is None:
        raise InputError(f"sweep {args.file}: --out DIR is required")
    if args.scheduler is not None and args.shard is not None:
        raise InputError("--scheduler and --shard are alternatives: --shard I/N is for job arrays without Dask")
    if args.scheduler is not None:
        parse_scheduler(args.scheduler)
    return parse_shard(args.shard) if args.shard is not None else None


def cmd_sweep(args, argv) -> int:
    from .sweep import load_spec
    from .sweep.run import run_sweep

    shard = _check_sweep_args(args)
    if args.merge is not None:
        return _merge(args)
    spec = load_spec(args.file)  # validates everything before any compute
    if args.out.exists() and not args.out.is_dir():
        raise InputError(f"--out {args.out}: exists and is not a directory")
    if args.scheduler is None:  # Dask workers choose their device themselves (they may have a GPU the client lacks)
        from .sweep.device import select_device

        select_device(args.device)
    log = _Progress(args.quiet)
    step = f"dt = auto (<= {spec.dt_max:g})" if spec.dt == "auto" else f"dt <= {spec.dt:g}"
    where = f" on {args.scheduler}" if args.scheduler else (f", shard {shard[0]}/{shard[1]}" if shard else "")
    log.say(f"sweep {args.file}: {spec.n_runs} rollouts of {spec.system} ({spec.mode}) in {spec.n_chunks} chunks "
            f"of {spec.chunk_size}, {spec.t_final:g} s at {step}{where}")  # fmt: skip
    try:
        if args.scheduler is not None:
            from .sweep.dist import ClusterError, run_sweep_dask

            try:
                store = run_sweep_dask(spec, args.out, args.scheduler, resume=args.resume, progress=not args.quiet,
                                       device=args.device)  # fmt: skip
            except ClusterError as exc:
                _error(exc)
                return 1
        else:
            store = run_sweep(spec, args.out, resume=args.resume, progress=not args.quiet, shard=shard)
    except KeyboardInterrupt:
        from .sweep.store import SweepStore

        done = len(SweepStore(args.out, spec).done()) if (args.out / "spec.toml").exists() else 0
        again = f"--shard {args.shard}" if shard else "--resume"
        _error(f"interrupted: {done} of {spec.n_chunks} chunks written; continue with "
               f"`jaxmm sweep {args.file} --out {args.out} {again}`")  # fmt: skip
        return 130
    if shard is not None:
        left = store.missing()
        print(f"results: {store.zarr_path} (shard {shard[0]}/{shard[1]}: {getattr(store, 'elapsed', 0.0):.1f} s; "
              f"{spec.n_chunks - len(left)} of {spec.n_chunks} chunks in the store)")  # fmt: skip
        print(f"when every shard has finished: jaxmm sweep --merge {args.out}")
        return 0
    print(f"results: {store.zarr_path} ({spec.n_runs} rollouts, {getattr(store, 'elapsed', 0.0):.1f} s)")
    execution = getattr(store, "execution", None)
    if execution:
        print(f"dask: {execution['n_chunks']} chunks on {len(execution['workers'])} workers, "
              f"{execution['written_by_workers']} written by the workers, {execution['gathered_by_client']} "
              "gathered by the client")  # fmt: skip
    if not args.no_report:
        return _render(args.out)
    return 0


def _merge(args) -> int:
    """--merge DIR: exit 0 when every chunk is there (COMPLETE written, report rendered), 1 naming the
    missing chunks and their shards otherwise, 2 when DIR holds no sweep."""
    from .sweep.run import merge_sweep
    from .sweep.store import IncompleteError

    try:
        store = merge_sweep(args.merge)
    except IncompleteError as exc:
        _error(exc)
        return 1
    print(f"complete: {store.zarr_path} ({store.spec.n_runs} rollouts in {store.spec.n_chunks} chunks)")
    if not args.no_report:
        return _render(args.merge)
    return 0


def _render(out: Path) -> int:
    from .report.render import render_report

    info = render_report(out)
    html = info.get("html") if isinstance(info, dict) else None
    print(f"report: {html or out / 'report' / 'report.html'}")
    return 0


def cmd_report(args, argv) -> int:
    return _render(args.dir)


def _add_sweep(sub):
    p = sub.add_parser(
        "sweep",
        help="run a sweep file (TOML) into a result store, then render its report",
        description="Run a declarative gain / initial-condition sweep (see sweeps/*.toml) in chunks through the "
        "batched simulator; results go to DIR/results.zarr (an xarray Dataset), the report to DIR/report/.",
    )
    p.add_argument("file", type=Path, nargs="?", metavar="FILE.toml", help="sweep specification")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (required with FILE.toml)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep in DIR (on any scheduler)")
    p.add_argument("--no-report", action="store_true", help="do not render the report at the end")
    p.add_argument(
        "--device",
        default="auto",
        choices=DEVICES,
        help="where the rollouts run: auto (a GPU if JAX sees one, else the CPU; default), cpu, gpu",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the chunks on a Dask cluster: local:N (a LocalCluster of N worker processes here), "
        "a scheduler address (tcp://host:8786) or a scheduler file (needs pip install 'jaxmm[dist]')",
    )
    p.add_argument(
        "--shard",
        metavar="I/N",
        help="job-array mode: run only shard I of N (1 <= I <= N) into the shared store DIR; finish with --merge DIR",
    )
    p.add_argument("--merge", type=Path, metavar="DIR",
                   help="check that every chunk of the sweep in DIR is there (exit 1 naming the missing shards "
                   "and chunks), mark it complete and render its report")  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or messages on stderr")
    p.set_defaults(func=cmd_sweep)
    r = sub.add_parser(
        "report",
        help="render the report of a finished sweep",
        description="Render DIR/report/report.html and report.md from a finished sweep in DIR.",
    )
    r.add_argument("dir", type=Path, metavar="DIR", help="a sweep's output directory")
    r.set_defaults(func=cmd_report)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Path-following simulations of nonholonomic mobile manipulators (Mazur & Szakiel).",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_simulate(sub)
    _add_sweep(sub)
    from . import conditions, tune  # edges with their own parsers; imported here, not at module import

    tune.add_parser(sub)
    conditions.add_parser(sub)
    return parser


def _error(msg: str):
    print(f"{PROG}: error: {' '.join(str(msg).splitlines())}", file=sys.stderr, flush=True)


def _persistent_compilation_cache():
    """Keep XLA's compiled programs on disk (JAX's persistent compilation cache), so a rollout compiled
    once on this machine loads in about a second next time: the CLI's compiles (10-30 s) are paid once
    per system, mode and batch shape. ``JAXMM_XLA_CACHE`` names the directory; ``0`` turns it off."""
    import os

    where = os.environ.get("JAXMM_XLA_CACHE", "")
    if where == "0" or jax.config.jax_compilation_cache_dir:
        return
    from .codegen import cache_dir

    jax.config.update("jax_compilation_cache_dir", where or str(cache_dir().parent / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    jax.config.update("jax_enable_x64", True)  # before any computation; the library never does this
    _persistent_compilation_cache()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage errors (status 2), --help and --version (status 0)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return args.func(args, argv)
    except InputError as exc:
        _error(exc)
        return 2
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except OSError as exc:
        _error(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else exc)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
