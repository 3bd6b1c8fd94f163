"""What a result depends on besides its inputs: package versions, platform, git revision.

Stored with every CLI run (``run.json``) and every sweep store, so a result
can be traced to the code and libraries that produced it.
"""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path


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
    for dist in ("jaxlib", "numpy", "scipy", "matplotlib", "xarray", "zarr"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:  # pragma: no cover - optional at run time
            out[dist] = None
    out.update(python=platform.python_version(), platform=platform.platform(), jax_backend=jax.default_backend(),
               device=device or device_description(), git_revision=git_revision())  # fmt: skip
    return out
