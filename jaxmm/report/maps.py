"""Sweep maps: what a finished sweep's Dataset says, as numbers and as figures.

The Dataset is the one :func:`jaxmm.studies.sweep.store.open_results` returns: one
dimension per grid axis (named by its override key), ``sample`` for
Monte-Carlo runs (the sampled keys are coordinates along it), ``subsystem``
and ``tau`` for the metrics that have them.

Analysis (NumPy, xarray, scipy; no plotting, tested on hand-made Datasets):

- :func:`run_metrics` / :func:`unit_metrics`: the per-rollout scalars the
  report ranks by (slower subsystem's rate, settling time of both, peak
  torque); a *unit* is a grid point, worst case over its samples, when the
  sweep has grid axes and samples, else one rollout;
- :func:`pareto_front`, :func:`best_rows`, :func:`outcome_fractions`,
  :func:`wilson_interval`, :func:`lyapunov_level`, :func:`roa_rows`,
  :func:`boundaries` (the sufficient conditions of Theorems 1 and 2).

Figures (matplotlib object-oriented API on an Agg canvas, nothing global):
:func:`outcome_bars`, :func:`roa_grid_map`, :func:`roa_samples_map`,
:func:`rate_map`, :func:`line_plot`, :func:`pareto_plot`; each returns a
:class:`FigureItem` (file name, title, Figure, caption).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm, ListedColormap, TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..errors import InputError
from ..keys import parse_key
from ..outcomes import CONVERGED, OUTCOME_COLORS, OUTCOMES, UNKNOWN_COLOR, UNRESOLVED, outcome_color

SAMPLE = "sample"
LABEL_DIMS = ("subsystem", "tau")
MAX_FACETS = 6  # small multiples per figure; further values of the facet axis are left out (and said so)
MAX_ROWS = 40  # rows of per-grid-point tables
ANNOTATE_CELLS = 64  # heatmaps with at most this many cells print their values
DPI = 120


# --- dimensions ---------------------------------------------------------------------------
def run_dims(ds) -> list[str]:
    """Dimensions of one rollout's scalars: the grid axes in file order, then ``sample``."""
    return [d for d in ds["outcome"].dims if d not in LABEL_DIMS]


def grid_dims(ds) -> list[str]:
    return [d for d in run_dims(ds) if d != SAMPLE]


def sampled_keys(ds) -> list[str]:
    """The Monte-Carlo keys (non-dimension coordinates along ``sample``)."""
    if SAMPLE not in ds.dims:
        return []
    return [str(k) for k, c in ds.coords.items() if k not in ds.dims and c.dims == (SAMPLE,)]


def is_gain(key: str) -> bool:
    return parse_key(key).group == "gains"


def is_initial(key: str) -> bool:
    return parse_key(key).group in ("x0", "init")


def is_limit(key: str) -> bool:
    """An actuator-limit axis (``plant.tau_max.NAME``, ``plant.tau_max``)."""
    return parse_key(key).name == "tau_max"


def is_scenario(key: str) -> bool:
    """An axis of the scenario rather than of the gains or the start: a path number, a limit, a noise level."""
    k = parse_key(key)
    return k.group in ("path", "noise") or k.name == "tau_max"


def has_limits(ds) -> bool:
    return bool(int(ds.attrs.get("limits", 0))) or any(is_limit(d) for d in grid_dims(ds))


def has_noise(ds) -> bool:
    return bool(int(ds.attrs.get("noise", 0)))


def path_info(ds, part: str = "platform") -> dict:
    """The store's description of a path (kind, direction, baseline numbers); {} where unknown."""
    try:
        return dict(json.loads(ds.attrs["paths"]).get(part, {}))
    except (KeyError, TypeError, ValueError, AttributeError):
        return {}


def outcome_names(ds) -> list[str]:
    """The outcome words the store recorded (its own table: a store written by another version keeps them)."""
    try:
        return list(json.loads(ds.attrs["outcome_names"]))
    except (KeyError, TypeError, ValueError):
        return list(OUTCOMES)


def outcome_label(code: int, names) -> str:
    return names[code] if 0 <= code < len(names) else f"unknown (code {code})"


def unresolved_code(ds) -> int:
    """Code of the "numerically unresolved" class (RK4 outside its stability region: numbers are not a solution)."""
    names = outcome_names(ds)
    return names.index(OUTCOMES[UNRESOLVED]) if OUTCOMES[UNRESOLVED] in names else UNRESOLVED


def axis_scale(ds, key: str) -> str:
    return str(ds[key].attrs.get("scale", "lin")) if key in ds.coords else "lin"


def is_relative(ds, key: str) -> bool:
    return key in ds.coords and bool(int(ds[key].attrs.get("relative", 0)))


def use_log(ds, key: str) -> bool:
    """Log axis where the sweep axis is ``log``; a ``values`` list of positives spanning a factor >= 10 too."""
    scale = axis_scale(ds, key)
    if scale == "log":
        return True
    if scale == "list" and key in ds.dims:
        v = np.asarray(ds[key].values, float)
        return bool(np.all(v > 0) and v.max() / v.min() >= 10)
    return False


def key_unit(key: str, system: str = "") -> str:
    """Unit of an override key's value ("" for gains and unknown keys)."""
    try:
        k = parse_key(key)
    except InputError:
        return ""
    group, name = k.group, k.name
    if group == "init":
        return {"l": "m", "s": "m", "theta_err": "rad"}.get(name, "")
    if group == "path":
        return {"radius": "m", "a": "m", "b": "m", "amplitude": "m", "wavelength": "m", "center": "m", "point": "m",
                "angle": "rad", "phase": "rad", "s_max": "m"}.get(name, "")  # fmt: skip
    if name == "tau_max":
        return "N" if k.item == "f_2" else "N m"
    if group == "x0":
        if name in ("x", "y", "s"):
            return "m"
        if name == "th2":
            return "m" if system == "nhh" else "rad"  # the RTR arm's second joint is prismatic
        if name in ("theta", "th1", "th3", "psi"):
            return "rad"
        if name in ("v", "sdot"):
            return "m/s"
        if name == "th2dot":
            return "m/s" if system == "nhh" else "rad/s"
        if name.endswith("dot") or name in ("omega", "u1", "u2"):
            return "rad/s"
        return ""
    if group in ("plant", "nominal", "params"):
        if name.startswith("m"):
            return "kg"
        if name.startswith("I"):
            return "kg m^2"
        if name.startswith(("l", "r", "b", "d")):
            return "m"
    return ""


