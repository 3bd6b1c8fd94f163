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

**Integrity.** A chunk's marker is a small JSON file holding, besides the runs it
covers, the SHA-256 of each array's slice as written (dtype, shape and bytes).
Whatever reads the store checks the data against them (:meth:`SweepStore.verify`):
:func:`open_results` (hence ``jaxmm report``) refuses a store whose data does not
match, naming the arrays and chunks (a chunk file deleted, truncated or altered
after its marker was written; a chunk file zarr cannot decode), and ``jaxmm sweep
--resume`` recomputes exactly those chunks (:meth:`SweepStore.repair`), so the
repaired store is bit for bit the one an untouched run writes. Markers of an
older jaxmm (the text ``START STOP``) carry no checksums and are taken on trust.

Several processes may write one store at once (Dask workers, job-array
shards): each chunk is one zarr chunk of every array (the zarr chunking is
the sweep's ``chunk_size``), so the writers of different chunks touch
different files, and only metadata written at creation is shared. Creation
itself is all-or-nothing: the skeleton is built in a sibling directory and
renamed onto DIR, so of several processes creating one store at once exactly
one succeeds and the others find its finished skeleton (a job-array shard then
joins it; any other run is refused like any existing store). The sibling is
named ``.NAME.creating-PID@HOST-XXXX``: one left behind by a killed creation is
removed by the next creation in that parent directory once its process is gone
(same host) or it is older than :data:`STALE_CREATING_S`.

The arrays are created without writing (or allocating) their data: unwritten
runs read as the fill values, NaN for floats and -1 for integer codes
(:data:`jaxmm.outcomes.NO_OUTCOME`).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io import naming, provenance
from ...io import write_text_atomic as atomic_write
from ...keys import key_units, parse_key
from ...outcomes import NO_OUTCOME, OUTCOMES, flag_attrs, outcome_attrs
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
VARIABLES["dt_refinements"] = (
    (),
    True,
    dict(
        units="1",
        long_name="times the rollout was rerun at half its "
        "step because it was numerically unresolved (dt = auto; 0 otherwise)",
    ),
)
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
LABEL_LONG_NAMES = {"subsystem": "error subsystem (platform: ||(l, theta~)||; arm: ||xi_m|| or ||(e_p, e_s)||)",
                    "tau": "input (the system's tau_names)", SAMPLE_DIM: "Monte-Carlo sample index"}  # fmt: skip


def dim_name(key: str) -> str:
    """The Dataset name of a swept override key: ``gains.K2`` -> ``gains_K2`` (a Python identifier, so that
    ``ds.sel(gains_K2=10)`` works; the key itself is kept as the coordinate's ``key`` attribute)."""
    return re.sub(r"\W", "_", key)  # plant.tau_max.tau_R+tau_L -> plant_tau_max_tau_R_tau_L


def _key_attrs(spec: SweepSpec, key: str, relative: bool = False, scale: str | None = None) -> dict:
    """Attributes of the coordinate of a swept key: the key, units, a long name, how it was swept."""
    unit = "1 (factor of the baseline)" if relative else key_units(key, spec.system)
    out = dict(key=key, units=unit or "1", long_name=f"{key} ({'factor of its baseline' if relative else 'value'})")
    if scale is not None:
        out.update(scale=scale, relative=int(relative))
    return out


# A ".NAME.creating-*" sibling older than this is a killed creation's leftover whatever its owner (seconds).
STALE_CREATING_S = 600.0
CREATING = ".{name}.creating-"


def _digest(a: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes (C order): what a marker records per array."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str} {a.shape}\n".encode())
    h.update(a.tobytes())
    return h.hexdigest()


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
        store another shard created); without either it is refused, and a store
        of another spec is always refused. A run that loses the race to create
        the store against another process is refused the same way, unless it
        joins. ``device`` describes where the chunks are computed, for the
        provenance (default: this process's device); ``rhs_kind`` what
        evaluates the right-hand side (``Simulator.rhs_kind``).
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out}: exists and is not a directory")
        no_sweep = f"--out {out}: exists, is not empty and holds no sweep; choose an empty or new directory"
        raced = False
        if not (out / SPEC).exists():
            if out.exists() and any(out.iterdir()):
                raise InputError(no_sweep)
            if cls._create(out, spec, dt_used, device, rhs_kind):
                return cls(out, spec, rhs_kind)
            if not (out / SPEC).exists():  # lost the race, to something that is not a sweep
                raise InputError(no_sweep)
            raced = True  # another process created a store here at the same moment
        if (out / SPEC).read_text() != spec.text:
            raise InputError(f"--out {out}: holds a different sweep (its spec.toml differs from "
                             f"{spec.path or 'this spec'}); choose another directory")  # fmt: skip
        if not (resume or join):
            how = "was just created by another process running the same sweep" if raced else "already holds this sweep"
            raise InputError(f"--out {out}: {how}; pass --resume to continue it (or --shard I/N to run as a "
                             "job-array shard), or choose another directory")  # fmt: skip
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
        Stale siblings of killed creations are removed first (:func:`clean_stale_creating`).
        """
        parent = out.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        clean_stale_creating(out)
        prefix = CREATING.format(name=out.name)
        tmp = parent / f"{prefix}{os.getpid()}@{socket.gethostname()}-{uuid.uuid4().hex[:8]}"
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

    def _stored_dtype(self, name: str) -> np.dtype:
        return np.dtype(np.int32) if VARIABLES[name][1] else np.dtype(self.spec.dtype)

    def _trailing_shape(self, name: str) -> tuple[int, ...]:
        sizes = {"subsystem": len(SUBSYSTEMS), "tau": len(get_system(self.spec.system).tau_names)}
        return tuple(sizes[d] for d in VARIABLES[name][0])

    def _init_zarr(self, dt_used: float, device: str | None = None):
        """Create the arrays (metadata only for the per-run variables: no data is written or allocated, whatever
        the run count) and write the per-run coordinates.

        xarray writes the variables with no runs (dimension names, attributes, the zarr chunking of the
        sweep, fill values NaN and -1), then zarr resizes them to the run count: a metadata change. The
        coordinates (each run's swept values, :meth:`_run_coords`) follow as arrays of their own, named in the
        variables' ``coordinates`` attribute, so plain ``xarray.open_zarr`` shows them as coordinates.
        """
        import xarray as xr
        import zarr

        system = get_system(self.spec.system)
        coords = self._run_coords()
        data, enc = {}, {}
        for name, (trailing, integer, attrs) in VARIABLES.items():
            shape = self._trailing_shape(name)
            data[name] = ((RUN_DIM, *trailing), np.zeros((0, *shape), self._stored_dtype(name)),
                          dict(attrs, **_flag_attrs(name, system.name)))  # fmt: skip
            enc[name] = {"chunks": (self.spec.chunk_size, *shape)}
            if integer:
                enc[name]["fill_value"] = NO_OUTCOME  # unwritten runs read -1 (no outcome), not 0 (converged)
        # the coordinates too start with no runs (xarray records them in the variables' `coordinates` attribute)
        empty = {k: (d, np.zeros((0,), np.asarray(v).dtype), a) for k, (d, v, a) in coords.items()}
        # Written once, read whole: chunks of 2^19 runs (4 MB), not the sweep's chunk_size (10^7 runs at 256 would
        # be 39 000 files per coordinate).
        coord_chunk = max(1, min(self.spec.n_runs, max(self.spec.chunk_size, 2**19)))
        enc.update({k: {"chunks": (coord_chunk,)} for k in coords})
        ds = xr.Dataset(data, coords=empty)  # label coordinates (subsystem, tau) come from open_results
        ds.attrs.update(self.attrs(dt_used, device))
        try:
            ds.to_zarr(self.zarr_path, mode="w", encoding=enc, consolidated=False)
            group = zarr.open_group(self.zarr_path, mode="r+", use_consolidated=False)
            for name in VARIABLES:
                group[name].resize((self.spec.n_runs, *self._trailing_shape(name)))
            for name, (_, values, _) in coords.items():  # small: one number per run
                group[name].resize((self.spec.n_runs,))
                group[name][:] = np.asarray(values)
        except OSError as exc:  # a full disk names no file: name the store
            raise naming(exc, self.zarr_path) from exc

    def _run_coords(self) -> dict:
        """Per-run coordinates along "run" (the swept values of every rollout, its sample index), so that
        the flat store read with plain ``xarray.open_zarr`` can be reshaped (see the ``comment`` attribute)."""
        s = self.spec
        idx = np.unravel_index(np.arange(s.n_runs), s.shape) if s.n_runs else ()
        out = {}
        for j, a in enumerate(s.axes):
            out[dim_name(a.key)] = ((RUN_DIM,), np.asarray(a.values, float)[idx[j]],
                                    _key_attrs(s, a.key, a.relative, a.scale))  # fmt: skip
        if s.montecarlo:
            out[SAMPLE_DIM] = (
                (RUN_DIM,),
                idx[-1].astype(np.int64),
                dict(units="1", long_name=LABEL_LONG_NAMES[SAMPLE_DIM]),
            )
            for k, vals in s.samples().items():
                out[dim_name(k)] = ((RUN_DIM,), np.asarray(vals, float)[idx[-1]], _key_attrs(s, k))
        return out

    def _comment(self) -> str:
        s = self.spec
        names = [dim_name(a.key) for a in s.axes] + ([SAMPLE_DIM] if s.montecarlo else [])
        return (f"One rollout per entry of the 'run' dimension ({s.n_runs} runs): the C-order product of "
                f"{' x '.join(f'{n} ({m})' for n, m in zip(names, s.shape, strict=True)) or 'nothing'}, whose "
                f"per-run values are the coordinates of the same names. Reshape with ds.set_index(run={names})"
                ".unstack('run'), or open DIR with jaxmm.studies.sweep.store.open_results(DIR), which does that "
                "and adds the subsystem and tau labels (subsystem_labels, tau_labels). Every variable has units "
                "and long_name; outcome has CF flag_values/flag_meanings, flags and conditions_violated "
                "flag_masks/flag_meanings. Unwritten runs hold NaN (integers: -1); DIR/COMPLETE marks a finished "
                "sweep. The sweep file is spec_toml.")  # fmt: skip

    def attrs(self, dt_used: float, device: str | None = None) -> dict:
        s = self.spec
        system = get_system(s.system)
        return dict(
            title=f"jaxmm sweep: {s.description}" if s.description else "jaxmm sweep",
            comment=self._comment(), source=f"jaxmm ({self.rhs_kind or s.rhs} right-hand side, RK4)",
            dims=json.dumps([dim_name(a.key) for a in s.axes] + ([SAMPLE_DIM] if s.montecarlo else [])),
            keys=json.dumps({dim_name(a.key): a.key for a in s.axes} | {dim_name(k): k for k in s.samples()}),
            subsystem_labels=json.dumps(list(SUBSYSTEMS)), tau_labels=json.dumps(list(system.tau_names)),

            spec_toml=s.text, spec_path=str(s.path), description=s.description, system=s.system, mode=s.mode,
            scenario=s.scenario, t_final=s.t_final, dt_requested=s.dt, dt_used=dt_used, precision=s.dtype,
            coriolis=s.coriolis, correction=int(s.correction), outcome_names=json.dumps(list(OUTCOMES)),
            rhs=self.rhs_kind or s.rhs, dt_max=s.dt_max, dt_safety=s.dt_safety, **_scenario_attrs(s),
            summary_config=json.dumps(vars(s.summary)), provenance=json.dumps(provenance(device)),
        )  # fmt: skip

    # --- chunks ---------------------------------------------------------------------
    def done(self) -> set[int]:
        d = self.dir / CHUNKS
        return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()

    def marker_path(self, i: int) -> Path:
        return self.dir / CHUNKS / f"{i:06d}"

    def write_chunk(self, i: int, metrics: dict):
        """Write chunk ``i``'s metrics (arrays with a leading run axis; exactly the store's variables), then its
        marker with the checksum of each array as written (cast to the stored dtype)."""
        import xarray as xr

        sl = self.spec.chunk_slice(i)
        if set(metrics) != set(VARIABLES):
            raise ValueError(f"chunk {i}: metrics {sorted(metrics)} are not the store's variables {sorted(VARIABLES)}")
        arrays = {}
        for k, v in metrics.items():
            a = np.ascontiguousarray(np.asarray(v).astype(self._stored_dtype(k), copy=False))
            if a.shape != (sl.stop - sl.start, *self._trailing_shape(k)):
                raise ValueError(f"chunk {i}: {k} has shape {a.shape}, expected ({sl.stop - sl.start}, ...)")
            arrays[k] = a
        data = {k: ((RUN_DIM, *METRIC_DIMS[k]), a) for k, a in arrays.items()}
        try:
            xr.Dataset(data).to_zarr(self.zarr_path, region={RUN_DIM: sl}, consolidated=False)
        except OSError as exc:  # a full disk names no file: name the store
            raise naming(exc, self.zarr_path) from exc
        marker = dict(runs=[sl.start, sl.stop], sha256={k: _digest(a) for k, a in arrays.items()})
        atomic_write(self.marker_path(i), json.dumps(marker) + "\n")

    def checksums(self, i: int) -> dict[str, str] | None:
        """The checksums chunk ``i``'s marker records (None: no marker, or an older marker without them)."""
        try:
            text = self.marker_path(i).read_text()
        except OSError:
            return None
        try:
            doc = json.loads(text)
        except ValueError:
            return None  # an older jaxmm's "START STOP" marker: taken on trust
        return doc.get("sha256") if isinstance(doc, dict) else None

    def read(self, chunks=None, *, verify: bool = True) -> tuple[dict[str, np.ndarray], dict[int, list[str]]]:
        """The store's arrays (flat over runs) and, with ``verify``, the problems found: chunk -> list of
        "NAME (what is wrong)" for each chunk with a marker (or those of ``chunks``) whose data does not match
        the checksums in its marker or cannot be read. Runs of chunks without a marker read as fill values
        (NaN, -1), never as whatever a killed write left."""
        import zarr

        done = self.done()
        check = sorted(done if chunks is None else set(chunks) & done)
        problems: dict[int, list[str]] = {}
        out = {}
        try:
            group = zarr.open_group(self.zarr_path, mode="r", use_consolidated=False)
        except Exception as exc:
            raise InputError(f"{self.dir}: the result store {self.zarr_path} cannot be opened ({exc})") from None
        sums = {i: self.checksums(i) for i in check} if verify else {}
        for name in VARIABLES:
            shape, dtype = (self.spec.n_runs, *self._trailing_shape(name)), self._stored_dtype(name)
            full = np.full(shape, NO_OUTCOME if VARIABLES[name][1] else np.nan, dtype)
            try:
                arr = group[name]
            except Exception as exc:
                for i in check:
                    problems.setdefault(i, []).append(f"{name} (array missing: {_why(exc)})")
                out[name] = full
                continue
            try:
                whole = arr[:]  # one read; chunk by chunk only to find what failed
            except Exception:
                whole = None
            for i in sorted(done):
                sl = self.spec.chunk_slice(i)
                try:
                    part = whole[sl] if whole is not None else arr[sl]
                except Exception as exc:
                    if i in sums:
                        problems.setdefault(i, []).append(f"{name} (cannot be read: {_why(exc)})")
                    continue
                full[sl] = part
                want = (sums.get(i) or {}).get(name) if i in sums else None
                if i in sums and sums[i] is not None and (want is None or _digest(part) != want):
                    problems.setdefault(i, []).append(
                        f"{name} (data differs from its marker's checksum: a chunk file missing or altered)"
                    )
            out[name] = full
        return out, problems

    def verify(self, chunks=None) -> dict[int, list[str]]:
        """Chunk -> problems, for the finished chunks (or those of ``chunks``) whose data does not match their
        markers (see :meth:`read`); empty when all match."""
        return self.read(chunks)[1]

    def repair(self, chunks=None) -> dict[int, list[str]]:
        """Verify the finished chunks (or those of ``chunks``) and withdraw the marker of each that does not
        match (and ``COMPLETE``), so that the run recomputes exactly those; returns what was wrong."""
        if not (self.done() if chunks is None else set(chunks) & self.done()):
            return {}
        bad = self.verify(chunks)
        if bad:
            (self.dir / COMPLETE).unlink(missing_ok=True)
            for i in bad:
                self.marker_path(i).unlink(missing_ok=True)
        return bad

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


