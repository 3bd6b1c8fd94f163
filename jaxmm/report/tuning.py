"""The tuning report: figures, ``report.md`` and one self-contained ``report.html`` from a tuning study.

:func:`render_tuning_report` takes a :class:`jaxmm.studies.tune.Study` (nothing here computes a rollout)
and writes into a directory:

- ``landscape.png`` (two tuned gains: the grid's objective as a heatmap on log axes, the optimiser's paths,
  the paper, grid-best and tuned points, the sufficient-condition boundaries k3 = 1/2, K1 = 1/2,
  Lambda = I/2, K2 = Kmax^2/2 where an axis is one of those gains);
- ``profiles.png`` (the objective along each gain through the tuned point, with the "5 % worse" level and
  the local quadratic model of the Hessian);
- ``history.png`` (objective and relative gradient per iteration of every optimiser run, the stopping
  rule's thresholds, and why each run stopped);
- ``validation_errors.png`` (the error norms of paper, grid-best and tuned gains on the held-out starts);
- ``traj_*.png``: paper against tuned gains from the same start in the panels ``jaxmm simulate`` draws
  (:func:`jaxmm.report.figures.compare_figures`);
- ``report.md`` (the figures as image links) and ``report.html`` (the same document, figures embedded as
  base64 ``data:`` URIs, no external files, no scripts), built once as blocks (:mod:`jaxmm.report.render`).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..io import write_atomic, write_text_atomic
from ..studies.tune import OPTIMIZER_NAMES
from ..summaries import SUBSYSTEMS
from . import figures as F
from . import maps as M
from .render import Block, Report, Table, to_html, to_markdown

DPI = 110
SETS = ("paper", "grid best", "tuned")
SET_STYLE = {"paper": dict(marker="*", color="white", ms=15), "grid best": dict(marker="s", color="C1", ms=9),
             "tuned": dict(marker="o", color="C3", ms=10)}  # fmt: skip
KIND = {"nhh": "(nh,h) RTR arm", "nhnh": "(nh,nh) 3-pendulum"}


def _figure(w, h) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _name(key: str) -> str:
    return key.removeprefix("gains.")


def _title(study, text: str) -> str:
    c = study.config
    return f"{text}\n{KIND.get(c['system'], c['system'])} ({c['system']}), {c['mode']} mode, {c['t_final']:g} s"


def _points(study) -> dict:
    """log-gains of the compared sets."""
    keys = study.result.keys
    return {n: np.log([study.gain_sets[n][k] for k in keys]) for n in SETS if n in study.gain_sets}


def _kmax(study) -> float:
    ks = [row.get("kmax") for row in study.validation.values()]
    ks = [k for k in ks if k is not None and math.isfinite(k)]
    return max(ks) if ks else math.nan


def _norm(values):
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return Normalize(0, 1), "J"
    if v.min() > 0 and v.max() / v.min() > 3:
        return LogNorm(v.min(), v.max()), "J (log colour scale)"
    return Normalize(v.min(), v.max()), "J"


# --- figures -------------------------------------------------------------------------------------------
def landscape_figure(study) -> M.FigureItem:
    """Objective heatmap over two tuned gains, optimiser paths, compared points, condition boundaries."""
    r, c = study.result, study.config
    g = r.grid
    kx, ky = r.keys
    xv, yv = np.exp(g.axes[0]), np.exp(g.axes[1])
    xe, ye = M._edges(xv, True), M._edges(yv, True)
    J = g.objective.T  # (ny, nx)
    norm, clabel = _norm(J)
    fig = _figure(7.4, 6.0)
    ax = fig.add_subplot()
    import matplotlib as mpl

    cmap = mpl.colormaps["viridis"].with_extremes(bad="white")
    mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(J), cmap=cmap, norm=norm, edgecolors="0.85", linewidth=0.3)
    ax.set_xscale("log")
    ax.set_yscale("log")
    handles = []
    for i, run in enumerate(r.runs):
        p = np.exp(run.log_gains)
        ax.plot(p[:, 0], p[:, 1], ".-", color=f"C{(i + 4) % 10}", lw=1.3, ms=4)
        ax.plot(p[-1:, 0], p[-1:, 1], "x", color=f"C{(i + 4) % 10}", ms=7)
        status = "converged" if run.converged else "not converged"
        handles.append(Line2D([], [], color=f"C{(i + 4) % 10}", marker=".", label=f"run {i + 1} ({status}, "
                              f"{run.iterations} it.)"))  # fmt: skip
    for name, th in _points(study).items():
        st = SET_STYLE[name]
        ax.plot(*np.exp(th), ls="", marker=st["marker"], ms=st["ms"], mfc=st["color"], mec="k", zorder=5)
        handles.append(Line2D([], [], ls="", marker=st["marker"], ms=8, mfc=st["color"], mec="k",
                              label=f"{name} (J = {_f(_set_objective(study, name))})"))  # fmt: skip
    # Every point drawn must stay visible: the limits cover the grid, the paths and the compared points.
    allx = np.concatenate([xe] + [np.exp(run.log_gains[:, 0]) for run in r.runs])
    ally = np.concatenate([ye] + [np.exp(run.log_gains[:, 1]) for run in r.runs])
    lim_x, lim_y = (allx.min() / 1.2, allx.max() * 1.2), (ally.min() / 1.2, ally.max() * 1.2)
    ax.set_xlim(*lim_x)
    ax.set_ylim(*lim_y)
    kmax = _kmax(study)
    bx = M.boundaries(kx, c["system"], c["mode"], kmax)
    by = M.boundaries(ky, c["system"], c["mode"], kmax)
    h1, o1 = M._draw_boundaries(ax, bx, vertical=True, lim=lim_x)
    h2, o2 = M._draw_boundaries(ax, by, vertical=False, lim=lim_y, style0=len(bx))
    handles += h1 + h2
    for i in range(len(r.keys)):  # the user's bounds, grey
        for v in (r.bounds.lo[i], r.bounds.hi[i]):
            if 0 < v < math.inf:
                (ax.axvline if i == 0 else ax.axhline)(v, color="0.4", lw=2.5, alpha=0.5)
    if r.bounds.any():
        handles.append(Line2D([], [], color="0.4", lw=2.5, alpha=0.5, label="your --bounds"))
    ax.set_xlabel(f"{kx} (log scale)")
    ax.set_ylabel(f"{ky} (log scale)")
    fig.colorbar(mesh, ax=ax, label=clabel, shrink=0.9)
    ax.legend(handles=handles, fontsize=7, loc="best", framealpha=0.85)
    fig.suptitle(_title(study, f"Objective landscape over {kx} x {ky}"), fontsize=10)
    outside = o1 + o2
    notes = list(g.notes) + [f"boundary outside the plotted range (not drawn): {lab}" for lab in outside]
    cond_note = "" if (bx or by) else " Neither axis carries one of the paper's sufficient conditions in this mode."
    caption = (f"The grid's objective J ({g.shape_text} points, {c['n_init']} training starts; blank: not finite) "
               "on log axes; lines: the optimiser's iterates from each start (x: where it stopped); markers: the "
               f"paper gains, the grid's best point and the tuned gains; black lines: the sufficient-condition "
               f"boundaries (Theorem 1/2) where an axis is one of those gains.{cond_note}")  # fmt: skip
    if notes:
        caption += " Notes: " + "; ".join(notes) + "."
    return M.FigureItem("landscape.png", f"Objective landscape over {kx} x {ky}", fig, caption)


def _set_objective(study, name) -> float:
    r = study.result
    return {"paper": r.base_objective, "grid best": r.grid.best_objective, "tuned": r.objective}[name]


def profiles_figure(study) -> M.FigureItem:
    """The objective along each gain through the tuned point (the others fixed)."""
    fl, c, r = study.flatness, study.config, study.result
    k = len(r.keys)
    ncol = min(k, 3)
    nrow = -(-k // ncol)
    fig = _figure(4.6 * ncol + 0.4, 3.6 * nrow + 0.8)
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    level = fl.objective + fl.worse * abs(fl.objective)
    kmax = _kmax(study)
    for i, key in enumerate(r.keys):
        ax = axes[i]
        th, J = fl.profile[i]
        x = np.exp(th)
        ax.plot(x, J, ".-", color="C0", label="objective along the gain")
        d = th - fl.log_gains[i]
        quad = fl.objective + fl.gradient[i] * d + 0.5 * fl.hessian[i, i] * d**2
        ax.plot(x, quad, "--", color="C2", lw=1.0, label="quadratic model (Hessian)")
        ax.axhline(level, color="C3", lw=1.0, ls=":", label=f"{100 * fl.worse:g} % worse than the tuned J")
        ax.axvline(float(np.exp(fl.log_gains[i])), color="C3", lw=1.0, label="tuned value")
        lo, hi = fl.measured_range[i]
        if math.isfinite(lo) and math.isfinite(hi):
            ax.axvspan(float(np.exp(fl.log_gains[i] + lo)), float(np.exp(fl.log_gains[i] + hi)), color="C3",
                       alpha=0.1)  # fmt: skip
        for v in (r.bounds.lo[i], r.bounds.hi[i]):
            if 0 < v < math.inf:
                ax.axvline(v, color="0.4", lw=2.5, alpha=0.5)
        M._draw_boundaries(ax, M.boundaries(key, c["system"], c["mode"], kmax), vertical=True,
                           lim=(x.min(), x.max()))  # fmt: skip
        ax.set_xscale("log")
        fin = J[np.isfinite(J)]
        if fin.size:
            top = min(float(fin.max()), fl.objective + 4 * max(level - fl.objective, 1e-300))
            ax.set_ylim(float(fin.min()) - 0.05 * (top - fin.min()), top)
        ax.set_xlabel(f"{key} (log scale; other gains at their tuned values)")
        ax.set_ylabel("J")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[k:]:
        ax.set_visible(False)
    fig.suptitle(_title(study, "Objective along each gain through the tuned point"), fontsize=10)
    caption = (f"J along each tuned gain (factor {math.exp(fl.profile[0][0][-1] - fl.log_gains[0]):.3g} either "
               f"side), the other gains fixed at their tuned values; shaded: where J stays within "
               f"{100 * fl.worse:g} % of the tuned value; dashed: the local quadratic model from the Hessian "
               "(central differences of the exact gradient); black: the sufficient-condition boundaries where "
               "they apply; grey: your bounds.")  # fmt: skip
    return M.FigureItem("profiles.png", "Objective along each gain through the tuned point", fig, caption)


def history_figure(study) -> M.FigureItem:
    """J and the relative gradient per iteration of each run, with the stopping thresholds."""
    r = study.result
    fig = _figure(10.0, 4.2)
    a1, a2 = fig.subplots(1, 2)
    positive = all(np.all(run.history[np.isfinite(run.history)] > 0) for run in r.runs)
    for i, run in enumerate(r.runs):
        col = f"C{(i + 4) % 10}"
        h = run.history
        lab = f"run {i + 1}: {'converged' if run.converged else 'NOT converged'} ({run.status})"
        (a1.semilogy if positive else a1.plot)(np.arange(len(h)), h, ".-", color=col, label=lab)
        scale = np.maximum(np.abs(h), 1e-300)
        a2.semilogy(np.arange(len(h)), np.maximum(run.grad_norms / scale, 1e-300), ".-", color=col, label=lab)
        rel = run.rel_improvement
        ok = np.isfinite(rel)
        if ok.any():
            a2.semilogy(np.flatnonzero(ok), np.maximum(rel[ok], 1e-300), "x:", color=col, ms=4)
    a1.axhline(r.grid.best_objective, color="C1", ls="--", lw=1, label=f"grid best {_f(r.grid.best_objective)}")
    if math.isfinite(r.base_objective):
        a1.axhline(r.base_objective, color="0.3", ls=":", lw=1, label=f"paper gains {_f(r.base_objective)}")
    a1.set_xlabel("iteration")
    a1.set_ylabel("objective J")
    a1.grid(True, alpha=0.3)
    a1.legend(fontsize=7)
    s = r.stop
    a2.axhline(s.gtol, color="k", ls="--", lw=1, label=f"gtol {s.gtol:g} (||dJ/du|| / |J|)")
    a2.axhline(s.rtol, color="k", ls=":", lw=1, label=f"rtol {s.rtol:g} (x: relative improvement)")
    a2.set_xlabel("iteration")
    a2.set_ylabel("relative gradient (dots), relative improvement (x)")
    a2.grid(True, alpha=0.3)
    a2.legend(fontsize=7)
    head = "converged" if r.converged else "NOT converged"
    opt = OPTIMIZER_NAMES[r.optimizer]
    fig.suptitle(_title(study, f"Optimiser history ({opt}): {head}, {r.status}"), fontsize=10)
    caption = (f"Objective (left) and stopping measures (right) per iteration of each {opt} run from the "
               f"grid's best points. Stopping rule: {s.text(r.optimizer)}. Result: {r.stop_reason}.")  # fmt: skip
    return M.FigureItem("history.png", "Objective history and why the optimiser stopped", fig, caption)


def validation_errors_figure(study) -> M.FigureItem:
    """Error norms per subsystem on the held-out starts, per gain set."""
    fig = _figure(10.0, 4.0)
    axes = fig.subplots(1, 2)
    for j, ax in enumerate(axes):
        for c, name in enumerate(SETS):
            if name not in study.traces:
                continue
            t, e = study.traces[name]
            for k in range(e.shape[0]):
                ax.semilogy(t, np.maximum(e[k, :, j], 1e-16), color=f"C{c}", alpha=0.7,
                            label=name if k == 0 else None)  # fmt: skip
        ax.set_xlabel("t [s]")
        unit = "m, rad"
        ax.set_ylabel(f"{SUBSYSTEMS[j]} error norm [{unit}]")
        ax.set_title(("platform ||(l, theta~)||", "arm " + ("||(e_p, e_s)||" if study.config["system"] == "nhh"
                                                             else "||xi_m|| = ||(l_m, theta~_m)||"))[j],
                     fontsize=9)  # fmt: skip
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(_title(study, "Errors on the held-out starts"), fontsize=10)
    caption = (f"Error norms of both subsystems on the {study.config['n_init']} held-out starts (seed "
               f"{study.config['validation_seed']}), one line per start and gain set.")  # fmt: skip
    return M.FigureItem("validation_errors.png", "Errors on the held-out starts", fig, caption)


TRAJECTORY_PANELS = {
    "nhh": ("platform_l.png", "platform_theta.png", "ee_errors.png", "torques.png", "platform_xy.png"),
    "nhnh": ("platform_l.png", "platform_theta.png", "arm_frenet_errors.png", "tip_errors.png", "torques.png",
             "platform_xy.png"),
}  # fmt: skip


def trajectory_figures(study) -> list[M.FigureItem]:
    """Paper vs tuned gains from the same start, in the panels ``jaxmm simulate`` draws."""
    c = study.config
    system, mode = c["system"], c["mode"]
    views = []
    for name, tr in study.trajectories.items():
        views.append((f"{name} gains", F.TrajectoryView(
            system=system, mode=mode, t=tr.t, state=tr.state, state_names=tuple(c["state_names"]), tau=tr.tau,
            tau_names=tuple(c["tau_names"]), signals=tr.signals, desired_xy=tr.desired_xy,
            title=f"{KIND.get(system, system)} {system}, {mode} mode, base start: "
                  + " vs ".join(study.trajectories), flags=dict(tr.flags)),
        ))  # fmt: skip
    names = [n for n in TRAJECTORY_PANELS[system] if not (n == "torques.png" and mode == "kinematic")]
    gains_text = "; ".join(f"{n}: " + ", ".join(f"{_name(k)} = {v:.4g}" for k, v in tr.gains.items())
                           for n, tr in study.trajectories.items())  # fmt: skip
    out = []
    for name, fig in F.compare_figures(views, names).items():
        title = {"platform_l.png": "platform distance error l", "platform_theta.png": "platform orientation error",
                 "ee_errors.png": "end-effector error", "arm_frenet_errors.png": "arm Frenet errors",
                 "tip_errors.png": "pendulum tip error", "torques.png": "applied inputs",
                 "platform_xy.png": "platform path"}[name]  # fmt: skip
        out.append(
            M.FigureItem(
                f"traj_{name}",
                f"Paper vs tuned gains: {title}",
                fig,
                f"The same start (the scenario's x0) with each gain set ({gains_text}); units in the axis labels.",
            )  # fmt: skip
        )
    return out


# --- tables ----------------------------------------------------------------------------------------------
def _f(v, digits=4) -> str:
    return M.fmt(v, digits) if v is not None else "-"


def _pair(v) -> str:
    return " / ".join(_f(x) for x in v)


def _conditions_text(row) -> str:
    if not row["conditions"]:
        return "none apply"
    parts = []
    for c in row["conditions"]:
        ok = c["holds"]
        parts.append(f"{c['condition']}: {'yes' if ok else 'NO' if ok is False else 'unknown'}")
    return "; ".join(parts)


def validation_table(study) -> Table:
    keys = study.result.keys
    header = (["gain set"] + [_name(k) for k in keys]
              + ["J (training starts)", "J (held-out)", "final error mean, platform / arm",
                 "final error max, platform / arm", "peak error max, platform / arm",
                 "settling time max [s], platform / arm", "slowest rate [1/s], platform / arm",
                 "peak |tau| max [N m, N]", "max |lambda dt|", "outcomes", "sufficient conditions met"])  # fmt: skip
    rows = []
    for name in SETS:
        row = study.validation.get(name)
        if row is None:
            continue
        rows.append([name] + [_f(row["gains"][k]) for k in keys]
                    + [_f(row["objective_train"]), _f(row["objective"]), _pair(row["final_error_mean"]),
                       _pair(row["final_error_max"]), _pair(row["peak_error_max"]),
                       _pair(row["settling_time_max"]), _pair(row["rate_min"]),
                       "n/a (kinematic)" if study.config["mode"] == "kinematic" else _f(max(row["peak_tau_max"])),
                       _f(row["max_lam_dt"], 3), ", ".join(f"{k}: {v}" for k, v in row["outcomes"].items()),
                       _conditions_text(row)])  # fmt: skip
    tol = study.objective["tol"]
    cap = (f"Held-out validation: {study.config['n_init']} starts drawn with another seed than the training starts. "
           f"Errors in m and rad (platform ||(l, theta~)||, arm error norm); settling time: the last time the error "
           f"was above tol = {tol:g}; rate: the exponential convergence rate over the last half of the horizon; "
           "max |lambda dt|: the largest RK4 met (stability bound 2.78; near it the result depends on the step); "
           "conditions: the paper's sufficient conditions that apply in this mode (K2 against the Kmax met)."
           )  # fmt: skip
    return Table(header, rows, cap)


def runs_table(study) -> Table:
    r = study.result
    header = ["run", "start", "J at start", "J at end", "iterations", "evaluations", "converged", "why it stopped"]
    rows = []
    for i, run in enumerate(r.runs):
        conv = "yes" if run.converged else "NO"
        rows.append([str(i + 1), run.start_label, _f(run.history[0], 6), _f(run.best_objective, 6),
                     str(run.iterations), str(run.evaluations), conv, run.message])  # fmt: skip
    return Table(header, rows, f"Optimiser runs ({OPTIMIZER_NAMES[r.optimizer]}), one per start; the cap is --iters "
                               f"{r.stop.max_iters}.")  # fmt: skip


def mismatch_table(study) -> Table | None:
    mm = study.mismatch
    if mm.skipped:
        return None
    header = ["gain set", "J nominal plant"] + [f"J, plant masses x{f:g}" for f in mm.factors] + ["outcomes"]
    rows = []
    for name in mm.objective:
        d = mm.degradation(name)
        cells = [f"{_f(j)} ({100 * v:+.1f} %)" for j, v in zip(mm.objective[name], d, strict=True)]
        outs = " | ".join(f"x{f:g}: " + ", ".join(f"{k} {v}" for k, v in o.items())
                          for f, o in zip(mm.factors, mm.outcomes[name], strict=True))  # fmt: skip
        rows.append([name, _f(mm.nominal_objective[name])] + cells + [outs])
    cap = (f"The plant's {', '.join(mm.keys)} scaled by each factor while the controller keeps the nominal (paper) "
           "model; J on the held-out starts and its change against the exact model.")  # fmt: skip
    return Table(header, rows, cap)


def flatness_table(study) -> Table:
    fl = study.flatness
    header = ["gain", "tuned value", "d2J/d(log g)^2", "range for 5 % worse (profile)", "range (quadratic model)"]
    header[3] = f"range for {100 * fl.worse:g} % worse (profile)"
    rows = []
    for i, key in enumerate(fl.keys):
        v = float(np.exp(fl.log_gains[i]))

        def rng(pair, v=v):
            lo, hi = pair
            a = f"{v * math.exp(lo):.4g}" if math.isfinite(lo) else "beyond"
            b = f"{v * math.exp(hi):.4g}" if math.isfinite(hi) else "beyond"
            return f"{a} .. {b}"

        rows.append([key, f"{v:.4g}", _f(fl.hessian[i, i]), rng(fl.measured_range[i]), rng(fl.quad_range[i])])
    lam = ", ".join(_f(x) for x in fl.eigenvalues)
    vec = "; ".join("(" + ", ".join(f"{x:+.2f}" for x in fl.eigenvectors[:, j]) + ")"
                    for j in range(len(fl.keys)))  # fmt: skip
    cap = (f"Curvature of J in log-gain space at the tuned point (Hessian by central differences, step {fl.h:g}, of "
           f"the exact gradient through the rollout). Eigenvalues {lam}; eigenvectors (columns, in the order "
           f"{', '.join(_name(k) for k in fl.keys)}) {vec}. 'beyond': J stays within the level over the whole "
           "profile.")  # fmt: skip
    return Table(header, rows, cap)


def _overview(study) -> Table:
    c, o, r = study.config, study.objective, study.result
    w = ", ".join(f"{s} {v:g}" for s, v in zip(o["subsystems"], o["error_weights"], strict=True))
    rows = [
        ["system, mode", f"{KIND.get(c['system'], c['system'])} ({c['system']}), {c['mode']}"],
        ["tuned gains (bounds)", ", ".join(f"{k} ({r.bounds.text(i)})" for i, k in enumerate(r.keys))],
        ["objective", f"{o['name']}: {o['text']} [{o['units']}]"],
        ["subsystem weights w_i", w],
        ["time weight a (ise)", f"{o['time_weight']:g}"],
        ["torque penalty", (f"rho = {o['torque_weight']:g}, tau_max = "
                            + ", ".join(f"{k} {v:g}" for k, v in o["tau_max"].items())
                            if o["torque_penalty_active"] else
                            "off" + (" (kinematic mode: no torques)" if c["mode"] == "kinematic" else ""))],
        ["horizon, step", f"{c['t_final']:g} s, dt = {c['dt']:.6g} s ({c['n_steps']} RK4 steps)"
                          + (f"; --dt auto: from the stiffness at the starts, dt_max {c['dt_max']:g} s"
                             if c.get("dt_requested") == "auto" else "")],
        ["training starts", f"{c['n_init']} (seed {c['seed']}, q perturbed by N(0, {c['spread']:g}^2))"],
        ["grid", f"{r.grid.shape_text} points ({r.grid.evaluations} evaluated), +-x{c['grid_span']:g} around the "
                 f"paper gains, widened up to {c['widen']} times"],
        ["optimiser", f"{OPTIMIZER_NAMES[r.optimizer]} from the {len(r.runs)} best grid points; "
                      f"{r.stop.text(r.optimizer)}"],
        ["right-hand side", c["rhs"]],
        ["command", " ".join(c["command"])],
    ]  # fmt: skip
    return Table(["item", "value"], rows, "What was tuned, and how.")


def build(study) -> Report:
    """The report document of a tuning study (figures drawn, nothing written)."""
    r, c = study.result, study.config
    blocks, figures = [], []

    def add_fig(item):
        figures.append(item)
        blocks.append(Block("figure", item, len(figures)))

    blocks.append(Block("h2", "Result"))
    blocks.append(Block("p", study.headline()))
    blocks.append(Block("p", ("" if r.converged else "NOT CONVERGED. ") + r.stop_reason[:1].upper()
                        + r.stop_reason[1:] + "."))  # fmt: skip
    if not r.converged and r.status == "max_iters":
        blocks.append(Block("p", f"The iteration cap (--iters {r.stop.max_iters}) stopped the search before the "
                                 "stopping rule was met: raise --iters to let it finish; the gains below are the "
                                 "best point found so far."))  # fmt: skip
    if r.grid.notes:
        blocks.append(Block("list", list(r.grid.notes)))
    warn = study.all_warnings()
    if warn:
        blocks.append(Block("list", [f"Warning: {w}" for w in warn]))
    blocks.append(Block("table", _overview(study)))

    blocks.append(Block("h2", "Objective landscape"))
    if len(r.keys) == 2:
        add_fig(landscape_figure(study))
    else:
        blocks.append(Block("p", f"{len(r.keys)} tuned gains: the landscape is shown as the objective along each gain "
                                 "through the tuned point (below, How flat the optimum is)."))  # fmt: skip

    blocks.append(Block("h2", "Optimiser"))
    add_fig(history_figure(study))
    blocks.append(Block("table", runs_table(study)))

    blocks.append(Block("h2", "Validation on held-out starts"))
    blocks.append(Block("table", validation_table(study)))
    if study.step_check is not None:
        blocks.append(Block("p", "Step check (the same held-out starts integrated with half the step):"))
        blocks.append(Block("list", study.step_check.sentences(study.max_lam_dt())))
    add_fig(validation_errors_figure(study))

    blocks.append(Block("h2", "Robustness to model mismatch"))
    blocks.append(Block("list", study.mismatch.sentences()))
    t = mismatch_table(study)
    if t is not None:
        blocks.append(Block("table", t))

    blocks.append(Block("h2", "Trajectories: paper vs tuned gains"))
    for item in trajectory_figures(study):
        add_fig(item)

    blocks.append(Block("h2", "How flat the optimum is"))
    if study.flatness is not None:
        blocks.append(Block("list", study.flatness.sentences()))
        blocks.append(Block("table", flatness_table(study)))
        add_fig(profiles_figure(study))
    else:
        blocks.append(Block("p", "Not computed: the tuned objective is not finite."))

    footer = [(k, str(v)) for k, v in c.get("provenance", {}).items()]
    footer += [("right-hand side", str(c["rhs"])), ("dt used", f"{c['dt']:.6g} s"), ("t_final", f"{c['t_final']:g} s"),
               ("tuning time", f"{r.seconds:.1f} s")]  # fmt: skip
    title = f"Tuning report: {c['system']} {c['mode']}, {', '.join(r.keys)} ({study.objective['name']})"
    return Report(title, blocks, figures, [], footer)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def render_tuning_report(study, out_dir) -> dict:
    """Write the figures, ``report.md`` and ``report.html`` of ``study`` into ``out_dir`` (atomically, file by
    file; the two documents last). Returns dict(html, markdown, figures=[paths])."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = build(study)
    png, paths = {}, []
    for item in rep.figures:
        data = _png(item.fig)
        png[item.name] = data
        paths.append(write_atomic(out / item.name, lambda f, data=data: f.write(data)))
    md = write_text_atomic(out / "report.md", to_markdown(rep))
    page = write_text_atomic(out / "report.html", to_html(rep, png))
    return dict(html=page, markdown=md, figures=paths)


__all__ = ["build", "render_tuning_report", "landscape_figure", "profiles_figure", "history_figure",
           "trajectory_figures", "validation_table"]  # fmt: skip