def axis_label(ds, key: str) -> str:
    if is_relative(ds, key):
        return f"{key} [x baseline]"
    unit = key_unit(key, str(ds.attrs.get("system", "")))
    return f"{key} [{unit}]" if unit else key


def fmt(v, digits: int = 4) -> str:
    """A number for tables and captions: 4 significant digits, inf as "inf", NaN as "nan"."""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.{digits}g}"


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")


# --- per-rollout and per-unit metrics ---------------------------------------------------------
def run_metrics(ds):
    """Scalars per rollout (dims: :func:`run_dims`).

    ``rate``: the slower subsystem's exponential rate (min over platform, arm,
    ignoring a NaN subsystem: its error fell below the fit floor), 1/s;
    ``settling``: the later subsystem's settling time, s; ``torque``: the
    largest peak input over the tau names (N m; N for a prismatic joint);
    ``converged``; ``outcome``; ``lyapunov0``.
    """
    import xarray as xr

    rate = ds["rate"].min("subsystem", skipna=True) if "subsystem" in ds["rate"].dims else ds["rate"]
    settling = ds["settling_time"]
    if "subsystem" in settling.dims:
        settling = settling.max("subsystem", skipna=False)
    torque = ds["peak_tau"].max("tau", skipna=True) if "tau" in ds["peak_tau"].dims else ds["peak_tau"]
    data = dict(rate=rate, settling=settling, torque=torque, converged=ds["outcome"] == CONVERGED,
                outcome=ds["outcome"], lyapunov0=ds["lyapunov0"])  # fmt: skip
    if "tail_rms_error" in ds:  # the larger steady-state error level of the two subsystems
        steady = ds["tail_rms_error"]
        data["steady"] = steady.max("subsystem", skipna=True) if "subsystem" in steady.dims else steady
    if "saturation_fraction" in ds:  # the most saturated input's fraction of the time at its limit
        sat = ds["saturation_fraction"]
        data["saturation"] = sat.max("tau", skipna=True) if "tau" in sat.dims else sat
    out = xr.Dataset(data)
    return out.drop_vars([c for c in out.coords if c in LABEL_DIMS], errors="ignore")


def unit_metrics(ds):
    """The units the tables rank: grid points (worst case over their samples) or single rollouts.

    With grid axes and samples, a grid point's ``rate`` is the smallest over its
    samples, ``settling`` and ``torque`` the largest, and it counts as
    converged only if every sample converged (``n_converged`` of ``n``).
    Otherwise each rollout is a unit (``n`` = 1).
    """
    import xarray as xr

    m = run_metrics(ds)
    if SAMPLE in m.dims and grid_dims(ds):
        agg = m[["rate"]].min(SAMPLE, skipna=True)
        agg["settling"] = m["settling"].max(SAMPLE, skipna=False)
        agg["torque"] = m["torque"].max(SAMPLE, skipna=False)
        for name in ("steady", "saturation"):
            if name in m:
                agg[name] = m[name].max(SAMPLE, skipna=True)
        agg["converged"] = m["converged"].all(SAMPLE)
        agg["n_converged"] = m["converged"].sum(SAMPLE)
        agg["n"] = m["converged"].count(SAMPLE)
        return agg
    m = m.drop_vars(["outcome", "lyapunov0"])
    m["n_converged"] = m["converged"].astype(int)
    m["n"] = xr.ones_like(m["converged"], dtype=int)
    return m


def flatten(m, ds) -> tuple[dict, dict]:
    """(coordinates, values) of every cell of ``m``, each a dict of 1-D arrays in C order.

    Coordinates are the dims' values; a ``sample`` dim gives the sample index
    and the sampled keys' values.
    """
    dims = list(m["converged"].dims)
    shape = [m.sizes[d] for d in dims]
    idx = np.indices(shape).reshape(len(dims), -1) if dims else np.zeros((0, 1), int)
    coords = {}
    for j, d in enumerate(dims):
        if d == SAMPLE:
            coords[SAMPLE] = idx[j]
            for k in sampled_keys(ds):
                coords[k] = np.asarray(ds[k].values)[idx[j]]
        else:
            coords[d] = np.asarray(ds[d].values)[idx[j]]
    values = {str(k): np.asarray(v.transpose(*dims).values).reshape(-1) for k, v in m.data_vars.items()}
    return coords, values


