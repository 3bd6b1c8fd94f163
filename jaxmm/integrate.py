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
    ``fn`` to rounding (a fused kernel). ``steps(x, acc, step, args, dt, t_tail, n, n_intervals, m) -> (x
    after, acc, xs (m, n_x), taus (m, n_tau))``, if given, runs ``n_intervals`` (<= m; m one of
    ``steps.rows``) save intervals of ``n`` such steps with :func:`jaxmm.summaries.update` folded in after each
    step's first stage, in one kernel call, returning each interval's start state and torque (rows past
    n_intervals zero), for the summary settings ``steps_config`` = (SummaryConfig, singular_tol, frenet_tol)
    only; ``acc`` is the accumulator packed by ``steps.pack`` (``steps.unpack`` gives the pytree back). ``kind``
    says what it is (recorded with results).
    """

    fn: Callable
    rate: Callable | None = None
    step: Callable | None = None
    kind: str = "custom"
    steps: Callable | None = None
    steps_config: tuple | None = None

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
    decimated trajectory is kept: memory does not grow with ``save_every``. A field with a multi-step kernel
    for these summary settings (``field.steps``) runs each save interval in one call.

    ``perturb(args, step) -> args``, if given, gives the arguments the field sees during RK4 step ``step``
    (an int32 index; ``n_save * save_every`` for the end state), the same for its four stages: how a
    measurement error sampled per step reaches the right-hand side as an explicit input, keeping each step
    an ordinary deterministic RK4 step. It must be a function of (args, step) alone (a counter-based draw),
    so that a rollout does not depend on how it is batched. A rollout with ``perturb`` is integrated step by
    step here, never by the multi-step kernel: a kernel that runs many steps per call cannot take a new
    input each step (its draws would have to be generated inside it).
    """
    cfg = summary or SummaryConfig()
    n_steps = n_save * save_every
    tau_shape = jax.eval_shape(field, x0, args)[1].tau
    t_tail = cfg.tail_start * n_steps * dt
    # A perturbation is a new input every step, which the multi-step kernel (many steps per call on fixed
    # arguments) cannot take: such a rollout runs step by step (`block`).
    fused = perturb is None and field.steps is not None and field.steps_config == (cfg, singular_tol, frenet_tol)

    def upd(acc, k, x, info):
        return _summ.update(acc, k, x, info, dt=dt, t_tail=t_tail, cfg=cfg, singular_tol=singular_tol,
                            frenet_tol=frenet_tol)  # fmt: skip

    def args_at(k):
        return args if perturb is None else perturb(args, k)

    def step(carry, _):
        x, acc, k, tau_saved, first = carry
        x_new, info = field_step(field, x, dt, args_at(k))
        # The saved torque is the one applied at the block's first state (RK4 stage 1);
        # selecting it here keeps a single RK4 copy in the compiled loop body.
        tau_saved = jnp.where(first, info.tau, tau_saved)
        return (x_new, upd(acc, k, x, info), k + 1, tau_saved, jnp.array(False)), None

    def block(carry, _):
        x, acc, k = carry
        tau0 = jnp.zeros(tau_shape.shape, tau_shape.dtype)
        # No xs: nothing of size save_every is materialised (a sweep saves nothing, so save_every = n_steps).
        (x_end, acc, k, tau, _), _ = jax.lax.scan(step, (x, acc, k, tau0, jnp.array(True)), None, length=save_every)
        return (x_end, acc, k), (x, tau)

    acc0 = _summ.init(tau_shape.shape[0], x0.dtype)
    if fused:  # many save intervals per kernel call: the same steps and updates as `block`
        m = max(r for r in field.steps.rows if r <= n_save) if n_save > 1 else 1
        n_calls = -(-n_save // m)

        def calls(carry, j):
            x, acc, k = carry
            n_int = jnp.minimum(m, n_save - j * m).astype(jnp.int32)
            x_end, acc, xs_j, taus_j = field.steps(x, acc, k, args, dt, t_tail, save_every, n_int, m)
            return (x_end, acc, k + n_int * save_every), (xs_j, taus_j)

        # The accumulator crosses the loop packed in one float64 vector: carried leaf by leaf, each call cost
        # XLA a copy or two conversions per leaf (about 45 small operations around the one custom call).
        (xT, acc, k), (xs, taus) = jax.lax.scan(
            calls, (x0, field.steps.pack(acc0), jnp.array(0, jnp.int32)), jnp.arange(n_calls, dtype=jnp.int32)
        )
        acc = field.steps.unpack(acc)
        xs, taus = xs.reshape(-1, xs.shape[-1])[:n_save], taus.reshape(-1, taus.shape[-1])[:n_save]
    else:
        (xT, acc, k), (xs, taus) = jax.lax.scan(block, (x0, acc0, jnp.array(0, jnp.int32)), None, length=n_save)
    _, infoT = field(xT, args_at(k))
    acc = upd(acc, k, xT, infoT)
    xs, taus = jnp.concatenate([xs, xT[None]]), jnp.concatenate([taus, infoT.tau[None]])
    if summary is None:
        return xs, taus, acc.diag
    return xs, taus, acc.diag, _summ.finalize(acc, dt=dt, n_steps=n_steps, cfg=cfg)
