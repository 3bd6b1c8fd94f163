"""The sweep result store: a zarr store written chunk by chunk, opened as an xarray Dataset.

Layout of an output directory::

    DIR/spec.toml        the sweep file as run (identity of the sweep)
    DIR/results.zarr     flat arrays over a "run" dimension, zarr-chunked like the sweep
    DIR/chunks/NNNNNN    marker of a finished chunk, written only after its data
    DIR/SHARDS           N, when the sweep runs as job-array shards (``--shard I/N``)
    DIR/COMPLETE         written only once every chunk marker exists

A chunk whose write was interrupted has no marker and is recomputed on
``--resume``; a store without ``COMPLETE`` is never read as complete.
:func:`open_results` reshapes the flat runs to the sweep's dimensions.

Several processes may write one store at once (Dask workers, job-array
shards): each chunk is one zarr chunk of every array (the zarr chunking is
the sweep's ``chunk_size``), so the writers of different chunks touch
different files, and only metadata written at creation is shared. Creation
itself is all-or-nothing: the skeleton is built in a sibling directory and
renamed onto DIR, so of several processes creating one store at once exactly
one succeeds and the others find its finished skeleton.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io import provenance
from ...io import write_text_atomic as atomic_write
from ...keys import parse_key
from ...outcomes import OUTCOMES, flag_attrs, outcome_attrs
from ...scenarios import path_summary
from ...summaries import METRICS, SUBSYSTEMS
from ...systems import get_system
from ...systems.theory import bit_texts
from .shard import describe_missing
from .spec import SAMPLE_DIM, SweepSpec, parse_spec

ZARR = "results.zarr"
SPEC = "spec.toml"
CHUNKS = "chunks"
COMPLETE = "COMPLETE"
SHARDS = "SHARDS"
RUN_DIM = "run"

# What the store holds per rollout: the summaries' metrics (jaxmm.summaries.METRICS), the step each ran at and the
# sufficient gain conditions each violates (jaxmm.studies.sweep.run.run_chunk): name -> (trailing dims, integer?,
# attributes). Everything the report reads is here or in the attributes.
VARIABLES = {name: (m.dims, m.integer, dict(units=m.units, long_name=m.long_name)) for name, m in METRICS.items()}
VARIABLES["dt"] = ((), False, dict(units="s", long_name="RK4 step the rollout ran at"))
VARIABLES["conditions_violated"] = ((), True, dict(units="1", long_name="sufficient gain conditions violated "
                                                   "(bitmask; K2 against the run's own sup ||K_l||)"))  # fmt: skip
VARIABLES["start_margin"] = (
    (),
    False,
    dict(
        units="1",
        long_name="1 - c l of the platform's start as requested "
        "in Frenet coordinates (init.*; inf: a pose); <= 0: outside the chart",
    ),
)
METRIC_DIMS = {name: v[0] for name, v in VARIABLES.items()}


class SweepStore:
    """A sweep's output directory (see the module docstring)."""

    def __init__(self, out_dir, spec: SweepSpec, rhs_kind: str | None = None):
        self.dir = Path(out_dir)
        self.spec = spec
        self.zarr_path = self.dir / ZARR
        self.rhs_kind = rhs_kind  # what computes the chunks ("generated (c)", ...), for the store's attributes

    # --- creation ------------------------------------------------------------------
    @classmethod
    def create_or_resume(cls, out_dir, spec: SweepSpec, *, resume: bool, dt_used: float, join: bool = False,
                         device: str | None = None, rhs_kind: str | None = None) -> SweepStore:  # fmt: skip
        """Create DIR's store for ``spec``, or reopen it.

        An existing store of the same spec is reopened with ``resume`` (its
        finished chunks are kept) or ``join`` (a job-array shard joining the
        store another shard created); without either it is refused, as is a
        store of another spec. ``device`` describes where the chunks are
        computed, for the provenance (default: this process's device); ``rhs_kind`` what
        evaluates the right-hand side (``Simulator.rhs_kind``).
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: exists and is not a directory")
        no_sweep = f"--out {out}: exists, is not empty and holds no sweep; choose an empty or new directory"
        if not (out / SPEC).exists():
            if out.exists() and any(out.iterdir()):
                raise InputError(no_sweep)
            if cls._create(out, spec, dt_used, device, rhs_kind):
                return cls(out, spec, rhs_kind)
            if not (out / SPEC).exists():  # lost the race, to something that is not a sweep
                raise InputError(no_sweep)
            join = True  # lost the race to another process creating this same store (shards starting together)
        if not (resume or join):
            raise InputError(f"--out {out}: already holds a sweep; pass --resume to continue it, or choose another")
        if (out / SPEC).read_text() != spec.text:
            raise InputError(f"--out {out}: holds a different sweep (its spec.toml differs from {spec.path})")
        store = cls(out, spec, rhs_kind)
        if not store.zarr_path.exists():
            store._init_zarr(dt_used, device)
        return store

    @classmethod
    def _create(cls, out: Path, spec: SweepSpec, dt_used: float, device: str | None, rhs_kind: str | None) -> bool:
        """Build the skeleton (chunks/, the zarr arrays, spec.toml) beside ``out`` and rename it onto ``out``.

        Returns False when another process got there first (``out`` no longer
        empty). Where the rename cannot be done (``out`` a mount point, say),
        the skeleton is built in place, spec.toml last: safe for one process.
        """
        out.absolute().parent.mkdir(parents=True, exist_ok=True)
        tmp = out.absolute().parent / f".{out.name}.creating-{uuid.uuid4().hex[:12]}"
        try:
            cls._build(tmp, spec, dt_used, device, rhs_kind)
            os.rename(tmp, out)  # atomic; replaces an empty directory, fails on a non-empty one
            return True
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                return False
            if not (out.is_dir() and not any(out.iterdir())):
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        cls._build(out, spec, dt_used, device, rhs_kind)
        return True

    @classmethod
    def _build(cls, d: Path, spec: SweepSpec, dt_used: float, device: str | None, rhs_kind: str | None):
        d.mkdir(parents=True, exist_ok=True)
        (d / CHUNKS).mkdir(exist_ok=True)
        cls(d, spec, rhs_kind)._init_zarr(dt_used, device)
        atomic_write(d / SPEC, spec.text)  # last: marks the directory as this sweep's

    @classmethod
    def open(cls, out_dir) -> SweepStore:
        """The store in ``out_dir`` with the spec it holds; InputError when there is none."""
        out = Path(out_dir)
        if not (out / SPEC).is_file():
            raise InputError(f"{out}: no sweep here (no {SPEC}); run `jaxmm sweep FILE.toml --out {out}` first")
        return cls(out, parse_spec((out / SPEC).read_text(), str(out / SPEC)))

    def _init_zarr(self, dt_used: float, device: str | None = None):
        import xarray as xr

        system = get_system(self.spec.system)
        n, dtype = self.spec.n_runs, np.dtype(self.spec.dtype)
        sizes = {"subsystem": len(SUBSYSTEMS), "tau": len(system.tau_names)}
        data = {}
        for name, (trailing, integer, attrs) in VARIABLES.items():
            kind = np.int32 if integer else dtype
            fill = -1 if integer else np.nan
            data[name] = ((RUN_DIM, *trailing), np.full((n, *[sizes[d] for d in trailing]), fill, kind),
                          dict(attrs, **_flag_attrs(name, system.name)))  # fmt: skip
        ds = xr.Dataset(data)  # label coordinates (subsystem, tau names) are added by open_results
        ds.attrs.update(self.attrs(dt_used, device))
        enc = {k: {"chunks": (self.spec.chunk_size, *ds[k].shape[1:])} for k in ds.data_vars}
        ds.to_zarr(self.zarr_path, mode="w", encoding=enc, consolidated=False)

    def attrs(self, dt_used: float, device: str | None = None) -> dict:
        s = self.spec
        return dict(
            spec_toml=s.text, spec_path=str(s.path), description=s.description, system=s.system, mode=s.mode,
            scenario=s.scenario, t_final=s.t_final, dt_requested=s.dt, dt_used=dt_used, precision=s.dtype,
            coriolis=s.coriolis, correction=int(s.correction), outcome_names=json.dumps(list(OUTCOMES)),
            rhs=self.rhs_kind or s.rhs, **_scenario_attrs(s),
            summary_config=json.dumps(vars(s.summary)), provenance=json.dumps(provenance(device)),
        )  # fmt: skip

    # --- chunks ---------------------------------------------------------------------
    def done(self) -> set[int]:
        d = self.dir / CHUNKS
        return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()

    def write_chunk(self, i: int, metrics: dict):
        """Write chunk ``i``'s metrics (arrays with a leading run axis), then its marker."""
        import xarray as xr

        sl = self.spec.chunk_slice(i)
        data = {k: ((RUN_DIM, *METRIC_DIMS.get(k, ())), np.asarray(v)) for k, v in metrics.items()}
        xr.Dataset(data).to_zarr(self.zarr_path, region={RUN_DIM: sl}, consolidated=False)
        atomic_write(self.dir / CHUNKS / f"{i:06d}", f"{sl.start} {sl.stop}\n")

    def missing(self) -> list[int]:
        """The chunks without a marker, ascending."""
        return sorted(set(range(self.spec.n_chunks)) - self.done())

    def mark_complete(self):
        missing = self.missing()
        if missing:
            raise IncompleteError(f"{self.dir}: cannot mark complete, {describe_missing(missing, self.n_shards())}")
        atomic_write(self.dir / COMPLETE, json.dumps(dict(n_runs=self.spec.n_runs, n_chunks=self.spec.n_chunks)))

    def update_attrs(self, **attrs):
        """Add attributes to the result store (e.g. how a distributed run went); call with no writer active."""
        import zarr

        zarr.open_group(self.zarr_path, mode="r+", use_consolidated=False).attrs.update(attrs)

    # --- shards -----------------------------------------------------------------------
    def record_shards(self, n_shards: int):
        """Note that the sweep runs as ``n_shards`` job-array shards (refused if it runs as a different count)."""
        have = self.n_shards()
        if have is not None and have != n_shards:
            raise InputError(f"--shard: {self.dir} is being run as {have} shards, not {n_shards}; "
                             f"use --shard I/{have}")  # fmt: skip
        if have is None:
            atomic_write(self.dir / SHARDS, f"{n_shards}\n")

    def n_shards(self) -> int | None:
        p = self.dir / SHARDS
        return int(p.read_text()) if p.is_file() else None

    def is_complete(self) -> bool:
        return (self.dir / COMPLETE).exists()


