"""Figures of one saved trajectory, after the paper's Figs. 6-14 (matplotlib, Agg backend).

Everything here works on NumPy arrays already computed (no JAX): the caller
(:mod:`jaxmm.cli`) runs the simulation, evaluates the error signals and the
desired platform path, and hands them over in a :class:`TrajectoryView`.
Figures are built with the object-oriented API on an Agg canvas (no pyplot,
no global backend switch, nothing left open).

Files, per system (:data:`FIGURES`):

- ``nhh``: ``ee_errors.png`` (e_x, e_y, e_z of the end effector against Pi(s),
  arm base frame; paper Figs. 6-8), then the platform figures;
- ``nhnh``: ``tip_errors.png`` (tip minus its projection on the arm path,
  X_b and Z_b components; Figs. 12-13), ``arm_frenet_errors.png`` (l_m and
  th~_m; Fig. 14 and its distance companion), then the platform figures;
- both: ``platform_xy.png`` (XY path against the desired line; Fig. 9),
  ``platform_l.png`` (l(t); Fig. 10), ``platform_theta.png`` (th~(t);
  Fig. 11), ``torques.png`` (the applied inputs).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io import write_atomic

PLATFORM_FIGURES = ("platform_xy.png", "platform_l.png", "platform_theta.png", "torques.png")
FIGURES = {
    "nhh": ("ee_errors.png", *PLATFORM_FIGURES),
    "nhnh": ("tip_errors.png", "arm_frenet_errors.png", *PLATFORM_FIGURES),
}
KIND_LABELS = {"nhh": "(nh,h)", "nhnh": "(nh,nh)"}
# Units of the inputs by name (MODEL.md: f_2 is the prismatic joint's force); anything else is a torque.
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
    description of the run put in every figure's title.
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

    def column(self, name: str) -> np.ndarray:
        return self.state[:, self.state_names.index(name)]


def figure_names(system: str) -> tuple[str, ...]:
    """File names :func:`simulate_figures` produces for ``system`` ("nhh" or "nhnh")."""
    return FIGURES[system]


# --- helpers ------------------------------------------------------------------------
def _new(n_axes: int = 1, height: float | None = None):
    fig = Figure(figsize=(7.0, height or (3.6 if n_axes == 1 else 2.3 * n_axes + 0.6)), dpi=DPI,
                 layout="constrained")  # fmt: skip
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_axes, 1, sharex=True, squeeze=False)[:, 0]
    return fig, list(axes)


def _suptitle(fig, text: str, view: TrajectoryView):
    fig.suptitle(f"{text}\n{view.title}" if view.title else text, fontsize=11)


def _runs(views) -> list[tuple[str | None, TrajectoryView]]:
    """One view, or several to overlay: a sequence of (label, view) pairs (the first one's title is used)."""
    return [(None, views)] if isinstance(views, TrajectoryView) else list(views)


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
    _suptitle(fig, text, runs[0][1])
    return fig


# --- the figures ----------------------------------------------------------------------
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
    """Platform XY path against the desired line (paper Fig. 9)."""
    runs = _runs(view)
    first = runs[0][1]
    fig, (ax,) = _new(1, height=4.8)
    d = np.asarray(first.desired_xy)
    ax.plot(d[:, 0], d[:, 1], "--", color="0.35", lw=1.2, label="desired path")
    for j, (label, v) in enumerate(runs):
        x, y = v.column("x"), v.column("y")
        ax.plot(x, y, lw=1.6, color=f"C{j}", label="platform (point M)" if label is None else f"{label}: point M")
        ax.plot(x[-1:], y[-1:], "s", color=f"C{j}", label=f"end, t = {v.t[-1]:g} s" if label is None else None)
    x, y = first.column("x"), first.column("y")
    ax.plot(x[:1], y[:1], "o", color="C2" if len(runs) == 1 else "k", label=f"start, t = {first.t[0]:g} s")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    _suptitle(fig, "Mobile platform path, XY plot (cf. paper Fig. 9)", first)
    return fig


def platform_l(view):
    """Platform distance error l(t) (paper Fig. 10)."""
    runs = _runs(view)
    fig, (ax,) = _new(1)
    _series(ax, runs, lambda v: v.signals["l"], "$l$ [m]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, "Mobile platform distance error $l$ (cf. paper Fig. 10)", runs[0][1])
    return fig


def platform_theta(view):
    """Platform orientation error th~(t) (paper Fig. 11)."""
    runs = _runs(view)
    fig, (ax,) = _new(1)
    _series(ax, runs, lambda v: v.signals["theta_err"], r"$\tilde\theta$ [rad]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, r"Mobile platform orientation error $\tilde\theta$ (cf. paper Fig. 11)", runs[0][1])
    return fig


def torques(view):
    """Applied inputs: the two wheel torques on one axes, then one axes per arm input (several runs: one colour
    per run, the left wheel dashed)."""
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
    _suptitle(fig, text, first)
    return fig


_MAKERS = {
    "ee_errors.png": ee_errors,
    "tip_errors.png": tip_errors,
    "arm_frenet_errors.png": arm_frenet_errors,
    "platform_xy.png": platform_xy,
    "platform_l.png": platform_l,
    "platform_theta.png": platform_theta,
    "torques.png": torques,
}


def simulate_figures(view: TrajectoryView) -> dict:
    """{file name: matplotlib Figure} for one run, in the order of :data:`FIGURES`."""
    return {name: _MAKERS[name](view) for name in figure_names(view.system)}


def compare_figures(views, names=None) -> dict:
    """The same panels with several runs overlaid: ``views`` = [(label, TrajectoryView)] (one system; the
    first view's title goes into every figure's title); ``names``: which figures (default all of
    :func:`figure_names`). Returns {file name: Figure}."""
    runs = list(views)
    if not runs:
        raise ValueError("compare_figures needs at least one (label, view) pair")
    system = runs[0][1].system
    return {name: _MAKERS[name](runs) for name in (names or figure_names(system))}


def save_png(fig, path):
    """Write ``fig`` as PNG to ``path`` atomically (see :func:`jaxmm.io.write_atomic`)."""
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


__all__ = ["FIGURES", "TrajectoryView", "compare_figures", "figure_names", "simulate_figures", "save_png"]