# --- tables' numbers ----------------------------------------------------------------------------
def pareto_front(rate, torque) -> np.ndarray:
    """Indices of the non-dominated points, rate maximised and torque minimised, by increasing torque.

    A point is dominated when another has rate >= and torque <= with one of them
    strict; points with a non-finite coordinate take no part. Exact duplicates
    of a front point are on the front too.
    """
    rate, torque = np.asarray(rate, float).ravel(), np.asarray(torque, float).ravel()
    ok = np.flatnonzero(np.isfinite(rate) & np.isfinite(torque))
    order = ok[np.lexsort((-rate[ok], torque[ok]))]  # torque up, then rate down
    front, best, last = [], -np.inf, None
    for i in order:
        if rate[i] > best or (last is not None and rate[i] == rate[last] and torque[i] == torque[last]):
            front.append(i)
            best, last = max(best, rate[i]), i
    return np.asarray(front, dtype=int)


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (scipy's binomtest); NaNs for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def lyapunov_level(lyapunov0, converged) -> tuple[float, int]:
    """(c*, samples inside): the largest Lyapunov level {V0 < c*} whose samples all converged.

    c* is the smallest V(0) among the non-converged samples (infinite when all
    converged); samples with a non-finite V(0) take no part.
    """
    v = np.asarray(lyapunov0, float).ravel()
    c = np.asarray(converged, bool).ravel()
    fin = np.isfinite(v)
    bad = v[fin & ~c]
    c_star = float(bad.min()) if bad.size else math.inf
    return c_star, int(np.sum(fin & (v < c_star)))


def outcome_fractions(outcome, names) -> list[dict]:
    """One row per outcome class (every named class, then any unknown code met): code, name, count, fraction."""
    codes = np.asarray(outcome).ravel().astype(int)
    n = codes.size
    present = sorted(set(codes.tolist()) - set(range(len(names))))
    rows = []
    for code in [*range(len(names)), *present]:
        k = int(np.sum(codes == code))
        rows.append(dict(code=code, name=outcome_label(code, names), count=k, fraction=k / n if n else math.nan))
    return rows


def roa_rows(ds) -> tuple[list[dict], list[str]]:
    """Monte-Carlo region-of-attraction estimates: per grid point (or one row), plus the pooled one.

    Each row: ``coords`` (grid values; empty when pooled or without grid
    axes), ``k`` converged of ``n``, ``fraction``, Wilson 95 % ``low``,
    ``high``, ``c_star`` and ``n_inside`` (:func:`lyapunov_level`). Returns
    (rows, notes); no rows without a ``sample`` dimension.
    """
    if SAMPLE not in ds.dims:
        return [], []
    m = run_metrics(ds)
    grid = grid_dims(ds)
    notes = []

    def row(sub, coords):
        conv = np.asarray(sub["converged"].values, bool).ravel()
        k, n = int(conv.sum()), conv.size
        lo, hi = wilson_interval(k, n)
        c_star, inside = lyapunov_level(sub["lyapunov0"].values, conv)
        return dict(coords=coords, k=k, n=n, fraction=k / n if n else math.nan, low=lo, high=hi, c_star=c_star,
                    n_inside=inside)  # fmt: skip

    if not grid:
        return [row(m, {})], notes
    shape = [m.sizes[d] for d in grid]
    total = math.prod(shape)
    rows = []
    for flat in range(min(total, MAX_ROWS)):
        pos = np.unravel_index(flat, shape)
        sel = dict(zip(grid, (int(p) for p in pos), strict=True))
        rows.append(row(m.isel(sel), {d: ds[d].values[i] for d, i in sel.items()}))
    if total > MAX_ROWS:
        notes.append(f"ROA table: the first {MAX_ROWS} of {total} grid points are listed")
    pooled = row(m, None)
    rows.append(pooled)
    return rows, notes


METRICS = (
    # (row title, unit key, "max" or "min", unit)
    ("max convergence rate", "rate", "max", "1/s"),
    ("min settling time", "settling", "min", "s"),
    ("min peak torque", "torque", "min", "N m"),
)


def best_rows(coords: dict, values: dict) -> list[dict]:
    """Per metric of :data:`METRICS`: the best converged unit (first one on ties), or None where none qualifies.

    Rows: ``metric``, ``unit``, ``index`` (into the flattened units), ``value``,
    ``coords`` (that unit's coordinates) and ``values`` (all its metrics).
    """
    conv = np.asarray(values["converged"], bool)
    out = []
    for title, key, sense, unit in METRICS:
        v = np.asarray(values[key], float)
        ok = conv & np.isfinite(v)
        if not ok.any():
            out.append(dict(metric=title, unit=unit, index=None, value=math.nan, coords={}, values={}))
            continue
        cand = np.where(ok, v if sense == "min" else -v, np.inf)
        i = int(np.argmin(cand))
        out.append(dict(metric=title, unit=unit, index=i, value=float(v[i]),
                        coords={k: c[i] for k, c in coords.items()},
                        values={k: x[i] for k, x in values.items()}))  # fmt: skip
    return out


def nice_levels(lo: float, hi: float, at_most: int = 8) -> list[float]:
    """Round values 1, 2, 5 x 10^k from the largest one <= ``lo`` to the smallest one >= ``hi`` (at most ``at_most``,
    thinned evenly, ``hi``'s kept); [] unless 0 < lo <= hi are finite."""
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        return []
    levels = []
    for k in range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1):
        levels += [m * 10.0**k for m in (1, 2, 5)]
    first = max((v for v in levels if v <= lo), default=levels[0])
    last = min(v for v in levels if v >= hi)
    levels = [v for v in levels if first <= v <= last]
    if len(levels) > at_most:
        idx = np.unique(np.round(np.linspace(0, len(levels) - 1, at_most)).astype(int))
        levels = [levels[i] for i in idx]
    return levels


def limit_rows(coords: dict, values: dict) -> tuple[list[dict], str | None]:
    """ "Best gains under this limit": per actuator limit, the converged unit with the highest rate (first on ties).

    With an actuator-limit axis (``plant.tau_max.NAME`` / ``plant.tau_max``; the first one): one row per value of
    that axis, among the units simulated under it (their torques were clipped there); returns (rows, that key).
    Without one: one row per round limit T (:func:`nice_levels` over the converged units' peak inputs), among the
    units whose peak input stayed at or below T (they would have run unchanged under it); returns (rows, None).
    Rows: ``limit``, ``index`` (into the flattened units; None where none qualifies), ``n`` (candidates).
    """
    conv = np.asarray(values["converged"], bool)
    rate, torque = np.asarray(values["rate"], float), np.asarray(values["torque"], float)
    ok = conv & np.isfinite(rate)
    keys = [k for k in coords if k != SAMPLE and is_limit(k)]

    def best(mask):
        if not mask.any():
            return None
        return int(np.argmax(np.where(mask, rate, -np.inf)))

    rows = []
    if keys:
        lim = np.asarray(coords[keys[0]], float)
        for value in np.unique(lim):
            mask = ok & (lim == value)
            rows.append(dict(limit=float(value), index=best(mask), n=int(mask.sum())))
        return rows, keys[0]
    fin = ok & np.isfinite(torque)
    if not fin.any():
        return [], None
    for value in nice_levels(float(torque[fin].min()), float(torque[fin].max())):
        mask = fin & (torque <= value)
        rows.append(dict(limit=value, index=best(mask), n=int(mask.sum())))
    return rows, None


def kmax(ds) -> float:
    """The largest ||K_l|| met in the sweep (empirical Kmax of Theorem 2); NaN if none is finite.

    Numerically unresolved runs take no part (their states are not a solution).
    """
    if "max_kl_norm" not in ds:
        return math.nan
    v = np.asarray(ds["max_kl_norm"].values, float)
    v = v[np.isfinite(v) & (np.asarray(ds["outcome"].values) != unresolved_code(ds))]
    return float(v.max()) if v.size else math.nan


def baseline_values(ds) -> dict:
    """Baseline values of the relative axes (their factors multiply these; the store records each as its
    coordinate's ``baseline`` attribute); {} where unknown."""
    dims = [d for d in grid_dims(ds) if is_relative(ds, d) and "baseline" in ds[d].attrs]
    return {d: float(ds[d].attrs["baseline"]) for d in dims}


