"""The ``jaxmm`` command line: the only place that parses arguments and reads the environment.

    jaxmm simulate --system {nhh,nhnh} [--scenario paper] [--mode dynamic|kinematic] [--t-final T]
                   [--dt DT|auto] [--dt-max DT] [--save-dt S] [--coriolis christoffel|alternative]
                   [--set KEY=VALUE ...] [--reference] [--force] --out DIR
    jaxmm sweep FILE.toml --out DIR [--resume] [--no-report] [--no-rollouts] [--device auto|cpu|gpu]
                [--scheduler local:N|ADDRESS | --shard I/N]     (see jaxmm.studies.sweep.dist and .shard)
    jaxmm sweep --merge DIR [--no-report] [--no-rollouts]
    jaxmm report DIR [--no-rollouts]
    jaxmm inspect DIR --at KEY=VALUE ... --out OUT            (one rollout of a finished sweep, in full)
    jaxmm tune --system S --gains gains.k3,... [--dt DT|auto] --out DIR      (see jaxmm.studies.tune)
    jaxmm conditions --system S [--conditions k3,K1,...] --out DIR   (see jaxmm.studies.conditions)

Before running a command (never for ``--help``, which imports no JAX), :func:`main`
reads the environment once (:meth:`jaxmm.Settings.from_env`; a bad variable is an
error naming it), asks XLA for one CPU host device per core
(:func:`jaxmm.use_host_devices`), turns on float64 and JAX's persistent compilation
cache; the settings are then passed down. Bad input (:class:`jaxmm.InputError`) is
one line ``jaxmm: error: ...`` with exit status 2, before any computation and before
anything is written; argparse's usage errors also exit with 2. Progress goes to
stderr, results and file locations to stdout.

The console script and ``python -m jaxmm.cli`` call :func:`run`: :func:`main`, the
exit handlers, then ``os._exit`` (see :func:`leave` for why); library code and the
tests call :func:`main`, which returns.
"""

from __future__ import annotations

import argparse
import atexit
import os
import sys

from .. import __version__
from ..errors import InputError
from . import conditions, inspect, simulate, sweep, tune
from ._common import PROG, Context, error

COMMANDS = (simulate, sweep, inspect, tune, conditions)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Path-following simulations of nonholonomic mobile manipulators (Mazur & Szakiel).",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        cmd.add_parser(sub)
    return parser


def _setup(settings):
    """The process's JAX set-up, before any computation (library calls that ``import jaxmm`` never makes)."""
    from ..runtime import enable_x64, persistent_compilation_cache, use_host_devices

    use_host_devices(settings.host_devices, xla_flags=settings.xla_flags)
    enable_x64()
    persistent_compilation_cache(settings)


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage errors (status 2), --help and --version (status 0)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        from ..runtime import Settings

        ctx = Context(argv=argv, settings=Settings.from_env(), quiet=bool(getattr(args, "quiet", False)))
        _setup(ctx.settings)
        return args.func(args, ctx)
    except InputError as exc:
        error(exc)
        return 2
    except KeyboardInterrupt:
        error("interrupted")
        return 130
    except OSError as exc:
        error(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else exc)
        return 1


def leave(status: int):
    """End the process with ``status`` once the exit handlers have run, without the interpreter's teardown.

    Why: after the handlers (zarr's event loop, Dask's pools, tqdm's monitor, JAX's own), CPython's finalisation
    (freeing XLA's clients, compiled programs and every module) took 0.9-1.0 s of each ``jaxmm sweep`` here
    (BENCHMARKS.md, session 14) and leaves nothing behind: every file jaxmm writes is complete and closed before
    :func:`main` returns (:mod:`jaxmm.io` writes atomically), and stdout and stderr are flushed here."""
    atexit._run_exitfuncs()  # what the interpreter would run first (CPython; LIFO, each handler's errors printed)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (jaxmm ... | head) or stream: nothing left to deliver
            pass
    os._exit(0 if status is None else int(status))


def run() -> None:
    """The ``jaxmm`` console script: :func:`main`, then :func:`leave` with its status (an unexpected exception
    propagates, with the interpreter's usual exit)."""
    leave(main())


__all__ = ["main", "build_parser", "run", "leave"]
