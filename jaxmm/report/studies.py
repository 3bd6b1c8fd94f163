"""Figures and tables of the condition studies (:mod:`jaxmm.studies.conditions`), drawn from their result objects;
nothing here computes a rollout. The tuning report is :mod:`jaxmm.report.tuning`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io import write_atomic
from ..summaries import SUBSYSTEMS

DPI = 110


def _figure(**kw) -> Figure:
    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path) -> Path:
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


# --- condition studies ------------------------------------------------------------------------------
SYSTEM_WORDS = {"nhh": "(nh,h) RTR arm", "nhnh": "(nh,nh) 3-pendulum"}


def plot_condition_study(r, path) -> Path:
    """Fraction converged against the gain (log x) at every gain the search evaluated (filled: passed), the
    bracket, the theoretical bound(s), the gains too slow for the horizon, and the governed subsystem's
    median rate next to its theoretical rate."""
    c, b = r.condition_info, r.bracket
    ev = sorted(r.evaluations, key=lambda e: e.gain)
    g = np.array([e.gain for e in ev])
    frac = np.array([e.fraction for e in ev])
    ok = np.array([e.passed for e in ev])
    fig = _figure(figsize=(7.6, 4.8), layout="constrained")
    ax = fig.add_subplot()
    ax.semilogx(g, frac, "-", color="C0", lw=1, alpha=0.6)
    ax.semilogx(g[ok], frac[ok], "o", color="C2", ms=5, label="all starts converge (passes)")
    ax.semilogx(g[~ok], frac[~ok], "x", color="C3", ms=6, mew=1.5, label="some start fails")
    xs = [*g]
    bounds = [(r.bound, "k", "--", f"theoretical bound {c.text}: {r.bound:.4g}")]
    if c.needs_kmax:
        bounds.append((r.bound_paper_start, "0.4", ":", f"bound, Kmax at the paper start: {r.bound_paper_start:.4g}"))
        if r.bound_region is not None:
            bounds.append((r.bound_region, "0.6", "-.", f"bound, Kmax over a region of poses: {r.bound_region:.4g}"))
    lo, hi = g.min() / 1.5, g.max() * 1.5
    for v, *_ in bounds:  # the main bound is always shown; the others where they are near the gains
        if v is not None and math.isfinite(v) and (v == r.bound or lo / 10 <= v <= hi * 10):
            xs.append(v)
    lo, hi = min(xs) / 1.5, max(xs) * 1.5
    ax.set_xlim(lo, hi)
    for v, col, ls, lab in bounds:
        if v is not None and math.isfinite(v) and lo <= v <= hi:
            ax.axvline(v, color=col, ls=ls, lw=1.4, label=lab)
    if b.failing is not None and b.passing is not None:
        ax.axvspan(b.failing, b.passing, color="C2", alpha=0.3, label=f"bracket ({b.failing:.4g}, {b.passing:.4g}]")
    elif b.passing is not None:
        ax.axvspan(lo, b.passing, color="C2", alpha=0.12, label=f"no failure down to {b.passing:.3g} (search limit)")
    slow = np.array([e.slow for e in ev])
    if slow.any():  # a rug along the bottom: failures there may be slowness, not instability
        ax.plot(g[slow], np.full(slow.sum(), -0.03), "^", color="0.45", ms=5, ls="",
                label="theoretical rate too slow for the horizon")  # fmt: skip
    ax.set_xlabel(f"{r.condition}" + (" (Lambda = value * I)" if r.condition == "Lambda" else "") + " [-]")
    ax.set_ylabel("fraction of starts converged [-]", color="C0")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(True, which="major", alpha=0.3)
    ax2 = ax.twinx()
    sub = SUBSYSTEMS[c.subsystem]
    rm = np.array([e.rate_median for e in ev])
    rt = np.array([e.rate_theory for e in ev])
    ax2.semilogx(g, rm, "s", color="C1", ms=3.5, label=f"median {sub} rate, measured")
    ax2.semilogx(g, rt, "-", color="C1", lw=1, alpha=0.7, label=f"{sub} rate, theory (slowest loop)")
    ax2.set_ylabel(f"{sub} convergence rate [1/s]", color="C1")
    ax2.set_xlim(lo, hi)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(h1 + h2, l1 + l2, fontsize=7, loc="outside lower center", ncols=2)
    hz = sorted({e.t_final for e in ev})
    hz_text = f"{hz[0]:.4g} s" if len(hz) == 1 else f"{hz[0]:.3g}-{hz[-1]:.3g} s"
    ax.set_title(f"{SYSTEM_WORDS.get(r.system, r.system)}, {r.mode} mode: {c.text} ({c.theorem})\n"
                 f"{r.samples} fixed starts near the paper start, horizon {hz_text}, criterion "
                 f"{r.criterion}, {b.rounds} rounds", fontsize=9)  # fmt: skip
    return _save(fig, path)


def _f(v):
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def _bracket_cell(r) -> str:
    b = r.bracket
    if b.failing is not None and b.passing is not None:
        out = f"({b.failing:.4g}, {b.passing:.4g}]"
        if not b.monotone:
            out += ", non-monotone (a smaller gain passes too)"
        return out + ("" if b.status != "rounds exhausted" else f", width {b.width:.3g} (rounds exhausted)")
    if b.passing is not None:
        return f"<= {b.passing:.4g} (no failure down to the search limit)"
    return f"> {b.failing:.4g} (no pass up to the search limit)" if b.failing is not None else "-"


def conditions_table(results) -> str:
    """The Markdown table of condition studies (one row per condition)."""
    head = ("| condition | empirical boundary (failing, passing] | theoretical bound | margin (bound / passing) "
            "| Lyapunov function | horizon | rounds |")  # fmt: skip
    lines = [head, "|" + "---|" * 7]
    for r in results:
        text = r.condition_info.text
        margin = "-" if not math.isfinite(r.margin) else (
            (">" if r.bracket.status == "no failure down to the limit" else "") + f"{r.margin:.3g}x")  # fmt: skip
        bnd = _f(r.bound)
        if r.condition_info.needs_kmax:
            bnd += f" (Kmax {_f(r.kmax_along)} along the runs; paper start {_f(r.bound_paper_start)})"
        hs = sorted({e.t_final for e in r.evaluations}) or [r.t_final]
        hz = (f"{hs[0]:.4g} s" if len(hs) == 1 else f"{hs[0]:.4g}-{hs[-1]:.4g} s") + (" (auto)" if r.horizon_auto
                                                                                    else "")  # fmt: skip
        hz += " **see warnings**" if r.warnings else ""
        lines.append(f"| {text} | {_bracket_cell(r)} | {bnd} | {margin} | {r.lyapunov.statement(text)} | {hz} "
                     f"| {r.bracket.rounds} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _details(r) -> str:
    c = r.condition_info
    out = [f"## {c.text} ({c.theorem})", "", f"**{r.headline()}.**", "",
           f"- Convergence criterion: {r.criterion_text}.",
           (f"- Horizon: per round, from the slowest theoretical rate of its gains (the slowest of {r.rate_text}); "
            f"round 0: {r.t_final:.4g} s ({r.horizon_rate:.3g} 1/s at {r.condition} = {r.horizon_gain:.4g})"
            if r.horizon_auto else f"- Horizon: {r.t_final:.4g} s (given)") + ".",
           f"- Lyapunov function: {r.lyapunov.statement(c.text)}.",
           f"- Search: {r.bracket.status} after {r.bracket.rounds} rounds of "
           f"{len(r.evaluations) // max(r.bracket.rounds, 1)} gains; limits [{r.bracket.lo_limit:.3g}, "
           f"{r.bracket.hi_limit:.3g}], relative width asked {r.bracket.rel_width:g}; the same {r.samples} "
           f"Monte-Carlo starts in every round (sweeps in `{r.out_dir}/round_<k>/`)."]  # fmt: skip
    if c.needs_kmax:
        at = json.dumps(r.kmax_along_at, default=str)
        out.append(f"- Kmax: {_f(r.kmax_along)} along the study's runs (at {at}); {_f(r.kmax_region)} over a region "
                   f"of poses around the paper start (bound {_f(r.bound_region)}); the paper start's gives "
                   f"{_f(r.bound_paper_start)}.")  # fmt: skip
    for w in r.warnings:
        out.append(f"- **Warning**: {w}.")
    out += ["", f"| {r.condition} | passes | converged / starts | median {SUBSYSTEMS[c.subsystem]} rate [1/s] "
            "| theoretical rate [1/s] | horizon [s] | runs with V increasing | round |", "|" + "---|" * 8]  # fmt: skip
    for e in sorted(r.evaluations, key=lambda e: e.gain):
        slow = " (too slow)" if e.slow else ""
        out.append(f"| {e.gain:.5g} | {'yes' if e.passed else 'no'} | {e.n_converged} / {e.n} | {_f(e.rate_median)} "
                   f"| {_f(e.rate_theory)}{slow} | {e.t_final:.4g} | {e.lyapunov_increases} | {e.round} |")  # fmt: skip
    return "\n".join(out) + "\n"


def conditions_markdown(system: str, theorem: str, results) -> str:
    head = (f"# Empirical boundaries vs sufficient conditions ({system}, {theorem})\n\n"
            "Each gain is varied alone (the others at the paper's values) from the same Monte-Carlo starts near "
            "the paper start; a gain passes when every start converges (criterion below each result). Margin: "
            "the theoretical bound divided by the smallest passing gain (how conservative the sufficient "
            "condition is there). Lyapunov function: runs in which the paper's Lyapunov function increased at "
            "some step, and which conditions those runs violate.\n\n")  # fmt: skip
    return head + conditions_table(results) + "\n" + "\n".join(_details(r) for r in results)
