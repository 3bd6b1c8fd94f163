"""Figures and tables of the condition studies (:mod:`jaxmm.studies.conditions`), drawn from their result objects;
nothing here computes a rollout. The tuning report is :mod:`jaxmm.report.tuning`."""

from __future__ import annotations

import json
import math
from pathlib import Path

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
def plot_condition_study(r, path) -> Path:
    """Fraction converged and median rate against the gain (log x), with the bound and the boundary band."""
    c = r.condition_info
    fig = _figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.add_subplot()
    ax.semilogx(r.gains, r.fraction_converged, "o-", color="C0", label="fraction converged")
    ax.set_xlabel(f"{r.condition}" + (" (Lambda = value * I)" if r.condition == "Lambda" else ""))
    ax.set_ylabel("fraction converged", color="C0")
    ax.set_ylim(-0.05, 1.05)
    if math.isfinite(r.bound):
        ax.axvline(r.bound, color="k", ls="--", label=f"theoretical bound {r.bound:.3g}")
    if r.bound_region is not None and math.isfinite(r.bound_region) and r.bound_region < 1e3 * max(r.gains):
        ax.axvline(r.bound_region, color="0.5", ls=":", label=f"bound, Kmax over region {r.bound_region:.3g}")
    b = r.boundary
    if b.found:
        if b.lower is not None:
            lo, lab = b.lower, f"empirical boundary in ({b.lower:.3g}, {b.value:.3g}]"
        else:
            lo, lab = r.gains[0] / 1.5, f"empirical boundary <= {b.value:.3g} (every grid value converges)"
        ax.axvspan(lo, b.value, color="C2", alpha=0.25, label=lab)
        ax.axvline(b.value, color="C2")
    ax2 = ax.twinx()
    sub = SUBSYSTEMS[c.subsystem]
    ax2.semilogx(r.gains, r.rate_median, "s-", color="C1", label=f"median {sub} convergence rate")
    ax2.set_ylabel("convergence rate, 1/s", color="C1")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
    ax.set_title(f"{r.system}: {c.text} ({c.theorem}), {r.samples} starts, {r.t_final:g} s")
    return _save(fig, path)


def _f(v):
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def conditions_table(results) -> str:
    """The Markdown table of condition studies (one row per condition)."""
    head = ("| condition | theoretical bound | empirical boundary +- uncertainty | Kmax region (at th1, th2, th3) "
            "| Kmax along trajectories (at) | Lyapunov increases | only where violated |")  # fmt: skip
    lines = [head, "|" + "---|" * 7]
    for r in results:
        b = r.boundary
        emp = ("not found" + (f" ({b.note})" if b.note else "")) if not b.found else (
            f"{b.value:.4g} +- {b.uncertainty:.3g} (in ({b.lower:.4g}, {b.value:.4g}])" if b.lower is not None
            else f"<= {b.value:.4g} (smallest grid value)")  # fmt: skip
        if b.found and b.lower is not None and not b.monotone:
            emp += " non-monotone"
        kr = (
            "-"
            if r.kmax_region is None
            else f"{r.kmax_region:.4g} at ({', '.join(f'{x:.3f}' for x in r.kmax_region_at)})"
        )
        ka = "-" if r.kmax_along is None else f"{r.kmax_along:.4g} at {json.dumps(r.kmax_along_at, default=str)}"
        bnd = _f(r.bound) + ("" if r.bound_region is None else f" (region: {_f(r.bound_region)})")
        ly = ", ".join(f"{g:.3g}: {f:.2f}" for g, f in zip(r.gains, r.lyapunov_increase_fraction, strict=True))
        lines.append(
            f"| {r.condition_info.text} | {bnd} | {emp} | {kr} | {ka} | {ly} | {r.increases_only_where_violated} |"
        )
    return "\n".join(lines) + "\n"


def conditions_markdown(system: str, theorem: str, results) -> str:
    return (f"# Empirical boundaries vs sufficient conditions ({system}, {theorem})\n\n"
            "Converged: outcome converged, or not converged in time with the governed subsystem's error decaying "
            "(settled below tol, or positive tail rate and final error below initial; platform for k3, K1, arm for "
            "Lambda, K2). "
            "Lyapunov increases: per gain value, the fraction of rollouts whose Lyapunov function increased at "
            "some step.\n\n" + conditions_table(results))  # fmt: skip
