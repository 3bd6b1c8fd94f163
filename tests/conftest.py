"""Test configuration: what a program using jaxmm does first, and strict dtypes.

- one XLA CPU host device per core (jaxmm.use_host_devices, before any JAX computation), so batches are split
  over the cores as in the CLI;
- float64 everywhere (the project's default for correctness);
- strict dtype promotion: an implicit int/float or float32/float64 mix is an error, not a silent cast.
"""

import os

import jax

import jaxmm

jaxmm.use_host_devices(int(os.environ["JAXMM_HOST_DEVICES"]) if os.environ.get("JAXMM_HOST_DEVICES") else None,
                       xla_flags=os.environ.get("XLA_FLAGS", ""))  # fmt: skip
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