def _why(exc: BaseException) -> str:
    """An exception in a few words on one line (zarr's and numcodecs' decoding errors name no array)."""
    text = " ".join(str(exc).split()) or "no message"
    return f"{type(exc).__name__}: {text[:160]}"


def clean_stale_creating(out) -> list[Path]:
    """Remove the ``.NAME.creating-*`` siblings of ``out`` that killed creations left: those whose process
    (recorded in the name, on this host) is gone, and any older than :data:`STALE_CREATING_S`. Returns them."""
    out = Path(out)
    parent, prefix = out.absolute().parent, CREATING.format(name=out.name)
    removed = []
    try:
        siblings = [p for p in parent.iterdir() if p.name.startswith(prefix)]
    except OSError:
        return removed
    host = socket.gethostname()
    for p in siblings:
        owner = p.name[len(prefix) :].rsplit("-", 1)[0]
        pid, _, where = owner.partition("@")
        gone = where == host and pid.isdigit() and not _alive(int(pid))
        try:
            old = time.time() - p.lstat().st_mtime > STALE_CREATING_S
        except OSError:
            continue
        if gone or old:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class CorruptError(InputError):
    """A store whose data does not match its chunk markers (``open_results`` and ``jaxmm report`` refuse it)."""


def corrupt_message(store: SweepStore, problems: dict[int, list[str]], limit: int = 6, advice: bool = True) -> str:
    """One line naming the damaged chunks and arrays, and (``advice``) the command that recomputes them."""
    spec, parts = store.spec, []
    for i in sorted(problems)[:limit]:
        sl = spec.chunk_slice(i)
        parts.append(f"chunk {i} (runs {sl.start}-{sl.stop - 1}): " + ", ".join(problems[i]))
    more = f"; ... ({len(problems)} chunks in all)" if len(problems) > limit else ""
    file = spec.path or store.dir / SPEC  # the store's own spec.toml resumes it (the same text)
    head = f"{store.dir}: the result store does not match its chunk markers: {'; '.join(parts)}{more}"
    return head + (f"; recompute those chunks with `jaxmm sweep {file} --out {store.dir} --resume`" if advice else "")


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

    Grid axes are dimensions named by their keys with "." replaced by "_"
    (:func:`dim_name`: ``gains.K2`` -> ``gains_K2``, so ``ds.sel(gains_K2=10)``
    works; the key is the coordinate's ``key`` attribute; coordinates: the axis
    values, factors where the axis is relative); Monte-Carlo runs form a
    "sample" dimension with the sampled keys (named the same way) as
    coordinates along it; error metrics have a "subsystem" dimension (platform,
    arm) and peak_tau a "tau" dimension. Every variable and coordinate has
    ``units`` and ``long_name`` attributes.
    Every chunk with a marker is checked against the checksums the marker
    records (:meth:`SweepStore.read`): a store whose data does not match raises
    :class:`CorruptError` naming the chunks and arrays. Raises InputError when the
    directory holds no sweep, is incomplete (unless ``allow_incomplete``; the
    unfinished runs then read NaN and outcome -1), or its store cannot be read.
    """
    import xarray as xr

    out = Path(out_dir)
    store = SweepStore.open(out)
    spec = store.spec
    if not store.is_complete() and not allow_incomplete:
        raise IncompleteError(incomplete_message(store))
    try:
        flat = xr.open_zarr(store.zarr_path, consolidated=False)  # metadata and attributes; data from store.read
    except Exception as exc:
        raise InputError(f"{out}: the result store {store.zarr_path} cannot be read ({_why(exc)})") from None
    missing = [k for k in _metric_names() if k not in flat]
    if missing or flat.sizes.get(RUN_DIM) != spec.n_runs:
        raise InputError(f"{out}: the result store is corrupt (missing {missing or 'runs'})")
    arrays, problems = store.read()
    if problems:
        raise CorruptError(corrupt_message(store, problems))
    dims, shape = tuple(dim_name(d) for d in spec.dims), spec.shape
    data = {}
    for k in flat.data_vars:
        v = flat[k]
        values = arrays[k] if k in arrays else v.values
        data[k] = ((*dims, *v.dims[1:]), values.reshape(*shape, *v.shape[1:]), dict(v.attrs))
        data[k][2].pop("coordinates", None)
    label = lambda d: dict(units="1", long_name=LABEL_LONG_NAMES[d])  # noqa: E731
    coords = {dim_name(k): v for k, v in spec.coords().items()}
    coords.update(subsystem=("subsystem", list(SUBSYSTEMS), label("subsystem")),
                  tau=("tau", list(get_system(spec.system).tau_names), label("tau")))  # fmt: skip
    if spec.montecarlo:
        coords[SAMPLE_DIM] = (SAMPLE_DIM, coords[SAMPLE_DIM], label(SAMPLE_DIM))
    for key, vals in spec.samples().items():
        coords[dim_name(key)] = (SAMPLE_DIM, vals, _key_attrs(spec, key))
    ds = xr.Dataset(data, coords=coords, attrs=dict(flat.attrs, complete=int(store.is_complete())))
    ds.attrs["comment"] = (f"Runs laid out over {list(dims)}: select with keyword names (ds.sel({dims[0]}=...)); "
                           "each coordinate's 'key' attribute is the sweep file's key. Every variable has units "
                           "and long_name; outcome has CF flag_values/flag_meanings.") if dims else ""  # fmt: skip
    base = spec.baseline() if any(a.relative for a in spec.axes) else None
    for a in spec.axes:
        ds[dim_name(a.key)].attrs.update(_key_attrs(spec, a.key, a.relative, a.scale))
        if a.relative:  # the value its factors multiply (the report draws boundaries in factors of it)
            ds[dim_name(a.key)].attrs["baseline"] = spec._baseline_value(base, a.key)
    return ds
