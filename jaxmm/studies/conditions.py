"""Empirical stability boundaries against the paper's sufficient gain conditions.

Theorem 1 (nh,h): K1 > 1/2, k3 > 1/2.  Theorem 2 (nh,nh): in addition
Lambda > I/2 and K2 > Kmax^2/2, Kmax = sup ||K_l|| (spectral norm) over the
motion (the table: :mod:`jaxmm.systems.theory`). A *condition study* varies one
gain (the others at the paper's values) from a fixed set of Monte-Carlo starts
in a small box around the paper's start, and brackets the gain at which the
loop stops converging (:func:`bracket_search`):

1. round 0: ``points`` log-spaced gains from bound/span to bound*span;
2. while every gain passes, extend downwards a factor ``span`` per round (while
   the largest fails, upwards) until a failing and a passing gain are found or
   the gain reaches ``limit`` x bound (bound / ``limit`` upwards);
3. then place ``points`` log-spaced gains inside the bracket (failing gain,
   passing gain] per round until passing / failing - 1 <= ``rel_width``.

Each round is one sweep (``DIR/round_<k>/``, open it with ``jaxmm report`` or
``jaxmm inspect``) over the same Monte-Carlo starts (same box, seed and count).
A gain *passes* when every start converges (:func:`converged_mask`); the
boundary is the smallest passing gain above which every evaluated gain passed.

The horizon: by default several (:data:`N_TIME_CONSTANTS`) time constants of the
slowest theoretical rate of the loop the condition governs, over the gains of
each round (so a round that extends towards slower gains runs longer;
:func:`choose_horizon`; the platform's linearised Samson loop
r^2 + k3 r + k2 v^2 = 0 for k3 and K1, Lambda's smallest eigenvalue for Lambda
and K2 (``Condition.rate``), and in dynamic mode also the velocity-error loop
behind it, :func:`velocity_loop_rate`), clamped to [T_MIN, T_MAX]; every evaluated gain
whose rate is too slow for the horizon is named in a warning
(:func:`horizon_warnings`), since a failure there may be slowness rather than
instability.

"Converged" (``criterion="decay"``, the default) means: outcome "converged", or
"not converged in time" with the error of the subsystem the condition governs
(platform for k3 and K1, arm for Lambda and K2) at or below the summary
tolerance, or below its initial value with a positive tail convergence rate.
Diverged, non-finite and numerically unresolved runs fail, and so do the
governed subsystem's own failures; a failure of the other subsystem alone (for
a platform condition: the arm's singular K_l or J, or its Frenet validity) is
judged by the governed subsystem's decay instead (the (nh,h) paper gains wind
the arm into a singular J whatever k3 is). ``criterion="strict"`` accepts only
the outcome "converged". :func:`criterion_text` says it in words next to each
result.

The Lyapunov check is counts, never a bare yes/no: over every run of the study,
how many had an increase of the paper's Lyapunov function at some step, and how
many of those violate the condition studied, another condition, or none.

A study (it runs sweeps); the numerical core never imports it. ``jaxmm conditions``
(:mod:`jaxmm.cli.conditions`) runs it and draws its figures (:mod:`jaxmm.report.studies`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import outcomes as O
from ..choices import CONDITION_CRITERIA
from ..errors import InputError
from ..outcomes import CONVERGED, NOT_CONVERGED, UNRESOLVED, outcome_name
from ..summaries import SUBSYSTEMS
from ..systems.theory import CONDITIONS, THEOREMS, Condition

CRITERIA = CONDITION_CRITERIA  # "decay", "strict": the names live in jaxmm.choices
# Stiffness of the (nh,nh) velocity loop per unit of K2 (and, conservatively, K1): |lambda| ~ 19.75 K2.
STIFFNESS_PER_GAIN = 1975.0 / 100.0
DT_CAP = 1e-3
# The horizon: this many time constants 1/rate of the slowest theoretical rate, within [T_MIN, T_MAX] s.
# Three time constants bring a linear error to 5 % of its start: enough for the "decay" criterion (an
# error below its start and still falling); the "strict" one (below tol = 1e-3 from about 1) needs ~7.
N_TIME_CONSTANTS = 3.0
T_MIN, T_MAX = 5.0, 200.0
# Default half-widths of the Monte-Carlo box around the paper start.
START_BOX = {
    "nhnh": {"init.l": 0.1, "init.theta_err": 0.1, "x0.th1": 0.05, "x0.th3": 0.05},
    "nhh": {"init.l": 0.1, "init.theta_err": 0.1, "x0.th1": 0.05, "x0.th3": 0.05},
}
# Default half-width (rad) of the pendulum-pose region over which Kmax is sampled.
REGION_HALF_WIDTH = 0.2
SUMMARY_TOL, TAIL_START = 1e-3, 0.5


# --- Kmax ----------------------------------------------------------------------------
def kl_norm(th, params, path):
    """||K_l||_2 at the pendulum pose th = (th1, th2, th3) (K_l does not depend on psi)."""
    from ..controllers import frenet_arm_control

    q = jnp.concatenate([jnp.asarray(th), jnp.zeros(1, jnp.asarray(th).dtype)])
    _, _, K_l, _ = frenet_arm_control(q, params, path, jnp.eye(2, dtype=q.dtype))
    return jnp.linalg.norm(K_l, 2)


def estimate_kmax_region(params, path, box, n_samples: int, seed: int = 0):
    """sup ||K_l|| over ``n_samples`` uniform poses in ``box`` ((3, 2): [lo, hi] of th1, th2, th3).

    Returns ``(kmax, maximiser (3,))``; vmapped and jitted. Non-finite norms
    (a singular K_l) make the estimate infinite.
    """
    box = np.asarray(box, dtype=float)
    if box.shape != (3, 2) or not np.all(box[:, 0] <= box[:, 1]):
        raise InputError(f"Kmax region: box must be 3 rows [lo, hi] (th1, th2, th3) with lo <= hi, got {box.tolist()}")
    if int(n_samples) < 1:
        raise InputError(f"Kmax region: n_samples must be positive, got {n_samples}")
    u = np.random.default_rng(seed).random((int(n_samples), 3))
    th = box[:, 0] + (box[:, 1] - box[:, 0]) * u
    norms = np.asarray(jax.jit(jax.vmap(lambda t: kl_norm(t, params, path)))(jnp.asarray(th)))
    norms = np.where(np.isfinite(norms), norms, np.inf)
    i = int(np.argmax(norms))
    return float(norms[i]), th[i]


def _key(ds, name) -> str:
    """The override key of a dimension or coordinate (the store names ``gains.K2``'s dimension ``gains_K2``)."""
    return str(ds[name].attrs.get("key", name)) if name in ds.variables else str(name)


def kmax_along(ds):
    """max ||K_l|| met along the sweep's trajectories (numerically unresolved runs left out):
    ``(kmax, {key: coordinate} of the maximiser)``, keys as the sweep file names them (``gains.K2``)."""
    v = np.asarray(ds["max_kl_norm"].values, dtype=float)
    v = np.where(np.isnan(v), -np.inf, v)
    if "outcome" in ds:
        v = np.where(np.asarray(ds["outcome"].values) == UNRESOLVED, -np.inf, v)
    if v.size == 0 or not np.any(np.isfinite(v) | (v == np.inf)):
        return math.nan, {}
    dims = list(ds["max_kl_norm"].dims)
    idx = np.unravel_index(int(np.argmax(v)), v.shape)
    where = {_key(ds, d): ds[d].values[i].item() for d, i in zip(dims, idx, strict=True)}
    if "sample" in dims:  # the sampled start values of that rollout
        for k in ds.coords:
            if ds[k].dims == ("sample",) and k != "sample":
                where[_key(ds, k)] = float(ds[k].values[idx[dims.index("sample")]])
    return float(v[idx]), where


# --- the boundary on a set of evaluated gains -------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Boundary:
    """The empirical boundary on a set of evaluated gains.

    ``found``: some gain passes and so does every larger one.
    ``value``: the smallest such gain; the true boundary lies in
    (``lower``, ``value``] where ``lower`` is the largest failing gain below it
    (None: ``value`` is the smallest gain evaluated, the boundary is at or below
    it); ``uncertainty = value - lower`` (None when ``lower`` is None).
    ``monotone``: no gain below ``lower`` passes.
    """

    found: bool
    value: float | None = None
    lower: float | None = None
    uncertainty: float | None = None
    monotone: bool = True
    note: str = ""

    def as_dict(self):
        return dataclasses.asdict(self)


def empirical_boundary(gain_values, all_converged) -> Boundary:
    """Smallest gain from which on every evaluated gain passes (``all_converged`` per gain)."""
    g = np.asarray(gain_values, dtype=float).ravel()
    c = np.asarray(all_converged, dtype=bool).ravel()
    if g.size == 0 or g.size != c.size:
        raise InputError(f"empirical_boundary: need equally many gains and flags, got {g.size} and {c.size}")
    if not np.all(np.isfinite(g)):
        raise InputError("empirical_boundary: gain values must be finite")
    order = np.argsort(g, kind="stable")
    g, c = g[order], c[order]
    if not c[-1]:
        note = "no gain evaluated converges" if not c.any() else "the largest gain evaluated fails"
        return Boundary(found=False, monotone=not c.any(), note=f"not found: {note}")
    fails = np.flatnonzero(~c)
    if fails.size == 0:
        return Boundary(found=True, value=float(g[0]), note="every gain evaluated converges: boundary at or below them")
    j = int(fails[-1])
    monotone = not c[:j].any()
    note = "" if monotone else "non-monotone: some smaller gains converge too"
    return Boundary(found=True, value=float(g[j + 1]), lower=float(g[j]), uncertainty=float(g[j + 1] - g[j]),
                    monotone=monotone, note=note)  # fmt: skip


# --- the bracketing search ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """How :func:`bracket_search` looks: ``points`` gains per round, round 0 over bound/span..bound*span,
    extension by a factor ``span`` per round down to ``limit`` x bound (up to bound / ``limit``), bisection
    until passing / failing - 1 <= ``rel_width``, at most ``max_rounds`` rounds in all."""

    points: int = 7
    span: float = 10.0
    limit: float = 1e-4
    rel_width: float = 0.05
    max_rounds: int = 10

    def check(self):
        if int(self.points) < 2:
            raise InputError(f"--points must be at least 2, got {self.points}")
        if not (self.span > 1 and math.isfinite(self.span)):
            raise InputError(f"--span must be a finite factor above 1, got {self.span}")
        if not (0 < self.limit < 1 / self.span):
            raise InputError(f"--limit must be in (0, 1/span) = (0, {1 / self.span:g}), got {self.limit}")
        if not (0 < self.rel_width and math.isfinite(self.rel_width)):
            raise InputError(f"--rel-width must be a positive relative width, got {self.rel_width}")
        if int(self.max_rounds) < 1:
            raise InputError(f"--max-rounds must be at least 1, got {self.max_rounds}")
        return self


BRACKETED = "bracketed"
NO_FAILURE = "no failure down to the limit"
NO_PASS = "no pass up to the limit"
ROUNDS_EXHAUSTED = "rounds exhausted"


@dataclasses.dataclass(frozen=True)
class Bracket:
    """What :func:`bracket_search` found.

    ``status``: BRACKETED (``failing`` < ``passing``, every gain evaluated above ``passing`` passed, and
    passing / failing - 1 <= rel_width), NO_FAILURE (every gain passed down to ``lo_limit``: ``passing``
    is the smallest), NO_PASS (every gain failed up to ``hi_limit``), or ROUNDS_EXHAUSTED (the current
    bracket, not yet as narrow as asked). ``evaluations``: ``(gain, passed, round)`` in the order evaluated.
    """

    status: str
    failing: float | None
    passing: float | None
    monotone: bool
    rounds: int
    lo_limit: float
    hi_limit: float
    rel_width: float
    evaluations: tuple = ()

    @property
    def width(self) -> float:
        """passing / failing - 1 (NaN without both)."""
        if self.failing is None or self.passing is None:
            return math.nan
        return self.passing / self.failing - 1.0


def _next_gains(boundary: Boundary, g_min, g_max, s: SearchSettings, lo_lim, hi_lim):
    """(status, gains of the next round or None)."""
    n = int(s.points)
    if not boundary.found:  # the largest gain evaluated fails: look upwards
        if g_max >= hi_lim * (1 - 1e-12):
            return NO_PASS, None
        return None, np.geomspace(g_max, min(g_max * s.span, hi_lim), n + 1)[1:]
    if boundary.lower is None:  # every gain evaluated passes: look downwards
        if g_min <= lo_lim * (1 + 1e-12):
            return NO_FAILURE, None
        return None, np.geomspace(max(g_min / s.span, lo_lim), g_min, n + 1)[:-1]
    if boundary.value / boundary.lower - 1.0 <= s.rel_width:
        return BRACKETED, None
    return None, np.geomspace(boundary.lower, boundary.value, n + 2)[1:-1]


def bracket_search(evaluate: Callable[[np.ndarray, int], np.ndarray], centre: float,
                   settings: SearchSettings = SearchSettings()) -> Bracket:  # fmt: skip
    """Bracket the gain at which ``evaluate`` starts passing, around ``centre`` (the theoretical bound).

    ``evaluate(gains (points,), round) -> passed (points,) bool`` is called once per round with
    ``settings.points`` gains (always as many: one compiled batch shape). See the module docstring for
    the rounds; a gain passes at some point and fails below is the boundary only if every gain
    evaluated above it passed (``Bracket.monotone`` says whether some gain below the bracket passed too).
    """
    s = settings.check()
    if not (centre > 0 and math.isfinite(centre)):
        raise InputError(f"bracket_search: the centre must be a positive finite gain, got {centre}")
    lo_lim, hi_lim = centre * s.limit, centre / s.limit
    gains, passed, evals = [], [], []
    todo = np.geomspace(centre / s.span, centre * s.span, int(s.points))
    status = ROUNDS_EXHAUSTED
    k = 0
    while todo is not None and k < s.max_rounds:
        ok = np.asarray(evaluate(np.asarray(todo, float), k), dtype=bool).reshape(-1)
        if ok.shape != todo.shape:
            raise ValueError(f"evaluate returned {ok.shape[0]} flags for {todo.shape[0]} gains")
        gains += list(map(float, todo))
        passed += list(map(bool, ok))
        evals += [(float(g), bool(p), k) for g, p in zip(todo, ok, strict=True)]
        k += 1
        b = empirical_boundary(gains, passed)
        st, todo = _next_gains(b, min(gains), max(gains), s, lo_lim, hi_lim)
        if st is not None:
            status = st
    b = empirical_boundary(gains, passed)
    failing = b.lower if b.found else None
    passing = b.value if b.found else None
    if not b.found:  # the largest gain evaluated fails (up to the limit, or when the rounds ran out)
        failing = max(gains)
    return Bracket(status=status, failing=failing, passing=passing, monotone=b.monotone, rounds=k,
                   lo_limit=lo_lim, hi_limit=hi_lim, rel_width=s.rel_width, evaluations=tuple(evals))  # fmt: skip


# --- convergence ----------------------------------------------------------------------------------
def converged_mask(ds, criterion: str = "decay", subsystem: int | None = None, tol: float | None = None) -> np.ndarray:
    """Per rollout: did it converge (see the module docstring for the criteria)?

    ``ds``: a sweep Dataset (or a dict of arrays with ``outcome``, ``final_error``, ``initial_error``,
    ``rate``; then pass ``tol``). ``subsystem`` (an index into SUBSYSTEMS; None: all) restricts the
    "decay" test to the subsystem a condition governs; the outcome's failure classes still count for
    the whole system.
    """
    if criterion not in CRITERIA:
        raise InputError(f"criterion {criterion!r}: expected one of {list(CRITERIA)}")
    val = lambda k: np.asarray(getattr(ds[k], "values", ds[k]))  # noqa: E731
    out = val("outcome")
    ok = out == CONVERGED
    if criterion == "decay":
        judged = out == NOT_CONVERGED
        if subsystem is not None:  # the other subsystem's own failure classes do not decide this one's
            judged = judged | _others_failure(out, val("flags") if "flags" in ds else None, subsystem)
        fin, ini, rate = (val(k).astype(float) for k in ("final_error", "initial_error", "rate"))
        if tol is None:
            tol = json.loads(getattr(ds, "attrs", {}).get("summary_config", "{}")).get("tol", SUMMARY_TOL)
        dec = (fin <= tol) | ((fin < ini) & (rate > 0))  # settled (its tail fit may sit at round-off), or decaying
        decaying = np.all(dec, axis=-1) if subsystem is None else dec[..., subsystem]
        finite = np.isfinite(fin).all(axis=-1) if subsystem is None else np.isfinite(fin[..., subsystem])
        ok = ok | (judged & decaying & finite)
    return ok


def _others_failure(outcome, flags, subsystem: int):
    """Runs whose outcome is a failure of the other subsystem alone: for the platform (0), a singular K_l or J
    (the arm's matrices) or the arm's Frenet validity lost without the platform's; for the arm, none (its
    reference lives in the platform's frame, so the platform's failures are its own too)."""
    if subsystem != 0:
        return np.zeros(np.shape(outcome), bool)
    arm_frenet = np.zeros(np.shape(outcome), bool)
    if flags is not None:
        f = np.asarray(flags).astype(np.int64)
        arm_frenet = ((f & O.FLAG_FRENET_ARM) != 0) & ((f & O.FLAG_FRENET_PLATFORM) == 0)
    return (outcome == O.SINGULAR) | ((outcome == O.LEFT_FRENET) & arm_frenet)


def criterion_text(condition: Condition, criterion: str, tol: float, t_final, samples: int) -> str:
    """The convergence criterion of a study, in words (written next to each result); ``t_final``: the
    horizon in seconds, or a text saying how it was chosen."""
    sub = SUBSYSTEMS[condition.subsystem]
    within = f"t = {t_final:.4g} s" if isinstance(t_final, (int, float)) else t_final
    head = f"a gain passes when all {samples} starts converge within {within}; converged:"
    if criterion == "strict":
        return f"{head} outcome 'converged' (both subsystems' errors <= tol = {tol:g} at the horizon)"
    return (f"{head} outcome 'converged' (both errors <= tol = {tol:g} at the horizon), or 'not converged in "
            f"time' with the {sub} error <= tol or decaying (final < initial, positive rate over the last "
            f"{100 * (1 - TAIL_START):.0f} % of the horizon); diverged, non-finite or numerically unresolved "
            "fails, and so does a failure of the " + sub + " itself (" + ("its Frenet validity lost; the arm's "
            "singular K_l/J or Frenet validity alone are judged by the platform's decay" if condition.subsystem == 0
            else "singular K_l/J, Frenet validity lost") + ")")  # fmt: skip


# --- the horizon ------------------------------------------------------------------------------------
def _gains_with(system, condition, value):
    from ..systems import get_system

    g = get_system(system).paper_gains()
    v = np.eye(2) * float(value) if condition == "Lambda" else float(value)
    return dataclasses.replace(g, **{condition: v})


@functools.lru_cache(maxsize=4)
def _paper_start_inertia(system: str) -> np.ndarray:
    """Q* (m, m) at rest at the paper start, with the paper's parameters."""
    from ..systems import get_system

    s = get_system(system)
    q, zeta, _ = s.split(s.paper_state())
    return np.asarray(s.reduced(q, jnp.zeros_like(zeta), s.Params()).Qs, dtype=float)


def velocity_loop_rate(system: str, gains, subsystem: int) -> float:
    """Slowest rate (1/s) of the velocity-error loop Q* Edot = -K E (paper (33), at rest: C* = C_K = 0) of
    one subsystem's block (platform: v, omega; arm: the rest) at the paper start: the smallest eigenvalue of
    Q*_bb^-1 K_bb. In dynamic mode it is the other half of a loop's speed: with the (nh,h) paper K2 = 0.01
    the arm's velocity error decays at 0.0067 1/s, with K1 = 1 the platform's at 0.074 1/s."""
    from ..systems import get_system

    qs = _paper_start_inertia(system)
    k = np.asarray(get_system(system).K_diag(gains), dtype=float)
    b = slice(0, 2) if subsystem == 0 else slice(2, len(k))
    return float(np.min(np.linalg.eigvals(np.linalg.solve(qs[b, b], np.diag(k[b]))).real))


def rate_text(system: str, condition: str, mode: str = "dynamic") -> str:
    """What :func:`loop_rate` takes the minimum of, in words."""
    c = CONDITIONS[system][condition]
    if mode != "dynamic":
        return c.rate_text
    return (f"{c.rate_text}, and the {SUBSYSTEMS[c.subsystem]}'s velocity-error loop Q* Edot = -K E at the paper "
            "start")  # fmt: skip


def loop_rate(system: str, condition: str, value: float, mode: str = "dynamic") -> float:
    """The slowest theoretical rate (1/s) of the loop ``condition`` governs, at gain ``value`` (others at the
    paper's values): ``Condition.rate`` of :mod:`jaxmm.systems.theory` (the ideal loop), and in dynamic mode
    the smaller of that and :func:`velocity_loop_rate` of the same subsystem (the velocity loop behind it)."""
    c = CONDITIONS[system][condition]
    g = _gains_with(system, condition, value)
    r = c.rate(g)
    return r if mode != "dynamic" else min(r, velocity_loop_rate(system, g, c.subsystem))


def choose_horizon(system: str, condition: str, gains, n_tc: float = N_TIME_CONSTANTS, t_min: float = T_MIN,
                   t_max: float = T_MAX, mode: str = "dynamic") -> tuple[float, float, float]:  # fmt: skip
    """``(t_final, slowest rate, the gain where it is)``: ``n_tc`` time constants of the slowest theoretical
    rate over ``gains``, clamped to [t_min, t_max] (a non-positive rate: t_max)."""
    rates = np.array([loop_rate(system, condition, g, mode) for g in np.ravel(gains)])
    i = int(np.argmin(rates))
    r = float(rates[i])
    t = t_max if not r > 0 else min(max(n_tc / r, t_min), t_max)
    return float(t), r, float(np.ravel(gains)[i])


def horizon_warnings(system: str, condition: str, gains, t_final, n_tc: float = N_TIME_CONSTANTS,
                     mode: str = "dynamic"):  # fmt: skip
    """Warnings for the gains whose slowest theoretical rate is too slow for their horizon (``n_tc`` / rate >
    t_final; ``t_final`` one horizon or one per gain), naming the slowest of them and its rate; [] when none."""
    g, order = np.unique(np.asarray(gains, float), return_index=True)
    t_each = np.broadcast_to(np.asarray(t_final, float), np.shape(gains))[order]
    rates = np.array([loop_rate(system, condition, x, mode) for x in g])
    slow = ~(n_tc / np.where(rates > 0, rates, np.nan) <= t_each)
    if not slow.any():
        return []
    j = int(np.argmin(np.where(slow, rates, np.inf)))
    r = rates[j]
    tau = f"time constant {1 / r:.3g} s" if r > 0 else "not decaying"
    lo, hi = g[slow].min(), g[slow].max()
    where = f"at {condition} = {lo:.4g}" if lo == hi else f"at {condition} in [{lo:.4g}, {hi:.4g}]"
    t_text = f"{t_each[0]:.4g} s" if np.all(t_each[slow] == t_each[slow][0]) else "up to " + (
        f"{t_each[slow].max():.4g} s")  # fmt: skip
    return [f"horizon {t_text} is shorter than {n_tc:g} time constants of the slowest of "
            f"{rate_text(system, condition, mode)} {where} ({sum(slow)} of {len(g)} gains; slowest {r:.3g} 1/s at "
            f"{condition} = {g[j]:.4g}, {tau}): a failure there may be slowness, not instability, and a pass there "
            "rests on a small decay"]  # fmt: skip


# --- one study ------------------------------------------------------------------------
def theoretical_bound(condition: str, kmax: float | None = None, system: str = "nhnh") -> float:
    """The bound of ``condition`` (of :mod:`jaxmm.systems.theory`'s table; K2's from ``kmax``)."""
    return CONDITIONS[system][condition].bound(kmax)


def _gain_key(condition):
    return f"gains.{condition}"


def _paper_start_kmax():
    from ..systems import NHNH

    x0 = NHNH.paper_state()
    return float(kl_norm(x0[3:6], NHNH.Params(), NHNH.paper_task().arm_path))


def study_dt(system, condition, gains, dt=None):
    """The RK4 step: ``dt`` if given, else DT_CAP, reduced for (nh,nh) K1/K2 studies so that K_max * 19.75 * dt < 2."""
    if dt is not None:
        return float(dt)
    stiff = max([100.0, *gains]) if (system == "nhnh" and condition in ("K1", "K2")) else 100.0
    return min(DT_CAP, DT_CAP * 100.0 / stiff)  # K * 19.75 * dt <= 1.975 < 2, as at the paper's K2 = 100


def build_spec(system, condition, *, gains, samples, t_final, dt, seed=0, mode="dynamic", box=None, chunk_size=None):
    """The sweep spec (TOML text, parsed) of one round of a condition study."""
    from .sweep.spec import parse_spec

    box = START_BOX[system] if box is None else box
    n = len(gains) * samples
    c_ = CONDITIONS[system][condition]
    lines = [
        f'description = "condition study: {c_.text} ({system}, {c_.theorem})"',
        "[sweep]", f'system = "{system}"', f'mode = "{mode}"', f"t_final = {float(t_final)!r}",
        f"dt = {float(dt)!r}", f"chunk_size = {int(chunk_size or min(n, 64))}",
        "[summary]", f"tol = {SUMMARY_TOL!r}", f"tail_start = {TAIL_START!r}",
        "[[axis]]", f'key = "{_gain_key(condition)}"', f"values = [{', '.join(repr(float(g)) for g in gains)}]",
        "[montecarlo]", f"samples = {int(samples)}", f"seed = {int(seed)}", "[montecarlo.box]",
    ]  # fmt: skip
    from ..scenarios import get_value, scenario

    base = scenario(system)
    for k, hw in box.items():
        c = get_value(base, system, k)  # the paper start's value (init.*: its Frenet coordinates)
        lines.append(f'"{k}" = [{c - hw!r}, {c + hw!r}]')
    return parse_spec("\n".join(lines) + "\n", f"<conditions {system} {condition}>")


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One gain of a study: ``n_converged`` of ``n`` starts converged (``passed``: all); ``rate_median``
    (1/s) of the governed subsystem over the starts; ``rate_theory`` its slowest theoretical rate;
    ``lyapunov_increases``: runs whose Lyapunov function increased at some step; ``round``; ``dt``;
    ``slow``: N_TIME_CONSTANTS / rate_theory exceeds the horizon (a failure may be slowness); ``t_final``: the
    horizon it ran to, s."""

    gain: float
    passed: bool
    n_converged: int
    n: int
    rate_median: float
    rate_theory: float
    lyapunov_increases: int
    outcome_counts: dict
    round: int
    dt: float
    slow: bool = False
    t_final: float = math.nan

    @property
    def fraction(self) -> float:
        return self.n_converged / self.n if self.n else math.nan


@dataclasses.dataclass(frozen=True)
class LyapunovCount:
    """Runs of a study whose Lyapunov function increased at some step (beyond the summaries' tolerance):
    ``with_increase`` of ``runs``; of those, ``violating`` violate the condition studied, ``other_only``
    violate another condition only, ``satisfying`` satisfy every one; ``violating_runs``: runs (with or
    without an increase) that violate the condition studied; ``by_condition``: increases per condition
    text. K2 is judged against each run's own sup ||K_l|| along its motion (the store's
    ``conditions_violated``)."""

    runs: int
    with_increase: int
    violating: int
    other_only: int
    satisfying: int
    violating_runs: int
    by_condition: dict

    def statement(self, text: str) -> str:
        if not self.with_increase:
            return f"no increase observed in {self.runs} runs ({self.violating_runs} of them violate {text})"
        parts = [f"{self.violating} violate {text}"]
        if self.other_only:
            parts.append(f"{self.other_only} violate another condition only")
        parts.append(f"{self.satisfying} satisfy every condition")
        return f"increase in {self.with_increase} of {self.runs} runs: " + ", ".join(parts)


@dataclasses.dataclass
class StudyResult:
    """One condition study (see the module docstring); ``bound``: the theoretical bound (K2: Kmax^2/2 with
    Kmax along the study's trajectories); ``bound_paper_start``: K2's with Kmax at the paper start."""

    system: str
    condition: str
    mode: str
    criterion: str
    criterion_text: str
    bracket: Bracket
    evaluations: list
    bound: float
    bound_paper_start: float
    lyapunov: LyapunovCount
    horizon_auto: bool
    horizon_rate: float
    horizon_gain: float
    warnings: list
    kmax_region: float | None = None
    kmax_region_at: list | None = None
    kmax_along: float | None = None
    kmax_along_at: dict | None = None
    bound_region: float | None = None
    outcome_counts: dict = dataclasses.field(default_factory=dict)
    t_final: float = math.nan
    samples: int = 0
    starts: dict = dataclasses.field(default_factory=dict)
    elapsed_s: float = 0.0
    out_dir: str = ""
    round_dirs: list = dataclasses.field(default_factory=list)

    @property
    def condition_info(self) -> Condition:
        return CONDITIONS[self.system][self.condition]

    @property
    def rate_text(self) -> str:
        """What the theoretical rate is the slowest of (:func:`rate_text`)."""
        return rate_text(self.system, self.condition, self.mode)

    # per evaluated gain, sorted by gain
    def _sorted(self):
        return sorted(self.evaluations, key=lambda e: e.gain)

    @property
    def gains(self) -> np.ndarray:
        return np.array([e.gain for e in self._sorted()])

    @property
    def fraction_converged(self) -> np.ndarray:
        return np.array([e.fraction for e in self._sorted()])

    @property
    def rate_median(self) -> np.ndarray:
        return np.array([e.rate_median for e in self._sorted()])

    @property
    def margin(self) -> float:
        """bound / the smallest passing gain: how conservative the condition is (NaN if nothing passed)."""
        p = self.bracket.passing
        return self.bound / p if p and math.isfinite(self.bound) else math.nan

    def headline(self) -> str:
        """One sentence: the bracket against the bound (``K2 > Kmax^2/2 holds with margin 400x ...``)."""
        c, b, name = self.condition_info, self.bracket, self.condition
        where = f"over {self.samples} starts near the paper start"
        bound = f"the bound {self.bound:.4g}" + (f" (Kmax = {self.kmax_along:.4g} along the runs)"
                                                 if c.needs_kmax and self.kmax_along else "")  # fmt: skip
        if b.passing is None:
            end = "the search limit" if b.status == NO_PASS else "the rounds ran out"
            return f"{c.text}: no gain converges {where} up to {name} = {b.failing:.4g} ({end}; {bound})"
        if b.failing is None:
            end = (f"the search limit, {b.lo_limit / self._centre():.0e} x the bound at the paper start"
                   if b.status == NO_FAILURE else "the rounds ran out before the search limit")  # fmt: skip
            return (f"{c.text} holds with margin > {self.margin:.3g}x {where}: every start converges down to "
                    f"{name} = {b.passing:.4g} ({end}); {bound}")  # fmt: skip
        inside = f"the empirical boundary lies in ({b.failing:.4g}, {b.passing:.4g}]"
        if b.status == ROUNDS_EXHAUSTED:
            inside += f" (width {b.width:.3g}, not yet {b.rel_width:g}: rounds exhausted)"
        slow = [e for e in self.evaluations if e.gain == b.failing and e.slow]
        note = ""
        if slow:  # then the failure may be slowness: the true boundary may lie lower
            note = (f"; the failing gain's loop ({slow[0].rate_theory:.3g} 1/s) is too slow for its "
                    f"{slow[0].t_final:.4g} s horizon, so the boundary may lie lower")  # fmt: skip
        if b.failing is not None and math.isfinite(self.bound) and b.failing >= self.bound:
            return f"{c.text} fails above its bound {where}: {inside}, at or above {bound}{note}"
        return f"{c.text} holds with margin {self.margin:.3g}x {where}: {inside}, {bound}{note}"

    def _centre(self) -> float:
        return math.sqrt(self.bracket.lo_limit * self.bracket.hi_limit)  # lo = centre * limit, hi = centre / limit

    def row(self) -> dict:
        b, c = self.bracket, self.condition_info
        return dict(
            system=self.system, mode=self.mode, condition=c.text, gain=self.condition, theorem=c.theorem,
            headline=self.headline(), criterion=self.criterion, criterion_text=self.criterion_text,
            status=b.status, failing=b.failing, passing=b.passing, width=b.width, rel_width=b.rel_width,
            monotone=b.monotone, rounds=b.rounds, search_limits=[b.lo_limit, b.hi_limit],
            theoretical_bound=self.bound, theoretical_bound_paper_start=self.bound_paper_start,
            theoretical_bound_region=self.bound_region, margin=self.margin,
            kmax_region=self.kmax_region, kmax_region_at=self.kmax_region_at, kmax_along=self.kmax_along,
            kmax_along_at=self.kmax_along_at,
            lyapunov=dict(dataclasses.asdict(self.lyapunov), statement=self.lyapunov.statement(c.text)),
            horizon=dict(t_final=self.t_final, auto=self.horizon_auto, slowest_rate=self.horizon_rate,
                         at_gain=self.horizon_gain, rate=self.rate_text, n_time_constants=N_TIME_CONSTANTS),
            warnings=list(self.warnings),
            evaluations=[dict(dataclasses.asdict(e), fraction=e.fraction) for e in self._sorted()],
            outcome_counts=self.outcome_counts, samples=self.samples, starts=self.starts,
            elapsed_s=round(self.elapsed_s, 2), sweep_dir=self.out_dir, round_dirs=self.round_dirs,
        )  # fmt: skip


def _nan_none(a):
    return [None if not np.isfinite(x) else float(x) for x in np.ravel(a)]


def _evaluate_round(ds, system, condition, criterion, k, t_final, mode="dynamic"):
    """Evaluations (one per gain) of one round's Dataset."""
    c = CONDITIONS[system][condition]
    dim = next(d for d in ds["outcome"].dims if d != "sample")
    ds = ds.sortby(dim)
    g = np.asarray(ds[dim].values, dtype=float)
    ok = converged_mask(ds, criterion, c.subsystem)  # (gain, sample)
    rate = np.asarray(ds["rate"].values, dtype=float)[..., c.subsystem]
    incr = np.asarray(ds["lyapunov_increase_fraction"].values, dtype=float) > 0
    out = np.asarray(ds["outcome"].values)
    dts = np.asarray(ds["dt"].values, dtype=float)
    evals = []
    for i, gi in enumerate(g):
        r = rate[i][np.isfinite(rate[i])]
        theory = loop_rate(system, condition, gi, mode)
        evals.append(Evaluation(
            gain=float(gi), passed=bool(ok[i].all()), n_converged=int(ok[i].sum()), n=int(ok[i].size),
            rate_median=float(np.median(r)) if r.size else math.nan, rate_theory=theory,
            lyapunov_increases=int(incr[i].sum()),
            outcome_counts={outcome_name(o): int((out[i] == o).sum()) for o in np.unique(out[i])}, round=int(k),
            dt=float(np.nanmax(dts[i])), slow=not (theory > 0 and N_TIME_CONSTANTS / theory <= t_final),
            t_final=float(t_final)))  # fmt: skip
    return evals


def _horizons_text(evals) -> str:
    by = {}
    for e in evals:
        by.setdefault(e.round, e.t_final)
    return ", ".join(f"{t:.4g} s" for _, t in sorted(by.items()))


def _lyapunov_count(datasets, system, condition) -> LyapunovCount:
    names = list(CONDITIONS[system])
    bit = 1 << names.index(condition)
    incr = np.concatenate([np.ravel(np.asarray(d["lyapunov_increase_fraction"].values, float) > 0) for d in datasets])
    bits = np.concatenate([np.ravel(np.asarray(d["conditions_violated"].values)).astype(np.int64) for d in datasets])
    this = (bits & bit) != 0
    other = (bits & ~bit) != 0
    by = {CONDITIONS[system][n].text: int(np.sum(incr & ((bits & (1 << j)) != 0))) for j, n in enumerate(names)}
    return LyapunovCount(runs=int(incr.size), with_increase=int(incr.sum()), violating=int(np.sum(incr & this)),
                         other_only=int(np.sum(incr & ~this & other)), satisfying=int(np.sum(incr & (bits == 0))),
                         violating_runs=int(this.sum()), by_condition=by)  # fmt: skip


def condition_study(system, condition, out_dir, *, search: SearchSettings = SearchSettings(), samples=6,
                    t_final=None, dt=None, seed=0, mode="dynamic", criterion="decay",
                    region_half_width=REGION_HALF_WIDTH, region_samples=4096, progress=False, settings=None,
                    log=None) -> StudyResult:  # fmt: skip
    """Run one condition study into ``out_dir`` (a new or empty directory; one sweep per round in
    ``out_dir/round_<k>/``) and analyse it.

    ``t_final`` None: :func:`choose_horizon` over round 0's gains; a horizon shorter than that (the
    user's) is kept and warned about. The search is centred on the bound (for K2: Kmax^2/2 with Kmax =
    ||K_l|| at the paper start; the reported bound uses Kmax along the study's trajectories).
    """
    from .sweep.run import run_sweep
    from .sweep.store import open_results

    parse_conditions(system, condition)
    search = search.check()
    if int(samples) < 1:
        raise InputError(f"--samples must be positive, got {samples}")
    if t_final is not None and not (t_final > 0 and math.isfinite(t_final)):
        raise InputError(f"--t-final must be a positive number of seconds, got {t_final}")
    if dt is not None and not (dt > 0 and math.isfinite(dt)):
        raise InputError(f"--dt must be a positive number of seconds, got {dt}")
    if criterion not in CRITERIA:
        raise InputError(f"--criterion {criterion!r}: expected one of {list(CRITERIA)}")
    c = CONDITIONS[system][condition]
    if mode not in c.modes:
        raise InputError(f"--mode {mode}: {c.text} applies only in {' or '.join(c.modes)} mode")
    say = log or (lambda m: None)
    bound0 = 0.5 * _paper_start_kmax() ** 2 if c.needs_kmax else theoretical_bound(condition, None, system)
    round0 = np.geomspace(bound0 / search.span, bound0 * search.span, int(search.points))
    t_auto, r_slow, g_slow = choose_horizon(system, condition, round0, mode=mode)
    warnings = []  # the horizon's (a cap at T_MAX, or the user's shorter one) are horizon_warnings' below
    horizon = t_auto if t_final is None else float(t_final)  # round 0's; later rounds choose their own
    out = Path(out_dir)
    datasets, dirs, specs = [], [], []
    t0 = time.perf_counter()

    def evaluate(gains, k):
        step = study_dt(system, condition, gains, dt)
        t_k = choose_horizon(system, condition, gains, mode=mode)[0] if t_final is None else float(t_final)
        spec = build_spec(system, condition, gains=gains, samples=int(samples), t_final=t_k, dt=step, seed=seed,
                          mode=mode)  # fmt: skip
        if specs and any(
            not np.array_equal(a, b) for a, b in zip(spec.samples().values(), specs[0].samples().values(), strict=True)
        ):
            raise AssertionError("the Monte-Carlo starts changed between rounds")  # pragma: no cover
        specs.append(spec)
        d = out / f"round_{k}"
        say(f"conditions: {system} {c.text}: round {k}, {condition} in [{gains.min():.4g}, {gains.max():.4g}], "
            f"{t_k:.4g} s")  # fmt: skip
        run_sweep(spec, d, progress=progress, settings=settings, log=log)
        ds = open_results(d)
        datasets.append(ds)
        dirs.append(str(d))
        ev = _evaluate_round(ds, system, condition, criterion, k, t_k, mode)
        evals.extend(ev)
        order = np.argsort(np.argsort(gains))  # the round's evaluations come sorted by gain
        return np.array([ev[j].passed for j in order])

    evals: list[Evaluation] = []
    bracket = bracket_search(evaluate, bound0, search)
    all_g = [e.gain for e in evals]
    warnings += horizon_warnings(system, condition, all_g, [e.t_final for e in evals], mode=mode)
    res = {}
    if c.needs_kmax:
        from ..systems import NHNH

        x0 = np.asarray(NHNH.paper_state()[3:6])
        box = np.stack([x0 - region_half_width, x0 + region_half_width], axis=1)
        kr, at = estimate_kmax_region(NHNH.Params(), NHNH.paper_task().arm_path, box, region_samples, seed)
        along = [kmax_along(d) for d in datasets]
        ka, where = max(along, key=lambda kw: kw[0] if math.isfinite(kw[0]) else -math.inf)
        res.update(kmax_region=kr, kmax_region_at=[float(x) for x in at], kmax_along=ka, kmax_along_at=where,
                   bound_region=theoretical_bound(condition, kr, system))  # fmt: skip
        bound = theoretical_bound(condition, ka, system)
    else:
        bound = theoretical_bound(condition, None, system)
    counts: dict = {}
    for d in datasets:
        o = np.asarray(d["outcome"].values)
        for k in np.unique(o):
            counts[outcome_name(k)] = counts.get(outcome_name(k), 0) + int((o == k).sum())
    starts = {str(k): [float(x) for x in v] for k, v in specs[0].samples().items()}
    return StudyResult(system=system, condition=condition, mode=mode, criterion=criterion,
                       criterion_text=criterion_text(c, criterion, SUMMARY_TOL, horizon if t_final is not None else (
                           f"each round's horizon ({N_TIME_CONSTANTS:g} time constants of the slowest theoretical "
                           f"rate of its gains, {T_MIN:g}-{T_MAX:g} s: {_horizons_text(evals)})"), int(samples)),
                       bracket=bracket, evaluations=evals, bound=bound, bound_paper_start=bound0,
                       lyapunov=_lyapunov_count(datasets, system, condition), horizon_auto=t_final is None,
                       horizon_rate=r_slow, horizon_gain=g_slow, warnings=warnings, outcome_counts=counts,
                       t_final=horizon, samples=int(samples), starts=starts, elapsed_s=time.perf_counter() - t0,
                       out_dir=str(out), round_dirs=dirs, **res)  # fmt: skip


# --- several studies -----------------------------------------------------------------------
def run_conditions(system, conditions, out, *, samples, search=SearchSettings(), t_final=None, dt=None,
                   mode="dynamic", criterion="decay", progress=True, log=None, settings=None):  # fmt: skip
    """Run every study into ``out/sweep_<condition>/`` and write ``out/conditions.json``; returns the results."""
    from ..io import json_safe, write_json_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda m: None)
    results = []
    for c in conditions:
        text = CONDITIONS[system][c].text
        say(f"conditions: {system} {text}: {search.points} gains per round x {samples} starts ...")
        r = condition_study(system, c, out / f"sweep_{c}", search=search, samples=samples, t_final=t_final, dt=dt,
                            mode=mode, criterion=criterion, progress=progress, settings=settings,
                            log=log)  # fmt: skip
        say(f"conditions: {system} {text} done in {r.elapsed_s:.1f} s ({r.bracket.rounds} rounds): {r.headline()}")
        for w in r.warnings:
            say(f"conditions: warning: {text}: {w}")
        results.append(r)
    write_json_atomic(out / "conditions.json", [json_safe(r.row()) for r in results])
    return results


def parse_conditions(system, text) -> list[str]:
    """``"k3,K1"`` -> the conditions of ``system`` named (None: all of them); InputError naming a bad one."""
    if system not in CONDITIONS:
        raise InputError(f"--system {system!r}: expected one of {list(CONDITIONS)}")
    if text is None:
        return list(CONDITIONS[system])
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    if not names:
        raise InputError("--conditions: give a comma-separated list, e.g. k3,K1")
    for n in names:
        if n not in CONDITIONS[system]:
            raise InputError(f"--conditions: {n!r} is not a condition of {system} ({THEOREMS[system]}); "
                             f"expected some of {list(CONDITIONS[system])}")  # fmt: skip
    return list(dict.fromkeys(names))