def _scenario_attrs(spec: SweepSpec) -> dict:
    """What the report needs to know of the scenario beyond the axes: the paths (kind, direction, baseline numbers,
    JSON), whether actuator limits or measurement noise take part anywhere (0/1)."""
    base = spec.baseline()
    swept = [parse_key(k) for k in spec.swept_keys]
    limits = base.plant.tau_max is not None or any(k.name == "tau_max" for k in swept)
    noise = base.task.sensor is not None or any(k.group == "noise" for k in swept)
    return dict(paths=json.dumps(path_summary(spec.system, base.task)), limits=int(limits), noise=int(noise))


class IncompleteError(InputError):
    """A sweep with chunks missing, or not yet marked complete (``jaxmm sweep --merge`` exits 1 on it)."""


def incomplete_message(store: SweepStore) -> str:
    """Why ``store`` is not complete, and the command that finishes it."""
    spec, out, missing, n_shards = store.spec, store.dir, store.missing(), store.n_shards()
    file = spec.path or "FILE.toml"
    head = f"{out}: sweep incomplete ({spec.n_chunks - len(missing)} of {spec.n_chunks} chunks written"
    if not missing:
        return f"{head}, not marked complete); finish it with `jaxmm sweep --merge {out}` " \
               f"(or `jaxmm sweep {file} --out {out} --resume`)"  # fmt: skip
    if n_shards:
        return f"{head}; {describe_missing(missing, n_shards)}); run those shards with " \
               f"`jaxmm sweep {file} --out {out} --shard I/{n_shards}`, then `jaxmm sweep --merge {out}`"  # fmt: skip
    return f"{head}); finish it with `jaxmm sweep {file} --out {out} --resume`"


