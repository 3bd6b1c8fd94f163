"""Sweep specifications: TOML files in ``sweeps/``, validated before any compute.

Format (every key optional unless marked)::

    description = "what question this sweep answers"

    [sweep]
    system = "nhnh"            # required: "nhh" or "nhnh"
    mode = "dynamic"           # or "kinematic"
    scenario = "paper"
    t_final = 20.0             # seconds
    dt = "auto"                # "auto" (the default): per rollout from its stiffness (below), or a fixed
                               # largest RK4 step in seconds (recorded; for a deliberate fixed step)
    dt_max = 1e-2              # with dt = "auto": the largest step; classes are dt_max / 2^k
    dt_safety = 0.7            # with dt = "auto": aim at |lambda dt| <= dt_safety * 2.78
    chunk_size = 256           # rollouts per compiled batch (clipped, with a note, to the number of runs)
    coriolis = "christoffel"   # or "alternative"
    correction = true          # the dynamic controller adds C_K
    dtype = "float64"          # or "float32"
    frenet_tol = 0.0           # 1 - c l at or below this counts as leaving Frenet validity
    singular_tol = 1e-6        # rcond of K_l or J below this counts as singular
    rhs = "generated"          # the generated closed form (default), or "reference": the autodiff rhs

    [summary]                  # jaxmm.summaries.SummaryConfig fields
    tol = 1e-3
    tail_start = 0.5

    [path.platform]            # optional: the platform's desired path (default: the scenario's line)
    kind = "circle"            # line | circle | ellipse | sinusoid (jaxmm.paths.PLANAR_KINDS)
    center = [0.0, 0.0]        # the kind's numbers (unset ones: its defaults); see README "Paths"
    radius = 5.0
    direction = "ccw"          # circle, ellipse: "ccw" (curvature > 0) or "cw"
    [path.arm]                 # optional: the arm's path; (nh,nh): the same planar kinds, in the X_b Z_b
    kind = "circle"            # plane; (nh,h): line | circle in space (jaxmm.paths.SPATIAL_KINDS), and
    radius = 0.2               # s_max, the end of the path

    [set]                      # fixed overrides, the CLI's --set keys
    "gains.K1" = 50
    "plant.tau_max" = 20.0     # actuator limits: one number (every input) or one per input
    "noise.sigma.th3" = 1e-3   # measurement noise (standard deviation) on one coordinate of q or zeta
    "noise.seed" = 0

    [[axis]]                   # one grid axis per table; axes combine as a full grid
    key = "gains.K2"           # any --set key: gains.*, x0.*, init.*, plant.*, nominal.*, params.*,
                               # path.PART.PARAM (path.platform.radius, path.platform.center_2), noise.*,
                               # plant.tau_max.NAME (its values may include inf: no limit)
    log = [1.0, 1000.0, 13]    # exactly one of: lin = [lo, hi, n], log = [lo, hi, n], values = [...]
    relative = false           # true: values multiply the baseline value (mismatch factors)

    [montecarlo]               # optional: seeded uniform samples over a box, one "sample" dimension
    samples = 500
    seed = 0
    [montecarlo.box]
    "init.l" = [-1.0, 1.0]
    "init.theta_err" = [-3.0, 3.0]

The runs are the C-order product of the grid axes (in file order) and, last,
the Monte-Carlo samples. Every problem raises InputError naming the file and
the key; an axis (or box) over a physical parameter that must be positive
(a mass, inertia, length, the wheel radius or half track) is refused if any of
its values is not. Axis values are materialised on first use
(:attr:`Axis.values`), so a huge axis is refused by the size checks
(:mod:`jaxmm.studies.sweep.budget`) before it costs memory. A path's kind and
direction are fixed for the whole sweep (they are part of the compiled
configuration); its numbers, the actuator limits and the noise levels and seed
may be swept like any other value. ``noise.seed`` is each rollout's own: fixed
in ``[set]``, every run sees the same noise sequence (common random numbers);
on an axis (``values = [0, 1, 2, 3]``) each value is one realisation.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import tomllib
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...fields import RHS_CHOICES
from ...keys import parse_key
from ...models.lagrange import CORIOLIS_FACTORIZATIONS
from ...scenarios import (
    SCENARIOS,
    Scenario,
    apply_overrides,
    batch_overrides,
    get_value,
    path_kinds,
    scenario,
    set_path,
    task_keys,
)
from ...summaries import SummaryConfig
from ...systems import MODES, SYSTEMS, get_system
from ...systems.base import SEED_LIMIT

TOP_KEYS = {"description", "sweep", "summary", "set", "axis", "montecarlo", "path"}
SWEEP_KEYS = {"system", "mode", "scenario", "t_final", "dt", "chunk_size", "coriolis", "correction", "dtype",
              "frenet_tol", "singular_tol", "dt_max", "dt_safety", "rhs"}  # fmt: skip
AXIS_KEYS = {"key", "lin", "log", "values", "relative"}
MC_KEYS = {"samples", "seed", "box"}
SAMPLE_DIM = "sample"


@dataclasses.dataclass(frozen=True)
class Axis:
    """One grid axis: ``values`` are the coordinates (factors when ``relative``).

    ``source`` is what the file gave: (lo, hi, n) for ``lin``/``log``, the list for ``values``; the values are
    computed from it on first use (``size`` and ``bounds`` need no array).
    """

    key: str
    source: tuple
    scale: str  # "lin", "log" or "list"
    relative: bool = False

    @property
    def size(self) -> int:
        return int(self.source[2]) if self.scale in ("lin", "log") else len(self.source)

    @property
    def bounds(self) -> tuple[float, float]:
        """(smallest, largest) value (factors when relative)."""
        vals = self.source[:2] if self.scale in ("lin", "log") and self.size > 1 else (
            self.source[:1] if self.scale in ("lin", "log") else self.source)  # fmt: skip
        return float(min(vals)), float(max(vals))

    @functools.cached_property
    def values(self) -> np.ndarray:
        if self.scale == "lin":
            return np.linspace(*self.source[:2], self.source[2])
        if self.scale == "log":
            return np.geomspace(*self.source[:2], self.source[2])
        return np.array(self.source, dtype=float)


@dataclasses.dataclass(frozen=True)
class MonteCarlo:
    """Seeded uniform samples over a box of override keys."""

    samples: int
    seed: int
    box: dict  # key -> (lo, hi)

    def draw(self) -> dict[str, np.ndarray]:
        """key -> (samples,) values; the same for the same seed."""
        rng = np.random.default_rng(self.seed)
        u = rng.random((self.samples, len(self.box)))
        return {k: lo + (hi - lo) * u[:, j] for j, (k, (lo, hi)) in enumerate(self.box.items())}


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep. ``text`` is the file's content, stored with the results."""

    system: str
    mode: str = "dynamic"
    scenario: str = "paper"
    t_final: float = 20.0
    dt: float | str = "auto"  # "auto", or a fixed largest step in seconds
    dt_max: float = 1e-2
    dt_safety: float = 0.7
    chunk_size: int = 256
    coriolis: str = "christoffel"
    correction: bool = True
    dtype: str = "float64"
    frenet_tol: float = 0.0
    singular_tol: float = 1e-6
    rhs: str = "generated"
    summary: SummaryConfig = SummaryConfig()
    fixed: dict = dataclasses.field(default_factory=dict)
    paths: dict = dataclasses.field(default_factory=dict)  # part -> its [path.PART] table
    axes: tuple = ()
    montecarlo: MonteCarlo | None = None
    description: str = ""
    text: str = ""
    path: str | None = None
    notes: tuple = ()  # what validation adjusted and the user should hear (a clipped chunk_size)

    # --- layout of the runs ------------------------------------------------------
    @property
    def dims(self) -> tuple[str, ...]:
        return tuple(a.key for a in self.axes) + ((SAMPLE_DIM,) if self.montecarlo else ())

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(a.size for a in self.axes) + ((self.montecarlo.samples,) if self.montecarlo else ())

    @property
    def n_runs(self) -> int:
        return math.prod(self.shape)

    @property
    def n_chunks(self) -> int:
        return -(-self.n_runs // self.chunk_size)

    def chunk_slice(self, i: int) -> slice:
        return slice(i * self.chunk_size, min((i + 1) * self.chunk_size, self.n_runs))

    def samples(self) -> dict[str, np.ndarray]:
        return self.montecarlo.draw() if self.montecarlo else {}

    def coords(self) -> dict[str, np.ndarray]:
        """Dimension coordinates (axis values; the sample index)."""
        out = {a.key: np.asarray(a.values) for a in self.axes}
        if self.montecarlo:
            out[SAMPLE_DIM] = np.arange(self.montecarlo.samples)
        return out

    def baseline(self) -> Scenario:
        """The scenario with the ``[path.*]`` tables and the fixed ``[set]`` overrides applied."""
        sc = scenario(self.system, self.scenario)
        for part, table in self.paths.items():
            sc = set_path(sc, self.system, part, table, where=f"{self._where()}[path.{part}] ")
        return apply_overrides(sc, self.system, self.fixed)

    @property
    def swept_keys(self) -> list[str]:
        return [a.key for a in self.axes] + (list(self.montecarlo.box) if self.montecarlo else [])

    @property
    def task_varies(self) -> bool:
        """Whether runs differ in their task (a path number, the noise, a start requested in Frenet coordinates or
        a pose replacing it): then every run carries its own, batched."""
        return task_keys(self.swept_keys)

    def _baseline_value(self, base: Scenario, key: str) -> float:
        """The baseline value a relative axis's factors multiply (InputError naming the axis otherwise)."""
        try:
            if key.startswith("init."):
                raise InputError("a Frenet coordinate of the start has no baseline to multiply")
            v = get_value(base, self.system, key)
            if not math.isfinite(v):
                raise InputError(f"its baseline is {v} (no limit)")
            return v
        except InputError as exc:
            raise InputError(f"relative = true needs a scalar gain, state or "
                             f"parameter key with a finite baseline ({exc})") from None  # fmt: skip

    def overrides(self, index: int, _cache=None) -> dict[str, float]:
        """Absolute override values of run ``index`` (flat, C order over ``dims``)."""
        base, samples = _cache if _cache else (self.baseline(), self.samples())
        pos = np.unravel_index(index, self.shape)
        out = {}
        for a, i in zip(self.axes, pos, strict=False):
            v = float(a.values[i])
            out[a.key] = v * self._baseline_value(base, a.key) if a.relative else v
        if self.montecarlo:
            for k, vals in samples.items():
                out[k] = float(vals[pos[-1]])
        return out

    def columns(self, indices, _cache=None) -> dict[str, np.ndarray]:
        """{key: (len(indices),) absolute values} of the runs ``indices``: :meth:`overrides`, run by run, as arrays."""
        base, samples = _cache if _cache else (self.baseline(), self.samples())
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        pos = np.unravel_index(idx, self.shape)
        out = {}
        for a, p in zip(self.axes, pos, strict=False):
            v = np.asarray(a.values, dtype=float)[p]
            out[a.key] = v * self._baseline_value(base, a.key) if a.relative else v
        if self.montecarlo:
            for k, vals in samples.items():
                out[k] = np.asarray(vals, dtype=float)[pos[-1]]
        return out

    def batch(self, indices) -> dict:
        """Batched Simulator.run arguments for the runs ``indices`` (the baseline with each run's overrides)."""
        base = self.baseline()
        return batch_overrides(base, self.system, self.columns(indices, (base, self.samples())))

    def condition_violations(self, limit: int = 1024) -> dict[str, int] | None:
        """The sufficient gain conditions (:mod:`jaxmm.systems.theory`) the sweep's gains violate, before any run:
        condition text -> number of rollouts violating it (only the violated ones).

        Counted over the grid of the gain axes (the other axes multiply the count); a gain swept by the
        Monte-Carlo box counts a grid point as violating if a corner of the box does (an upper bound). K2 >
        Kmax^2/2 needs each rollout's own Kmax, known only after it ran (the store's ``conditions_violated``),
        so it is not judged here. None when the gain grid has more than ``limit`` points (not enumerated).
        """
        from ...systems.theory import violated

        base = self.baseline()
        axes = [a for a in self.axes if parse_key(a.key).group == "gains"]
        box = {k: v for k, v in (self.montecarlo.box.items() if self.montecarlo else ()) if k.startswith("gains.")}
        n_grid = math.prod(a.size for a in axes)
        if n_grid * 2 ** len(box) > limit:
            return None
        scales = [self._baseline_value(base, a.key) if a.relative else 1.0 for a in axes]
        corners = [dict(zip(box, c, strict=True)) for c in itertools.product(*box.values())]
        counts: dict[str, int] = {}
        for point in itertools.product(*(a.values for a in axes)):
            grid = {a.key: float(v) * f for a, v, f in zip(axes, point, scales, strict=True)}
            texts = set()
            for corner in corners:
                gains = apply_overrides(base, self.system, {**grid, **corner}).gains
                texts.update(violated(self.system, self.mode, gains))
            for t in texts:
                counts[t] = counts.get(t, 0) + self.n_runs // n_grid
        return counts

    def _where(self) -> str:
        return f"{self.path}: " if self.path else ""


# --- parsing and validation -----------------------------------------------------------


def _err(where, msg):
    raise InputError(f"{where}{msg}")


def _check_keys(where, section, table, allowed):
    if not isinstance(table, dict):
        _err(where, f"[{section}] must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        _err(where, f"unknown key {unknown[0]!r} in [{section}]; expected one of {sorted(allowed)}")


def _number(where, name, v, *, positive=False, integer=False):
    ok = isinstance(v, int if integer else (int, float)) and not isinstance(v, bool)
    if not ok or (not integer and not math.isfinite(v)):
        _err(where, f"{name} must be {'an integer' if integer else 'a finite number'}, got {v!r}")
    if positive and v <= 0:
        _err(where, f"{name} must be positive, got {v!r}")
    return v


def _choice(where, name, v, choices):
    if v not in choices:
        _err(where, f"{name} = {v!r}: expected one of {list(choices)}")
    return v


def _axis(where, i, tbl) -> Axis:
    name = f"[[axis]] #{i + 1}"
    _check_keys(where, f"axis #{i + 1}", tbl, AXIS_KEYS)
    key = tbl.get("key")
    if not isinstance(key, str) or not key:
        _err(where, f"{name}: 'key' (a string such as \"gains.K2\") is required")
    name = f"{name} ({key})"
    given = [k for k in ("lin", "log", "values") if k in tbl]
    if len(given) != 1:
        _err(where, f"{name}: give exactly one of lin = [lo, hi, n], log = [lo, hi, n], values = [...]")
    kind = given[0]
    spec = tbl[kind]
    if kind == "values":
        if not isinstance(spec, list) or not spec:
            _err(where, f"{name}: values must be a non-empty list of numbers, got {spec!r}")
        try:
            limit = parse_key(key).name == "tau_max"
        except InputError:
            limit = False  # an unknown key: named in the message of _validate_keys
        # a torque limit may be +inf: no limit (the unlimited runs beside the limited ones)
        ok = lambda v: limit and isinstance(v, float) and v == math.inf  # noqa: E731
        source = tuple(v if ok(v) else float(_number(where, f"{name} values", v)) for v in spec)
        scale = "list"
    else:
        if not isinstance(spec, list) or len(spec) != 3:
            _err(where, f"{name}: {kind} must be [lo, hi, n], got {spec!r}")
        lo = _number(where, f"{name} {kind}[0]", spec[0])
        hi = _number(where, f"{name} {kind}[1]", spec[1])
        n = _number(where, f"{name} {kind}[2] (the number of values)", spec[2], integer=True)
        if n < 1:
            _err(where, f"{name}: empty range, {kind} asks for {n} values")
        if n > 1 and lo == hi:
            _err(where, f"{name}: empty range, lo == hi == {lo} with {n} values")
        if kind == "log" and (lo <= 0 or hi <= 0):
            _err(where, f"{name}: log range needs positive bounds, got [{lo}, {hi}]")
        source, scale = (float(lo), float(hi), int(n)), kind
    rel = tbl.get("relative", False)
    if not isinstance(rel, bool):
        _err(where, f"{name}: relative must be true or false, got {rel!r}")
    return Axis(key=key, source=source, scale=scale, relative=rel)


def parse_spec(text: str, path: str | None = None) -> SweepSpec:
    """Parse and validate a sweep spec; raises InputError naming the file and key."""
    where = f"{path}: " if path else ""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        _err(where, f"not valid TOML: {exc}")
    _check_keys(where, "top level", doc, TOP_KEYS)
    sw = doc.get("sweep")
    if sw is None:
        _err(where, 'missing [sweep] table (it needs at least system = "nhh" or "nhnh")')
    _check_keys(where, "sweep", sw, SWEEP_KEYS)
    if "system" not in sw:
        _err(where, '[sweep] system is required: "nhh" or "nhnh"')
    kw = dict(system=_choice(where, "[sweep] system", sw["system"], sorted(SYSTEMS)))
    if "mode" in sw:
        kw["mode"] = _choice(where, "[sweep] mode", sw["mode"], MODES)
    if "scenario" in sw:
        kw["scenario"] = _choice(where, "[sweep] scenario", sw["scenario"], SCENARIOS)
    if "t_final" in sw:
        kw["t_final"] = float(_number(where, "[sweep] t_final", sw["t_final"], positive=True))
    if "dt" in sw:
        if sw["dt"] == "auto":
            kw["dt"] = "auto"
        elif isinstance(sw["dt"], str):
            _err(where, f'[sweep] dt must be a positive number of seconds or "auto", got {sw["dt"]!r}')
        else:
            kw["dt"] = float(_number(where, "[sweep] dt", sw["dt"], positive=True))
    for key in ("dt_max", "dt_safety"):
        if key in sw:
            kw[key] = float(_number(where, f"[sweep] {key}", sw[key], positive=True))
    if kw.get("dt_safety", 0.7) > 1.0:
        _err(where, f"[sweep] dt_safety must be in (0, 1], got {kw['dt_safety']!r}")
    if "chunk_size" in sw:
        kw["chunk_size"] = _number(where, "[sweep] chunk_size", sw["chunk_size"], positive=True, integer=True)
    if "coriolis" in sw:
        kw["coriolis"] = _choice(where, "[sweep] coriolis", sw["coriolis"], CORIOLIS_FACTORIZATIONS)
    if "fast" in sw:
        _err(
            where,
            "[sweep] fast: the generated right-hand side is now the default; remove the key "
            '(rhs = "reference" selects the autodiff reference)',
        )
    if "correction" in sw:
        if not isinstance(sw["correction"], bool):
            _err(where, f"[sweep] correction must be true or false, got {sw['correction']!r}")
        kw["correction"] = sw["correction"]
    if "rhs" in sw:
        kw["rhs"] = _choice(where, "[sweep] rhs", sw["rhs"], RHS_CHOICES)
    if "frenet_tol" in sw:
        kw["frenet_tol"] = float(_number(where, "[sweep] frenet_tol", sw["frenet_tol"]))
    if "singular_tol" in sw:
        kw["singular_tol"] = float(_number(where, "[sweep] singular_tol", sw["singular_tol"], positive=True))
    if "dtype" in sw:
        kw["dtype"] = _choice(where, "[sweep] dtype", sw["dtype"], ("float64", "float32"))

    summ = doc.get("summary", {})
    fields = {f.name for f in dataclasses.fields(SummaryConfig)}
    _check_keys(where, "summary", summ, fields)
    for k, v in summ.items():
        _number(where, f"[summary] {k}", v, positive=(k != "tail_start"))
    if not 0.0 <= summ.get("tail_start", 0.5) < 1.0:
        _err(where, f"[summary] tail_start must be in [0, 1), got {summ['tail_start']!r}")
    kw["summary"] = SummaryConfig(**{k: float(v) for k, v in summ.items()})

    fixed = doc.get("set", {})
    if not isinstance(fixed, dict):
        _err(where, '[set] must be a table of "KEY" = value')
    kw["fixed"] = dict(fixed)

    paths = doc.get("path", {})
    if not isinstance(paths, dict) or not all(isinstance(t, dict) for t in paths.values()):
        _err(where, '[path.PART] must be tables, e.g. [path.platform] with kind = "circle"')
    for part in paths:
        try:
            path_kinds(get_system(kw["system"]), part)
        except InputError as exc:
            _err(where, f"[path.{part}]: {exc}")
    kw["paths"] = {part: dict(t) for part, t in paths.items()}

    axes_raw = doc.get("axis", [])
    if not isinstance(axes_raw, list):
        _err(where, "axes are [[axis]] tables (an array of tables)")
    axes = tuple(_axis(where, i, t) for i, t in enumerate(axes_raw))
    kw["axes"] = axes

    mc = doc.get("montecarlo")
    if mc is not None:
        _check_keys(where, "montecarlo", mc, MC_KEYS)
        n = _number(where, "[montecarlo] samples", mc.get("samples"), positive=True, integer=True)
        seed = _number(where, "[montecarlo] seed", mc.get("seed", 0), integer=True)
        if seed < 0:
            _err(where, f"[montecarlo] seed must be a non-negative integer, got {seed!r}")
        box = mc.get("box")
        if not isinstance(box, dict) or not box:
            _err(where, '[montecarlo.box] must give at least one "KEY" = [lo, hi]')
        clean = {}
        for k, v in box.items():
            if not (isinstance(v, list) and len(v) == 2):
                _err(where, f"[montecarlo.box] {k!r}: expected [lo, hi], got {v!r}")
            lo, hi = (float(_number(where, f"[montecarlo.box] {k!r}", x)) for x in v)
            if not lo < hi:
                _err(where, f"[montecarlo.box] {k!r}: empty range [{lo}, {hi}] (need lo < hi)")
            clean[k] = (lo, hi)
        kw["montecarlo"] = MonteCarlo(samples=n, seed=seed, box=clean)

    keys = [a.key for a in axes] + (list(kw["montecarlo"].box) if mc is not None else [])
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        _err(where, f"key {dup[0]!r} is swept more than once")
    if not keys:
        _err(where, "nothing to sweep: give at least one [[axis]] or a [montecarlo] box")

    n_runs = math.prod(a.size for a in axes) * (kw["montecarlo"].samples if mc is not None else 1)
    chunk = kw.get("chunk_size", SweepSpec.chunk_size)
    if chunk > n_runs:  # a chunk is padded to chunk_size: larger than the sweep would only compute padding
        kw["chunk_size"] = n_runs
        kw["notes"] = (f"[sweep] chunk_size = {chunk} is more than the sweep's {n_runs} rollouts: clipped to "
                       f"{n_runs} (one chunk)",)  # fmt: skip
    spec = SweepSpec(description=str(doc.get("description", "")), text=text, path=path, **kw)
    _validate_keys(spec, where)
    return spec


def _validate_keys(spec: SweepSpec, where: str):
    """Every key must exist for the system, and every value it takes must be allowed (a positive mass, ...):
    try the smallest and the largest value of each axis and box on the baseline (no compute, no array of
    values: the checked constraints are bounds, so the extremes decide)."""
    system = get_system(spec.system)
    sc = scenario(system, spec.scenario)
    for part, table in spec.paths.items():
        try:
            sc = set_path(sc, system, part, table, where=f"[path.{part}] ")
        except InputError as exc:
            _err(where, str(exc))
    try:
        base = apply_overrides(sc, system, spec.fixed)
    except InputError as exc:
        _err(where, f"[set] {exc}")
    for a in spec.axes:
        try:
            scale = spec._baseline_value(base, a.key) if a.relative else 1.0
            # the bounds decide the checked constraints (a positive radius, mass or limit); a list's every value
            # and a seed axis's (whole numbers, not a bound) are checked one by one
            for v in _values_to_check(a):
                apply_overrides(base, system, {a.key: v * scale})
        except InputError as exc:
            _err(where, f"[[axis]] {a.key!r}: {exc}")
    if spec.montecarlo:
        for k, bounds in spec.montecarlo.box.items():
            try:
                for v in bounds:
                    apply_overrides(base, system, {k: v})
            except InputError as exc:
                _err(where, f"[montecarlo.box] {k!r}: {exc}")


def _values_to_check(a: Axis):
    """The values of axis ``a`` that :func:`_validate_keys` tries: its bounds, every value of a list, and every
    value of a noise seed axis (at most SEED_LIMIT: more could not all be distinct whole seeds)."""
    if a.scale == "list":
        return [float(v) for v in a.source]
    if parse_key(a.key).group == "noise" and parse_key(a.key).name == "seed":
        if a.size > SEED_LIMIT:
            raise InputError(f"{a.size} seeds: at most 2^24 distinct whole numbers 0 <= seed < 2^24")
        return [float(v) for v in a.values]
    return list(a.bounds)


def load_spec(path) -> SweepSpec:
    """Read and validate a sweep file; InputError if it is missing or invalid."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"sweep file not found: {p}" + (" (it is a directory)" if p.is_dir() else ""))
    return parse_spec(p.read_text(), str(p))