def boundaries(key: str, system: str, mode: str = "dynamic", k_max: float = math.nan,
               baseline: float | None = None) -> list[tuple[float, str]]:  # fmt: skip
    """The theoretical sufficient-condition boundaries on a gain axis: [(value on the axis, label)].

    Theorem 1 ((nh,h)): K1 > 1/2, k3 > 1/2. Theorem 2 ((nh,nh)): k3 > 1/2,
    K1 > 1/2, Lambda > I/2, K2 > Kmax^2/2 (Kmax: the largest ||K_l|| met in
    the sweep). K1 and K2 act only in the dynamic mode. ``baseline``: the
    axis holds factors of this value (relative axis); None for absolute.
    """
    if not is_gain(key):
        return []
    name = key.removeprefix("gains.")
    thm = "Theorem 2" if system == "nhnh" else "Theorem 1"
    out = []
    if name == "k3":
        out.append((0.5, f"k3 = 1/2 ({thm}: k3 > 1/2)"))
    elif name == "K1" and mode == "dynamic":
        out.append((0.5, f"K1 = 1/2 ({thm}: K1 > 1/2)"))
    elif system == "nhnh" and name in ("Lambda", "Lambda_1", "Lambda_2"):
        out.append((0.5, f"{name} = 1/2 (Theorem 2: Lambda > I/2)"))
    elif system == "nhnh" and name == "K2" and mode == "dynamic" and math.isfinite(k_max):
        out.append((k_max**2 / 2, f"K2 = Kmax^2/2 = {fmt(k_max**2 / 2)}, empirical Kmax = {fmt(k_max)} (Theorem 2)"))
    if baseline is not None:
        if not baseline or not math.isfinite(baseline):
            return []
        out = [(v / baseline, f"{label}, as a factor of the baseline {fmt(baseline)}") for v, label in out]
    return out


def axis_boundaries(ds, key: str, k_max: float, baselines: dict) -> tuple[list, list[str]]:
    """:func:`boundaries` of a sweep axis, and a note where they cannot be drawn."""
    system, mode = str(ds.attrs.get("system", "")), str(ds.attrs.get("mode", "dynamic"))
    rel = is_relative(ds, key)
    if rel and key not in baselines:
        if boundaries(key, system, mode, k_max):
            return [], [f"{key} is relative and its baseline is unknown: its theoretical boundary is not drawn"]
        return [], []
    return boundaries(key, system, mode, k_max, baselines.get(key) if rel else None), []


# --- figures --------------------------------------------------------------------------------------
@dataclasses.dataclass
class FigureItem:
    """One figure of the report: ``name`` (PNG file name), ``title``, ``fig`` and ``caption``."""

    name: str
    title: str
    fig: Figure
    caption: str


