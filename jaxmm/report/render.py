"""The sweep report: figures, ``report.md`` and one self-contained ``report.html`` from a finished sweep.

:func:`render_report` reads ``DIR`` with :func:`jaxmm.studies.sweep.store.open_results`
and writes into ``DIR/report/``:

- one PNG per figure (:mod:`jaxmm.report.maps` decides which apply: outcome
  classes always; a region-of-attraction map with two initial-condition
  grid axes (``x0.*``, ``init.*``); a Monte-Carlo scatter, ROA fraction with
  its Wilson interval and the certified Lyapunov level c* with samples; a
  convergence-rate heatmap over two gain axes (else over the first two grid
  axes); a line plot per grid axis; the Pareto front of rate against peak
  input; a few representative rollouts, see below), the rest is said in a "Skipped" list;
- ``report.md``: an index of the figures, the figures as image links, the
  tables (outcome fractions, ROA estimates, Pareto front, best gains, the
  sweep file verbatim) and a provenance footer;
- ``report.html``: the same document with the figures embedded as base64
  ``data:`` URIs (no external files, no scripts).

The document is built once as a list of blocks and written twice, so the two
files always list the same figures.

Representative rollouts (best, worst, one on each side of an empirical
boundary: :func:`jaxmm.report.maps.representative_runs`) are picked from the
Dataset alone, and the report gives the ``jaxmm inspect DIR --at ...`` command
that re-runs each. Re-running them is the CLI's job (``jaxmm sweep`` and
``jaxmm report`` do it, into ``DIR/report/rollouts/<name>/``, unless
``--no-rollouts``); when it passes their figures in (``rollouts``), the report
embeds each one's error figure next to its command.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from ..io import write_atomic, write_text_atomic
from . import maps as M

REPORT_DIR = "report"
MAX_LINE_PLOTS = 6
INDEX_BEGIN, INDEX_END = "<!-- figure-index -->", "<!-- /figure-index -->"


@dataclasses.dataclass
class Table:
    header: list
    rows: list
    caption: str = ""


@dataclasses.dataclass
class Block:
    kind: str  # "h2", "p", "figure", "table", "pre" (TOML), "list" (of strings)
    content: object
    number: int = 0  # figure number


@dataclasses.dataclass
class Report:
    title: str
    blocks: list
    figures: list  # FigureItem, in order
    skipped: list
    footer: list  # (label, value)


# --- building -----------------------------------------------------------------------------------
def _coord_header(ds, key: str) -> str:
    if key == M.SAMPLE:
        return "sample #"
    return M.axis_label(ds, key)


def _coord_keys(coords: dict) -> list:
    return list(coords)


def _unit_text(ds) -> str:
    if M.SAMPLE in ds.dims and M.grid_dims(ds):
        return f"grid point (worst case over its {ds.sizes[M.SAMPLE]} samples)"
    return "rollout"


def _overview(ds) -> Table:
    cfg = _json(ds.attrs.get("summary_config"))
    dims = ", ".join(f"{M.key_of(ds, d)} ({ds.sizes[d]}, {M.axis_scale(ds, d) if d != M.SAMPLE else 'Monte-Carlo'})"
                     for d in M.run_dims(ds))  # fmt: skip
    rows = [
        ["system", str(ds.attrs.get("system", "?"))],
        ["mode", str(ds.attrs.get("mode", "?"))],
        ["rollouts", str(int(np.asarray(ds["outcome"]).size))],
        ["dimensions", dims],
    ]
    keys = M.sampled_keys(ds)
    if keys:
        rows.append(["sampled keys", ", ".join(M.key_of(ds, k) for k in keys)])
    rows += [
        ["horizon t_final", f"{M.fmt(ds.attrs.get('t_final', math.nan))} s"],
        ["convergence tolerance", M.fmt(cfg.get("tol", math.nan)) if cfg else "?"],
    ]
    return Table(["item", "value"], rows)


def _step_summary(ds) -> tuple[str, Table | None]:
    """What step the rollouts ran at, from the Dataset's ``dt``, ``dt_refinements`` and ``outcome``: with
    dt = "auto", the steps used, how many rollouts were rerun at smaller steps and how many stayed numerically
    unresolved after the last halving; with a fixed dt, how many it left unresolved."""
    from ..outcomes import UNRESOLVED

    outcome = np.asarray(ds["outcome"].values).ravel()
    unresolved = outcome == UNRESOLVED
    n = outcome.size
    dt = np.asarray(ds["dt"].values, float).ravel() if "dt" in ds else np.full(n, np.nan)
    ran = np.isfinite(dt)
    requested = ds.attrs.get("dt_requested")
    if str(requested) != "auto":
        text = (f"Step: fixed, dt = {M.fmt(float(np.nanmax(dt)) if ran.any() else requested)} s for every rollout; "
                f"{int(unresolved.sum())} of {n} numerically unresolved (RK4 met |lambda dt| beyond 2.78)")  # fmt: skip
        if unresolved.any():
            text += '; dt = "auto" (stiffness-aware steps, the default) or a smaller dt would resolve them'
        return text + ".", None
    ref = np.asarray(ds["dt_refinements"].values).ravel() if "dt_refinements" in ds else np.zeros(n, int)
    rerun = ref > 0
    halvings = int(ref.max()) if ref.size else 0
    text = (f"Step: dt = \"auto\" (each rollout's from its stiffness at the start, at most "
            f"{M.fmt(float(ds.attrs.get('dt_max', math.nan)))} s); {int(rerun.sum())} of {n} rollouts were rerun at "
            f"smaller steps (numerically unresolved along the motion at their first step), and "
            f"{int((rerun & unresolved).sum())} of those stayed numerically unresolved after the last halving"
            + (f" ({halvings} halvings at most)" if halvings else "")
            + (f"; {int(unresolved.sum())} rollouts are numerically unresolved in all" if unresolved.any() else "")
            + ".")  # fmt: skip
    steps, counts = np.unique(dt[ran], return_counts=True)
    rows = [[M.fmt(float(v)), str(int(c)), str(int((rerun & (dt == v)).sum()))]
            for v, c in zip(steps, counts, strict=True)]  # fmt: skip
    return text, Table(["RK4 step (s)", "rollouts", "of them rerun"], rows, "Steps the rollouts ran at (dt = auto).")


def _json(text) -> dict:
    try:
        out = json.loads(text)
        return out if isinstance(out, dict) else {}
    except (TypeError, ValueError):
        return {}


def build(ds, rollouts: list | None = None, sweep_dir: str = "DIR") -> Report:
    """The report document of a sweep Dataset (figures drawn, nothing written).

    ``rollouts``: what the CLI re-ran of :func:`jaxmm.report.maps.representative_runs` (dicts with ``name``,
    ``png`` (bytes of its error figure), ``path`` (relative to the report directory) and ``summary`` (one
    line)); None: the picks are listed with the commands that re-run them. ``sweep_dir``: the directory
    the commands name."""
    system = str(ds.attrs.get("system", ""))
    grid = M.grid_dims(ds)
    if grid:
        ds = ds.sortby(grid)  # a values = [...] list may be unsorted; maps and lines need increasing axes
    has_mc = M.SAMPLE in ds.dims
    k_max = M.kmax(ds) if system == "nhnh" else math.nan
    baselines = M.baseline_values(ds)
    names = M.outcome_names(ds)
    blocks, figures, skipped = [], [], []

    def add_fig(item):
        figures.append(item)
        blocks.append(Block("figure", item, len(figures)))

    desc = str(ds.attrs.get("description", "")).strip()
    blocks.append(Block("h2", "Overview"))
    if desc:
        blocks.append(Block("p", desc))
    if not int(ds.attrs.get("complete", 1)):
        blocks.append(Block("p", "Warning: this sweep is incomplete; unfinished runs carry outcome code -1."))
    blocks.append(Block("table", _overview(ds)))

    # Outcome classes
    blocks.append(Block("h2", "Outcome classes"))
    add_fig(M.outcome_bars(ds))
    rows = M.outcome_fractions(ds["outcome"].values, names)
    n_all = sum(r["count"] for r in rows)
    blocks.append(Block("table", Table(
        ["outcome", "rollouts", "fraction"],
        [[r["name"], str(r["count"]), M.fmt(r["fraction"])] for r in rows] + [["total", str(n_all), M.fmt(1.0)]],
        "Fraction of rollouts per outcome class.")))  # fmt: skip
    text, table = _step_summary(ds)
    blocks.append(Block("p", text))
    if table is not None:
        blocks.append(Block("table", table))

    # Region of attraction (a heading only where there is something under it)
    ic = [d for d in grid if M.is_initial(M.key_of(ds, d))]
    scen = [d for d in grid if M.is_scenario(M.key_of(ds, d))]
    if len(ic) >= 2 or (ic and scen) or has_mc:
        blocks.append(Block("h2", "Region of attraction"))
    if len(ic) >= 2:
        add_fig(M.roa_grid_map(ds, ic[0], ic[1]))
    elif ic and scen:  # the ROA against a path's curvature, a limit, a noise level
        add_fig(M.roa_grid_map(ds, ic[0], scen[0]))
    else:
        found = f" (found {', '.join(M.key_of(ds, d) for d in ic)})" if ic else ""
        skipped.append(f"ROA grid map: needs two initial-condition grid axes (x0.*, init.*), or one and a path, limit "
                       f"or noise axis{found}")  # fmt: skip
    if has_mc:
        roa, notes = M.roa_rows(ds)
        add_fig(M.roa_samples_map(ds, roa))
        header = [_coord_header(ds, d) for d in grid] + ["converged / samples", "ROA fraction",
                                                           "95 % Wilson interval", "c* (Lyapunov level)",
                                                           "samples with V(0) < c*"]  # fmt: skip
        trows = []
        for r in roa:
            cells = ([M.fmt(r["coords"][d]) for d in grid] if r["coords"] is not None
                     else ["all pooled"] + [""] * (len(grid) - 1))  # fmt: skip
            trows.append(cells + [f"{r['k']} / {r['n']}", M.fmt(r["fraction"]),
                                  f"[{M.fmt(r['low'])}, {M.fmt(r['high'])}]", M.fmt(r["c_star"]),
                                  str(r["n_inside"])])  # fmt: skip
        cap = (
            "Monte-Carlo estimate of the region of attraction: fraction of converged samples with its 95 % Wilson "
            "score interval; c* is the smallest Lyapunov value V(0) (paper (19)/(34)/(39)) among non-converged "
            "samples, so every sample with V(0) < c* converged (inf: all converged)."
        )
        if grid:
            cap += " One row per grid point, then all samples pooled over the grid."
        if notes:
            cap += " " + "; ".join(notes) + "."
        blocks.append(Block("table", Table(header, trows, cap)))
    else:
        skipped.append("Monte-Carlo ROA scatter, fraction and Lyapunov level set: the sweep has no samples")

    # Convergence-rate map
    blocks.append(Block("h2", "Convergence rate"))
    n_before = len(figures)
    gains = [d for d in grid if M.is_gain(M.key_of(ds, d))]
    pair = (gains[0], gains[1]) if len(gains) >= 2 else (grid[0], grid[1]) if len(grid) >= 2 else None
    if pair is not None:  # the platform and the arm apart: the slower one's rate alone hides the other's
        for sub in M.SUBSYSTEM_NAMES:
            add_fig(M.rate_map(ds, *pair, k_max, baselines, subsystem=sub))
    if pair is not None and len(gains) < 2:
        skipped.append(f"rate map over two gain axes: the sweep has {len(gains)} gain axes; the rate maps are "
                       f"drawn over {M.key_of(ds, grid[0])} x {M.key_of(ds, grid[1])} instead")  # fmt: skip
    elif pair is None:
        skipped.append(f"rate heatmap: needs two grid axes (the sweep has {len(grid)})")
    if grid:
        for d in grid[:MAX_LINE_PLOTS]:
            add_fig(M.line_plot(ds, d, k_max, baselines))
        if len(grid) > MAX_LINE_PLOTS:
            skipped.append(f"line plots: drawn for the first {MAX_LINE_PLOTS} of {len(grid)} grid axes")
    else:
        skipped.append("line plots: no grid axis (only Monte-Carlo samples)")
    if len(figures) == n_before:
        blocks.append(Block("p", "No rate heatmap or line plot: the sweep has no grid axis (see Skipped); the "
                                 "rates are in the tables below."))  # fmt: skip

    # Pareto front and best gains (units: grid points, worst case over samples; or rollouts)
    units = M.unit_metrics(ds)
    coords, values = M.flatten(units, ds)
    unit_text = _unit_text(ds)
    conv = np.asarray(values["converged"], bool)
    front = M.pareto_front(np.where(conv, values["rate"], np.nan), values["torque"])
    ckeys = _coord_keys(coords)
    kinematic = str(ds.attrs.get("mode")) == "kinematic"
    blocks.append(Block("h2", "Pareto front: convergence rate against peak input"))
    if kinematic:
        skipped.append("Pareto front and peak-torque ranking: kinematic mode computes no torques")
        blocks.append(Block("p", "Kinematic mode: velocities are imposed and no torques are computed, so there is "
                                 "no trade-off of rate against peak input to show."))  # fmt: skip
    elif front.size:
        add_fig(M.pareto_plot(ds, coords, values, front, unit_text))
        header = [_coord_header(ds, k) for k in ckeys] + ["rate [1/s]", "peak input [N m]", "settling time [s]"]
        trows = [[M.fmt(coords[k][i]) for k in ckeys]
                 + [M.fmt(values["rate"][i]), M.fmt(values["torque"][i]), M.fmt(values["settling"][i])]
                 for i in front]  # fmt: skip
        blocks.append(Block("table", Table(header, trows,
                                           f"Non-dominated converged units (one unit: a {unit_text}), by increasing "
                                           "peak input: rate maximised, peak input minimised.")))  # fmt: skip
    else:
        skipped.append("Pareto front: no converged run with a finite rate and peak input")
        blocks.append(Block("p", "No Pareto front: no converged run with a finite rate and peak input."))
    if not kinematic:
        blocks.append(Block("h2", "Best gains under a torque limit"))
        blocks.append(_limit_table(ds, coords, values, ckeys, unit_text))

    blocks.append(Block("h2", "Best gains by metric"))
    best = M.best_rows(coords, values)
    header = (["metric", "best value"] + [_coord_header(ds, k) for k in ckeys]
              + ["rate [1/s]", "settling time [s]", "peak input [N m]"])  # fmt: skip
    trows = []
    for b in best:
        if kinematic and b["metric"] == "min peak torque":
            trows.append([b["metric"], "n/a (kinematic mode: no torques)"] + [""] * (len(ckeys) + 3))
            continue
        if b["index"] is None:
            trows.append([b["metric"], "none converged"] + [""] * (len(ckeys) + 3))
            continue
        torque = "n/a" if kinematic else M.fmt(b["values"]["torque"])  # kinematic mode computes no torques
        trows.append([b["metric"], f"{M.fmt(b['value'])} {b['unit']}"] + [M.fmt(b["coords"][k]) for k in ckeys]
                     + [M.fmt(b["values"][k]) for k in ("rate", "settling")] + [torque])  # fmt: skip
    blocks.append(Block("table", Table(header, trows,
                                       f"Best converged unit (one unit: a {unit_text}) per metric; the rate is the "
                                       "slower subsystem's, the settling time the later one's, the peak input the "
                                       "largest over the inputs.")))  # fmt: skip

    _representative(ds, blocks, add_fig, rollouts, sweep_dir)

    blocks.append(Block("h2", "Lyapunov function along the rollouts"))
    lyap = lyapunov_increases(ds)
    blocks.append(Block("p", lyap["summary"]))
    if lyap["rows"]:
        blocks.append(Block("table", Table(lyap["header"], lyap["rows"], lyap["caption"])))

    blocks.append(Block("h2", "Sweep specification"))
    blocks.append(Block("pre", str(ds.attrs.get("spec_toml", "(not stored)"))))

    prov = _json(ds.attrs.get("provenance"))
    footer = [(k, str(v)) for k, v in prov.items()]
    footer += [("right-hand side", str(ds.attrs.get("rhs", "?"))),
               ("precision", str(ds.attrs.get("precision", "?"))), ("dt used", f"{M.fmt(ds.attrs.get('dt_used'))} s"),
               ("t_final", f"{M.fmt(ds.attrs.get('t_final'))} s"), ("coriolis", str(ds.attrs.get("coriolis", "?"))),
               ("correction", str(ds.attrs.get("correction", "?"))),
               ("summary config", str(ds.attrs.get("summary_config", "?")))]  # fmt: skip
    title = f"Sweep report: {desc}" if desc else "Sweep report"
    return Report(title, blocks, figures, skipped, footer)


def _limit_table(ds, coords, values, ckeys, unit_text) -> Block:
    """The "best gains under this limit" table (:func:`jaxmm.report.maps.limit_rows`), beside the Pareto front."""
    rows, key = M.limit_rows(coords, values, ds)
    if not rows:
        return Block("p", "No converged run with a finite rate and peak input: no best gains under a limit.")
    shown = [k for k in ckeys if k != key]
    sat = "saturation" in values
    header = ([_coord_header(ds, key) if key else "peak input limit [N m]"] + [_coord_header(ds, k) for k in shown]
              + ["rate [1/s]", "peak input [N m]", "settling time [s]"]
              + (["time at the limit (most saturated input)"] if sat and key else []) + ["candidates"])  # fmt: skip
    trows = []
    for r in rows:
        i = r["index"]
        head = [M.fmt(r["limit"]) if math.isfinite(r["limit"]) else "inf (none)"]
        if i is None:
            trows.append(head + ["none converged"] + [""] * (len(header) - 3) + [str(r["n"])])
            continue
        cells = [M.fmt(coords[k][i]) for k in shown] + [M.fmt(values[m][i]) for m in ("rate", "torque", "settling")]
        if sat and key:
            cells.append(M.fmt(values["saturation"][i]))
        trows.append(head + cells + [str(r["n"])])
    if key:
        cap = (f"For each value of the actuator-limit axis {M.key_of(ds, key)}: the converged {unit_text} with the "
               "highest rate among those simulated under that limit (the plant received the controller's torques "
               "clipped to it; the controller did not know). 'inf' is the unlimited run.")  # fmt: skip
    else:
        cap = (f"For round torque limits T: the converged {unit_text} with the highest rate among those whose peak "
               "input stayed at or below T, which would run unchanged on actuators limited to T (the Pareto front "
               "read at those limits). A sweep with a plant.tau_max axis simulates the limits instead.")  # fmt: skip
    return Block("table", Table(header, trows, cap))


MAX_LYAPUNOV_ROWS = 25


def inspect_command(sweep_dir: str, at: dict) -> str:
    """The command that re-runs one rollout of the sweep in ``sweep_dir`` (``at``: {key: value})."""
    # 6 digits name a grid value unambiguously (inspect takes the nearest) and read better than repr's 17
    args = " ".join(f"--at {k}={v:.6g}" if isinstance(v, float) else f"--at {k}={v}" for k, v in at.items())
    return f"jaxmm inspect {sweep_dir} {args} --out OUT"


def _representative(ds, blocks, add_fig, rollouts, sweep_dir):
    """The "Representative rollouts" section: the rollouts the CLI re-ran (their error figures), or the picks
    and the commands that re-run them."""
    picks = M.representative_runs(ds)
    if not picks:
        return
    blocks.append(Block("h2", "Representative rollouts"))
    done = {r["name"]: r for r in (rollouts or [])}
    text = ("A few rollouts re-run one by one from the sweep's coordinates (the best, the worst, one on each side "
            "of an empirical boundary). ")  # fmt: skip
    text += ("Each was re-run from the sweep file (its trajectory.npz and run.json are in the directory named "
             "under it) and its error figure is shown; the command under it re-runs it with every figure "
             "`jaxmm simulate` draws."
             if done else "They were not re-run for this report; the command under each does it.")  # fmt: skip
    blocks.append(Block("p", text))
    for p in picks:
        cmd = inspect_command(sweep_dir, p["at"])
        r = done.get(p["name"])
        if r is not None:
            why = p["why"][:1].upper() + p["why"][1:]
            cap = f"{why}. Re-run: {r.get('summary', '')}. Command: {cmd}. All its files: {r['dir']}/."
            add_fig(M.FigureItem(r["path"], f"Rollout: {p['title']}", None, cap, png=r["png"]))
        else:
            blocks.append(Block("p", f"{p['title']}: {p['why']}. Re-run it with: {cmd}"))


def _condition_words(ds, bits: int) -> list[str]:
    """The texts of the conditions set in ``bits`` (the store's ``conditions_violated``), plus "C_K omitted" where
    the controller drops C_K under a non-Christoffel factorization, which breaks the skew-symmetry both proofs use
    (paper Property 1)."""
    texts = json.loads(ds["conditions_violated"].attrs.get("condition_texts", "[]"))
    out = [t for i, t in enumerate(texts) if int(bits) & (1 << i)]
    ck_omitted = str(ds.attrs.get("coriolis")) != "christoffel" and not int(ds.attrs.get("correction", 1))
    if ck_omitted and str(ds.attrs.get("mode")) == "dynamic":
        out.insert(0, "C_K omitted (Property 1)")
    return out


def lyapunov_increases(ds) -> dict:
    """Where the paper's Lyapunov function (19)/(34)/(39) increased (which gains and starts), and
    whether that happens only where a sufficient condition is violated (the store's ``conditions_violated``,
    K2 judged against each run's own sup ||K_l|| along its motion)."""
    frac = np.asarray(ds["lyapunov_increase_fraction"].values, float).ravel()
    peak = np.asarray(ds["lyapunov_peak_increase"].values, float).ravel()
    bits = np.asarray(ds["conditions_violated"].values).ravel()
    hit = np.flatnonzero(frac > 0)
    n = frac.size
    if not len(hit):
        return dict(summary=f"No increase of the Lyapunov function (beyond its tolerance) was observed in any of "
                    f"the {n} rollouts.", rows=[], header=[], caption="")  # fmt: skip
    dims = list(ds["lyapunov_increase_fraction"].dims)
    shape = ds["lyapunov_increase_fraction"].shape
    header = [*dims, "steps with V increasing", "largest increase", "conditions violated"]
    rows, n_violating = [], 0
    for i in hit:
        bad = _condition_words(ds, bits[i])
        n_violating += bool(bad)
        if len(rows) < MAX_LYAPUNOV_ROWS:
            pos = np.unravel_index(int(i), shape)
            coords = [M.fmt(ds[d].values[pos[j]]) if d != "sample" else str(pos[j]) for j, d in enumerate(dims)]
            rows.append(coords + [f"{100 * frac[i]:.2g} %", M.fmt(peak[i]), ", ".join(bad) or "none"])
    summary = (f"The Lyapunov function increased in {len(hit)} of {n} rollouts; {n_violating} of those violate a "
               f"sufficient condition of the paper and {len(hit) - n_violating} satisfy all of them.")  # fmt: skip
    caption = (f"Rollouts whose Lyapunov function increased (first {MAX_LYAPUNOV_ROWS} shown), with the share of "
               "steps where it did, the largest one-step increase, and the conditions their gains violate (K2 "
               "against the run's own sup ||K_l|| along its motion).")  # fmt: skip
    return dict(summary=summary, rows=rows, header=header, caption=caption)


# --- writing ------------------------------------------------------------------------------------
def _png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=M.DPI)
    return buf.getvalue()


def _md_cell(text) -> str:
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _md_text(text) -> str:
    """Plain text in Markdown: only a "<" that could open an HTML tag is escaped (a "K2 > Kmax^2/2" stays as
    written, rather than the "&gt;" a reader of the raw file would see)."""
    return re.sub(r"<(?=[A-Za-z/!?])", "&lt;", str(text))


def _fence(text: str) -> str:
    n = 3
    while "`" * n in text:
        n += 1
    return "`" * n


def figure_anchor(name: str) -> str:
    """The HTML id of a figure (``fig-`` and its file name without ``.png``)."""
    return "fig-" + M.safe_name(name.removesuffix(".png"))


def _fig_label(block) -> str:
    return f"Figure {block.number}: {block.content.title}"


def to_markdown(rep: Report) -> str:
    out = [f"# {_md_text(rep.title)}", "", "## Figures", "", INDEX_BEGIN]
    for b in rep.blocks:
        if b.kind == "figure":
            out.append(f"{b.number}. [{_md_cell(_fig_label(b)).replace(']', ')')}]({b.content.name})")
    out += [INDEX_END, ""]
    if rep.skipped:
        out += ["## Skipped", ""] + [f"- {_md_text(s)}" for s in rep.skipped] + [""]
    for b in rep.blocks:
        if b.kind == "h2":
            out += [f"## {_md_text(b.content)}", ""]
        elif b.kind == "p":
            out += [_md_text(b.content), ""]
        elif b.kind == "figure":
            alt = _fig_label(b).replace("]", ")").replace("[", "(")
            out += [f"![{alt}]({b.content.name})", "", f"*{_md_text(_fig_label(b))}.* {_md_text(b.content.caption)}",
                    ""]  # fmt: skip
        elif b.kind == "table":
            t = b.content
            out.append("| " + " | ".join(_md_cell(h) for h in t.header) + " |")
            out.append("|" + "---|" * len(t.header))
            out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in t.rows]
            out += ["", f"*{_md_text(t.caption)}*", ""] if t.caption else [""]
        elif b.kind == "pre":
            f = _fence(b.content)
            out += [f + "toml", b.content.rstrip("\n"), f, ""]
        elif b.kind == "list":
            out += [f"- {_md_text(item)}" for item in b.content] + [""]
    out += ["---", "", "**Provenance.** " + "; ".join(f"{k}: {_md_text(v)}" for k, v in rep.footer), ""]
    return "\n".join(out)


