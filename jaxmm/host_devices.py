"""Use every CPU core: XLA host devices, over which :class:`jaxmm.Simulator` splits a batch.

XLA's CPU backend runs one jitted computation on one device; elementwise
batch work inside it is not spread over cores. Several *host devices*
(``--xla_force_host_platform_device_count``) plus a batch sharded over them
(``jax.sharding``) keep every core busy. XLA reads the flag when the CPU
backend starts, so :func:`configure` must run before the first computation;
``import jaxmm`` calls it. The count is ``$JAXMM_HOST_DEVICES`` if set
(``1`` turns this off), else the number of cores this process may use. An
explicit device count already in ``$XLA_FLAGS`` is left alone. Dask workers
are started with one device each (:mod:`jaxmm.sweep.dist`).

Sharding splits the batch into equal parts, one per device, each running the
same per-rollout code, so results do not depend on the device count
(tests/test_host_devices.py checks bit equality).
"""

from __future__ import annotations

import os

ENV = "JAXMM_HOST_DEVICES"
FLAG = "--xla_force_host_platform_device_count"


def default_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def configure(environ=os.environ) -> int | None:
    """Add the host-device flag to ``XLA_FLAGS`` (see the module docstring); returns the count set, or None."""
    flags = environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return None
    raw = environ.get(ENV, "").strip()
    try:
        n = int(raw) if raw else default_count()
    except ValueError:
        raise ValueError(f"${ENV} must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"${ENV} must be a positive integer, got {raw!r}")
    if n == 1:
        return None
    environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    return n


def batch_sharding(batch_size: int | None):
    """A NamedSharding splitting axis 0 over the CPU devices, or None (one device, no batch, or a batch
    that does not divide evenly: then one device runs it, with identical results)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    if batch_size is None or len(devices) < 2 or devices[0].platform != "cpu" or batch_size % len(devices):
        return None
    mesh = Mesh(devices, ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))
