"""What the CLI's commands share: the run context, progress lines, argument checks, error lines."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from ..errors import InputError

PROG = "jaxmm"


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Help that shows every option's default and keeps the descriptions' line breaks.

    An option whose help already says its default in words ("(default: all)") is left as written, and so are
    flags, required options and options without a default (a "(default: None)" or "(default: False)" says
    nothing)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.required or action.default in (None, False, [], argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


def add_command(sub, name: str, *, help: str, description: str, epilog: str | None = None):
    return sub.add_parser(name, help=help, description=description, epilog=epilog, formatter_class=Formatter)


def number(kind):
    """An argparse type: ``kind`` (int or float) with a one-line error."""

    def conv(s):
        try:
            return kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {s!r}") from None

    conv.__name__ = kind.__name__
    return conv


@dataclasses.dataclass
class Context:
    """One CLI invocation: its argv, the settings read from the environment (jaxmm.Settings), quietness."""

    argv: list
    settings: object
    quiet: bool = False

    def __post_init__(self):
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}

    def say(self, msg: str):
        """A progress line on stderr (nothing with --quiet)."""
        if not self.quiet:
            print(f"{PROG}: {msg}", file=sys.stderr, flush=True)

    def warn(self, msg: str):
        """A warning on stderr, also with --quiet (it is about the results, not progress)."""
        print(f"{PROG}: warning: {' '.join(str(msg).split())}", file=sys.stderr, flush=True)

    @property
    def log(self):
        """The progress sink handed to the library (None when quiet)."""
        return None if self.quiet else self.say

    @contextlib.contextmanager
    def step(self, key: str, what: str):
        self.say(f"{what} ...")
        t = time.perf_counter()
        yield
        self.timings[key] = round(time.perf_counter() - t, 3)
        self.say(f"{what}: done in {self.timings[key]:.1f} s (total {time.perf_counter() - self.t0:.1f} s)")


def error(msg):
    print(f"{PROG}: error: {' '.join(str(msg).splitlines())}", file=sys.stderr, flush=True)


def positive(flag: str, value: float, what: str = "number of seconds"):
    if value is None or not math.isfinite(value) or value <= 0:
        raise InputError(f"{flag} must be a positive finite {what}, got {value!r}")


def check_out_dir(out: Path):
    """Refuse an --out that cannot become a directory, without leaving anything behind.

    Besides the permission bits, a probe directory is created (and removed) where ``out`` would be made:
    only that tells a read-only mount or a pseudo-filesystem (``/proc``) apart from a writable directory.
    """
    import tempfile

    if out.exists():
        if not out.is_dir():
            raise InputError(f"--out {str(out)!r} exists and is not a directory")
        if not os.access(out, os.W_OK | os.X_OK):
            raise InputError(f"--out {str(out)!r}: directory is not writable")
        parent = out
    else:
        parent = out.absolute().parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise InputError(f"--out {str(out)!r}: {str(parent)!r} is not a directory")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"--out {str(out)!r}: cannot create it inside {str(parent)!r} (not writable)")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".jaxmm-probe-", dir=parent))
    except OSError as exc:
        where = "write into it" if parent == out else f"create it inside {str(parent)!r}"
        raise InputError(f"--out {str(out)!r}: cannot {where} ({exc.strerror or exc})") from None


def check_disk(out: Path, need: int, what: str, change: str):
    """InputError when the filesystem of ``out`` has less than ``need`` bytes free (naming sizes and what to do)."""
    from ..resources import fmt_bytes, free_disk

    free = free_disk(out)
    if free is not None and need > free:
        raise InputError(f"--out {str(out)!r}: {what} needs about {fmt_bytes(need)} of disk, more than the "
                         f"{fmt_bytes(free)} free there; {change}")  # fmt: skip


def dt_value(text: str):
    """An argparse type: a positive number of seconds or ``auto``."""
    if text == "auto":
        return "auto"
    return number(float)(text)


dt_value.__name__ = "dt"
