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
from ..keys import key_units, parse_key
from ..outcomes import CONVERGED, OUTCOME_COLORS, OUTCOMES, UNKNOWN_COLOR, UNRESOLVED, outcome_color

SAMPLE = "sample"
SUBSYSTEM_NAMES = ("platform", "arm")  # the store's subsystem labels, in order (jaxmm.summaries.SUBSYSTEMS)
# A rate map whose finite values spread less than this fraction of their median is said in words, not drawn in
# colours: the tail fit's rounding differs from cell to cell at about 1e-6 relative, far below anything physical.
RATE_REL_TOL = 1e-3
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
    """An actuator-limit axis (``plant.tau_max.NAME``, ``plant.tau_max``); False for what is no key."""
    try:
        return parse_key(key).name == "tau_max"
    except InputError:
        return False


def is_scenario(key: str) -> bool:
    """An axis of the scenario rather than of the gains or the start: a path number, a limit, a noise level."""
    try:
        k = parse_key(key)
    except InputError:
        return False
    return k.group in ("path", "noise") or k.name == "tau_max"


def has_limits(ds) -> bool:
    return bool(int(ds.attrs.get("limits", 0))) or any(is_limit(key_of(ds, d)) for d in grid_dims(ds))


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


def key_of(ds, name: str) -> str:
    """The sweep file's key of a dimension or coordinate (the store names ``gains.K2``'s dimension
    ``gains_K2`` and keeps the key as its ``key`` attribute); the name itself where there is none."""
    return str(ds[name].attrs.get("key", name)) if name in ds.variables else str(name)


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
    """Unit of an override key's value ("" for gains and unknown keys): :func:`jaxmm.keys.key_units`."""
    return key_units(key, system)


