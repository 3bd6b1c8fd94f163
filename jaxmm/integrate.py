"""Fixed-step RK4 in ``lax.scan``: one rollout of a vector field, with its summaries.

A :class:`VectorField` is a value: a right-hand side ``field(x, args) -> (xdot,
info)`` (``info`` carries what the summaries and diagnostics read: torques, errors,
margins, conditioning, the Lyapunov function, a stiffness estimate; see
:class:`jaxmm.systems.base.StepInfo`), optionally with an xdot-only ``rate`` and a
fused RK4 ``step``. It is built before jit (:mod:`jaxmm.fields`: the autodiff
reference or the generated closed form); :func:`rollout` neither knows nor imports
how it was made.

:func:`rollout` is a pure function of one system instance (no jit, no vmap):
:class:`jaxmm.Simulator` jits and batches it at the edge, and it can be
differentiated with ``jax.grad``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from . import summaries as _summ
from .summaries import SummaryConfig


@dataclasses.dataclass(frozen=True, eq=False)
class VectorField:
    """A closed-loop right-hand side (static: hashed by identity, so one field compiles once).

    ``fn(x, args) -> (xdot, info)``: x (n_x,), args any pytree (for the systems: (gains,
    plant, nominal, task)). ``rate(x, args) -> xdot``, if given, must equal ``fn(x, args)[0]``
    (RK4's stages 2-4 call it: a kernel that computes xdot alone). ``step(x, dt, args) ->
    (x_next, info at x)``, if given, is one classical RK4 step equal to :func:`rk4_step` on
    ``fn`` to rounding (a fused kernel). ``kind`` says what it is (recorded with results).
    """

    fn: Callable
    rate: Callable | None = None
    step: Callable | None = None
    kind: str = "custom"

    def __call__(self, x, args):
        return self.fn(x, args)


def rk4_step(f, x, dt, rate=None):
    """One classical RK4 step of xdot = f(x)[0]; also returns f(x)[1] at the step's start.

    ``rate(x)``, if given, must equal ``f(x)[0]``: stages 2-4 call it instead of f (a kernel that
    computes xdot alone; under XLA unused outputs are dropped anyway).
    """
    rate = rate or (lambda y: f(y)[0])
    k1, info = f(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), info


def field_step(field: VectorField, x, dt, args):
    """One RK4 step of ``field`` (its fused ``step`` when it has one): (x_next, info at x)."""
    if field.step is not None:
        return field.step(x, dt, args)
    rate = None if field.rate is None else (lambda y: field.rate(y, args))
    return rk4_step(lambda y: field(y, args), x, dt, rate)


def rollout(field: VectorField, x0, args, *, dt, n_save, save_every, singular_tol=1e-6, frenet_tol=0.0,
            summary: SummaryConfig | None = None, perturb: Callable | None = None):  # fmt: skip
    """Integrate ``field`` from ``x0`` for ``n_save * save_every`` RK4 steps of size ``dt``.

    Returns ``(xs, taus, diag)``: states (n_save + 1, n_x) and torques
    (n_save + 1, n_tau) at t = k * save_every * dt, k = 0..n_save, and the
    :class:`~jaxmm.diagnostics.Diagnostics` of every step (and the end state).
    With ``summary`` (a :class:`~jaxmm.summaries.SummaryConfig`), a fourth
    item follows: the metrics dict of :func:`jaxmm.summaries.finalize`. Only the
    decimated trajectory is kept: memory does not grow with ``save_every``.

    ``perturb(args, step) -> args``, if given, gives the arguments the field sees during RK4 step ``step``
    (an int32 index; ``n_save * save_every`` for the end state), the same for its four stages: how a
    measurement error sampled per step reaches the right-hand side as an explicit input, keeping each step
    an ordinary deterministic RK4 step. It must be a function of (args, step) alone (a counter-based draw),
    so that a rollout does not depend on how it is batched. A rollout with ``perturb`` is integrated step by
    step here: a kernel that runs many steps per call cannot take a new input each step.
    """
    cfg = summary or SummaryConfig()
    n_steps = n_save * save_every
    tau_shape = jax.eval_shape(field, x0, args)[1].tau

    def upd(acc, k, x, info):
        return _summ.update(acc, k, x, info, dt=dt, t_tail=cfg.tail_start * n_steps * dt, cfg=cfg,
                            singular_tol=singular_tol, frenet_tol=frenet_tol)  # fmt: skip

    def args_at(k):
        return args if perturb is None else perturb(args, k)

    def step(carry, j):
        x, acc, k, tau_saved = carry
        x_new, info = field_step(field, x, dt, args_at(k))
        # The saved torque is the one applied at the block's first state (RK4 stage 1);
        # selecting it here keeps a single RK4 copy in the compiled loop body.
        tau_saved = jnp.where(j == 0, info.tau, tau_saved)
        return (x_new, upd(acc, k, x, info), k + 1, tau_saved), None

    def block(carry, _):
        x, acc, k = carry
        tau0 = jnp.zeros(tau_shape.shape, tau_shape.dtype)
        (x_end, acc, k, tau), _ = jax.lax.scan(step, (x, acc, k, tau0), jnp.arange(save_every))
        return (x_end, acc, k), (x, tau)

    acc0 = _summ.init(tau_shape.shape[0], x0.dtype)
    (xT, acc, k), (xs, taus) = jax.lax.scan(block, (x0, acc0, jnp.array(0, jnp.int32)), None, length=n_save)
    _, infoT = field(xT, args_at(k))
    acc = upd(acc, k, xT, infoT)
    xs, taus = jnp.concatenate([xs, xT[None]]), jnp.concatenate([taus, infoT.tau[None]])
    if summary is None:
        return xs, taus, acc.diag
    return xs, taus, acc.diag, _summ.finalize(acc, dt=dt, n_steps=n_steps, cfg=cfg)
