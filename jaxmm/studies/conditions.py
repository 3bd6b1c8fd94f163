"""Empirical stability boundaries against the paper's sufficient gain conditions.

Theorem 1 (nh,h): K1 > 1/2, k3 > 1/2.  Theorem 2 (nh,nh): in addition
Lambda > I/2 and K2 > Kmax^2/2, Kmax = sup ||K_l|| (spectral norm) over the
motion.  A *condition study* sweeps one gain on a log axis across its
theoretical bound (the other gains at the paper's values) with Monte-Carlo
starts in a small box around the paper's start, and reports

- the empirical boundary: the smallest grid gain from which on every sampled
  start converges (:func:`empirical_boundary`), with the grid interval that
  brackets it;
- for K2: Kmax sampled over a region of pendulum poses
  (:func:`estimate_kmax_region`) and along the simulated trajectories
  (:func:`kmax_along`), and the bounds Kmax^2/2 from both;
- the Lyapunov check: per gain value the fraction of rollouts whose Lyapunov
  function increased at some step, and whether increases happen only where the
  sufficient condition is violated.

"Converged" over a short horizon (``criterion="decay"``, the default) means:
outcome "converged", or "not converged in time" with the error of the
subsystem the condition governs (platform for k3 and K1, arm for Lambda and
K2) at or below the summary tolerance, or below its initial value with a
positive tail convergence rate; failures
of either subsystem (diverged, left Frenet validity, singular, numerically
unresolved) never count.
``criterion="strict"`` accepts only the outcome "converged".

A study (it runs sweeps); the numerical core never imports it. ``jaxmm conditions``
(:mod:`jaxmm.cli.conditions`) runs it and draws its figures (:mod:`jaxmm.report.studies`).
The conditions themselves are :mod:`jaxmm.systems.theory`'s table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..outcomes import CONVERGED, NOT_CONVERGED, outcome_name
from ..summaries import SUBSYSTEMS
from ..systems.theory import CONDITIONS, THEOREMS, Condition

CRITERIA = ("decay", "strict")
# Stiffness of the (nh,nh) velocity loop per unit of K2 (and, conservatively, K1): |lambda| ~ 19.75 K2.
STIFFNESS_PER_GAIN = 1975.0 / 100.0
DT_CAP = 1e-3
# Default half-widths of the Monte-Carlo box around the paper start.
START_BOX = {
    "nhnh": {"init.l": 0.1, "init.theta_err": 0.1, "x0.th1": 0.05, "x0.th3": 0.05},
    "nhh": {"init.l": 0.1, "init.theta_err": 0.1, "x0.th1": 0.05, "x0.th3": 0.05},
}
# Default half-width (rad) of the pendulum-pose region over which Kmax is sampled.
REGION_HALF_WIDTH = 0.2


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


def kmax_along(ds):
    """max ||K_l|| met along the sweep's trajectories: ``(kmax, {dim: coordinate} of the maximiser)``."""
    v = np.asarray(ds["max_kl_norm"].values, dtype=float)
    v = np.where(np.isnan(v), -np.inf, v)
    if v.size == 0 or not np.any(np.isfinite(v) | (v == np.inf)):
        return math.nan, {}
    idx = np.unravel_index(int(np.argmax(v)), v.shape)
    where = {d: ds[d].values[i].item() for d, i in zip(ds["max_kl_norm"].dims, idx, strict=True)}
    if "sample" in where:  # the sampled start values of that rollout
        for k in ds.coords:
            if ds[k].dims == ("sample",) and k != "sample":
                where[k] = float(ds[k].values[idx[list(ds["max_kl_norm"].dims).index("sample")]])
    return float(v[idx]), where