def axis_label(ds, key: str) -> str:
    """``key [unit]`` of a dimension or coordinate, named by its sweep-file key."""
    name = key_of(ds, key)
    if is_relative(ds, key):
        return f"{name} [x baseline]"
    unit = key_unit(name, str(ds.attrs.get("system", "")))
    return f"{name} [{unit}]" if unit else name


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
    ``rate_platform``, ``rate_arm``: each subsystem's own;
    ``settling``: the later subsystem's settling time, s (``settling_platform``,
    ``settling_arm``: each one's); ``torque``: the
    largest peak input over the tau names (N m; N for a prismatic joint);
    ``converged``; ``outcome``; ``lyapunov0``.
    """
    import xarray as xr

    rate = ds["rate"].min("subsystem", skipna=True) if "subsystem" in ds["rate"].dims else ds["rate"]
    settling = ds["settling_time"]
    if "subsystem" in settling.dims:
        settling = settling.max("subsystem", skipna=False)
    torque = ds["peak_tau"].max("tau", skipna=True) if "tau" in ds["peak_tau"].dims else ds["peak_tau"]
    out = xr.Dataset(dict(rate=rate, settling=settling, torque=torque, converged=ds["outcome"] == CONVERGED,
                          outcome=ds["outcome"], lyapunov0=ds["lyapunov0"]))  # fmt: skip
    if "subsystem" in ds["rate"].dims:
        for j, name in enumerate(SUBSYSTEM_NAMES):
            out[f"rate_{name}"] = ds["rate"].isel(subsystem=j, drop=True)
            out[f"settling_{name}"] = ds["settling_time"].isel(subsystem=j, drop=True)
    if "tail_rms_error" in ds:  # the larger steady-state error level of the two subsystems
        steady = ds["tail_rms_error"]
        out["steady"] = steady.max("subsystem", skipna=True) if "subsystem" in steady.dims else steady
    if "saturation_fraction" in ds:  # the most saturated input's fraction of the time at its limit
        sat = ds["saturation_fraction"]
        out["saturation"] = sat.max("tau", skipna=True) if "tau" in sat.dims else sat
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
        for name in SUBSYSTEM_NAMES:
            if f"rate_{name}" in m:
                agg[f"rate_{name}"] = m[f"rate_{name}"].min(SAMPLE, skipna=True)
                agg[f"settling_{name}"] = m[f"settling_{name}"].max(SAMPLE, skipna=False)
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


def limit_rows(coords: dict, values: dict, ds=None) -> tuple[list[dict], str | None]:
    """ "Best gains under this limit": per actuator limit, the converged unit with the highest rate (first on ties).

    With an actuator-limit axis (``plant.tau_max.NAME`` / ``plant.tau_max``; the first one): one row per value of
    that axis, among the units simulated under it (their torques were clipped there); returns (rows, that key).
    Without one: one row per round limit T (:func:`nice_levels` over the converged units' peak inputs), among the
    units whose peak input stayed at or below T (they would have run unchanged under it); returns (rows, None).
    Rows: ``limit``, ``index`` (into the flattened units; None where none qualifies), ``n`` (candidates).
    ``coords`` are named by the store's dimension names where ``ds`` is given (:func:`key_of` reads their keys).
    """
    conv = np.asarray(values["converged"], bool)
    rate, torque = np.asarray(values["rate"], float), np.asarray(values["torque"], float)
    ok = conv & np.isfinite(rate)
    keys = [k for k in coords if k != SAMPLE and is_limit(k if ds is None else key_of(ds, k))]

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


# --- representative rollouts ----------------------------------------------------------------------
def _at(ds, dims, pos) -> dict:
    """``jaxmm inspect --at`` arguments of the rollout at index ``pos`` (one per run dim): {key: value}."""
    out = {}
    for d, i in zip(dims, pos, strict=True):
        out["sample" if d == SAMPLE else key_of(ds, d)] = int(i) if d == SAMPLE else float(ds[d].values[i])
    return out


def representative_runs(ds, max_picks: int = 4) -> list[dict]:
    """A few rollouts worth looking at one by one: the best converged (highest rate of the slower subsystem),
    the worst (the largest final / initial error among the non-converged, else the slowest converged), and one
    on each side of an empirical boundary (two neighbours along a grid axis, gain axes first, one converged
    and one not).

    Rows: ``name`` (file-safe), ``title``, ``why``, ``pos`` {dim: index} and ``at`` {key: value; "sample":
    index}, what ``jaxmm inspect DIR --at KEY=VALUE ...`` takes. Numerically unresolved runs are never picked
    (their numbers are not a solution). Computed from the Dataset alone.
    """
    dims = run_dims(ds)
    m = run_metrics(ds)
    conv = np.asarray(m["converged"].transpose(*dims).values, bool)
    codes = np.asarray(m["outcome"].transpose(*dims).values).astype(int)
    ok = (codes != unresolved_code(ds)) & (codes >= 0)
    rate = np.asarray(m["rate"].transpose(*dims).values, float)
    e0 = np.asarray(ds["initial_error"].max("subsystem").transpose(*dims).values, float)
    e1 = np.asarray(ds["final_error"].max("subsystem").transpose(*dims).values, float)
    names = outcome_names(ds)
    picks = []

    def add(name, title, why, flat):
        pos = tuple(int(i) for i in np.unravel_index(int(flat), conv.shape))
        if any(p["pos_t"] == pos for p in picks):
            return
        picks.append(dict(name=name, title=title, why=why, pos=dict(zip(dims, pos, strict=True)),
                          at=_at(ds, dims, pos), pos_t=pos))  # fmt: skip

    settle = np.asarray(m["settling"].transpose(*dims).values, float).ravel()
    good = np.flatnonzero((conv & ok & np.isfinite(rate)).ravel())
    by_rate = good.size > 1 and uniform_value(rate.ravel()[good]) is None  # equal rates rank nothing: settling does
    if good.size and by_rate:
        i = good[np.argmax(rate.ravel()[good])]
        add("best", "best: the highest rate", f"converged, the highest rate of the slower subsystem "
            f"({fmt(rate.ravel()[i])} 1/s)", i)  # fmt: skip
    elif good.size:
        i = good[np.argmin(settle[good])]
        add("best", "best: the earliest settled", f"converged, settled first ({fmt(settle[i])} s; the rates are "
            f"all {fmt(rate.ravel()[i])} 1/s)", i)  # fmt: skip
    bad = np.flatnonzero((~conv & ok).ravel())
    if bad.size:
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(np.isfinite(e1), e1 / np.maximum(e0, 1e-300), np.inf).ravel()
        i = bad[np.argmax(ratio[bad])]
        add("worst", "worst: the largest final / initial error", f"{outcome_label(int(codes.ravel()[i]), names)}, "
            f"final / initial error {fmt(ratio[i])}", i)  # fmt: skip
    elif good.size > 1 and by_rate:
        i = good[np.argmin(rate.ravel()[good])]
        add("worst", "worst: the lowest rate", f"every run converged; the lowest rate ({fmt(rate.ravel()[i])} 1/s)", i)
    elif good.size > 1:
        i = good[np.argmax(settle[good])]
        add("worst", "worst: the latest settled", f"every run converged; settled last ({fmt(settle[i])} s)", i)
    order = [d for d in dims if d != SAMPLE and is_gain(key_of(ds, d))] + [
        d for d in dims if d != SAMPLE and not is_gain(key_of(ds, d))]  # fmt: skip
    crossings = []  # (dim, lower position, upper position): neighbours along dim, one converged and one not
    for d in order:
        j = dims.index(d)
        a = np.moveaxis(conv & ok, j, -1)
        both = np.moveaxis(ok, j, -1)
        change = (a[..., :-1] != a[..., 1:]) & both[..., :-1] & both[..., 1:]
        hits = np.argwhere(change)
        hits = hits[np.argsort(np.abs(np.arange(len(hits)) - (len(hits) - 1) / 2), kind="stable")]  # middle first
        for h in hits:
            lo = tuple(int(x) for x in np.insert(h[:-1], j, h[-1]))
            crossings.append((d, lo, lo[:j] + (lo[j] + 1,) + lo[j + 1 :]))
    taken = {p["pos_t"] for p in picks}
    fresh = [c for c in crossings if c[1] not in taken and c[2] not in taken]  # show new rollouts where there are
    if crossings:
        d, *ends = (fresh or crossings)[0]
        j, k = dims.index(d), key_of(ds, d)
        for pos in ends:
            c = bool(conv[pos])
            add(f"boundary_{'converged' if c else 'not_converged'}",
                f"at the empirical boundary along {k}: {'converged' if c else 'not converged'}",
                f"{outcome_label(int(codes[pos]), names)} at {k} = {fmt(ds[d].values[pos[j]])}, its neighbour "
                f"along {k} {'does not' if c else 'does'} converge", np.ravel_multi_index(pos, conv.shape))  # fmt: skip
    for p in picks:
        p.pop("pos_t")
    return picks[:max_picks]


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
    rel, name = is_relative(ds, key), key_of(ds, key)
    if rel and key not in baselines:
        if boundaries(name, system, mode, k_max):
            return [], [f"{name} is relative and its baseline is unknown: its theoretical boundary is not drawn"]
        return [], []
    return boundaries(name, system, mode, k_max, baselines.get(key) if rel else None), []


# --- figures --------------------------------------------------------------------------------------
@dataclasses.dataclass
class FigureItem:
    """One figure of the report: ``name`` (PNG file name, relative to the report directory), ``title``, ``fig``
    and ``caption``; or, with ``fig`` None, ``png``: the bytes of a figure drawn elsewhere."""

    name: str
    title: str
    fig: Figure | None
    caption: str
    png: bytes | None = None  # an image drawn elsewhere (fig None): a re-run rollout's, already on disk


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
    others.sort(key=lambda d: not is_limit(key_of(ds, d)))  # limits next to unlimited: a limit axis facets first
    notes = [f"{key_of(ds, d)} fixed at its first value {fmt(ds[d].values[0])}" for d in others[1:]]
    base = {d: 0 for d in others[1:]}
    if not others:
        return [(base, "")], notes
    facet = others[0]
    n = ds.sizes[facet]
    m = min(n, MAX_FACETS)
    if n > m:
        notes.insert(0, f"small multiples over the first {m} of {n} values of {key_of(ds, facet)}")
    return [({**base, facet: i}, f"{key_of(ds, facet)} = {fmt(ds[facet].values[i])}") for i in range(m)], notes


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
    labels = [tick_label(x) for x in v]
    if which == "x":  # side by side: label every k-th tick where all would not fit (about 13 digits per inch)
        width_in = ax.get_position().width * ax.get_figure().get_figwidth()
        need = sum(len(t) + 2 for t in labels)
        k = max(1, math.ceil(need / max(0.75 * 13 * width_in, 1.0)))
        labels = [t if i % k == 0 else "" for i, t in enumerate(labels)]
    axis.set_ticks(positions(v, log), labels=labels)
    if log:
        axis.set_minor_locator(NullLocator())


FRENET_STYLE = dict(color="k", ls="--", lw=1.8)
RADIUS_KEY = "path.platform.radius"


def _draw_frenet_bound(ax, ds, xdim: str, ydim: str, sel: dict, xe, ye):
    """Draw the Frenet validity bound of the platform's start, 1 - c l = 0, on an ROA map; its legend label, or None.

    On a circle (the store's ``paths`` attribute) over ``init.l`` and the radius it is l = 1/c = +R (direction ccw:
    the left normal points inwards) or -R (cw), exactly; with the radius fixed (or a facet), a line at that l.
    Otherwise the zero contour of the stored ``start_margin`` (each run's requested 1 - c(s) l), where it changes
    sign on the map. ``xdim``, ``ydim`` and ``sel``'s names are the store's dimensions (:func:`key_of`).
    """
    info = path_info(ds)
    kx, ky = key_of(ds, xdim), key_of(ds, ydim)
    if info.get("kind") == "circle" and "init.l" in (kx, ky):
        sgn = 1.0 if info.get("direction", "ccw") == "ccw" else -1.0
        x_is_l = kx == "init.l"
        other, other_edges = (ydim, ye) if x_is_l else (xdim, xe)
        if key_of(ds, other) == RADIUS_KEY:
            lo, hi = float(min(other_edges)), float(max(other_edges))
            R = np.geomspace(lo, hi, 200) if lo > 0 and use_log(ds, other) else np.linspace(lo, hi, 200)
            ax.plot(*((sgn * R, R) if x_is_l else (R, sgn * R)), **FRENET_STYLE)
            return f"Frenet bound l = {'' if sgn > 0 else '-'}R (1 - c l = 0, c = {'' if sgn > 0 else '-'}1/R)"
        rdim = next((d for d in sel if key_of(ds, d) == RADIUS_KEY), None)
        radius = float(ds[rdim].values[sel[rdim]]) if rdim is not None else info.get("radius")
        if radius is None:
            return None
        (ax.axvline if x_is_l else ax.axhline)(sgn * radius, **FRENET_STYLE)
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
    kx, ky = key_of(ds, xdim), key_of(ds, ydim)
    fig.suptitle(_title(ds, f"Region of attraction: outcome over {kx} and {ky}"), fontsize=11)
    name = "roa_map.png"
    what = "initial-condition axes" if is_initial(kx) and is_initial(ky) else "axes"
    text = f"Outcome class of each rollout over the {what} {kx} (x) and {ky} (y); colours name the classes."
    if bounds:
        text += (" Dashed: the Frenet validity bound of the start, 1 - c l = 0; a start beyond it is outside the "
                 "Frenet chart of the path and is classed 'left Frenet validity'.")  # fmt: skip
    return FigureItem(name, f"Region of attraction over {kx} x {ky}", fig, _caption(text, notes))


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
        notes.append(
            f"drawn over the first two sampled keys {key_of(ds, keys[0])}, {key_of(ds, keys[1])} of {len(keys)}"
        )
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


# Why a cell has no rate, in the order checked (codes of the grey overlay drawn where the rate is NaN).
NO_RATE_REASONS = (
    ("started on the path", "#e8e8e8"),  # zero initial error: nothing to converge
    ("reached the floor before the tail", "#c8c8c8"),  # the error fell below the fit's floor before tail_start
    ("no rate fitted", "#ffffff"),  # fewer than 3 finite samples above the floor for any other reason
)


def _summary_cfg(ds) -> dict:
    try:
        cfg = json.loads(ds.attrs.get("summary_config", "{}"))
    except (TypeError, ValueError):
        cfg = {}
    return dict(dict(tol=1e-3, tail_start=0.5, log_floor=1e-12), **(cfg if isinstance(cfg, dict) else {}))


def no_rate_reason(ds, subsystem: str | None = None):
    """Per rollout (dims: :func:`run_dims`): why its ``subsystem`` rate is NaN, as a code into
    NO_RATE_REASONS (-1: it has a rate). None: the slower subsystem's (a rollout lacks it only when both lack
    theirs; the reason is the platform's when both agree, else "no rate fitted")."""
    floor = float(_summary_cfg(ds)["log_floor"])
    if subsystem is None:
        a, b = (no_rate_reason(ds, s) for s in SUBSYSTEM_NAMES)
        both = (a >= 0) & (b >= 0)
        return np.where(both, np.where(a == b, a, 2), -1)
    j = SUBSYSTEM_NAMES.index(subsystem)
    rate = np.asarray(ds["rate"].isel(subsystem=j).transpose(*run_dims(ds)).values, float)
    e0 = np.asarray(ds["initial_error"].isel(subsystem=j).transpose(*run_dims(ds)).values, float)
    e1 = np.asarray(ds["final_error"].isel(subsystem=j).transpose(*run_dims(ds)).values, float)
    code = np.where(e0 <= floor, 0, np.where(e1 <= floor, 1, 2))
    return np.where(np.isnan(rate), code, -1)


def _cell_reason(codes: np.ndarray, axes: tuple) -> np.ndarray:
    """One code per cell over ``axes``: -1 if any run has a rate, the common reason if all agree, else 2."""
    if not axes:
        return codes
    lo, hi = codes.min(axis=axes), codes.max(axis=axes)
    return np.where(hi < 0, -1, np.where(lo < 0, -1, np.where(lo == hi, lo, 2)))


def uniform_value(values, rel_tol: float = RATE_REL_TOL):
    """(median, spread) when the finite ``values`` spread (max - min) by at most ``rel_tol`` x |median|; else
    None. A map of such values is noise around one number: it is said in words, not in colours."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return None
    med, spread = float(np.median(v)), float(v.max() - v.min())
    return (med, spread) if spread <= rel_tol * abs(med) else None


def uniform_text(uniform, else_: bool = False) -> str:
    """ "0.1127 1/s everywhere (spread < 1e-05)" for :func:`uniform_value`'s (median, spread)."""
    med, spread = uniform
    bound = "no spread" if spread == 0 else f"spread < {10 ** math.ceil(math.log10(spread)):.0e}"
    return f"{fmt(med)} 1/s everywhere{' else' if else_ else ''} ({bound})"


def rate_map(ds, xdim: str, ydim: str, k_max: float, baselines: dict, subsystem: str | None = None) -> FigureItem:
    """Heatmap of a convergence rate over two grid axes, boundaries drawn: ``subsystem`` "platform" or "arm"
    (each its own; a sweep over a platform gain must not show the slower arm's flat rate), None: the slower.

    Cells without a rate say why (grey: started on the path, or the error reached the fit's floor before the
    tail); a map whose values differ by less than RATE_REL_TOL of their value is written as one number."""
    import matplotlib as mpl
    from matplotlib.ticker import ScalarFormatter

    m = run_metrics(ds)
    var = "rate" if subsystem is None else f"rate_{subsystem}"
    what = "the slower subsystem (min over platform, arm)" if subsystem is None else f"the {subsystem}"
    panels, notes = facet_layout(ds, (xdim, ydim))
    fig, axes = new_figure(len(panels))
    xlog, ylog = use_log(ds, xdim), use_log(ds, ydim)
    xv, yv = np.asarray(ds[xdim].values, float), np.asarray(ds[ydim].values, float)
    xe, ye = _edges(xv, xlog), _edges(yv, ylog)
    xp, yp = positions(xv, xlog), positions(yv, ylog)
    reasons_all = no_rate_reason(ds, subsystem)
    dims = run_dims(ds)
    cells, marks, reasons = [], [], []
    for sel, _ in panels:
        sub = m.isel(sel)
        extra = [d for d in sub[var].dims if d not in (xdim, ydim)]
        rate = sub[var].median(extra, skipna=True) if extra else sub[var]
        conv = sub["converged"].all(extra) if extra else sub["converged"]
        cells.append(np.asarray(rate.transpose(ydim, xdim).values, float))
        marks.append(~np.asarray(conv.transpose(ydim, xdim).values, bool))
        codes = reasons_all[tuple(sel.get(d, slice(None)) for d in dims)]  # isel of the panel, dims kept in order
        kept = [d for d in dims if d not in sel]
        codes = np.moveaxis(codes, [kept.index(ydim), kept.index(xdim)], [0, 1])
        reasons.append(_cell_reason(codes, tuple(range(2, codes.ndim))))
    flat = np.concatenate([c.ravel() for c in cells])
    uniform = uniform_value(flat)
    norm, cmap_name = _rate_norm(flat)
    if uniform is not None:
        norm = None
    cmap = mpl.colormaps[cmap_name].with_extremes(bad="white")
    grey = ListedColormap([c for _, c in NO_RATE_REASONS])
    gnorm = BoundaryNorm(np.arange(-0.5, len(NO_RATE_REASONS) + 0.5), grey.N)
    bx, bnote = axis_boundaries(ds, xdim, k_max, baselines)
    by, bnote2 = axis_boundaries(ds, ydim, k_max, baselines)
    notes += bnote + bnote2
    outside, legend = [], {}
    mesh = None
    used_reasons = set()
    for ax, (_, label), c, mk, rs in zip(axes, panels, cells, marks, reasons, strict=True):
        if uniform is None and norm is not None:
            mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(c), cmap=cmap, norm=norm, edgecolors="0.85",
                                 linewidth=0.3)  # fmt: skip
        elif uniform is not None:
            ax.pcolormesh(xe, ye, np.ma.masked_invalid(np.zeros_like(c)), cmap=ListedColormap(["#cfe8cf"]),
                          edgecolors="0.85", linewidth=0.3)  # fmt: skip
            ax.set_title(uniform_text(uniform, else_=bool((rs >= 0).any())), fontsize=10)
        if (rs >= 0).any():
            ax.pcolormesh(xe, ye, np.ma.masked_less(rs, 0), cmap=grey, norm=gnorm, edgecolors="0.85", linewidth=0.3)
            used_reasons |= set(np.unique(rs[rs >= 0]).tolist())
        if (rs >= 0).all():
            only = sorted(set(rs.ravel().tolist()))
            ax.text(0.5, 0.5, "no rate in any cell:\n" + "\n".join(NO_RATE_REASONS[k][0] for k in only),
                    transform=ax.transAxes, ha="center", va="center", fontsize=11,
                    bbox=dict(facecolor="white", alpha=0.85, edgecolor="0.6"))  # fmt: skip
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
        if c.size <= ANNOTATE_CELLS:
            for (iy, ix), val in np.ndenumerate(c):
                if math.isfinite(val) and norm is not None and uniform is None:
                    r, g, b, _ = cmap(norm(val))
                    ink = "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "0.1"
                    ax.annotate(fmt(val, 2), (xp[ix], yp[iy]), xytext=(0, 9), textcoords="offset points",
                                ha="center", va="center", fontsize=7, color=ink)  # fmt: skip
                elif rs[iy, ix] in (0, 1) and not (rs >= 0).all():
                    ax.annotate(("on path", "floor")[rs[iy, ix]], (xp[ix], yp[iy]), xytext=(0, 9), fontsize=7,
                                textcoords="offset points", ha="center", va="center", color="0.2")  # fmt: skip
        h1, o1 = _draw_boundaries(ax, bx, vertical=True, lim=(xp.min(), xp.max()))
        h2, o2 = _draw_boundaries(ax, by, vertical=False, lim=(yp.min(), yp.max()), style0=len(bx))
        outside += o1 + o2
        handles += h1 + h2
        ax.set_xlabel(axis_label(ds, xdim))
        ax.set_ylabel(axis_label(ds, ydim))
        if label:
            ax.set_title(f"{label}\n{ax.get_title()}" if ax.get_title() else label, fontsize=10)
        for h in handles:
            legend.setdefault(h.get_label(), h)
    cfg = _summary_cfg(ds)
    for k in sorted(used_reasons):
        text = NO_RATE_REASONS[k][0]
        if k == 1:
            tail = fmt(cfg["tail_start"] * float(ds.attrs.get("t_final", 1.0)))
            text += f" (error <= {fmt(cfg['log_floor'])} before the fit's tail from t = {tail} s)"
        legend.setdefault(text, Patch(facecolor=NO_RATE_REASONS[k][1], edgecolor="0.5", lw=0.5, label=text))
    if legend:
        wide = max(len(k) for k in legend) > 40  # two long entries side by side run off the figure
        fig.legend(handles=list(legend.values()), loc="outside lower center", fontsize=8,
                   ncols=1 if wide else min(len(legend), 2))  # fmt: skip
    if mesh is not None and norm is not None:
        cb = fig.colorbar(mesh, ax=axes, label=f"convergence rate, {subsystem or 'slower subsystem'} [1/s]", shrink=0.9)
        fmtr = ScalarFormatter(useOffset=False)  # an offset label ("1e-6+1.127e-1") hides what the colours mean
        cb.ax.yaxis.set_major_formatter(fmtr)
    notes += _outside_note(dict.fromkeys(outside))
    if uniform is not None:
        notes.insert(0, f"{uniform_text(uniform)} in every cell with a rate: the spread {fmt(uniform[1], 2)} is below "
                        f"{RATE_REL_TOL:g} of the value (rounding of the fit, not structure), so no colour scale "
                        "is drawn")  # fmt: skip
    reduce_note = ""
    if SAMPLE in ds.dims:
        reduce_note = f" Each cell is the median over its {ds.sizes[SAMPLE]} samples."
    kx, ky = key_of(ds, xdim), key_of(ds, ydim)
    fig.suptitle(_title(ds, f"Convergence rate of {what}"), fontsize=11)
    text = (f"Exponential convergence rate (1/s) of {what} over {kx} (x) and {ky} (y); grey cells say why a cell "
            f"has no rate; x: not every run of the cell converged; black lines: the theoretical"
            f" sufficient-condition boundaries where an axis is one of those gains.{reduce_note}")  # fmt: skip
    name = "rate_map.png" if subsystem is None else f"rate_map_{subsystem}.png"
    title = f"Convergence rate{'' if subsystem is None else ' of the ' + subsystem} over {kx} x {ky}"
    return FigureItem(name, title, fig, _caption(text, notes))


LINE_PANELS = (
    ("rate", "convergence rate [1/s]"),
    ("settling", "settling time [s]"),
    ("torque", "peak input max |tau| [N m]"),
)


def _band(v, has_rows=None):
    """Median and 10-90 % quantiles along axis 1, NaN where a row has no finite value."""
    fin = np.isfinite(v)
    has = fin.any(axis=1)
    med = np.full(v.shape[0], np.nan)
    q10, q90 = med.copy(), med.copy()
    if has.any():
        med[has] = np.nanmedian(v[has], axis=1)
        q10[has], q90[has] = np.nanquantile(v[has], [0.1, 0.9], axis=1)
    return med, q10, q90, has


def line_plot(ds, dim: str, k_max: float, baselines: dict) -> FigureItem:
    """Median and 10-90 % band over all other dims against one grid axis, the platform and the arm apart;
    converged fraction below."""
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
    kinematic = str(ds.attrs.get("mode")) == "kinematic"
    split = "rate_platform" in m
    reasons = {s_: no_rate_reason(ds, s_) for s_ in SUBSYSTEM_NAMES} if split else {}
    for ax, (key, ylabel) in zip(axes[: len(panels)], panels, strict=True):
        series = [(key, None, "C0")]
        if split and key in ("rate", "settling"):
            series = [(f"{key}_{s_}", s_, f"C{j}") for j, s_ in enumerate(SUBSYSTEM_NAMES)]
        drawn = False
        for var, sub_name, color in series:
            v = np.asarray(m[var].transpose(dim, *rest).values, float).reshape(len(x), -1)
            v = np.where(unresolved, np.nan, v)
            med, q10, q90, has = _band(v)
            if key == "torque" and kinematic:
                break
            if not has.any():
                if sub_name is not None and key == "rate":
                    r = np.moveaxis(reasons[sub_name], run_dims(ds).index(dim), 0).reshape(len(x), -1)
                    why = sorted({NO_RATE_REASONS[k][0] for k in np.unique(r[r >= 0]).tolist()})
                    notes.append(f"no {sub_name} rate in any run: {', '.join(why) or 'no rate fitted'}")
                continue
            lab = "" if sub_name is None else f"{sub_name} "
            if n_per > 1:
                ax.fill_between(x, q10, q90, color=color, alpha=0.2, lw=0, label=f"{lab}10-90 % of runs")
            ax.plot(x, med, "o-", color=color, lw=1.6, ms=4, label=f"{lab}median" if n_per > 1 else f"{lab}value")
            drawn = True
            if key == "torque":
                pos = v[np.isfinite(v)]
                if pos.size and np.all(pos > 0) and pos.max() / pos.min() >= 1e3:
                    ax.set_yscale("log")
        if key == "torque" and kinematic:
            ax.text(0.5, 0.5, "peak input: n/a\n(kinematic mode: no torques computed)", transform=ax.transAxes,
                    ha="center", va="center", color="0.4")  # fmt: skip
            ax.set_axis_off()
            continue
        elif not drawn:
            ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center", va="center", color="0.4")
        elif len(series) > 1:
            ax.legend(fontsize=7, loc="best")
        ax.set_ylabel(ylabel, fontsize=9)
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
    handles = list(h)
    if handles:
        fig.legend(handles=handles, loc="outside lower center", fontsize=8, ncols=min(len(handles), 3))
    notes += _outside_note(dict.fromkeys(outside + o))
    rest_keys = [key_of(ds, d) for d in rest]
    over = f"median and 10-90 % band over the {n_per} runs per value ({', '.join(rest_keys)})"
    if not rest:
        over = "one run per value"
    k = key_of(ds, dim)
    fig.suptitle(_title(ds, f"Metrics against {k}"), fontsize=11)
    extra = [label.split(",")[0].split(" [")[0] for key, label in panels[len(LINE_PANELS) :]]
    text = (
        f"Convergence rate and settling time of the platform and of the arm, peak input"
        f"{''.join(', ' + e for e in extra)} and converged fraction against {k}: {over}; all runs, converged or "
        "not; dashed black: theoretical boundary where it applies."
    )
    return FigureItem(f"line_{safe_name(dim)}.png", f"Metrics against {k}", fig, _caption(text, notes))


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
    "rate_map", "line_plot", "pareto_plot", "representative_runs", "key_of", "uniform_value", "no_rate_reason",
    "limit_rows", "nice_levels",
]  # fmt: skip