def _metric_names():
    return tuple(VARIABLES)


def _flag_attrs(name: str, system: str) -> dict:
    """CF-style attributes of the coded variables (what each value or bit means)."""
    if name == "outcome":
        return outcome_attrs()
    if name == "flags":
        return flag_attrs()
    if name == "conditions_violated":
        texts = bit_texts(system)
        return dict(flag_masks=[1 << i for i in range(len(texts))], flag_meanings=" ".join(
            t.replace(" ", "").replace(">", "_gt_").replace("/", "_over_").replace("^", "_pow_") for t in texts),
            condition_texts=json.dumps(texts))  # fmt: skip
    return {}


def open_results(out_dir, *, allow_incomplete: bool = False):
    """The sweep's results as an xarray Dataset with the sweep's axes as dimensions.

    Grid axes are dimensions named by their keys (coordinates: the axis values,
    factors where the axis is relative); Monte-Carlo runs form a "sample"
    dimension with the sampled keys as coordinates along it; error metrics have
    a "subsystem" dimension (platform, arm) and peak_tau a "tau" dimension.
    Raises InputError when the directory holds no sweep, is incomplete (unless
    ``allow_incomplete``), or its store cannot be read.
    """
    import xarray as xr

    out = Path(out_dir)
    store = SweepStore.open(out)
    spec = store.spec
    if not store.is_complete() and not allow_incomplete:
        raise IncompleteError(incomplete_message(store))
    try:
        flat = xr.open_zarr(store.zarr_path, consolidated=False).load()
    except Exception as exc:
        raise InputError(f"{out}: the result store {store.zarr_path} cannot be read ({exc})") from None
    missing = [k for k in _metric_names() if k not in flat]
    if missing or flat.sizes.get(RUN_DIM) != spec.n_runs:
        raise InputError(f"{out}: the result store is corrupt (missing {missing or 'runs'})")
    dims, shape = spec.dims, spec.shape
    data = {}
    for k in flat.data_vars:
        v = flat[k]
        data[k] = ((*dims, *v.dims[1:]), v.values.reshape(*shape, *v.shape[1:]), dict(v.attrs))
    coords = dict(spec.coords(), subsystem=list(SUBSYSTEMS), tau=list(get_system(spec.system).tau_names))
    samples = spec.samples()
    for key, vals in samples.items():
        coords[key] = (SAMPLE_DIM, vals)
    ds = xr.Dataset(data, coords=coords, attrs=dict(flat.attrs, complete=int(store.is_complete())))
    base = spec.baseline() if any(a.relative for a in spec.axes) else None
    for a in spec.axes:
        ds[a.key].attrs.update(scale=a.scale, relative=int(a.relative), key=a.key)
        if a.relative:  # the value its factors multiply (the report draws boundaries in factors of it)
            ds[a.key].attrs["baseline"] = spec._baseline_value(base, a.key)
    return ds
