"""The device a sweep runs on: ``--device auto|cpu|gpu``.

The simulator itself is device-agnostic (plain jit, inputs from NumPy); this
edge only picks JAX's default device for the process. ``auto`` keeps JAX's own
choice, which is a GPU whenever a CUDA/ROCm jaxlib sees one, else the CPU.
"""

from __future__ import annotations

from ..errors import InputError

DEVICES = ("auto", "cpu", "gpu")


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
