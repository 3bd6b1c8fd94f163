"""``jaxmm inspect``: re-run one rollout of a finished sweep by its coordinates, with the full trajectory.

    jaxmm inspect DIR --at gains.K2=10 --at init.l=0.5 --out OUT

Each ``--at KEY=VALUE`` names a sweep axis by its key (``gains.K2``) or by its Dataset name (``gains_K2``)
and a value: the nearest grid value is taken (``--exact``: the value must be a grid value), on a relative
axis the value is a factor of the baseline, as in the store. A Monte-Carlo sweep takes ``--at sample=I`` (the
sample index), or the sampled keys' values (the nearest sample, distances scaled by the box). An axis with
one value may be left out; any other missing axis is an error that lists the axes and their values.

The rollout is rebuilt from the sweep file in DIR (its baseline, ``[set]`` overrides and the run's own
overrides), at the step the sweep ran it at (its stored ``dt``), and written as ``jaxmm simulate`` writes
(:func:`jaxmm.cli.simulate.write_run`: trajectory.npz, the figures, run.json); run.json adds the sweep, the
coordinates chosen and the stored metrics of that run next to the re-run's, which agree to rounding.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import InputError
from ._common import PROG, add_command, check_out_dir, number, positive

SAMPLE = "sample"
SAVE_DT = 0.01  # s, the saved trajectory's interval (--save-dt; the report's re-runs use it too)


def add_parser(sub):
    p = add_command(
        sub,
        "inspect",
        help="re-run one rollout of a finished sweep by its coordinates; write its trajectory and figures",
        description="Re-run one rollout of the sweep in DIR, chosen by its coordinates (--at KEY=VALUE, one per "
        "axis: the nearest grid value, or --exact; --at sample=I for Monte-Carlo samples), and write "
        "trajectory.npz, the figures and run.json into --out, as `jaxmm simulate` does.",
        epilog="Example: jaxmm inspect out/roa --at init.l=0.5 --at init.theta_err=-1.2 --out out/roa_one. KEY is "
        "the sweep file's key (gains.K2) or the Dataset's dimension name (gains_K2); on a relative axis VALUE is "
        "the factor of the baseline.",
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="a finished sweep's output directory")
    p.add_argument(
        "--at", action="append", default=[], metavar="KEY=VALUE", help="a coordinate of the rollout; repeatable"
    )
    p.add_argument("--exact", action="store_true", help="require grid values (default: the nearest one)")
    p.add_argument(
        "--save-dt", type=number(float), default=SAVE_DT, metavar="S", help="interval of the saved trajectory, s"
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (created if needed)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=run)
    return p


def _parse_at(items) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--at {item!r}: expected KEY=VALUE, e.g. gains.K2=10")
        k, v = (t.strip() for t in item.split("=", 1))
        try:
            out[k] = float(v)
        except ValueError:
            raise InputError(f"--at {item!r}: {v!r} is not a number") from None
    return out


def locate(spec, at: dict, exact: bool = False) -> tuple[tuple[int, ...], list[str]]:
    """The run index per dimension of ``spec`` (grid axes, then the sample) that ``at`` names, and a note per
    coordinate that was rounded to the nearest one. InputError naming the key for anything that does not fit."""
    import numpy as np

    from ..studies.sweep.store import dim_name

    keys = {a.key: a for a in spec.axes}
    by_dim = {dim_name(a.key): a.key for a in spec.axes}
    sampled = dict(spec.montecarlo.box) if spec.montecarlo else {}
    sampled_dims = {dim_name(k): k for k in sampled}
    given, notes = {}, []
    for k, v in at.items():
        key = by_dim.get(k, sampled_dims.get(k, k))
        if key not in keys and key not in sampled and key != SAMPLE:
            known = [a.key for a in spec.axes] + ([SAMPLE, *sampled] if sampled else [])
            raise InputError(f"--at {k}: not a dimension of this sweep; expected one of {known}")
        if key in given:
            raise InputError(f"--at {k}: given twice")
        given[key] = v
    pos = []
    for a in spec.axes:
        vals = np.asarray(a.values, float)
        if a.key not in given:
            if len(vals) == 1:
                pos.append(0)
                continue
            raise InputError(f"--at {a.key}=VALUE is needed: the sweep has {len(vals)} values of {a.key} "
                             f"({_values_text(vals)})")  # fmt: skip
        v = given[a.key]
        if not math.isfinite(v):
            raise InputError(f"--at {a.key}: {v} is not a finite number")
        d = np.abs(np.log(vals / v)) if (a.scale == "log" and v > 0 and np.all(vals > 0)) else np.abs(vals - v)
        i = int(np.argmin(d))
        if not math.isclose(vals[i], v, rel_tol=1e-9, abs_tol=1e-12):
            if exact:
                raise InputError(f"--at {a.key}={v:g} is not a grid value (--exact); the values are "
                                 f"{_values_text(vals)}")  # fmt: skip
            notes.append(f"{a.key} = {vals[i]:.6g}, the grid value nearest to {v:g}")
        pos.append(i)
    if spec.montecarlo:
        n = spec.montecarlo.samples
        picked = [k for k in sampled if k in given]
        if SAMPLE in given:
            if picked:
                raise InputError(f"--at sample and --at {picked[0]}: give the sample index or the sampled values")
            i = given[SAMPLE]
            if not (float(i).is_integer() and 0 <= i < n):
                raise InputError(f"--at sample={i:g}: expected an index 0 .. {n - 1}")
            pos.append(int(i))
        elif picked:
            draws = spec.samples()
            dist = sum(((draws[k] - given[k]) / (sampled[k][1] - sampled[k][0])) ** 2 for k in picked)
            i = int(np.argmin(dist))
            notes.append(f"sample {i}, the nearest to " + ", ".join(f"{k} = {given[k]:g}" for k in picked) + " ("
                         + ", ".join(f"{k} = {draws[k][i]:.6g}" for k in sampled) + ")")  # fmt: skip
            pos.append(i)
        elif n == 1:
            pos.append(0)
        else:
            raise InputError(f"--at sample=I is needed (0 .. {n - 1}), or the sampled keys' values "
                             f"({', '.join(sampled)})")  # fmt: skip
    return tuple(pos), notes


def _values_text(vals) -> str:
    v = [f"{x:.6g}" for x in vals]
    return ", ".join(v) if len(v) <= 12 else f"{', '.join(v[:5])}, ..., {', '.join(v[-3:])}"


def rerun_simulator(spec, dt: float, save_dt: float, ctx):
    """The Simulator that re-runs rollouts of the sweep ``spec`` at step ``dt``, saving every ``save_dt`` s: the
    sweep's configuration (:func:`jaxmm.studies.sweep.run.spec_simulator`) with a trajectory kept, warning
    about its numerics as ``jaxmm simulate`` does."""
    from ..studies.sweep.run import spec_simulator

    return spec_simulator(spec, dt, ctx.settings, ctx.log, save_dt=save_dt, shard=True, warn_numerics=True)


def inspect_rollout(sweep_dir, at: dict, out: Path, ctx, *, exact: bool = False, save_dt: float = SAVE_DT,
                    command=None, sims: dict | None = None, only_figures=None, results=None) -> dict:  # fmt: skip
    """Re-run the rollout of the sweep in ``sweep_dir`` at ``at`` ({key: value}) and write it into ``out``
    (see the module docstring); returns :func:`jaxmm.cli.simulate.write_run`'s result plus ``at`` (the
    coordinates used), ``notes``, ``stored`` (the store's metrics of that run) and ``agrees``. ``sims``: a
    cache of Simulators by step across calls on one sweep (one compilation for several rollouts);
    ``only_figures``: draw only these figures (default: every one ``jaxmm simulate`` draws); ``results``: the
    sweep's Dataset already opened (:func:`~jaxmm.studies.sweep.store.open_results`; a quarter of a second per
    opening of a 64 x 64 store, paid once for a report's several rollouts)."""
    import numpy as np

    from ..io import json_safe
    from ..outcomes import NO_OUTCOME, outcome_name
    from ..scenarios import apply_overrides
    from ..studies.sweep.store import SweepStore, open_results
    from .simulate import write_run

    store = SweepStore.open(sweep_dir)
    spec = store.spec
    pos, notes = locate(spec, at, exact)
    ds = open_results(sweep_dir, allow_incomplete=True) if results is None else results
    sel = dict(zip(ds["outcome"].dims, pos, strict=True))
    here = ds.isel(sel)
    if int(here["outcome"]) == NO_OUTCOME:
        raise InputError(f"{sweep_dir}: that rollout has not been computed yet (its chunk is missing)")
    flat = int(np.ravel_multi_index(pos, spec.shape))
    overrides = spec.overrides(flat)
    sc = apply_overrides(spec.baseline(), spec.system, overrides)
    dt = float(here["dt"]) if math.isfinite(float(here["dt"])) else (spec.dt_max if spec.dt == "auto" else spec.dt)
    positive("--save-dt", save_dt)
    sims = {} if sims is None else sims
    if (dt, save_dt) not in sims:
        sims[dt, save_dt] = rerun_simulator(spec, dt, save_dt, ctx)
    sim = sims[dt, save_dt]
    check_out_dir(out)
    chosen = {a.key: float(a.values[i]) for a, i in zip(spec.axes, pos, strict=False)}
    if spec.montecarlo:
        chosen["sample"] = int(pos[-1])
    ctx.say(f"inspect {sweep_dir}: run {flat} of {spec.n_runs} at " + ", ".join(f"{k} = {v:.6g}" for k, v in
            chosen.items()) + (f" ({'; '.join(notes)})" if notes else ""))  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    with ctx.step("rollout", "compiling and running the rollout"):
        res = sim.run(x0=sc.x0, gains=sc.gains, plant=sc.plant, nominal=sc.nominal, task=sc.task)
    stored = {k: json_safe(np.asarray(here[k].values)) for k in ("outcome", "final_error", "rate", "settling_time")}
    stored["outcome"] = outcome_name(int(here["outcome"]))
    again = res.summary
    fe_s, fe_r = np.asarray(here["final_error"].values, float), np.asarray(again["final_error"], float)
    agrees = bool(outcome_name(int(again["outcome"])) == stored["outcome"]
                  and np.allclose(fe_r, fe_s, rtol=1e-6, atol=1e-12, equal_nan=True))  # fmt: skip
    sets = ", ".join(f"{k}={v:.6g}" for k, v in chosen.items())
    title = f"sweep {Path(sweep_dir).name}: {spec.system}, {spec.mode} mode, at {sets}"
    if len(title) > 100:
        title = f"sweep {Path(sweep_dir).name}: {spec.system}, {spec.mode} mode, run {flat}"
    info = {
        "command": list(command) if command is not None else [PROG, *ctx.argv],
        "sweep": str(sweep_dir),
        "sweep_spec": spec.path,
        "run_index": flat,
        "at_requested": dict(at),
        "at": chosen,
        "at_notes": notes,
        "overrides": {**spec.fixed, **overrides},
        "dt_requested": dt,
        "save_dt_requested": save_dt,
        "stored_in_sweep": stored,
        "agrees_with_sweep": agrees,
    }
    written = write_run(out, sim=sim, res=res, sc=sc, title=title, info=info, ctx=ctx, only_figures=only_figures)
    return dict(written, at=chosen, notes=notes, stored=stored, agrees=agrees, run_index=flat)


def run(args, ctx) -> int:
    from .simulate import print_written

    at = _parse_at(args.at)
    positive("--save-dt", args.save_dt)
    r = inspect_rollout(args.dir, at, Path(args.out), ctx, exact=args.exact, save_dt=args.save_dt)
    print("rollout: " + ", ".join(f"{k} = {v:.6g}" for k, v in r["at"].items()) + f" (run {r['run_index']})")
    for n in r["notes"]:
        print(f"  nearest: {n}")
    print_written(r)
    word = "agrees with" if r["agrees"] else "DIFFERS from"
    print(f"re-run {word} the sweep's stored metrics: outcome {r['summary']['outcome']} (stored "
          f"{r['stored']['outcome']})")  # fmt: skip
    return 0


__all__ = ["add_parser", "run", "inspect_rollout", "locate"]
