"""``jaxmm sweep`` (run a sweep file into a result store, then its report), ``jaxmm sweep --merge`` and
``jaxmm report``.

``jaxmm sweep --merge DIR`` exits with 1 when chunks are missing or damaged (an unfinished sweep, not bad
input; the message names them and their shards). ``--resume`` checks every finished chunk against the
checksums in its marker and recomputes the damaged ones with the missing ones; ``jaxmm report`` refuses a
damaged store (exit 2, naming the chunks and arrays). Sizes (step count, store, chunk working set) are
checked against this machine before anything is computed or written (exit 2).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..runtime import DEVICES
from ._common import add_command, check_out_dir, error

# The warm-up (warm_reruns) runs one rollout more than the report does: only where that is cheap, at most this many
# steps (a batch-1 rollout costs 0.45-1.6 us per step on the EPYC of BENCHMARKS.md session 14: under 0.35 s).
WARM_MAX_STEPS = 200_000
NO_ROLLOUTS_HELP = ("do not re-run the report's representative rollouts (best, worst, one on each side of a boundary) "
                    "into DIR/report/rollouts/; the report then lists the commands that would")  # fmt: skip


def add_parser(sub):
    p = add_command(
        sub,
        "sweep",
        help="run a sweep file (TOML) into a result store, then render its report",
        description="Run a declarative gain / initial-condition sweep (see sweeps/*.toml) in chunks through the "
        "batched simulator; results go to DIR/results.zarr (an xarray Dataset), the report to DIR/report/.",
    )
    p.add_argument("file", type=Path, nargs="?", metavar="FILE.toml", help="sweep specification")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (required with FILE.toml)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted sweep in DIR (on any scheduler): chunks missing, or whose data does not "
        "match the checksums in their markers, are computed; the rest are kept",
    )
    p.add_argument("--no-report", action="store_true", help="do not render the report at the end")
    p.add_argument("--no-rollouts", action="store_true", help=NO_ROLLOUTS_HELP)
    p.add_argument(
        "--device",
        default="auto",
        choices=DEVICES,
        help="where the rollouts run: auto (a GPU if JAX sees one, else the CPU), cpu, gpu",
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
    p.add_argument(
        "--merge",
        type=Path,
        metavar="DIR",
        help="check that every chunk of the sweep in DIR is there (exit 1 naming the missing shards "
        "and chunks), mark it complete and render its report",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or messages on stderr")
    p.set_defaults(func=run)
    r = add_command(
        sub,
        "report",
        help="render the report of a finished sweep",
        description="Render DIR/report/report.html and report.md from a finished sweep in DIR.",
    )
    r.add_argument("dir", type=Path, metavar="DIR", help="a sweep's output directory")
    r.add_argument("--no-rollouts", action="store_true", help=NO_ROLLOUTS_HELP)
    r.add_argument("-q", "--quiet", action="store_true", help="no progress messages on stderr")
    r.set_defaults(func=run_report)


def _check_sweep_args(args):
    """The sweep's flags fit together (InputError naming them otherwise); returns the parsed --shard."""
    from ..studies.sweep.dist import parse_scheduler
    from ..studies.sweep.shard import parse_shard

    if args.merge is not None:
        given = [
            f
            for f, v in (
                ("FILE.toml", args.file),
                ("--out", args.out),
                ("--resume", args.resume),
                ("--scheduler", args.scheduler),
                ("--shard", args.shard),
            )
            if v
        ]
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