def new_figure(n_panels: int = 1, *, ncols: int | None = None, panel_size=(5.6, 4.2)):
    ncols = ncols or min(n_panels, 3)
    nrows = -(-n_panels // ncols)
    fig = Figure(figsize=(panel_size[0] * ncols + 0.6, panel_size[1] * nrows + 0.8), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[n_panels:]:
        ax.set_visible(False)
    return fig, list(axes[:n_panels])


def facet_layout(ds, plot_dims) -> tuple[list[tuple[dict, str]], list[str]]:
    """Panels for the grid axes not plotted: the first becomes small multiples, later ones stay at their first value.

    Returns ([(isel dict, panel label)], notes); samples are left to the caller.
    """
    others = [d for d in grid_dims(ds) if d not in plot_dims]
    others.sort(key=lambda d: not is_limit(d))  # under limits next to unlimited: an actuator-limit axis facets first
    notes = [f"{d} fixed at its first value {fmt(ds[d].values[0])}" for d in others[1:]]
    base = {d: 0 for d in others[1:]}
    if not others:
        return [(base, "")], notes
    facet = others[0]
    n = ds.sizes[facet]
    m = min(n, MAX_FACETS)
    if n > m:
        notes.insert(0, f"small multiples over the first {m} of {n} values of {facet}")
    return [({**base, facet: i}, f"{facet} = {fmt(ds[facet].values[i])}") for i in range(m)], notes


def positions(values, log: bool) -> np.ndarray:
    """Where axis values are drawn: as they are, except +inf (an actuator limit's "none"), drawn one step beyond
    the largest finite value (the axis's own mean step: a ratio on a log axis) and labelled "inf"."""
    v = np.array(values, dtype=float)
    inf = np.isposinf(v)
    if not inf.any():
        return v
    fin = np.unique(v[np.isfinite(v)])
    if not fin.size:
        v[inf] = 1.0
    elif log and fin.size > 1 and fin[0] > 0:
        v[inf] = fin[-1] * (fin[-1] / fin[0]) ** (1.0 / (fin.size - 1))
    elif log:
        v[inf] = fin[-1] * 3.0
    else:
        v[inf] = fin[-1] + ((fin[-1] - fin[0]) / (fin.size - 1) if fin.size > 1 else max(abs(fin[-1]), 1.0))
    return v


def _edges(values, log: bool) -> np.ndarray:
    v = positions(values, log)
    if log:
        return np.exp(_edges(np.log(v), False))
    if v.size == 1:
        h = 0.5 * (abs(v[0]) if v[0] else 1.0)
        return np.array([v[0] - h, v[0] + h])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _draw_boundaries(ax, bounds, *, vertical: bool, lim, style0: int = 0):
    """Draw the boundary lines inside ``lim``; return the legend handles and the labels left out."""
    handles, outside = [], []
    lo, hi = min(lim), max(lim)
    for j, (value, label) in enumerate(bounds):
        if not lo <= value <= hi:
            outside.append(label)
            continue
        style = dict(color="k", ls=("--", "-.", ":")[(j + style0) % 3], lw=1.6)
        (ax.axvline if vertical else ax.axhline)(value, **style)
        handles.append(Line2D([], [], label=label, **style))
    return handles, outside


def _outside_note(outside) -> list[str]:
    return [f"boundary outside the swept range (not drawn): {label}" for label in outside]


def _caption(text: str, notes) -> str:
    notes = [n for n in dict.fromkeys(notes) if n]
    if not notes:
        return text
    return f"{text} Notes: {'; '.join(notes)}."


def _title(ds, text: str) -> str:
    sysname = {"nhh": "(nh,h) RTR arm", "nhnh": "(nh,nh) 3-pendulum"}.get(str(ds.attrs.get("system")), "")
    mode = ds.attrs.get("mode", "")
    return f"{text}\n{sysname}, {mode} mode" if sysname else text


def outcome_bars(ds) -> FigureItem:
    names = outcome_names(ds)
    rows = outcome_fractions(ds["outcome"].values, names)
    fig, (ax,) = new_figure(1, panel_size=(7.0, 3.6))
    y = np.arange(len(rows))
    ax.barh(y, [r["fraction"] for r in rows], color=[outcome_color(r["code"]) for r in rows], edgecolor="k", lw=0.5)
    for yi, r in zip(y, rows, strict=True):
        ax.text(r["fraction"] + 0.01, yi, f"{r['count']} ({100 * r['fraction']:.1f} %)", va="center", fontsize=9)
    ax.set_yticks(y, [r["name"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlim(0, 1.18)
    ax.set_xlabel("fraction of rollouts [-]")
    ax.grid(True, axis="x", alpha=0.3)
    n = int(np.asarray(ds["outcome"]).size)
    ax.set_title(_title(ds, f"Outcome classes of all {n} rollouts"), fontsize=11)
    text = f"Fraction of the {n} rollouts in each outcome class (count and percentage at each bar)."
    return FigureItem("outcomes.png", "Outcome classes", fig, text)


def _outcome_cmap(names):
    n = max(len(names), len(OUTCOME_COLORS))
    colors = [outcome_color(c) for c in range(n)] + [UNKNOWN_COLOR]
    cmap = ListedColormap(colors)
    # codes -1 and >= n are folded onto the last (unknown) colour by the caller
    return cmap, BoundaryNorm(np.arange(-0.5, n + 1.5), cmap.N), n


def _mode_codes(codes: np.ndarray, axis: int) -> np.ndarray:
    """The most frequent outcome code along ``axis`` (ties: the larger code, the more severe class)."""
    moved = np.moveaxis(codes, axis, -1)
    flat = moved.reshape(-1, moved.shape[-1])
    out = np.empty(flat.shape[0], int)
    for i, row in enumerate(flat):
        vals, counts = np.unique(row, return_counts=True)
        out[i] = vals[counts == counts.max()].max()
    return out.reshape(moved.shape[:-1])


def _outcome_handles(codes, names, marker: bool = False) -> list:
    present = sorted(set(np.asarray(codes).ravel().astype(int).tolist()))
    if marker:
        return [Line2D([], [], marker="o", ls="", ms=6, color=outcome_color(c), label=outcome_label(c, names))
                for c in present]  # fmt: skip
    return [Patch(facecolor=outcome_color(c), edgecolor="k", lw=0.5, label=outcome_label(c, names)) for c in present]


def _fig_legend(fig, handles, title=None):
    fig.legend(handles=handles, loc="outside lower center", fontsize=8, title=title, title_fontsize=9,
               ncols=min(len(handles), 3) or 1)  # fmt: skip


def tick_label(x: float) -> str:
    """3 significant digits, positional between 1e-3 and 1e5 (1000, 0.119, 21.1)."""
    if x == 0 or not math.isfinite(x):
        return fmt(x)
    if 1e-3 <= abs(x) < 1e5:
        return np.format_float_positional(x, precision=3, unique=True, fractional=False, trim="-")
    return f"{x:.3g}"


def value_ticks(ax, which: str, values, log: bool):
    """Ticks at the swept values (plain numbers) where there are few of them; log axes get no minor ticks."""
    from matplotlib.ticker import NullLocator

    v = np.unique(np.asarray(values, float))
    if v.size > 12:
        return
    axis = ax.xaxis if which == "x" else ax.yaxis
    axis.set_ticks(positions(v, log), labels=[tick_label(x) for x in v])
    if log:
        axis.set_minor_locator(NullLocator())


FRENET_STYLE = dict(color="k", ls="--", lw=1.8)
RADIUS_KEY = "path.platform.radius"


def _draw_frenet_bound(ax, ds, xdim: str, ydim: str, sel: dict, xe, ye):
    """Draw the Frenet validity bound of the platform's start, 1 - c l = 0, on an ROA map; its legend label, or None.

    On a circle (the store's ``paths`` attribute) over ``init.l`` and the radius it is l = 1/c = +R (direction ccw:
    the left normal points inwards) or -R (cw), exactly; with the radius fixed (or a facet), a line at that l.
    Otherwise the zero contour of the stored ``start_margin`` (each run's requested 1 - c(s) l), where it changes
    sign on the map.
    """
    info = path_info(ds)
    if info.get("kind") == "circle" and "init.l" in (xdim, ydim):
        sgn = 1.0 if info.get("direction", "ccw") == "ccw" else -1.0
        other, other_edges = (ydim, ye) if xdim == "init.l" else (xdim, xe)
        if other == RADIUS_KEY:
            lo, hi = float(min(other_edges)), float(max(other_edges))
            R = np.geomspace(lo, hi, 200) if lo > 0 and use_log(ds, other) else np.linspace(lo, hi, 200)
            ax.plot(*((sgn * R, R) if xdim == "init.l" else (R, sgn * R)), **FRENET_STYLE)
            return f"Frenet bound l = {'' if sgn > 0 else '-'}R (1 - c l = 0, c = {'' if sgn > 0 else '-'}1/R)"
        radius = float(ds[RADIUS_KEY].values[sel[RADIUS_KEY]]) if RADIUS_KEY in sel else info.get("radius")
        if radius is None:
            return None
        (ax.axvline if xdim == "init.l" else ax.axhline)(sgn * radius, **FRENET_STYLE)
        return f"Frenet bound l = {fmt(sgn * radius)} m (1 - c l = 0)"
    if "start_margin" not in ds:
        return None
    m = ds["start_margin"].isel({d: i for d, i in sel.items() if d in ds["start_margin"].dims})
    extra = [d for d in m.dims if d not in (xdim, ydim)]
    m = m.isel({d: 0 for d in extra}).transpose(ydim, xdim)
    z = np.asarray(m.values, float)
    if not (np.isfinite(z).all() and (z <= 0).any() and (z > 0).any()):
        return None
    ax.contour(positions(ds[xdim].values, use_log(ds, xdim)), positions(ds[ydim].values, use_log(ds, ydim)), z,
               levels=[0.0],
               colors="k", linestyles="--", linewidths=1.8)  # fmt: skip
    return "Frenet bound of the start, 1 - c(s) l = 0 (interpolated)"


def roa_grid_map(ds, xdim: str, ydim: str) -> FigureItem:
    """Outcome class over two grid axes, initial conditions or an initial condition and a scenario number such as
    the path's radius (the mode over samples where there are samples), with the Frenet bound of the start."""
    names = outcome_names(ds)
    cmap, norm, ncls = _outcome_cmap(names)
    panels, notes = facet_layout(ds, (xdim, ydim))
    fig, axes = new_figure(len(panels))
    xlog, ylog = use_log(ds, xdim), use_log(ds, ydim)
    xe, ye = _edges(ds[xdim].values, xlog), _edges(ds[ydim].values, ylog)
    all_codes, bounds = [], {}
    for ax, (sel, label) in zip(axes, panels, strict=True):
        o = ds["outcome"].isel(sel)
        extra = [d for d in o.dims if d not in (xdim, ydim)]
        o = o.transpose(ydim, xdim, *extra)
        codes = np.asarray(o.values).astype(int)
        if extra:
            codes = _mode_codes(codes.reshape(*codes.shape[:2], -1), axis=2)
        codes = np.where((codes >= 0) & (codes < ncls), codes, ncls)
        all_codes.append(codes)
        ax.pcolormesh(xe, ye, codes, cmap=cmap, norm=norm, edgecolors="w", linewidth=0.3)
        if xlog:
            ax.set_xscale("log")
        if ylog:
            ax.set_yscale("log")
        bound = _draw_frenet_bound(ax, ds, xdim, ydim, sel, xe, ye)
        if bound:
            bounds.setdefault(bound, Line2D([], [], label=bound, **FRENET_STYLE))
        ax.set_xlim(min(xe), max(xe))
        ax.set_ylim(min(ye), max(ye))
        value_ticks(ax, "x", ds[xdim].values, xlog)
        value_ticks(ax, "y", ds[ydim].values, ylog)
        ax.set_xlabel(axis_label(ds, xdim))
        ax.set_ylabel(axis_label(ds, ydim))
        if label:
            ax.set_title(label, fontsize=10)
    _fig_legend(fig, _outcome_handles(np.concatenate([c.ravel() for c in all_codes]), names) + list(bounds.values()),
                "outcome")  # fmt: skip
    if SAMPLE in ds.dims:
        notes.insert(0, f"each cell shows the most frequent class over its {ds.sizes[SAMPLE]} samples "
                        "(ties: the more severe class)")  # fmt: skip
    fig.suptitle(_title(ds, f"Region of attraction: outcome over {xdim} and {ydim}"), fontsize=11)
    name = "roa_map.png"
    what = "initial-condition axes" if is_initial(xdim) and is_initial(ydim) else "axes"
    text = f"Outcome class of each rollout over the {what} {xdim} (x) and {ydim} (y); colours name the classes."
    if bounds:
        text += (" Dashed: the Frenet validity bound of the start, 1 - c l = 0; a start beyond it is outside the "
                 "Frenet chart of the path and is classed 'left Frenet validity'.")  # fmt: skip
    return FigureItem(name, f"Region of attraction over {xdim} x {ydim}", fig, _caption(text, notes))


def roa_samples_map(ds, roa: list[dict]) -> FigureItem:
    """Monte-Carlo samples over the (first two) sampled keys, coloured by outcome.

    With one sampled key the y axis is the Lyapunov function at t = 0, with the
    certified level c* drawn. Samples inside the certified level set
    {V(0) < c*} are outlined.
    """
    names = outcome_names(ds)
    keys = sampled_keys(ds)
    panels, notes = facet_layout(ds, ())
    fig, axes = new_figure(len(panels))
    m = run_metrics(ds)
    all_codes, any_inside, any_level = [], False, False
    if len(keys) > 2:
        notes.append(f"drawn over the first two sampled keys {keys[0]}, {keys[1]} of {len(keys)}")
    for ax, (sel, label) in zip(axes, panels, strict=True):
        sub = m.isel(sel)
        codes = np.asarray(sub["outcome"].values).astype(int).ravel()
        conv = codes == CONVERGED
        v0 = np.asarray(sub["lyapunov0"].values, float).ravel()
        c_star, inside_n = lyapunov_level(v0, conv)
        inside = np.isfinite(v0) & (v0 < c_star)
        x = np.asarray(ds[keys[0]].values, float)
        if len(keys) >= 2:
            y, ylabel = np.asarray(ds[keys[1]].values, float), axis_label(ds, keys[1])
        else:
            y, ylabel = v0, "Lyapunov function at t = 0, V(0) [-]"
        all_codes.append(codes)
        for c in sorted(set(codes.tolist())):
            k = codes == c
            ax.scatter(x[k], y[k], s=28, c=outcome_color(c), edgecolors="none")
        if inside.any():
            ax.scatter(x[inside], y[inside], s=60, facecolors="none", edgecolors="k", lw=0.8)
            any_inside = True
        if len(keys) == 1:
            yf = y[np.isfinite(y)]
            if yf.size and np.all(yf > 0) and yf.max() / yf.min() >= 10:
                ax.set_yscale("log")
            if math.isfinite(c_star):
                ax.axhline(c_star, color="k", ls="--", lw=1.2)
                any_level = True
        ax.set_xlabel(axis_label(ds, keys[0]))
        ax.set_ylabel(ylabel)
        k_conv, n = int(conv.sum()), conv.size
        lo, hi = wilson_interval(k_conv, n)
        head = f"{label}\n" if label else ""
        ax.set_title(f"{head}converged {k_conv}/{n} = {fmt(k_conv / n, 3)}, 95 % CI [{fmt(lo, 3)}, {fmt(hi, 3)}]\n"
                     f"c* = {fmt(c_star)}, {inside_n} inside", fontsize=9)  # fmt: skip
        ax.grid(True, alpha=0.3)
    handles = _outcome_handles(np.concatenate(all_codes), names, marker=True)
    if any_inside:
        handles.append(Line2D([], [], marker="o", ls="", ms=8, mfc="none", mec="k", label="inside V(0) < c*"))
    if any_level:
        handles.append(Line2D([], [], color="k", ls="--", lw=1.2, label="level V(0) = c*"))
    _fig_legend(fig, handles, "outcome")
    fig.suptitle(_title(ds, "Region of attraction: Monte-Carlo samples"), fontsize=11)
    pooled = roa[-1] if roa else None
    text = (
        "Monte-Carlo samples coloured by outcome class; outlined: samples inside the largest Lyapunov level "
        "set {V(0) < c*} whose samples all converged (c*: the smallest V(0) among non-converged samples)."
    )
    if pooled:
        text += (f" All samples together: {pooled['k']}/{pooled['n']} converged, ROA fraction "
                 f"{fmt(pooled['fraction'], 3)} (95 % Wilson interval [{fmt(pooled['low'], 3)}, "
                 f"{fmt(pooled['high'], 3)}]).")  # fmt: skip
    return FigureItem("roa_samples.png", "Region of attraction, Monte-Carlo samples", fig, _caption(text, notes))


def _rate_norm(values):
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return None, "viridis"
    lo, hi = float(v.min()), float(v.max())
    if lo == hi:
        lo, hi = lo - 0.5 * (abs(lo) or 1.0), hi + 0.5 * (abs(hi) or 1.0)
    if lo < 0 < hi:
        return TwoSlopeNorm(vcenter=0.0, vmin=lo, vmax=hi), "RdBu"
    from matplotlib.colors import Normalize

    return Normalize(lo, hi), "viridis"


def rate_map(ds, xdim: str, ydim: str, k_max: float, baselines: dict) -> FigureItem:
    """Heatmap of the slower subsystem's convergence rate over two grid axes, boundaries drawn."""
    import matplotlib as mpl

    m = run_metrics(ds)
    panels, notes = facet_layout(ds, (xdim, ydim))
    fig, axes = new_figure(len(panels))
    xlog, ylog = use_log(ds, xdim), use_log(ds, ydim)
    xv, yv = np.asarray(ds[xdim].values, float), np.asarray(ds[ydim].values, float)
    xe, ye = _edges(xv, xlog), _edges(yv, ylog)
    xp, yp = positions(xv, xlog), positions(yv, ylog)
    cells, marks = [], []
    for sel, _ in panels:
        sub = m.isel(sel)
        extra = [d for d in sub["rate"].dims if d not in (xdim, ydim)]
        rate = sub["rate"].median(extra, skipna=True) if extra else sub["rate"]
        conv = sub["converged"].all(extra) if extra else sub["converged"]
        cells.append(np.asarray(rate.transpose(ydim, xdim).values, float))
        marks.append(~np.asarray(conv.transpose(ydim, xdim).values, bool))
    norm, cmap_name = _rate_norm(np.concatenate([c.ravel() for c in cells]))
    cmap = mpl.colormaps[cmap_name].with_extremes(bad="white")
    bx, bnote = axis_boundaries(ds, xdim, k_max, baselines)
    by, bnote2 = axis_boundaries(ds, ydim, k_max, baselines)
    notes += bnote + bnote2
    outside, legend = [], {}
    mesh = None
    for ax, (_, label), c, mk in zip(axes, panels, cells, marks, strict=True):
        mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(c), cmap=cmap, norm=norm, edgecolors="0.85", linewidth=0.3)
        if xlog:
            ax.set_xscale("log")
        if ylog:
            ax.set_yscale("log")
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        value_ticks(ax, "x", xv, xlog)
        value_ticks(ax, "y", yv, ylog)
        X, Y = np.meshgrid(xp, yp)
        handles = []
        if mk.any():
            ax.scatter(X[mk], Y[mk], marker="x", s=40, c="k", lw=1.2)
            handles.append(Line2D([], [], marker="x", ls="", color="k", label="not all runs converged"))
        if c.size <= ANNOTATE_CELLS and norm is not None:
            for (iy, ix), val in np.ndenumerate(c):
                if math.isfinite(val):
                    r, g, b, _ = cmap(norm(val))
                    ink = "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "0.1"
                    ax.annotate(fmt(val, 2), (xp[ix], yp[iy]), xytext=(0, 9), textcoords="offset points",
                                ha="center", va="center", fontsize=7, color=ink)  # fmt: skip
        h1, o1 = _draw_boundaries(ax, bx, vertical=True, lim=(xe[0], xe[-1]))
        h2, o2 = _draw_boundaries(ax, by, vertical=False, lim=(ye[0], ye[-1]), style0=len(bx))
        outside += o1 + o2
        handles += h1 + h2
        ax.set_xlabel(axis_label(ds, xdim))
        ax.set_ylabel(axis_label(ds, ydim))
        if label:
            ax.set_title(label, fontsize=10)
        for h in handles:
            legend.setdefault(h.get_label(), h)
    if legend:
        fig.legend(handles=list(legend.values()), loc="outside lower center", fontsize=8, ncols=min(len(legend), 2))
    if mesh is not None and norm is not None:
        fig.colorbar(mesh, ax=axes, label="convergence rate, slower subsystem [1/s]", shrink=0.9)
    notes += _outside_note(dict.fromkeys(outside))
    reduce_note = ""
    if SAMPLE in ds.dims:
        reduce_note = f" Each cell is the median over its {ds.sizes[SAMPLE]} samples."
    fig.suptitle(_title(ds, "Convergence rate of the slower subsystem (min over platform, arm)"), fontsize=11)
    text = (f"Exponential convergence rate (1/s) of the slower subsystem over {xdim} (x) and {ydim} (y);"
            f" blank: no rate could be fitted; x: not every run of the cell converged; black lines: the theoretical"
            f" sufficient-condition boundaries where an axis is one of those gains.{reduce_note}")  # fmt: skip
    return FigureItem("rate_map.png", f"Convergence rate over {xdim} x {ydim}", fig, _caption(text, notes))


LINE_PANELS = (
    ("rate", "convergence rate, slower subsystem [1/s]"),
    ("settling", "settling time, both subsystems [s]"),
    ("torque", "peak input max |tau| [N m]"),
)


def line_plot(ds, dim: str, k_max: float, baselines: dict) -> FigureItem:
    """Median and 10-90 % band over all other dims against one grid axis; converged fraction below."""
    m = run_metrics(ds)
    log = use_log(ds, dim)
    x = positions(ds[dim].values, log)
    panels = list(LINE_PANELS)
    if has_noise(ds) and "steady" in m:
        panels.append(("steady", "steady-state error, tail RMS, larger subsystem [m, rad]"))
    if has_limits(ds) and "saturation" in m:
        panels.append(("saturation", "time at the limit, most saturated input [-]"))
    fig, axes = new_figure(len(panels) + 1, ncols=2, panel_size=(5.2, 3.3))
    rest = [d for d in m["rate"].dims if d != dim]
    bounds, notes = axis_boundaries(ds, dim, k_max, baselines)
    lim = (x.min(), x.max()) if x.size > 1 else (x[0], x[0])
    outside = []
    n_per = int(np.prod([m.sizes[d] for d in rest])) if rest else 1
    codes = np.asarray(m["outcome"].transpose(dim, *rest).values).reshape(len(x), -1)
    unresolved = codes == unresolved_code(ds)
    if unresolved.any():
        notes.append(f"the metric panels leave out the {int(unresolved.sum())} numerically unresolved runs "
                     "(their numbers are not a solution)")  # fmt: skip
    for ax, (key, ylabel) in zip(axes[: len(panels)], panels, strict=True):
        v = np.asarray(m[key].transpose(dim, *rest).values, float).reshape(len(x), -1)
        v = np.where(unresolved, np.nan, v)
        fin = np.isfinite(v)
        has = fin.any(axis=1)
        med = np.full(len(x), np.nan)
        q10, q90 = med.copy(), med.copy()
        if has.any():
            med[has] = np.nanmedian(v[has], axis=1)
            q10[has], q90[has] = np.nanquantile(v[has], [0.1, 0.9], axis=1)
        if key == "torque" and str(ds.attrs.get("mode")) == "kinematic":
            ax.text(0.5, 0.5, "kinematic mode: no torques computed", transform=ax.transAxes, ha="center",
                    va="center", color="0.4")  # fmt: skip
        elif not has.any():
            ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center", va="center", color="0.4")
        else:
            if n_per > 1:
                ax.fill_between(x, q10, q90, color="C0", alpha=0.25, lw=0, label="10-90 % of runs")
            ax.plot(x, med, "o-", color="C0", lw=1.6, ms=4, label="median" if n_per > 1 else "value")
        ax.set_ylabel(ylabel, fontsize=9)
        pos = v[fin]
        if key == "torque" and pos.size and np.all(pos > 0) and pos.max() / pos.min() >= 1e3:
            ax.set_yscale("log")
        _finish_line_axis(ax, ds, dim, log)
        h, o = _draw_boundaries(ax, bounds, vertical=True, lim=lim)
        outside += o
    conv = np.asarray(m["converged"].transpose(dim, *rest).values, bool).reshape(len(x), -1)
    frac = conv.mean(axis=1)
    ax = axes[len(panels)]
    ax.plot(x, frac, "s-", color=OUTCOME_COLORS[0], lw=1.6, ms=4, label="converged fraction")
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("converged fraction [-]", fontsize=9)
    _finish_line_axis(ax, ds, dim, log)
    h, o = _draw_boundaries(ax, bounds, vertical=True, lim=lim)
    handles, labels = axes[0].get_legend_handles_labels()
    handles += [hh for hh in h if hh.get_label() not in labels]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", fontsize=8, ncols=min(len(handles), 3))
    notes += _outside_note(dict.fromkeys(outside + o))
    over = f"median and 10-90 % band over the {n_per} runs per value ({', '.join(rest)})"
    if not rest:
        over = "one run per value"
    fig.suptitle(_title(ds, f"Metrics against {dim}"), fontsize=11)
    extra = [label.split(",")[0].split(" [")[0] for key, label in panels[len(LINE_PANELS) :]]
    text = (
        f"Convergence rate of the slower subsystem, settling time, peak input{''.join(', ' + e for e in extra)} "
        f"and converged fraction against {dim}: {over}; all runs, converged or not; dashed black: theoretical "
        "boundary where it applies."
    )
    return FigureItem(f"line_{safe_name(dim)}.png", f"Metrics against {dim}", fig, _caption(text, notes))


def _finish_line_axis(ax, ds, dim, log):
    if log:
        ax.set_xscale("log")
    if log or axis_scale(ds, dim) == "list":
        value_ticks(ax, "x", ds[dim].values, log)
    ax.set_xlabel(axis_label(ds, dim), fontsize=9)
    ax.grid(True, alpha=0.3)


def pareto_plot(ds, coords: dict, values: dict, front: np.ndarray, unit_text: str) -> FigureItem:
    conv = np.asarray(values["converged"], bool)
    r, t = np.asarray(values["rate"], float), np.asarray(values["torque"], float)
    ok = conv & np.isfinite(r) & np.isfinite(t)
    fig, (ax,) = new_figure(1, panel_size=(7.0, 4.6))
    ax.scatter(t[ok], r[ok], s=22, c="0.6", label=f"converged {unit_text} ({int(ok.sum())})")
    ax.plot(t[front], r[front], "o-", color="C3", ms=6, lw=1.4, drawstyle="steps-post",
            label=f"Pareto front ({len(front)})")  # fmt: skip
    tt = t[ok]
    if tt.size and np.all(tt > 0) and tt.max() / tt.min() >= 100:
        ax.set_xscale("log")
    ax.set_xlabel("peak input max over tau of |tau| [N m] (minimise)")
    ax.set_ylabel("convergence rate, slower subsystem [1/s] (maximise)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=9, loc="best")
    fig.suptitle(_title(ds, "Pareto front: convergence rate against peak input"), fontsize=11)
    text = (
        f"Each grey point is a converged {unit_text}; red: the non-dominated ones (no other has a higher rate "
        f"and a lower peak input); their coordinates are in the Pareto table."
    )
    return FigureItem("pareto.png", "Pareto front: rate vs. peak input", fig, text)


__all__ = [
    "FigureItem", "pareto_front", "wilson_interval", "lyapunov_level", "outcome_fractions", "roa_rows", "best_rows",
    "boundaries", "run_metrics", "unit_metrics", "flatten", "kmax", "outcome_bars", "roa_grid_map", "roa_samples_map",
    "rate_map", "line_plot", "pareto_plot", "limit_rows", "nice_levels",
]  # fmt: skip
