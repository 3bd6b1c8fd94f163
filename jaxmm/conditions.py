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

An edge module (it runs sweeps and draws figures); the numerical core never
imports it.  :func:`add_parser` registers the ``jaxmm conditions`` command.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .summaries import CONVERGED, NOT_CONVERGED, OUTCOMES, SUBSYSTEMS

# The conditions of each theorem: gain key, bound on the scalar swept (Lambda = value * I).
CONDITIONS = {"nhh": ("k3", "K1"), "nhnh": ("k3", "K1", "Lambda", "K2")}
THEOREM = {"nhh": "Theorem 1", "nhnh": "Theorem 2"}
# The subsystem whose convergence rate a condition governs (index into jaxmm.summaries.SUBSYSTEMS).
SUBSYSTEM = {"k3": 0, "K1": 0, "Lambda": 1, "K2": 1}
TEXT = {"k3": "k3 > 1/2", "K1": "K1 > 1/2", "Lambda": "Lambda > I/2", "K2": "K2 > Kmax^2/2"}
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
    from .controllers import frenet_arm_control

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
def theoretical_bound(condition: str, kmax: float | None = None) -> float:
    if condition == "K2":
        return math.nan if kmax is None or not math.isfinite(kmax) else 0.5 * kmax**2
    return 0.5


def _gain_key(condition):
    return f"gains.{condition}"


def _paper_start_kmax():
    from .systems import NHNH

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
    lines = [
        f'description = "condition study: {TEXT[condition]} ({system}, {THEOREM[system]})"',
        "[sweep]", f'system = "{system}"', f'mode = "{mode}"', f"t_final = {float(t_final)!r}",
        f"dt = {float(dt)!r}", f"chunk_size = {int(chunk_size or min(n, 64))}",
        "[summary]", "tol = 1e-3", "tail_start = 0.5",
        "[[axis]]", f'key = "{_gain_key(condition)}"', f"values = [{', '.join(repr(float(g)) for g in gains)}]",
        "[montecarlo]", f"samples = {int(samples)}", f"seed = {int(seed)}", "[montecarlo.box]",
    ]  # fmt: skip
    from .paths import frenet
    from .scenario import scenario
    from .systems import get_system

    base = scenario(system)
    names = get_system(system).state_names
    fr = frenet(base.task.platform_path, base.x0[:2], base.x0[2])
    centre = {"init.l": float(fr.l), "init.theta_err": float(fr.theta), "init.s": float(fr.s)}
    for k, hw in box.items():
        c = centre[k] if k in centre else float(base.x0[names.index(k.split(".", 1)[1])])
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

    def row(self) -> dict:
        b = self.boundary
        return dict(
            system=self.system, condition=TEXT[self.condition], gain=self.condition, theoretical_bound=self.bound,
            theoretical_bound_region=self.bound_region, empirical_boundary=b.value, boundary_lower=b.lower,
            uncertainty=b.uncertainty, boundary_found=b.found, boundary_monotone=b.monotone, boundary_note=b.note,
            kmax_region=self.kmax_region, kmax_region_at=self.kmax_region_at, kmax_along=self.kmax_along,
            kmax_along_at=self.kmax_along_at, gains=self.gains.tolist(),
            fraction_converged=self.fraction_converged.tolist(), rate_median=_nan_none(self.rate_median),
            rate_subsystem=SUBSYSTEMS[SUBSYSTEM[self.condition]],
            lyapunov_increase_fraction=self.lyapunov_increase_fraction.tolist(),
            increases_only_where_violated=self.increases_only_where_violated, outcome_counts=self.outcome_counts,
            dt=self.dt, t_final=self.t_final, samples=self.samples, elapsed_s=round(self.elapsed_s, 2),
            sweep_dir=self.out_dir,
        )  # fmt: skip