def run(args, ctx) -> int:
    from ..runtime import select_device
    from ..studies.sweep import load_spec
    from ..studies.sweep.run import run_sweep

    shard = _check_sweep_args(args)
    if args.merge is not None:
        return _merge(args, ctx)
    from ..studies.sweep.budget import check_budget
    from ..systems.theory import THEOREMS

    spec = load_spec(args.file)  # validates everything before any compute
    if args.out.exists() and not args.out.is_dir():
        raise InputError(f"--out {args.out}: exists and is not a directory")
    check_out_dir(args.out)
    if args.scheduler is None:  # Dask workers choose their device themselves (they may have a GPU the client lacks)
        select_device(args.device)
    import jax

    cpu = jax.devices()[0].platform == "cpu"
    check_budget(spec, args.out, n_parallel=len(jax.devices()) if cpu and args.scheduler is None else 1)
    step = f"dt = auto (<= {spec.dt_max:g})" if spec.dt == "auto" else f"fixed dt <= {spec.dt:g}"
    where = f" on {args.scheduler}" if args.scheduler else (f", shard {shard[0]}/{shard[1]}" if shard else "")
    for note in spec.notes:
        ctx.say(f"note: {note}")
    ctx.say(
        f"sweep {args.file}: {spec.n_runs} rollouts of {spec.system} ({spec.mode}) in {spec.n_chunks} chunks "
        f"of {spec.chunk_size}, {spec.t_final:g} s at {step}{where}"
    )
    violations = spec.condition_violations()
    if violations:
        said = "; ".join(f"{t} in {n} of {spec.n_runs} rollouts" for t, n in violations.items())
        ctx.say(f"gains outside the sufficient conditions of {THEOREMS[spec.system]} (allowed; each rollout's are "
                f"stored in conditions_violated): {said}")  # fmt: skip
    sims: dict = {}  # the report's re-run Simulators, compiled while the chunks compute (warm_reruns)
    warm = None if args.no_report or args.no_rollouts or shard is not None else (lambda: warm_reruns(spec, ctx, sims))
    try:
        if args.scheduler is not None:
            from ..studies.sweep.dist import ClusterError, run_sweep_dask

            try:
                store = run_sweep_dask(
                    spec,
                    args.out,
                    args.scheduler,
                    resume=args.resume,
                    progress=not ctx.quiet,
                    device=args.device,
                    settings=ctx.settings,
                    log=ctx.log,
                )
            except ClusterError as exc:
                error(exc)
                return 1
        else:
            store = run_sweep(
                spec,
                args.out,
                resume=args.resume,
                progress=not ctx.quiet,
                shard=shard,
                settings=ctx.settings,
                log=ctx.log,
                meanwhile=warm,
            )
    except KeyboardInterrupt:
        from ..studies.sweep.store import SweepStore

        done = len(SweepStore(args.out, spec).done()) if (args.out / "spec.toml").exists() else 0
        again = f"--shard {args.shard}" if shard else "--resume"
        error(
            f"interrupted: {done} of {spec.n_chunks} chunks written; continue with "
            f"`jaxmm sweep {args.file} --out {args.out} {again}`"
        )
        return 130
    if shard is not None:
        left = store.missing()
        print(
            f"results: {store.zarr_path} (shard {shard[0]}/{shard[1]}: {getattr(store, 'elapsed', 0.0):.1f} s; "
            f"{spec.n_chunks - len(left)} of {spec.n_chunks} chunks in the store)"
        )
        print(f"when every shard has finished: jaxmm sweep --merge {args.out}")
        return 0
    print(f"results: {store.zarr_path} ({spec.n_runs} rollouts, {getattr(store, 'elapsed', 0.0):.1f} s)")
    execution = getattr(store, "execution", None)
    if execution:
        print(
            f"dask: {execution['n_chunks']} chunks on {len(execution['workers'])} workers, "
            f"{execution['written_by_workers']} written by the workers, {execution['gathered_by_client']} "
            "gathered by the client"
        )
    if not args.no_report:
        return render(args.out, ctx, rollouts=not args.no_rollouts, sims=sims)
    return 0


def warm_reruns(spec, ctx, sims: dict) -> None:
    """Compile and load what the report's representative re-runs need, into ``sims`` (their Simulator, as
    :func:`rerun_representatives` keys it): the rollout and its signals traced and compiled on the sweep's first
    run, its error figure drawn once (matplotlib, its fonts) into a scratch directory.

    ``jaxmm sweep`` has run_sweep call this while the chunks compute, on the thread that only waits for them:
    about a second of the report's start then overlaps the sweep (BENCHMARKS.md, session 14). A fixed step only
    (with dt = "auto" each pick has its own) and rollouts of at most :data:`WARM_MAX_STEPS` steps (a longer one
    would cost more than the compile it saves). Never raises: what fails here fails again in the re-run itself,
    which says so; the sweep must not lose its chunks to it."""
    from ..simulate import step_plan

    if spec.dt == "auto":
        return
    n_steps, dt, _ = step_plan(spec.t_final, spec.dt, None)  # the steps the sweep runs, the dt it stores
    if n_steps > WARM_MAX_STEPS:
        return
    import dataclasses
    import tempfile
    import warnings

    from ..scenarios import apply_overrides
    from .inspect import SAVE_DT, rerun_simulator
    from .simulate import write_run

    quiet = dataclasses.replace(ctx, quiet=True)
    key = (dt, SAVE_DT)
    try:
        # The process's warning filters, for a moment: the first run's numerics are the sweep's to report (its
        # device threads' Simulator warns about nothing itself, warn_numerics=False).
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if key not in sims:
                sims[key] = rerun_simulator(spec, dt, SAVE_DT, quiet)
            sim = sims[key]
            sc = apply_overrides(spec.baseline(), spec.system, spec.overrides(0))
            res = sim.run(x0=sc.x0, gains=sc.gains, plant=sc.plant, nominal=sc.nominal, task=sc.task)
            with tempfile.TemporaryDirectory() as tmp:
                write_run(Path(tmp), sim=sim, res=res, sc=sc, title="warm-up", info={}, ctx=quiet,
                          only_figures=("errors.png",))  # fmt: skip
    except Exception:  # noqa: BLE001 - see the docstring
        pass


