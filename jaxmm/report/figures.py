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


def _suptitle(fig, text: str, view: TrajectoryView):
    sub = view.title or f"{KIND_LABELS.get(view.system, '')} {view.system}, {view.mode} mode".strip()
    fig.suptitle(f"{text}\n{sub}", fontsize=11)
    _mark_flags(fig, view)


FLAG_STYLES = ("C3", "C4", "C5", "C6")


def _mark_flags(fig, view: TrajectoryView):
    """On every time axis of ``fig``: a vertical line at each flag's first time, with what it is."""
    if not view.flags:
        return
    for ax in fig.axes:
        if ax.get_xlabel() != "t [s]" and not ax.get_shared_x_axes().get_siblings(ax)[1:]:
            continue  # not a time axis (the XY plot)
        for j, (name, t) in enumerate(sorted(view.flags.items(), key=lambda kv: kv[1])):
            color = FLAG_STYLES[j % len(FLAG_STYLES)]
            ax.axvline(t, color=color, ls=":", lw=1.3)
            ax.annotate(f"first flag: {name}, t = {t:.4g} s", (t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(3, -3 - 9 * j), textcoords="offset points", ha="left", va="top", fontsize=7,
                        color=color, bbox=dict(fc="white", alpha=0.7, lw=0, pad=0.5))  # fmt: skip


def _time_series(ax, t, y, ylabel, *, label=None, color=None):
    ax.axhline(0.0, color="0.6", lw=0.8, zorder=0)
    ax.plot(t, y, lw=1.4, label=label, color=color)
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.set_xlim(t[0], t[-1])


def _error_stack(view: TrajectoryView, rows, text):
    """One figure of stacked error time series: rows = [(signal name, y label, panel title)]."""
    fig, axes = _new(len(rows))
    for ax, (name, ylabel, title) in zip(axes, rows, strict=True):
        _time_series(ax, view.t, view.signals[name], ylabel)
        ax.set_title(title, fontsize=10)
    axes[-1].set_xlabel("t [s]")
    _suptitle(fig, text, view)
    return fig


# --- the figures ----------------------------------------------------------------------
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


def errors(view: TrajectoryView):
    """The two path-following error norms on a log axis (what the sweeps' rates and settling times measure)."""
    fig, (ax,) = _new(1, height=3.8)
    arm = r"$\|\xi_m\|$" if view.system == "nhnh" else r"$\|(e_p, e_s)\|$"
    for e, color, lab in zip(error_norms(view).values(), ("C0", "C1"),
                             (r"platform $\|(l, \tilde\theta)\|$", f"arm {arm}"), strict=True):  # fmt: skip
        ax.semilogy(view.t, np.maximum(np.abs(e), 1e-16), lw=1.4, color=color, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error norm [m, rad]")
    ax.set_xlim(view.t[0], view.t[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower left", fontsize=9)
    _suptitle(fig, "Path-following errors of the platform and the arm (log scale)", view)
    return fig


def ee_errors(view: TrajectoryView):
    """(nh,h) end-effector errors e = k(q_r) - Pi(s), arm base frame (paper Figs. 6-8)."""
    rows = [
        ("e_x", r"$e_x$ [m]", "x coordinate (cf. paper Fig. 6)"),
        ("e_y", r"$e_y$ [m]", "y coordinate (cf. paper Fig. 7)"),
        ("e_z", r"$e_z$ [m]", "z coordinate (cf. paper Fig. 8)"),
    ]
    return _error_stack(view, rows, r"RTR end-effector error $k(q_r) - \Pi(s)$ (arm base frame)")


def tip_errors(view: TrajectoryView):
    """(nh,nh) tip position minus its projection on the arm path, X_b Z_b plane (paper Figs. 12-13)."""
    rows = [
        ("e_x", r"$e_x$ [m]", "x coordinate (cf. paper Fig. 12)"),
        ("e_z", r"$e_z$ [m]", "z coordinate (cf. paper Fig. 13)"),
    ]
    return _error_stack(view, rows, r"3-pendulum tip error $p - \Pi(s_m)$ ($X_b Z_b$ plane)")


def arm_frenet_errors(view: TrajectoryView):
    """(nh,nh) the arm's Frenet errors xi_m = (l_m, th~_m) (paper Fig. 14 and the distance error)."""
    rows = [
        ("l_m", r"$l_m$ [m]", r"distance error $l_m$"),
        ("theta_m_err", r"$\tilde\theta_m$ [rad]", r"orientation error $\tilde\theta_m$ (cf. paper Fig. 14)"),
    ]
    return _error_stack(view, rows, r"3-pendulum Frenet errors $\xi_m = (l_m, \tilde\theta_m)$")


def platform_xy(view: TrajectoryView):
    """Platform XY path against the desired line (paper Fig. 9)."""
    fig, (ax,) = _new(1, height=4.8)
    x, y = view.column("x"), view.column("y")
    d = np.asarray(view.desired_xy)
    ax.plot(d[:, 0], d[:, 1], "--", color="0.35", lw=1.2, label="desired path")
    ax.plot(x, y, lw=1.6, color="C0", label="platform (point M)")
    ax.plot(x[:1], y[:1], "o", color="C2", label=f"start, t = {view.t[0]:g} s")
    ax.plot(x[-1:], y[-1:], "s", color="C3", label=f"end, t = {view.t[-1]:g} s")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    _suptitle(fig, "Mobile platform path, XY plot (cf. paper Fig. 9)", view)
    return fig


def platform_l(view: TrajectoryView):
    """Platform distance error l(t) (paper Fig. 10)."""
    fig, (ax,) = _new(1)
    _time_series(ax, view.t, view.signals["l"], "$l$ [m]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, "Mobile platform distance error $l$ (cf. paper Fig. 10)", view)
    return fig


def platform_theta(view: TrajectoryView):
    """Platform orientation error th~(t) (paper Fig. 11)."""
    fig, (ax,) = _new(1)
    _time_series(ax, view.t, view.signals["theta_err"], r"$\tilde\theta$ [rad]")
    ax.set_xlabel("t [s]")
    _suptitle(fig, r"Mobile platform orientation error $\tilde\theta$ (cf. paper Fig. 11)", view)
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


def torques(view: TrajectoryView):
    """Applied inputs: the two wheel torques on one axes, then one axes per arm input. Each axes is scaled to
    the bulk of its inputs (:func:`robust_limits`); a peak beyond it is written in the panel."""
    names = list(view.tau_names)
    wheels = [n for n in names if n in ("tau_R", "tau_L")]
    groups = ([wheels] if wheels else []) + [[n] for n in names if n not in wheels]
    fig, axes = _new(len(groups))
    for ax, group in zip(axes, groups, strict=True):
        for k, name in enumerate(group):
            label = TAU_LABELS.get(name, name)
            _time_series(ax, view.t, view.tau[:, names.index(name)], None, label=label, color=f"C{k}")
        unit = TAU_UNITS.get(group[0], "N m")
        ax.set_ylabel(f"{', '.join(TAU_LABELS.get(n, n) for n in group)} [{unit}]")
        ys = np.concatenate([view.tau[:, names.index(n)] for n in group])
        lim = robust_limits(ys)
        if lim is not None:
            ax.set_ylim(*lim)
            peaks = []
            for name in group:
                y = view.tau[:, names.index(name)]
                i = int(np.nanargmax(np.abs(y)))
                if not lim[0] <= y[i] <= lim[1]:
                    peaks.append(f"{TAU_LABELS.get(name, name)} {y[i]:.3g} {unit} at t = {view.t[i]:.3g} s")
            if peaks:
                ax.text(0.99, 0.04, "off scale: " + "; ".join(peaks), transform=ax.transAxes, ha="right",
                        va="bottom", fontsize=7, color="0.3", bbox=dict(fc="white", alpha=0.8, lw=0))  # fmt: skip
        if len(group) > 1:
            ax.legend(loc="best", fontsize=9)
            ax.set_title("wheel torques", fontsize=10)
        else:
            ax.set_title(f"arm input {TAU_LABELS.get(group[0], group[0])}", fontsize=10)
    axes[-1].set_xlabel("t [s]")
    text = "Applied inputs"
    if view.mode == "kinematic":
        text += " (kinematic mode: velocities imposed, no torques computed)"
    _suptitle(fig, text, view)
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


def save_png(fig, path):
    """Write ``fig`` as PNG to ``path`` atomically (see :func:`jaxmm.io.write_atomic`)."""
    return write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=DPI))


__all__ = ["FIGURES", "TrajectoryView", "figure_names", "simulate_figures", "save_png", "error_norms", "robust_limits"]