def _clean(v):
    """JSON-safe: non-finite floats become None (recursively)."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer | np.bool_):
        return v.item()
    return v


def _nan_none(a):
    return [None if not np.isfinite(x) else float(x) for x in np.ravel(a)]


def condition_study(system, condition, out_dir, *, points=7, samples=6, t_final=10.0, dt=None, span=10.0, seed=0,
                    mode="dynamic", criterion="decay", region_half_width=REGION_HALF_WIDTH, region_samples=4096,
                    progress=False) -> StudyResult:  # fmt: skip
    """Run one condition study into ``out_dir`` (a new or empty directory) and analyse it.

    The gain takes ``points`` log-spaced values from bound/span to bound*span
    (for K2 the bound is Kmax^2/2 with Kmax = ||K_l|| at the paper start,
    only to place the axis; the reported bounds use the estimated Kmax).
    """
    from .sweep.run import run_sweep
    from .sweep.store import open_results

    if system not in CONDITIONS:
        raise InputError(f"--system {system!r}: expected one of {list(CONDITIONS)}")
    if condition not in CONDITIONS[system]:
        raise InputError(f"--conditions: {condition!r} is not a condition of {system} ({THEOREM[system]}); "
                         f"expected some of {list(CONDITIONS[system])}")  # fmt: skip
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
    run_sweep(spec, out_dir, progress=progress)
    ds = open_results(out_dir)
    key = _gain_key(condition)
    ds = ds.sortby(key)
    g = np.asarray(ds[key].values, dtype=float)
    ok = converged_mask(ds, criterion, SUBSYSTEM[condition])  # (gain, sample)
    frac = ok.mean(axis=1)
    boundary = empirical_boundary(g, ok.all(axis=1))
    rate = np.asarray(ds["rate"].values, dtype=float)[..., SUBSYSTEM[condition]]  # (gain, sample)
    with np.errstate(all="ignore"):
        rate_med = np.array([np.nanmedian(r) if np.isfinite(r).any() else np.nan for r in rate])
    incr = np.asarray(ds["lyapunov_increase_fraction"].values, dtype=float) > 0
    lyap_frac = incr.mean(axis=1)
    res = dict(system=system, condition=condition, gains=g, fraction_converged=frac, rate_median=rate_med)
    if condition == "K2":
        from .systems import NHNH

        x0 = np.asarray(NHNH.paper_state()[3:6])
        box = np.stack([x0 - region_half_width, x0 + region_half_width], axis=1)
        kr, at = estimate_kmax_region(NHNH.Params(), NHNH.paper_task().arm_path, box, region_samples, seed)
        ka, where = kmax_along(ds)
        res.update(kmax_region=kr, kmax_region_at=[float(x) for x in at], kmax_along=ka, kmax_along_at=where,
                   bound_region=theoretical_bound("K2", kr))  # fmt: skip
        bound = theoretical_bound("K2", ka)
    else:
        bound = theoretical_bound(condition)
    violated = g <= bound if math.isfinite(bound) else np.zeros_like(g, dtype=bool)
    only = bool(np.all(violated[lyap_frac > 0])) if math.isfinite(bound) else False
    out = np.asarray(ds["outcome"].values)
    counts = {OUTCOMES[k]: int((out == k).sum()) for k in range(len(OUTCOMES)) if (out == k).any()}
    return StudyResult(bound=bound, boundary=boundary, lyapunov_increase_fraction=lyap_frac,
                       increases_only_where_violated=only, outcome_counts=counts, dt=float(ds.attrs["dt_used"]),
                       t_final=float(t_final), samples=int(samples), elapsed_s=time.perf_counter() - t0,
                       out_dir=str(out_dir), **res)  # fmt: skip


# --- output ---------------------------------------------------------------------------
def plot_study(r: StudyResult, path):
    """Fraction converged and median rate against the gain (log x), with the bound and the boundary band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .report import write_atomic

    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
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
    sub = SUBSYSTEMS[SUBSYSTEM[r.condition]]
    ax2.semilogx(r.gains, r.rate_median, "s-", color="C1", label=f"median {sub} convergence rate")
    ax2.set_ylabel("convergence rate, 1/s", color="C1")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
    ax.set_title(f"{r.system}: {TEXT[r.condition]} ({THEOREM[r.system]}), {r.samples} starts, {r.t_final:g} s")
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def _f(v):
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def table_markdown(results) -> str:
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
            f"| {TEXT[r.condition]} | {bnd} | {emp} | {kr} | {ka} | {ly} | {r.increases_only_where_violated} |"
        )
    return "\n".join(lines) + "\n"


