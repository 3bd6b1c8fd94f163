"""Shared test references and helpers (imported by the test modules as ``from helpers import ...``).

- :func:`rel`: the error measure the agreement tests use (relative, with an absolute floor of 1, infinities of the
  same sign and NaN pairs equal);
- :func:`random_states`: states around a system's paper state (positions perturbed by 0.3, velocities random);
- :func:`per_step`: a Simulator whose fields run one RK4 step per call (the multi-step kernel stripped off);
- :data:`TOL`: the tolerance between the generated right-hand side and the autodiff reference; ``DTYPE_TOL``:
  per-dtype tolerances of end states against a float64 run.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

TOL = 1e-12  # the generated form against the reference (relative, with an absolute floor of 1)
# End states after a short rollout against float64: rounding accumulated over the steps (float32: 8e-7 to 1.4e-5
# measured after 0.2 s, test_dtypes.py)
DTYPE_TOL = {"float64": 1e-12, "float32": 1e-4}


def rel(a, b) -> float:
    """max |a - b| / (1 + |a|), with equal infinities and NaN pairs counted equal."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    same = (np.isnan(a) & np.isnan(b)) | (np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b)))
    with np.errstate(invalid="ignore"):  # inf - inf where both are +inf (no arm Frenet frame): masked
        err = np.where(same, 0.0, np.abs(a - b) / (1.0 + np.abs(a)))
    return float(np.max(err)) if err.size else 0.0


def random_states(system, n: int, seed: int):
    """(n, n_x) states: the paper state's positions plus N(0, 0.3^2), velocities and controller states N(0, 0.5^2)."""
    rng = np.random.default_rng(seed)
    x0 = np.asarray(system.paper_state())
    xs = x0 + rng.normal(0.0, 0.3, (n, x0.size))
    xs[:, len(system.q_names) :] = rng.normal(0.0, 0.5, (n, x0.size - len(system.q_names)))
    return jnp.asarray(xs)


def per_step(sim):
    """``sim`` with its fields stripped of the multi-step kernel: each RK4 step one kernel call, the summaries in
    XLA (the path the multi-step kernel replaces)."""
    from jaxmm.integrate import VectorField

    sim._fields = {k: VectorField(fn=f.fn, rate=f.rate, step=f.step, kind=f.kind) for k, f in sim._fields.items()}
    return sim
