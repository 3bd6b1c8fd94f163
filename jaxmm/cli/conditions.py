"""``jaxmm conditions``: empirical stability boundaries against the paper's sufficient gain conditions."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..choices import CONDITION_CRITERIA, SYSTEM_NAMES
from ..errors import InputError
from ._common import add_command, number

# jaxmm.studies.conditions.SearchSettings' defaults and its horizon rule, repeated here so that --help imports
# no JAX or NumPy (tests/test_conditions.py checks they agree).
SEARCH_DEFAULTS = dict(points=7, span=10.0, limit=1e-4, rel_width=0.05, max_rounds=10)
N_TIME_CONSTANTS, T_MIN, T_MAX = 3.0, 5.0, 200.0


def add_parser(sub):
    d = argparse.Namespace(**SEARCH_DEFAULTS)
    p = add_command(
        sub,
        "conditions",
        help="bracket the empirical stability boundary of each sufficient gain condition",
        description="For each sufficient gain condition of the paper (Theorem 1: k3 > 1/2, K1 > 1/2; Theorem 2: "
        "also Lambda > I/2, K2 > Kmax^2/2) vary that gain, the others at the paper's values, from a fixed set of "
        "Monte-Carlo starts near the paper start: extend the range until a failing and a passing gain are found "
        "(or --limit x the bound is reached), then bisect to --rel-width. Reports the bracket against the "
        "theoretical bound and their ratio, the convergence criterion, Kmax, and the Lyapunov function's increases "
        "as counts (figures, conditions.md, conditions.json; one sweep per round in DIR/sweep_<gain>/round_<k>/).",
        epilog=f"Horizon: by default {N_TIME_CONSTANTS:g} time constants of the slowest theoretical rate of the "
        f"loop tested over each round's gains (the platform's linearised Samson loop r^2 + k3 r + k2 v^2 = 0 for k3 "
        f"and K1, Lambda's smallest eigenvalue for Lambda and K2; in dynamic mode also the subsystem's "
        f"velocity-error loop Q* Edot = -K E at the paper start), within [{T_MIN:g}, {T_MAX:g}] s; a shorter "
        "--t-final is kept and every gain too slow for it is named in a warning.",
    )
    p.add_argument("--system", required=True, choices=SYSTEM_NAMES, help="the system whose theorem is tested")
    p.add_argument("--conditions", default=None, metavar="LIST", help="comma-separated, e.g. k3,K1 (default: all)")
    p.add_argument("--samples", type=number(int), default=6, metavar="N", help="Monte-Carlo starts per gain value")
    p.add_argument("--points", type=number(int), default=d.points, metavar="M", help="gains evaluated per round")
    p.add_argument("--span", type=number(float), default=d.span, metavar="F",
                   help="round 0 spans bound/F..bound*F; each extension round a factor F")  # fmt: skip
    p.add_argument("--limit", type=number(float), default=d.limit, metavar="L",
                   help="extend down to L x bound (up to bound / L) at most")  # fmt: skip
    p.add_argument("--rel-width", type=number(float), default=d.rel_width, metavar="W",
                   help="bisect until passing / failing gain - 1 <= W")  # fmt: skip
    p.add_argument("--max-rounds", type=number(int), default=d.max_rounds, metavar="R", help="rounds at most")
    p.add_argument("--criterion", default="decay", choices=CONDITION_CRITERIA,
                   help="decay: the governed subsystem settles or decays within the horizon; strict: outcome "
                   "converged")  # fmt: skip
    p.add_argument("--t-final", type=number(float), default=None, metavar="T",
                   help="horizon, s (default: from the slowest theoretical rate, see below)")  # fmt: skip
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
    from ..studies.conditions import SearchSettings, parse_conditions, run_conditions
    from ..systems.theory import THEOREMS

    conds = parse_conditions(args.system, args.conditions)
    search = SearchSettings(points=args.points, span=args.span, limit=args.limit, rel_width=args.rel_width,
                            max_rounds=args.max_rounds).check()  # fmt: skip
    if args.samples < 1:
        raise InputError(f"--samples must be at least 1, got {args.samples}")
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
        search=search,
        t_final=args.t_final,
        dt=args.dt,
        criterion=args.criterion,
        progress=not ctx.quiet,
        log=ctx.log,
        settings=ctx.settings,
    )
    files = {r.condition: plot_condition_study(r, out / f"condition_{r.condition}.png") for r in results}
    files["markdown"] = write_text_atomic(
        out / "conditions.md", conditions_markdown(args.system, THEOREMS[args.system], results)
    )
    files["json"] = out / "conditions.json"
    for r in results:
        print(r.headline())
        print(f"  Lyapunov function: {r.lyapunov.statement(r.condition_info.text)}")
        for w in r.warnings:
            print(f"  warning: {w}")
    for k, p in files.items():
        print(f"{'figure ' + k if k not in ('markdown', 'json') else 'table (' + k + ')'}: {p}")
    return 0
