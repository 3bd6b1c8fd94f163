"""Figures of one saved trajectory, after the paper's Figs. 6-14 (matplotlib, Agg backend).

Everything here works on NumPy arrays already computed (no JAX): the caller
(:mod:`jaxmm.cli`) runs the simulation, evaluates the error signals and the
desired platform path, and hands them over in a :class:`TrajectoryView`.
Figures are built with the object-oriented API on an Agg canvas (no pyplot,
no global backend switch, nothing left open).

Files, per system (:data:`FIGURES`; :func:`figure_names` leaves ``torques.png`` out in kinematic mode,
which computes no torques):

- both, first: ``errors.png`` (the path-following error norms of the platform and the arm, log scale: what
  the sweeps' rates and settling times are fitted to);
- ``nhh``: ``ee_errors.png`` (e_x, e_y, e_z of the end effector against Pi(s),
  arm base frame; paper Figs. 6-8), then the platform figures;
- ``nhnh``: ``tip_errors.png`` (tip minus its projection on the arm path,
  X_b and Z_b components; Figs. 12-13), ``arm_frenet_errors.png`` (l_m and
  th~_m; Fig. 14 and its distance companion), then the platform figures;
- both: ``platform_xy.png`` (XY path against the desired line; Fig. 9),
  ``platform_l.png`` (l(t); Fig. 10), ``platform_theta.png`` (th~(t);
  Fig. 11), ``torques.png`` (the applied inputs, on a scale set by the bulk of the motion: a start-up
  spike beyond it is written in the panel, not allowed to flatten the rest).

Every panel marks the first time each diagnostic flag was raised (and which), and every title names the
system and the mode.

:func:`compare_figures` draws the same panels with several runs overlaid (the tuning report's paper vs tuned
gains): one colour per run, each run's flags marked in its colour, the torque scale set by all of them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io import write_atomic

PLATFORM_FIGURES = ("platform_xy.png", "platform_l.png", "platform_theta.png", "torques.png")
FIGURES = {
    "nhh": ("errors.png", "ee_errors.png", *PLATFORM_FIGURES),
    "nhnh": ("errors.png", "tip_errors.png", "arm_frenet_errors.png", *PLATFORM_FIGURES),
}
KIND_LABELS = {"nhh": "(nh,h)", "nhnh": "(nh,nh)"}
# Units of the inputs by name (docs/model.md: f_2 is the prismatic joint's force); anything else is a torque.
TAU_UNITS = {"f_2": "N"}
TAU_LABELS = {"tau_R": r"$\tau_R$", "tau_L": r"$\tau_L$", "tau_1": r"$\tau_1$", "f_2": r"$f_2$",
              "tau_3": r"$\tau_3$", "tau_w": r"$\tau_w$"}  # fmt: skip
DPI = 120


@dataclasses.dataclass(frozen=True)
class TrajectoryView:
    """What the figures need from one run (NumPy arrays, one rollout, n saved instants).

    ``t`` (n,) s; ``state`` (n, n_x) in the layout ``state_names``; ``tau``
    (n, n_tau) named ``tau_names``; ``signals``: the system's error signals
    (``Simulator.signals``), each (n,) or (n, k); ``desired_xy`` (k, 2): points
    of the desired platform path covering the motion; ``title``: a short
    description of the run put in every figure's title (default: the system and mode);
    ``flags``: {flag words: first time raised, s} (``run.json``'s ``first_flag_times``).
    """

    system: str
    mode: str
    t: np.ndarray
    state: np.ndarray
    state_names: tuple[str, ...]
    tau: np.ndarray
    tau_names: tuple[str, ...]
    signals: dict
    desired_xy: np.ndarray
    title: str = ""
    flags: dict = dataclasses.field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        return self.state[:, self.state_names.index(name)]


def figure_names(system: str, mode: str = "dynamic") -> tuple[str, ...]:
    """File names :func:`simulate_figures` produces for ``system`` ("nhh" or "nhnh") in ``mode`` (no
    ``torques.png`` in kinematic mode: it computes no torques, and an all-zero figure says nothing)."""
    return tuple(n for n in FIGURES[system] if not (mode == "kinematic" and n == "torques.png"))


# --- helpers ------------------------------------------------------------------------
def _new(n_axes: int = 1, height: float | None = None):
    fig = Figure(figsize=(7.0, height or (3.6 if n_axes == 1 else 2.3 * n_axes + 0.6)), dpi=DPI,
                 layout="constrained")  # fmt: skip
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_axes, 1, sharex=True, squeeze=False)[:, 0]
    return fig, list(axes)


def _runs(views) -> list[tuple[str | None, TrajectoryView]]:
    """One view, or several to overlay: a sequence of (label, view) pairs (the first one's title is used)."""
    return [(None, views)] if isinstance(views, TrajectoryView) else list(views)


def _suptitle(fig, text: str, views):
    """The figure's title (the first view's title, default its system and mode) and the flag marks of every
    run (``views``: one view, or (label, view) pairs)."""
    runs = _runs(views)
    view = runs[0][1]
    sub = view.title or f"{KIND_LABELS.get(view.system, '')} {view.system}, {view.mode} mode".strip()
    fig.suptitle(f"{text}\n{sub}", fontsize=11)
    _mark_flags(fig, runs)


FLAG_STYLES = ("C3", "C4", "C5", "C6")


def _mark_flags(fig, views):
    """On every time axis of ``fig``: a vertical line at each flag's first time, with what it is. Several runs
    (overlays): each run's flags in that run's colour, named with its label."""
    runs = _runs(views)
    many = len(runs) > 1
    marks = []  # (t, text, colour), in time order within each run
    for j, (label, view) in enumerate(runs):
        for i, (name, t) in enumerate(sorted(view.flags.items(), key=lambda kv: kv[1])):
            color = f"C{j}" if many else FLAG_STYLES[i % len(FLAG_STYLES)]
            who = f"{label}: " if many and label else ""
            marks.append((t, f"{who}first flag: {name}, t = {t:.4g} s", color))
    if not marks:
        return
    for ax in fig.axes:
        if ax.get_xlabel() != "t [s]" and not ax.get_shared_x_axes().get_siblings(ax)[1:]:
            continue  # not a time axis (the XY plot)
        for j, (t, text, color) in enumerate(marks):
            ax.axvline(t, color=color, ls=":", lw=1.3)
            ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(3, -3 - 9 * j), textcoords="offset points", ha="left", va="top", fontsize=7,
                        color=color, bbox=dict(fc="white", alpha=0.7, lw=0, pad=0.5))  # fmt: skip


def _time_series(ax, t, y, ylabel, *, label=None, color=None):
    ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
    ax.plot(t, y, lw=1.4, label=label, color=color)
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.set_xlim(t[0], t[-1])


def _series(ax, runs, y_of, ylabel):
    """One time series per run on ``ax`` (colour per run, a legend when there are several)."""
    for j, (label, view) in enumerate(runs):
        _time_series(ax, view.t, y_of(view), ylabel, label=label, color=f"C{j}" if len(runs) > 1 else None)
    if len(runs) > 1:
        ax.legend(loc="best", fontsize=8)


def _error_stack(views, rows, text):
    """One figure of stacked error time series: rows = [(signal name, y label, panel title)]."""
    runs = _runs(views)
    fig, axes = _new(len(rows))
    for ax, (name, ylabel, title) in zip(axes, rows, strict=True):
        _series(ax, runs, lambda v, name=name: v.signals[name], ylabel)
        ax.set_title(title, fontsize=10)
    axes[-1].set_xlabel("t [s]")
    _suptitle(fig, text, runs)
    return fig


# --- the figures ----------------------------------------------------------------------
# Each takes one TrajectoryView, or a sequence of (label, TrajectoryView) to overlay (:func:`compare_figures`).
def error_norms(view: TrajectoryView) -> dict:
    """{"platform": ||(l, theta~)||, "arm": ||xi_m|| (nh,nh) or ||(e_p, e_s)|| (nh,h)} along the run, as the
    summaries measure them (``StepInfo.errors``)."""
    sg = view.signals
    platform = np.hypot(sg["l"], sg["theta_err"])
    if view.system == "nhnh":
        arm = np.hypot(sg["l_m"], sg["theta_m_err"])
    else:
        arm = np.sqrt(sg["e_x"] ** 2 + sg["e_y"] ** 2 + sg["e_z"] ** 2 + sg["e_s"] ** 2)
    return {"platform": platform, "arm": arm}


def errors(view):
    """The two path-following error norms on a log axis (what the sweeps' rates and settling times measure);
    several runs: one colour per run, the arm dashed."""
    runs = _runs(view)
    first = runs[0][1]
    many = len(runs) > 1
    fig, (ax,) = _new(1, height=3.8)
    arm = r"$\|\xi_m\|$" if first.system == "nhnh" else r"$\|(e_p, e_s)\|$"
    names = (r"platform $\|(l, \tilde\theta)\|$", f"arm {arm}")
    for j, (run_label, v) in enumerate(runs):
        for k, (e, lab) in enumerate(zip(error_norms(v).values(), names, strict=True)):
            color = f"C{j}" if many else f"C{k}"
            ax.semilogy(v.t, np.maximum(np.abs(e), 1e-16), lw=1.4, color=color,
                        ls="--" if many and k else "-", label=f"{run_label}: {lab}" if many else lab)  # fmt: skip
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error norm [m, rad]")
    ax.set_xlim(first.t[0], first.t[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8 if many else 9)
    _suptitle(fig, "Path-following errors of the platform and the arm (log scale)", runs)
    return fig


def ee_errors(view):
    """(nh,h) end-effector errors e = k(q_r) - Pi(s), arm base frame (paper Figs. 6-8)."""
    rows = [
        ("e_x", r"$e_x$ [m]", "x coordinate (cf. paper Fig. 6)"),
        ("e_y", r"$e_y$ [m]", "y coordinate (cf. paper Fig. 7)"),
        ("e_z", r"$e_z$ [m]", "z coordinate (cf. paper Fig. 8)"),
    ]
    return _error_stack(view, rows, r"RTR end-effector error $k(q_r) - \Pi(s)$ (arm base frame)")


def tip_errors(view):
    """(nh,nh) tip position minus its projection on the arm path, X_b Z_b plane (paper Figs. 12-13)."""
    rows = [
        ("e_x", r"$e_x$ [m]", "x coordinate (cf. paper Fig. 12)"),
        ("e_z", r"$e_z$ [m]", "z coordinate (cf. paper Fig. 13)"),
    ]
    return _error_stack(view, rows, r"3-pendulum tip error $p - \Pi(s_m)$ ($X_b Z_b$ plane)")


def arm_frenet_errors(view):
    """(nh,nh) the arm's Frenet errors xi_m = (l_m, th~_m) (paper Fig. 14 and the distance error)."""
    rows = [
        ("l_m", r"$l_m$ [m]", r"distance error $l_m$"),
        ("theta_m_err", r"$\tilde\theta_m$ [rad]", r"orientation error $\tilde\theta_m$ (cf. paper Fig. 14)"),
    ]
    return _error_stack(view, rows, r"3-pendulum Frenet errors $\xi_m = (l_m, \tilde\theta_m)$")


def platform_xy(view):
    """Platform XY path against the desired line (paper Fig. 9); several runs: one colour per run, one start."""
    runs = _runs(view)
    first = runs[0][1]
    fig, (ax,) = _new(1, height=4.8)
    d = np.asarray(first.desired_xy)
    ax.plot(d[:, 0], d[:, 1], "--", color="0.35", lw=1.2, label="desired path")
    if len(runs) == 1:
        x, y = first.column("x"), first.column("y")
        ax.plot(x, y, lw=1.6, color="C0", label="platform (point M)")
        ax.plot(x[:1], y[:1], "o", color="C2", label=f"start, t = {first.t[0]:g} s")
        ax.plot(x[-1:], y[-1:], "s", color="C3", label=f"end, t = {first.t[-1]:g} s")
    else:
        for j, (label, v) in enumerate(runs):
            x, y = v.column("x"), v.column("y")
            ax.plot(x, y, lw=1.6, color=f"C{j}", label=f"{label}: point M")
            ax.plot(x[-1:], y[-1:], "s", color=f"C{j}")
        x, y = first.column("x"), first.column("y")
        ax.plot(x[:1], y[:1], "o", color="k", label=f"start, t = {first.t[0]:g} s (squares: the ends)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    _suptitle(fig, "Mobile platform path, XY plot (cf. paper Fig. 9)", runs)
    return fig


def platform_l(view):
    """Platform distance error l(t) (paper Fig. 10)."""
    runs = _runs(view)
    fig, (ax,) = _new(1)
    _series(ax, runs, lambda v: v.signals["l"], "$l$ [m]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, "Mobile platform distance error $l$ (cf. paper Fig. 10)", runs)
    return fig


def platform_theta(view):
    """Platform orientation error th~(t) (paper Fig. 11)."""
    runs = _runs(view)
    fig, (ax,) = _new(1)
    _series(ax, runs, lambda v: v.signals["theta_err"], r"$\tilde\theta$ [rad]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, r"Mobile platform orientation error $\tilde\theta$ (cf. paper Fig. 11)", runs)
    return fig


def robust_limits(y, q: float = 0.01, pad: float = 0.15):
    """(lo, hi) covering the bulk of ``y`` (its q and 1 - q quantiles, padded, and 0), or None when that
    already covers all of it within a factor 1.5 of its span: a start-up spike then need not set the scale."""
    y = np.asarray(y, float)
    y = y[np.isfinite(y)]
    if y.size < 20:
        return None
    lo, hi = np.quantile(y, [q, 1 - q])
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    span = max(hi - lo, 1e-12 * max(abs(lo), abs(hi), 1.0))
    lo, hi = lo - pad * span, hi + pad * span
    full = y.max() - y.min()
    if full <= 1.5 * (hi - lo):
        return None
    return float(lo), float(hi)


def torques(view):
    """Applied inputs: the two wheel torques on one axes, then one axes per arm input. Each axes is scaled to
    the bulk of its inputs (:func:`robust_limits`, over every run drawn); a peak beyond it is written in the
    panel. Several runs: one colour per run, the left wheel dashed."""
    runs = _runs(view)
    first = runs[0][1]
    names = list(first.tau_names)
    wheels = [n for n in names if n in ("tau_R", "tau_L")]
    groups = ([wheels] if wheels else []) + [[n] for n in names if n not in wheels]
    fig, axes = _new(len(groups))
    many = len(runs) > 1
    for ax, group in zip(axes, groups, strict=True):
        for j, (run_label, v) in enumerate(runs):
            for k, name in enumerate(group):
                label = TAU_LABELS.get(name, name)
                if many:
                    label = f"{run_label}: {label}" if len(group) > 1 else run_label
                _time_series(ax, v.t, v.tau[:, names.index(name)], None, label=label,
                             color=f"C{j}" if many else f"C{k}")  # fmt: skip
                if many and k:
                    ax.lines[-1].set_linestyle("--")
        unit = TAU_UNITS.get(group[0], "N m")
        ax.set_ylabel(f"{', '.join(TAU_LABELS.get(n, n) for n in group)} [{unit}]")
        ys = np.concatenate([v.tau[:, names.index(n)] for _, v in runs for n in group])
        lim = robust_limits(ys)
        if lim is not None:
            ax.set_ylim(*lim)
            peaks = []
            for run_label, v in runs:
                for name in group:
                    y = v.tau[:, names.index(name)]
                    i = int(np.nanargmax(np.abs(y)))
                    if not lim[0] <= y[i] <= lim[1]:
                        who = f"{run_label}: " if many else ""
                        peaks.append(f"{who}{TAU_LABELS.get(name, name)} {y[i]:.3g} {unit} at t = {v.t[i]:.3g} s")
            if peaks:
                ax.text(0.99, 0.04, "off scale: " + "; ".join(peaks), transform=ax.transAxes, ha="right",
                        va="bottom", fontsize=7, color="0.3", bbox=dict(fc="white", alpha=0.8, lw=0))  # fmt: skip
        if len(group) > 1 or many:
            ax.legend(loc="best", fontsize=8 if many else 9)
        if len(group) > 1:
            ax.set_title("wheel torques" + (" (left wheel dashed)" if many else ""), fontsize=10)
        else:
            ax.set_title(f"arm input {TAU_LABELS.get(group[0], group[0])}", fontsize=10)
    axes[-1].set_xlabel("t [s]")
    text = "Applied inputs"
    if first.mode == "kinematic":
        text += " (kinematic mode: velocities imposed, no torques computed)"
    _suptitle(fig, text, runs)
    return fig


_MAKERS = {
    "errors.png": errors,
    "ee_errors.png": ee_errors,
    "tip_errors.png": tip_errors,
    "arm_frenet_errors.png": arm_frenet_errors,
    "platform_xy.png": platform_xy,
    "platform_l.png": platform_l,
    "platform_theta.png": platform_theta,
    "torques.png": torques,
}


def simulate_figures(view: TrajectoryView, only=None) -> dict:
    """{file name: matplotlib Figure} for one run, in the order of :data:`FIGURES` (``only``: those names)."""
    return {name: _MAKERS[name](view) for name in figure_names(view.system, view.mode) if only is None or name in only}


def compare_figures(views, names=None) -> dict:
    """The same panels with several runs overlaid: ``views`` = [(label, TrajectoryView)] (one system and mode;
    the first view's title goes into every figure's title, each run's flags are marked in its colour);
    ``names``: which figures (default all of :func:`figure_names` for that system and mode). Returns
    {file name: Figure}."""
    runs = list(views)
    if not runs:
        raise ValueError("compare_figures needs at least one (label, view) pair")
    first = runs[0][1]
    return {name: _MAKERS[name](runs) for name in (names or figure_names(first.system, first.mode))}


def save_png(fig, path):
    """Write ``fig`` as PNG to ``path`` atomically (see :func:`jaxmm.io.write_atomic`)."""
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


__all__ = ["FIGURES", "TrajectoryView", "compare_figures", "figure_names", "simulate_figures", "save_png",
           "error_norms", "robust_limits"]  # fmt: skip
