"""The process's settings and JAX set-up, done only when asked: ``import jaxmm`` changes nothing.

- :class:`Settings`: everything jaxmm takes from the environment, read in one
  place (:meth:`Settings.from_env`, which the CLI calls once) and passed down as a
  value. Library users pass a Settings (or keep the defaults); nothing deep in the
  package reads ``os.environ``.
- :func:`use_host_devices`: one XLA CPU host device per core, so that
  :class:`jaxmm.Simulator` can split a batch over the cores. XLA's CPU backend
  runs one jitted computation on one device and does not spread elementwise
  batch work over cores; several host devices plus a batch sharded over them
  keep every core busy. It must run before JAX's first computation (the CLI
  calls it first thing); afterwards it can only report the count JAX started
  with, and says so.
- :func:`enable_x64`, :func:`select_device`, :func:`persistent_compilation_cache`:
  the other ``jax.config`` changes the CLI (and a Dask worker) makes.

Results never depend on the device count (tests/test_host_devices.py checks it).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

from .errors import InputError

BACKENDS = ("auto", "c", "xla")
DEVICES = ("auto", "cpu", "gpu")
# What each environment variable sets (README "Environment").
ENV = {
    "JAXMM_FAST_BACKEND": "backend of the generated right-hand side: auto (C where it runs, else XLA), c or xla",
    "JAXMM_CACHE_DIR": "where generated code, compiled kernels and XLA's compilation cache live (~/.cache/jaxmm)",
    "JAXMM_CC": "the C compiler command for the generated kernels (else $CC, else cc/gcc/clang)",
    "JAXMM_HOST_DEVICES": "XLA CPU host devices the CLI asks for (default: one per core; 1: one device)",
    "JAXMM_XLA_CACHE": "the CLI's persistent XLA compilation cache directory (0: off)",
}


def default_cache_dir() -> Path:
    return Path.home() / ".cache" / "jaxmm"


@dataclasses.dataclass(frozen=True)
class Settings:
    """What jaxmm takes from its environment (defaults: none of it set).

    ``backend``: how the generated right-hand side runs ("auto": the compiled C kernel on
    CPU in float64 where a compiler works, else XLA; "c"; "xla"). ``cache_dir``: the
    derivation cache and compiled kernels (``cache_dir/closed_form``) and the CLI's XLA cache
    (``cache_dir/xla``). ``cc``: the C compiler command (None: cc, gcc or clang on PATH).
    ``host_devices``: what :func:`use_host_devices` asks for when the CLI starts (None: one
    per core). ``xla_cache``: the CLI's persistent compilation cache ("0": off; None: under
    ``cache_dir``). ``xla_flags``: the process's XLA_FLAGS (passed on to Dask workers).
    """

    backend: str = "auto"
    cache_dir: Path = dataclasses.field(default_factory=default_cache_dir)
    cc: str | None = None
    host_devices: int | None = None
    xla_cache: str | None = None
    xla_flags: str = ""

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise InputError(f"backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if self.host_devices is not None and (not isinstance(self.host_devices, int) or self.host_devices < 1):
            raise InputError(f"host_devices must be a positive integer, got {self.host_devices!r}")
        object.__setattr__(self, "cache_dir", Path(self.cache_dir))

    @property
    def closed_form_dir(self) -> Path:
        return self.cache_dir / "closed_form"

    @classmethod
    def from_env(cls, environ=None) -> Settings:
        """The settings the environment asks for (see :data:`ENV`); InputError naming a bad variable."""
        env = os.environ if environ is None else environ
        kw: dict = {}
        backend = env.get("JAXMM_FAST_BACKEND", "").strip().lower()
        if backend:
            if backend not in BACKENDS:
                raise InputError(f"$JAXMM_FAST_BACKEND must be one of {', '.join(BACKENDS)}, got {backend!r}")
            kw["backend"] = backend
        if env.get("JAXMM_CACHE_DIR"):
            kw["cache_dir"] = Path(env["JAXMM_CACHE_DIR"])
        cc = env.get("JAXMM_CC") or env.get("CC")
        if cc:
            kw["cc"] = cc
        raw = env.get("JAXMM_HOST_DEVICES", "").strip()
        if raw:
            try:
                n = int(raw)
            except ValueError:
                n = 0
            if n < 1:
                raise InputError(f"$JAXMM_HOST_DEVICES must be a positive integer, got {raw!r}")
            kw["host_devices"] = n
        if env.get("JAXMM_XLA_CACHE"):
            kw["xla_cache"] = env["JAXMM_XLA_CACHE"]
        kw["xla_flags"] = env.get("XLA_FLAGS", "")
        return cls(**kw)


def default_device_count() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_HOST_FLAG = "--xla_force_host_platform_device_count"


def use_host_devices(n: int | None = None, *, xla_flags: str = "") -> int:
    """Ask XLA for ``n`` CPU host devices (default: one per core); returns the count JAX will use.

    Call it before the first JAX computation (right after ``import jax``). Later,
    JAX's backend has started with its own count: this warns, naming that count, and
    returns it. A device count already in ``xla_flags`` (the process's XLA_FLAGS,
    :attr:`Settings.xla_flags`) is left alone.
    """
    import jax

    n = default_device_count() if n is None else int(n)
    if n < 1:
        raise InputError(f"use_host_devices: n must be a positive integer, got {n}")
    if _HOST_FLAG in xla_flags:
        return len(jax.devices("cpu"))
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend has started: too late to change the count
        have = len(jax.devices("cpu"))
        if have != n:
            warnings.warn(f"jaxmm.use_host_devices({n}): too late, JAX has already started with {have} CPU "
                          "device(s); call it before any JAX computation", stacklevel=2)  # fmt: skip
        return have
    return n


def enable_x64():
    """Turn on JAX's float64 mode (jaxmm's default dtype for correctness needs it)."""
    set_x64(True)


def set_x64(on: bool):
    """JAX's float64 mode on or off (a Dask worker mirrors its client's)."""
    import jax

    if bool(jax.config.jax_enable_x64) != bool(on):
        jax.config.update("jax_enable_x64", bool(on))


def select_device(name: str):
    """Make ``name``'s first device JAX's default for this process and return it.

    Raises InputError (naming ``--device``) when ``name`` is unknown, or is
    "gpu" and JAX sees no GPU. Changing the default device after arrays have
    been placed is harmless: the sweep's inputs are NumPy arrays, placed at
    each call.
    """
    import jax

    if name not in DEVICES:
        raise InputError(f"--device {name!r}: expected one of {list(DEVICES)}")
    if name == "auto":
        return jax.devices()[0]
    try:
        device = jax.devices(name)[0]
    except RuntimeError:
        seen = sorted({d.platform for d in jax.devices()})
        raise InputError(
            f"--device {name}: JAX sees no {name.upper()} here (platforms: {', '.join(seen)}); install a jaxlib "
            "with GPU support (e.g. pip install 'jax[cuda12]'), or use --device cpu or auto"
        ) from None
    jax.config.update("jax_default_device", device)
    return device


def persistent_compilation_cache(settings: Settings):
    """Keep XLA's compiled programs on disk (JAX's persistent compilation cache), so a rollout compiled
    once on this machine loads in about a second next time: the CLI's compiles are paid once per system,
    mode and batch shape. ``settings.xla_cache`` names the directory; "0" turns it off.

    Every program is kept, however quickly it compiled (JAX's default keeps only those over 1 s): a CLI
    process's compiles are mostly under a second each (a (nh,h) paper rollout's 0.8 s, its error signals',
    the Frenet placement of a sweep's runs, a chunk function near 1 s) and together cost seconds per
    process. Measured on a 2-core EPYC, warm `jaxmm simulate --system nhh`: 9.7-10.5 s with the 1 s
    threshold (nothing of it cached), 6.2-8.6 s with none; the cache held 26 entries, 180 kB."""
    import jax

    if settings.xla_cache == "0" or jax.config.jax_compilation_cache_dir:
        return
    jax.config.update("jax_compilation_cache_dir", settings.xla_cache or str(settings.cache_dir / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def standard_dtype_promotion():
    """A context in which JAX's standard (implicit) dtype promotion applies, whatever the process chose.

    For third-party numerics that mix integer widths internally (optax's L-BFGS indexes its memory with an
    int32 counter against int64 ranges), so that they also run where strict promotion is on (the tests).
    Scoped: the setting is restored on exit.
    """
    import jax

    return jax.numpy_dtype_promotion("standard")
