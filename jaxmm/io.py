"""Files: atomic writes, JSON-safe values, provenance (what a result depends on besides its inputs).

Used by the edges (studies, report, CLI); the numerical core never imports it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np


# --- atomic writes ---------------------------------------------------------------------------------
def _default_mode() -> int:
    """0o666 less the process umask: the mode an ordinary ``open(path, "w")`` would give."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Write a file so that it appears complete under its final name, or not at all.

    ``write(f)`` fills a binary file object opened on a temporary name in the
    same directory (``.NAME.XXXX.tmp``); the data is flushed and fsynced, then
    the file is moved over ``path`` with :func:`os.replace` (atomic on POSIX
    and Windows for one filesystem). Any exception (KeyboardInterrupt
    included) removes the temporary file and leaves an existing ``path``
    untouched. Returns ``path`` as a Path. An OSError that names no file (a full
    disk: ``[Errno 28]``) is raised again naming ``path``.
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise naming(exc, path) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_mode())  # mkstemp creates 0o600
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not exc.filename:
            raise naming(exc, path) from exc
        raise
    return path


def naming(exc: OSError, path) -> OSError:
    """``exc`` with ``path`` as its file name (the same errno and message), unless it names one already."""
    if exc.filename:
        return exc
    return (
        type(exc)(exc.errno, exc.strerror or str(exc), str(path)) if exc.errno else OSError(None, str(exc), str(path))
    )


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """:func:`write_atomic` for UTF-8 text."""
    return write_atomic(path, lambda f: f.write(text.encode("utf-8")))


def write_json_atomic(path: str | os.PathLike, value) -> Path:
    """:func:`write_atomic` of ``json_safe(value)`` as indented strict JSON (non-finite numbers become null)."""
    return write_text_atomic(path, json.dumps(json_safe(value), indent=2, allow_nan=False) + "\n")


# --- JSON ------------------------------------------------------------------------------------------
def json_safe(v):
    """A value strict JSON can hold: arrays become (nested) lists, NumPy scalars Python ones, non-finite
    floats None, frozen dataclasses dicts of their fields; recursively."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: json_safe(getattr(v, f.name)) for f in dataclasses.fields(v) if not f.metadata.get("static")}
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "__array__") or isinstance(v, np.ndarray):
        arr = np.asarray(v)
        return json_safe(arr.item() if arr.ndim == 0 else arr.tolist())
    return v


# --- provenance ------------------------------------------------------------------------------------
def git_revision() -> str:
    """The git revision of the jaxmm source tree ("+dirty" with uncommitted changes), or "unknown"."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        rev = out.stdout.strip()
        if out.returncode == 0 and rev:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                   capture_output=True, text=True, timeout=5).stdout.strip()  # fmt: skip
            return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def device_description(device=None) -> str:
    """``"platform:id kind"`` of ``device``, default JAX's default device here (``"cpu:0 cpu"``,
    ``"gpu:0 NVIDIA H100 80GB HBM3"``): the ``jax_default_device`` setting if any, else the first device."""
    import jax

    if device is None:
        device = jax.config.jax_default_device or jax.devices()[0]
    if isinstance(device, str):  # the setting may name a platform
        device = jax.devices(device)[0]
    return f"{device.platform}:{device.id} {device.device_kind}"


def provenance(device: str | None = None) -> dict:
    """Versions of jaxmm and its libraries, Python, platform, JAX backend, device and git revision.

    ``device`` describes where the computation ran when that is not this
    process (a sweep on Dask workers); default :func:`device_description`.
    """
    import jax

    from . import __version__

    out = dict(jaxmm=__version__, jax=jax.__version__)
    for dist in ("jaxlib", "numpy", "scipy", "matplotlib", "xarray", "zarr", "sympy"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:  # pragma: no cover - optional at run time
            out[dist] = None
    out.update(python=platform.python_version(), platform=platform.platform(), jax_backend=jax.default_backend(),
               device=device or device_description(), git_revision=git_revision())  # fmt: skip
    return out