def run_conditions(system, conditions, out, *, samples, points, t_final, dt, progress=True, log=print):
    """Run every study into ``out/<condition>/``; write figures and the table. Returns the file paths."""
    from .report import write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results, files = [], {}
    for c in conditions:
        log(f"conditions: {system} {TEXT[c]}: {points} gains x {samples} starts, {t_final:g} s ...")
        r = condition_study(system, c, out / f"sweep_{c}", points=points, samples=samples, t_final=t_final, dt=dt,
                            progress=progress)  # fmt: skip
        log(f"conditions: {system} {TEXT[c]} done in {r.elapsed_s:.1f} s")
        fig = out / f"condition_{c}.png"
        plot_study(r, fig)
        files[c] = fig
        results.append(r)
    md = (f"# Empirical boundaries vs sufficient conditions ({system}, {THEOREM[system]})\n\n"
          "Converged: outcome converged, or not converged in time with the governed subsystem's error decaying "
          "(settled below tol, or positive tail rate and final error below initial; platform for k3, K1, arm for "
          "Lambda, K2). "
          "Lyapunov increases: per gain value, the fraction of rollouts whose Lyapunov function increased at "
          "some step.\n\n" + table_markdown(results))  # fmt: skip
    files["markdown"] = write_text_atomic(out / "conditions.md", md) or out / "conditions.md"
    js = json.dumps([_clean(r.row()) for r in results], indent=2, default=str, allow_nan=False)
    files["json"] = write_text_atomic(out / "conditions.json", js + "\n") or out / "conditions.json"
    return results, files


def parse_conditions(system, text) -> list[str]:
    if system not in CONDITIONS:
        raise InputError(f"--system {system!r}: expected one of {list(CONDITIONS)}")
    if text is None:
        return list(CONDITIONS[system])
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    if not names:
        raise InputError("--conditions: give a comma-separated list, e.g. k3,K1")
    for n in names:
        if n not in CONDITIONS[system]:
            raise InputError(f"--conditions: {n!r} is not a condition of {system} ({THEOREM[system]}); "
                             f"expected some of {list(CONDITIONS[system])}")  # fmt: skip
    return list(dict.fromkeys(names))


def cmd_conditions(args, argv=None) -> int:
    conds = parse_conditions(args.system, args.conditions)
    for flag, v in (("--samples", args.samples), ("--points", args.points)):
        if v < 1 or (flag == "--points" and v < 2):
            raise InputError(f"{flag} must be at least {2 if flag == '--points' else 1}, got {v}")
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
    quiet = getattr(args, "quiet", False)
    log = (lambda m: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))  # noqa: E731
    _, files = run_conditions(args.system, conds, out, samples=args.samples, points=args.points,
                              t_final=args.t_final, dt=args.dt, progress=not quiet, log=log)  # fmt: skip
    for k, p in files.items():
        print(f"{'figure ' + k if k not in ('markdown', 'json') else 'table (' + k + ')'}: {p}")
    return 0


def add_parser(subparsers):
    """Register ``jaxmm conditions`` on an argparse subparsers object; returns the parser."""
    p = subparsers.add_parser(
        "conditions",
        help="empirical stability boundaries vs the paper's sufficient gain conditions",
        description="Sweep each gain across its sufficient-condition bound (Theorem 1: k3, K1; Theorem 2: also "
        "Lambda, K2 > Kmax^2/2) with Monte-Carlo starts near the paper's, and report the empirical boundary, Kmax "
        "and the Lyapunov check (figures, conditions.md, conditions.json in DIR).",
    )
    p.add_argument("--system", required=True, choices=sorted(CONDITIONS))
    p.add_argument("--conditions", default=None, metavar="LIST", help="comma-separated, e.g. k3,K1 (default: all)")
    p.add_argument("--samples", type=int, default=6, metavar="N", help="Monte-Carlo starts per gain value")
    p.add_argument("--points", type=int, default=7, metavar="M", help="gain values (log-spaced, bound/10..bound*10)")
    p.add_argument("--t-final", type=float, default=10.0, metavar="T", help="horizon, s")
    p.add_argument("--dt", type=float, default=None, metavar="DT", help="RK4 step (default: from the largest gain)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_conditions)
    return p
