"""Per-rollout diagnostics, accumulated inside the compiled scan as codes.

Nothing here raises inside compiled code: problems are bits in ``flags``
(an int32 bitmask, the bits of :mod:`jaxmm.outcomes`), turned into words at the
edges by :func:`jaxmm.outcomes.describe_flags`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import frozen
from .outcomes import FLAG_BITS, FLAG_FRENET_ARM, FLAG_FRENET_PLATFORM, FLAG_NONFINITE, FLAG_SINGULAR


@frozen
class Diagnostics:
    """Per-rollout diagnostics (one rollout; batched results carry a leading axis).

    ``flags``: int32 bitmask of :mod:`jaxmm.outcomes`' flag bits; ``first_flag_step``:
    step index at which the first flag was raised (-1 if none); ``first_step`` (4,): the
    same per flag, in bit order (:data:`jaxmm.outcomes.FLAG_BITS`); ``peak_tau`` (n_tau,):
    max |tau_i| over the run; ``min_margin_platform``, ``min_margin_arm``: the
    smallest 1 - c l met; ``min_rcond``: smallest reciprocal condition number
    of K_l or J; ``max_kl_norm``: largest spectral norm of K_l (nh,nh) or J (nh,h);
    ``det_last``: the signed determinant of K_l or J at the last step folded in
    (NaN before the first), kept to see its sign change.

    The SINGULAR flag is raised at a step where rcond < singular_tol *or* where
    det changed sign since the previous step: the matrix passed through a
    singularity between the two samples (a fast crossing that rcond, sampled once
    per step, can miss). ``first_step`` of SINGULAR is then the step after the
    crossing.
    """

    flags: jax.Array
    first_flag_step: jax.Array
    first_step: jax.Array
    peak_tau: jax.Array
    min_margin_platform: jax.Array
    min_margin_arm: jax.Array
    min_rcond: jax.Array
    max_kl_norm: jax.Array
    det_last: jax.Array


def init(n_tau: int, dtype) -> Diagnostics:
    inf = jnp.array(jnp.inf, dtype)
    return Diagnostics(
        flags=jnp.array(0, jnp.int32),
        first_flag_step=jnp.array(-1, jnp.int32),
        first_step=jnp.full(len(FLAG_BITS), -1, jnp.int32),
        peak_tau=jnp.zeros(n_tau, dtype),
        min_margin_platform=inf,
        min_margin_arm=inf,
        min_rcond=inf,
        max_kl_norm=jnp.zeros((), dtype),
        det_last=jnp.array(jnp.nan, dtype),
    )


def update(d: Diagnostics, step, x, info, *, singular_tol, frenet_tol) -> Diagnostics:
    """Fold the state ``x`` at step index ``step`` and its StepInfo into ``d``."""
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(info.tau))
    # det changed sign since the last step: a singularity was crossed in between (NaN compares false)
    crossed = jnp.sign(info.det) * jnp.sign(d.det_last) < 0
    # Each flag needs its condition observed: a NaN margin or rcond (a state that
    # already blew up) raises only NONFINITE, not every other flag too.
    new = (
        jnp.where(finite, 0, FLAG_NONFINITE)
        | jnp.where(info.margin_platform <= frenet_tol, FLAG_FRENET_PLATFORM, 0)
        | jnp.where(info.margin_arm <= frenet_tol, FLAG_FRENET_ARM, 0)
        | jnp.where((info.rcond < singular_tol) | crossed, FLAG_SINGULAR, 0)
    ).astype(jnp.int32)
    first = jnp.where((d.first_flag_step < 0) & (new != 0), step, d.first_flag_step).astype(jnp.int32)
    bits = jnp.array(FLAG_BITS, jnp.int32)
    first_each = jnp.where((d.first_step < 0) & ((new & bits) != 0), step, d.first_step).astype(jnp.int32)
    return Diagnostics(
        flags=d.flags | new,
        first_flag_step=first,
        first_step=first_each,
        peak_tau=jnp.fmax(d.peak_tau, jnp.abs(info.tau)),
        min_margin_platform=jnp.fmin(d.min_margin_platform, info.margin_platform),
        min_margin_arm=jnp.fmin(d.min_margin_arm, info.margin_arm),
        min_rcond=jnp.fmin(d.min_rcond, info.rcond),
        max_kl_norm=jnp.fmax(d.max_kl_norm, info.kl_norm),
        det_last=jnp.asarray(info.det, d.det_last.dtype),
    )
