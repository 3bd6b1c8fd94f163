"""What this machine has room for: available memory, free disk, and sizes in words.

Used before anything is computed or written, so that a run too large for the
machine is refused with a message naming the size (:class:`jaxmm.InputError`)
instead of dying in an allocation half-way. Reads ``/proc/meminfo`` (Linux) or
``os.sysconf``; never the environment.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux: MemAvailable; else free physical pages), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def existing_parent(path) -> Path:
    """``path`` if it exists, else its nearest existing ancestor (where a new directory would be created)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def free_disk(path) -> int | None:
    """Bytes free on the filesystem that holds (or would hold) ``path``, or None if unknown."""
    try:
        return shutil.disk_usage(existing_parent(path)).free
    except OSError:
        return None


def fmt_bytes(n: float) -> str:
    """``1.5 GiB``, ``7.3 TiB``, ``512 B``."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if abs(n) < 1024 or unit == "EiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"  # pragma: no cover