def _merge(args, ctx) -> int:
    """--merge DIR: exit 0 when every chunk is there (COMPLETE written, report rendered), 1 naming the
    missing chunks and their shards otherwise, 2 when DIR holds no sweep."""
    from ..studies.sweep.run import merge_sweep
    from ..studies.sweep.store import IncompleteError

    try:
        store = merge_sweep(args.merge)
    except IncompleteError as exc:
        error(exc)
        return 1
    print(f"complete: {store.zarr_path} ({store.spec.n_runs} rollouts in {store.spec.n_chunks} chunks)")
    if not args.no_report:
        return render(args.merge, ctx, rollouts=not args.no_rollouts)
    return 0


def render(out: Path, ctx=None, rollouts: bool = True, sims: dict | None = None) -> int:
    """Open the finished sweep in ``out``, re-run its representative rollouts (unless ``rollouts`` is False;
    ``sims``: Simulators already built for them, :func:`warm_reruns`) and write its report into ``out/report/``."""
    from ..report.render import render_report
    from ..studies.sweep.store import open_results

    ds = open_results(out)
    done = rerun_representatives(ds, out, ctx, sims) if rollouts and ctx is not None else None
    info = render_report(ds, out, rollouts=done)
    print(f"report: {info['html']}")
    return 0


def rerun_representatives(ds, out: Path, ctx, sims: dict | None = None) -> list:
    """Re-run the report's representative rollouts (:func:`jaxmm.report.maps.representative_runs`) with
    ``jaxmm inspect``'s code into ``out/report/rollouts/<name>/`` (trajectory.npz, run.json and the error
    figure the report embeds; the command in the report draws every figure); returns what the report embeds.
    ``sims``: {(dt, save_dt): Simulator} shared by the re-runs (one compilation for all), filled as needed."""
    import dataclasses
    import shutil

    from ..report.maps import representative_runs
    from ..report.render import REPORT_DIR, inspect_command
    from .inspect import inspect_rollout

    picks = representative_runs(ds)
    if not picks:
        return []
    base = out / REPORT_DIR / "rollouts"
    shutil.rmtree(base, ignore_errors=True)  # rollouts of an earlier rendering may be other picks
    done, sims = [], {} if sims is None else sims
    ctx.say(f"re-running {len(picks)} representative rollouts ({', '.join(p['name'] for p in picks)}) into {base}")
    for p in picks:
        d = base / p["name"]
        quiet = dataclasses.replace(ctx, quiet=True)  # fresh timings per rollout
        cmd = inspect_command(str(out), p["at"]).split()
        try:
            r = inspect_rollout(
                out, p["at"], d, quiet, exact=True, command=cmd, sims=sims, only_figures=("errors.png",), results=ds
            )  # the rest: the command, when wanted (8 s each)
        except InputError as exc:  # the report then lists this one's command instead of its figure
            ctx.say(f"representative rollout {p['name']} not re-run: {exc}")
            continue
        s = r["summary"]
        line = (
            f"{s['outcome']}; final errors platform {s['final_error']['platform']:.3g}, arm "
            f"{s['final_error']['arm']:.3g}" + ("" if r["agrees"] else "; DIFFERS from the stored metrics")
        )
        done.append(dict(name=p["name"], dir=str(d), path=f"rollouts/{p['name']}/errors.png",
                         png=(d / "errors.png").read_bytes(), summary=line))  # fmt: skip
    return done


def run_report(args, ctx) -> int:
    return render(args.dir, ctx, rollouts=not args.no_rollouts)