# --- the boundary ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Boundary:
    """The empirical boundary on a grid.

    ``found``: some grid value passes and so does every larger one.
    ``value``: the smallest such grid value; the true boundary lies in
    (``lower``, ``value``] where ``lower`` is the last failing grid value below
    it (None: ``value`` is the smallest grid value, the boundary is at or below
    it); ``uncertainty = value - lower`` (the grid spacing there; None when
    ``lower`` is None). ``monotone``: no grid value below ``lower`` passes.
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
    """Smallest gain from which on every grid value passes (``all_converged`` per value)."""
    g = np.asarray(gain_values, dtype=float).ravel()
    c = np.asarray(all_converged, dtype=bool).ravel()
    if g.size == 0 or g.size != c.size:
        raise InputError(f"empirical_boundary: need equally many gains and flags, got {g.size} and {c.size}")
    if not np.all(np.isfinite(g)):
        raise InputError("empirical_boundary: gain values must be finite")
    order = np.argsort(g, kind="stable")
    g, c = g[order], c[order]
    if not c[-1]:
        note = "no grid value converges" if not c.any() else "the largest grid value fails"
        return Boundary(found=False, monotone=not c.any(), note=f"not found: {note}")
    fails = np.flatnonzero(~c)
    if fails.size == 0:
        return Boundary(found=True, value=float(g[0]), note="every grid value converges: boundary at or below the grid")
    j = int(fails[-1])
    monotone = not c[:j].any()
    note = "" if monotone else "non-monotone: some smaller grid values converge too"
    return Boundary(found=True, value=float(g[j + 1]), lower=float(g[j]), uncertainty=float(g[j + 1] - g[j]),
                    monotone=monotone, note=note)  # fmt: skip


def converged_mask(ds, criterion: str = "decay", subsystem: int | None = None) -> np.ndarray:
    """Per rollout: did it converge (see the module docstring for the criteria)?

    ``subsystem`` (an index into SUBSYSTEMS; None: all) restricts the "decay"
    test to the subsystem a condition governs; the outcome's failure classes
    still count for the whole system.
    """
    if criterion not in CRITERIA:
        raise InputError(f"criterion {criterion!r}: expected one of {list(CRITERIA)}")
    out = np.asarray(ds["outcome"].values)
    ok = out == CONVERGED
    if criterion == "decay":
        fin = np.asarray(ds["final_error"].values)
        ini = np.asarray(ds["initial_error"].values)
        rate = np.asarray(ds["rate"].values)
        tol = json.loads(ds.attrs.get("summary_config", "{}")).get("tol", 1e-3)
        dec = (fin <= tol) | ((fin < ini) & (rate > 0))  # settled (its tail fit may sit at round-off), or decaying
        decaying = np.all(dec, axis=-1) if subsystem is None else dec[..., subsystem]
        ok = ok | ((out == NOT_CONVERGED) & decaying)
    return ok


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
    """The sweep spec (TOML text, parsed) of one condition study."""
    from .sweep.spec import parse_spec

    box = START_BOX[system] if box is None else box
    n = len(gains) * samples
    c_ = CONDITIONS[system][condition]
    lines = [
        f'description = "condition study: {c_.text} ({system}, {c_.theorem})"',
        "[sweep]", f'system = "{system}"', f'mode = "{mode}"', f"t_final = {float(t_final)!r}",
        f"dt = {float(dt)!r}", f"chunk_size = {int(chunk_size or min(n, 64))}",
        "[summary]", "tol = 1e-3", "tail_start = 0.5",
        "[[axis]]", f'key = "{_gain_key(condition)}"', f"values = [{', '.join(repr(float(g)) for g in gains)}]",
        "[montecarlo]", f"samples = {int(samples)}", f"seed = {int(seed)}", "[montecarlo.box]",
    ]  # fmt: skip
    from ..scenarios import get_value, scenario

    base = scenario(system)
    for k, hw in box.items():
        c = get_value(base, system, k)  # the paper start's value (init.*: its Frenet coordinates)
        lines.append(f'"{k}" = [{c - hw!r}, {c + hw!r}]')
    return parse_spec("\n".join(lines) + "\n", f"<conditions {system} {condition}>")


@dataclasses.dataclass
class StudyResult:
    system: str
    condition: str
    gains: np.ndarray
    fraction_converged: np.ndarray
    rate_median: np.ndarray  # median over starts of the rate of the subsystem the condition acts on
    bound: float
    boundary: Boundary
    lyapunov_increase_fraction: np.ndarray  # per gain: fraction of rollouts with any increase
    increases_only_where_violated: bool
    kmax_region: float | None = None
    kmax_region_at: list | None = None
    kmax_along: float | None = None
    kmax_along_at: dict | None = None
    bound_region: float | None = None
    outcome_counts: dict = dataclasses.field(default_factory=dict)
    dt: float = math.nan
    t_final: float = math.nan
    samples: int = 0
    elapsed_s: float = 0.0
    out_dir: str = ""

    @property
    def condition_info(self) -> Condition:
        return CONDITIONS[self.system][self.condition]

    def row(self) -> dict:
        b = self.boundary
        return dict(
            system=self.system, condition=self.condition_info.text, gain=self.condition, theoretical_bound=self.bound,
            theoretical_bound_region=self.bound_region, empirical_boundary=b.value, boundary_lower=b.lower,
            uncertainty=b.uncertainty, boundary_found=b.found, boundary_monotone=b.monotone, boundary_note=b.note,
            kmax_region=self.kmax_region, kmax_region_at=self.kmax_region_at, kmax_along=self.kmax_along,
            kmax_along_at=self.kmax_along_at, gains=self.gains.tolist(),
            fraction_converged=self.fraction_converged.tolist(), rate_median=_nan_none(self.rate_median),
            rate_subsystem=SUBSYSTEMS[self.condition_info.subsystem],
            lyapunov_increase_fraction=self.lyapunov_increase_fraction.tolist(),
            increases_only_where_violated=self.increases_only_where_violated, outcome_counts=self.outcome_counts,
            dt=self.dt, t_final=self.t_final, samples=self.samples, elapsed_s=round(self.elapsed_s, 2),
            sweep_dir=self.out_dir,
        )  # fmt: skip


def _nan_none(a):
    return [None if not np.isfinite(x) else float(x) for x in np.ravel(a)]


def condition_study(system, condition, out_dir, *, points=7, samples=6, t_final=10.0, dt=None, span=10.0, seed=0,
                    mode="dynamic", criterion="decay", region_half_width=REGION_HALF_WIDTH, region_samples=4096,
                    progress=False, settings=None, log=None) -> StudyResult:  # fmt: skip
    """Run one condition study into ``out_dir`` (a new or empty directory) and analyse it.

    The gain takes ``points`` log-spaced values from bound/span to bound*span
    (for K2 the bound is Kmax^2/2 with Kmax = ||K_l|| at the paper start,
    only to place the axis; the reported bounds use the estimated Kmax).
    """
    from .sweep.run import run_sweep
    from .sweep.store import open_results

    parse_conditions(system, condition)
    if int(points) < 2:
        raise InputError(f"--points must be at least 2, got {points}")
    if int(samples) < 1:
        raise InputError(f"--samples must be positive, got {samples}")
    if not (t_final > 0 and math.isfinite(t_final)):
        raise InputError(f"--t-final must be a positive number of seconds, got {t_final}")
    if dt is not None and not (dt > 0 and math.isfinite(dt)):
        raise InputError(f"--dt must be a positive number of seconds, got {dt}")
    centre = 0.5 * _paper_start_kmax() ** 2 if condition == "K2" else 0.5
    gains = np.geomspace(centre / span, centre * span, int(points))
    step = study_dt(system, condition, gains, dt)
    spec = build_spec(system, condition, gains=gains, samples=int(samples), t_final=t_final, dt=step, seed=seed,
                      mode=mode)  # fmt: skip
    t0 = time.perf_counter()
    run_sweep(spec, out_dir, progress=progress, settings=settings, log=log)
    ds = open_results(out_dir)
    key = _gain_key(condition)
    ds = ds.sortby(key)
    g = np.asarray(ds[key].values, dtype=float)
    sub = CONDITIONS[system][condition].subsystem
    ok = converged_mask(ds, criterion, sub)  # (gain, sample)
    frac = ok.mean(axis=1)
    boundary = empirical_boundary(g, ok.all(axis=1))
    rate = np.asarray(ds["rate"].values, dtype=float)[..., sub]  # (gain, sample)
    with np.errstate(all="ignore"):
        rate_med = np.array([np.nanmedian(r) if np.isfinite(r).any() else np.nan for r in rate])
    incr = np.asarray(ds["lyapunov_increase_fraction"].values, dtype=float) > 0
    lyap_frac = incr.mean(axis=1)
    res = dict(system=system, condition=condition, gains=g, fraction_converged=frac, rate_median=rate_med)
    if condition == "K2":
        from ..systems import NHNH

        x0 = np.asarray(NHNH.paper_state()[3:6])
        box = np.stack([x0 - region_half_width, x0 + region_half_width], axis=1)
        kr, at = estimate_kmax_region(NHNH.Params(), NHNH.paper_task().arm_path, box, region_samples, seed)
        ka, where = kmax_along(ds)
        res.update(kmax_region=kr, kmax_region_at=[float(x) for x in at], kmax_along=ka, kmax_along_at=where,
                   bound_region=theoretical_bound("K2", kr, system))  # fmt: skip
        bound = theoretical_bound("K2", ka, system)
    else:
        bound = theoretical_bound(condition, None, system)
    violated = g <= bound if math.isfinite(bound) else np.zeros_like(g, dtype=bool)
    only = bool(np.all(violated[lyap_frac > 0])) if math.isfinite(bound) else False
    out = np.asarray(ds["outcome"].values)
    counts = {outcome_name(k): int((out == k).sum()) for k in np.unique(out)}
    return StudyResult(bound=bound, boundary=boundary, lyapunov_increase_fraction=lyap_frac,
                       increases_only_where_violated=only, outcome_counts=counts, dt=float(ds.attrs["dt_used"]),
                       t_final=float(t_final), samples=int(samples), elapsed_s=time.perf_counter() - t0,
                       out_dir=str(out_dir), **res)  # fmt: skip


# --- several studies -----------------------------------------------------------------------
def run_conditions(system, conditions, out, *, samples, points, t_final, dt, progress=True, log=None, settings=None):
    """Run every study into ``out/sweep_<condition>/`` and write ``out/conditions.json``; returns the results."""
    from ..io import json_safe, write_json_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda m: None)
    results = []
    for c in conditions:
        text = CONDITIONS[system][c].text
        say(f"conditions: {system} {text}: {points} gains x {samples} starts, {t_final:g} s ...")
        r = condition_study(system, c, out / f"sweep_{c}", points=points, samples=samples, t_final=t_final, dt=dt,
                            progress=progress, settings=settings, log=log)  # fmt: skip
        say(f"conditions: {system} {text} done in {r.elapsed_s:.1f} s")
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
