"""``jaxmm conditions``: empirical stability boundaries against the paper's sufficient gain conditions."""

from __future__ import annotations

import math
from pathlib import Path

from ..choices import SYSTEM_NAMES
from ..errors import InputError
from ._common import add_command, number


def add_parser(sub):
    p = add_command(
        sub,
        "conditions",
        help="empirical stability boundaries vs the paper's sufficient gain conditions",
        description="Sweep each gain across its sufficient-condition bound (Theorem 1: k3, K1; Theorem 2: also "
        "Lambda, K2 > Kmax^2/2) with Monte-Carlo starts near the paper's, and report the empirical boundary, Kmax "
        "and the Lyapunov check (figures, conditions.md, conditions.json in DIR).",
    )
    p.add_argument("--system", required=True, choices=SYSTEM_NAMES, help="the system whose theorem is tested")
    p.add_argument("--conditions", default=None, metavar="LIST", help="comma-separated, e.g. k3,K1 (default: all)")
    p.add_argument("--samples", type=number(int), default=6, metavar="N", help="Monte-Carlo starts per gain value")
    p.add_argument(
        "--points", type=number(int), default=7, metavar="M", help="gain values (log-spaced, bound/10..bound*10)"
    )
    p.add_argument("--t-final", type=number(float), default=10.0, metavar="T", help="horizon, s")
    p.add_argument(
        "--dt", type=number(float), default=None, metavar="DT", help="RK4 step (default: from the largest gain)"
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)
    return p


def run(args, ctx) -> int:
    from ..io import write_text_atomic
    from ..report.studies import conditions_markdown, plot_condition_study
    from ..studies.conditions import parse_conditions, run_conditions
    from ..systems.theory import THEOREMS

    conds = parse_conditions(args.system, args.conditions)
    for flag, v in (("--samples", args.samples), ("--points", args.points)):
        if v < 1 or (flag == "--points" and v < 2):
            raise InputError(f"{flag} must be at least {2 if flag == '--points' else 1}, got {v}")
    for flag, v in (("--t-final", args.t_final), ("--dt", args.dt)):
        if v is not None and not (v > 0 and math.isfinite(v)):
            raise InputError(f"{flag} must be a positive finite number of seconds, got {v:g}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    for c in conds:
        d = out / f"sweep_{c}"
        if d.exists() and any(d.iterdir()):
            raise InputError(f"--out {out}: {d} already holds a study; choose a new directory")
    results = run_conditions(
        args.system,
        conds,
        out,
        samples=args.samples,
        points=args.points,
        t_final=args.t_final,
        dt=args.dt,
        progress=not ctx.quiet,
        log=ctx.log,
        settings=ctx.settings,
    )
    files = {r.condition: plot_condition_study(r, out / f"condition_{r.condition}.png") for r in results}
    files["markdown"] = write_text_atomic(
        out / "conditions.md", conditions_markdown(args.system, THEOREMS[args.system], results)
    )
    files["json"] = out / "conditions.json"
    for k, p in files.items():
        print(f"{'figure ' + k if k not in ('markdown', 'json') else 'table (' + k + ')'}: {p}")
    return 0
