"""The sweep result store: a zarr store written chunk by chunk, opened as an xarray Dataset.

Layout of an output directory::

    DIR/spec.toml        the sweep file as run (identity of the sweep)
    DIR/results.zarr     flat arrays over a "run" dimension, zarr-chunked like the sweep
    DIR/chunks/NNNNNN    marker of a finished chunk, written only after its data
    DIR/COMPLETE         written only once every chunk marker exists

A chunk whose write was interrupted has no marker and is recomputed on
``--resume``; a store without ``COMPLETE`` is never read as complete.
:func:`open_results` reshapes the flat runs to the sweep's dimensions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..provenance import provenance
from ..report import write_text_atomic as atomic_write
from ..summaries import OUTCOMES, SUBSYSTEMS
from ..systems import get_system
from .spec import SAMPLE_DIM, SweepSpec, parse_spec

ZARR = "results.zarr"
SPEC = "spec.toml"
CHUNKS = "chunks"
COMPLETE = "COMPLETE"
RUN_DIM = "run"

# Trailing dimensions of the per-rollout metrics (jaxmm.summaries.finalize keys).
METRIC_DIMS = {
    "initial_error": ("subsystem",), "final_error": ("subsystem",), "peak_error": ("subsystem",),
    "settling_time": ("subsystem",), "rate": ("subsystem",), "peak_tau": ("tau",),
}  # fmt: skip


class SweepStore:
    """A sweep's output directory (see the module docstring)."""

    def __init__(self, out_dir, spec: SweepSpec):
        self.dir = Path(out_dir)
        self.spec = spec
        self.zarr_path = self.dir / ZARR

    # --- creation ------------------------------------------------------------------
    @classmethod
    def create_or_resume(cls, out_dir, spec: SweepSpec, *, resume: bool, dt_used: float) -> SweepStore:
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: exists and is not a directory")
        existing = out / SPEC
        if existing.exists():
            if not resume:
                raise InputError(f"--out {out}: already holds a sweep; pass --resume to continue it, or choose another")
            if existing.read_text() != spec.text:
                raise InputError(f"--out {out}: holds a different sweep (its spec.toml differs from {spec.path})")
            store = cls(out, spec)
            if not store.zarr_path.exists():
                store._init_zarr(dt_used)
            return store
        if out.exists() and any(out.iterdir()):
            raise InputError(f"--out {out}: exists, is not empty and holds no sweep; choose an empty or new directory")
        out.mkdir(parents=True, exist_ok=True)
        (out / CHUNKS).mkdir(exist_ok=True)
        store = cls(out, spec)
        store._init_zarr(dt_used)
        atomic_write(out / SPEC, spec.text)  # last: marks the directory as this sweep's
        return store

    def _init_zarr(self, dt_used: float):
        import xarray as xr

        system = get_system(self.spec.system)
        n, dtype = self.spec.n_runs, np.dtype(self.spec.dtype)
        sizes = {"subsystem": len(SUBSYSTEMS), "tau": len(system.tau_names)}
        data = {}
        for name in _metric_names():
            trailing = METRIC_DIMS.get(name, ())
            kind = np.int32 if name in ("outcome", "flags") else dtype
            fill = -1 if kind is np.int32 else np.nan
            data[name] = ((RUN_DIM, *trailing), np.full((n, *[sizes[d] for d in trailing]), fill, kind))
        ds = xr.Dataset(data)  # label coordinates (subsystem, tau names) are added by open_results
        ds.attrs.update(self.attrs(dt_used))
        enc = {k: {"chunks": (self.spec.chunk_size, *ds[k].shape[1:])} for k in ds.data_vars}
        ds.to_zarr(self.zarr_path, mode="w", encoding=enc, consolidated=False)

    def attrs(self, dt_used: float) -> dict:
        s = self.spec
        return dict(
            spec_toml=s.text, spec_path=str(s.path), description=s.description, system=s.system, mode=s.mode,
            scenario=s.scenario, t_final=s.t_final, dt_requested=s.dt, dt_used=dt_used, precision=s.dtype,
            coriolis=s.coriolis, correction=int(s.correction), outcome_names=json.dumps(list(OUTCOMES)),
            summary_config=json.dumps(vars(s.summary)), provenance=json.dumps(provenance()),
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

    def mark_complete(self):
        missing = sorted(set(range(self.spec.n_chunks)) - self.done())
        if missing:
            raise InputError(f"{self.dir}: cannot mark complete, chunks missing: {missing[:10]}")
        atomic_write(self.dir / COMPLETE, json.dumps(dict(n_runs=self.spec.n_runs, n_chunks=self.spec.n_chunks)))

    def is_complete(self) -> bool:
        return (self.dir / COMPLETE).exists()


def _metric_names():
    return ("initial_error", "final_error", "peak_error", "settling_time", "rate", "outcome", "flags",
            "lyapunov_increase_fraction", "lyapunov_peak_increase", "lyapunov0", "max_lam_dt", "max_kl_norm",
            "min_rcond", "min_margin_platform", "min_margin_arm", "peak_tau", "dt")  # fmt: skip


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
    if not (out / SPEC).is_file():
        raise InputError(f"{out}: no sweep here (no {SPEC}); run `jaxmm sweep FILE.toml --out {out}` first")
    spec = parse_spec((out / SPEC).read_text(), str(out / SPEC))
    store = SweepStore(out, spec)
    if not store.is_complete() and not allow_incomplete:
        raise InputError(
            f"{out}: sweep incomplete ({len(store.done())} of {spec.n_chunks} chunks written); "
            f"finish it with `jaxmm sweep {spec.path or 'FILE.toml'} --out {out} --resume`"
        )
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
    for a in spec.axes:
        ds[a.key].attrs.update(scale=a.scale, relative=int(a.relative))
    return ds