CSS = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 0.2em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: left; }
th { background: #eee; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .caption { font-size: 0.9em; color: #444; margin-bottom: 1em; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; }
footer { margin-top: 3em; border-top: 1px solid #bbb; font-size: 0.85em; color: #555; }
"""


def to_html(rep: Report, png: dict) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">', f"<title>{e(rep.title)}</title>",
           f"<style>{CSS}</style>", "</head>", "<body>", f"<h1>{e(rep.title)}</h1>",
           '<nav id="figure-index">', "<h2>Figures</h2>", "<ol>"]  # fmt: skip
    for b in rep.blocks:
        if b.kind == "figure":
            out.append(f'<li><a href="#{e(figure_anchor(b.content.name))}">{e(_fig_label(b))}</a></li>')
    out += ["</ol>", "</nav>"]
    if rep.skipped:
        out += ['<section id="skipped">', "<h2>Skipped</h2>", "<ul>"]
        out += [f"<li>{e(s)}</li>" for s in rep.skipped]
        out += ["</ul>", "</section>"]
    for b in rep.blocks:
        if b.kind == "h2":
            out.append(f"<h2>{e(b.content)}</h2>")
        elif b.kind == "p":
            out.append(f"<p>{e(b.content)}</p>")
        elif b.kind == "figure":
            item = b.content
            data = base64.b64encode(png[item.name]).decode("ascii")
            out += [f'<figure id="{e(figure_anchor(item.name))}">',
                    f'<img src="data:image/png;base64,{data}" alt="{e(_fig_label(b))}">',
                    f"<figcaption><b>{e(_fig_label(b))}.</b> {e(item.caption)}</figcaption>", "</figure>"]  # fmt: skip
        elif b.kind == "table":
            t = b.content
            out += ["<table>", "<thead>", "<tr>" + "".join(f"<th>{e(str(h))}</th>" for h in t.header) + "</tr>",
                    "</thead>", "<tbody>"]  # fmt: skip
            out += ["<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in row) + "</tr>" for row in t.rows]
            out += ["</tbody>", "</table>"]
            if t.caption:
                out.append(f'<p class="caption">{e(t.caption)}</p>')
        elif b.kind == "pre":
            out.append(f"<pre><code>{e(b.content)}</code></pre>")
        elif b.kind == "list":
            out += ["<ul>"] + [f"<li>{e(str(item))}</li>" for item in b.content] + ["</ul>"]
    out += ["<footer>", "<h2>Provenance</h2>", "<table>", "<tbody>"]
    out += [f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rep.footer]
    out += ["</tbody>", "</table>", "</footer>", "</body>", "</html>", ""]
    return "\n".join(out)


def render_report(ds, out_dir, rollouts: list | None = None) -> dict:
    """Write the report of a sweep's results (the Dataset of :func:`jaxmm.studies.sweep.store.open_results`)
    into ``out_dir/report/``; ``rollouts``: see :func:`build` (their figures are already on disk).

    Returns ``dict(report_dir, html, markdown, figures=[dict(name, title, path)], skipped=[str])``.
    """
    rep_dir = Path(out_dir) / REPORT_DIR
    rep_dir.mkdir(parents=True, exist_ok=True)
    rep = build(ds, rollouts, str(out_dir))
    png = {}
    figures = []
    for item in rep.figures:
        if item.fig is None:  # a rollout's figure, written by whoever re-ran it
            png[item.name] = item.png
            figures.append(dict(name=item.name, title=item.title, path=str(rep_dir / item.name)))
            continue
        data = _png_bytes(item.fig)
        png[item.name] = data
        path = write_atomic(rep_dir / item.name, lambda f, data=data: f.write(data))
        figures.append(dict(name=item.name, title=item.title, path=str(path)))
    md = write_text_atomic(rep_dir / "report.md", to_markdown(rep))
    page = write_text_atomic(rep_dir / "report.html", to_html(rep, png))
    return dict(report_dir=str(rep_dir), html=str(page), markdown=str(md), figures=figures, skipped=list(rep.skipped))


__all__ = ["render_report", "build", "to_markdown", "to_html", "figure_anchor", "inspect_command"]
