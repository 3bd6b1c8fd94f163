"""Per-rollout summaries accumulated inside the scan (memory independent of the step count).

Carried alongside the state: path-following errors of the two subsystems
(platform, arm; see ``StepInfo.errors``), their peaks and last exceedance of
the tolerance, least-squares sums for the exponential convergence rate over
the tail of the run and the mean square error over it (the steady-state level,
which is what is left when measurement noise keeps the errors from vanishing), a
count of steps where the paper's Lyapunov function increased, the steps where
each input was at its actuator limit, the largest |lambda dt| RK4 met, and the
:class:`Diagnostics`.
:func:`finalize` turns the accumulator into metrics and an outcome code.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import diagnostics as _diag
from ._pytree import frozen
from .outcomes import CONVERGED, DIVERGED, LEFT_FRENET, NOT_CONVERGED, SINGULAR, UNRESOLVED

SUBSYSTEMS = ("platform", "arm")


@dataclasses.dataclass(frozen=True)
class Metric:
    """What one entry of :func:`finalize`'s result is: trailing dimensions per rollout ("subsystem":
    SUBSYSTEMS; "tau": the system's inputs), units, a long name, and whether it is an integer code."""

    dims: tuple[str, ...]
    units: str
    long_name: str
    integer: bool = False


# The metrics of one rollout, in finalize's order: the one list the store, the CLI and the report read.
METRICS = {
    "initial_error": Metric(("subsystem",), "m, rad", "path-following error norm at t = 0"),
    "final_error": Metric(("subsystem",), "m, rad", "path-following error norm at the horizon"),
    "peak_error": Metric(("subsystem",), "m, rad", "largest path-following error norm"),
    "settling_time": Metric(("subsystem",), "s", "last time the error was above tol (0: never)"),
    "rate": Metric(("subsystem",), "1/s", "exponential convergence rate over the tail (fit of log error)"),
    "tail_rms_error": Metric(("subsystem",), "m, rad", "RMS of the error norm over the tail (steady-state level)"),
    "lyapunov_increase_fraction": Metric((), "1", "fraction of steps where the Lyapunov function increased"),
    "lyapunov_peak_increase": Metric((), "mixed", "largest one-step increase of the Lyapunov function"),
    "lyapunov0": Metric((), "mixed", "Lyapunov function at t = 0"),
    "max_lam_dt": Metric((), "1", "largest |lambda dt| RK4 met (stability bound 2.78)"),
    "unresolved_lam_dt": Metric(
        (),
        "1",
        "|lambda dt| at the first step beyond RK4's bound 2.78, before it could spoil the state (0: never beyond)",
    ),
    "outcome": Metric((), "1", "outcome class (jaxmm.outcomes.OUTCOMES)", integer=True),
    "flags": Metric((), "1", "diagnostic flags met (bitmask, jaxmm.outcomes.FLAG_NAMES)", integer=True),
    "peak_tau": Metric(("tau",), "N m or N", "largest |input| applied"),
    "saturation_fraction": Metric(("tau",), "1", "fraction of the time each input was held at its limit tau_max"),
    "max_kl_norm": Metric((), "1", "largest spectral norm of K_l (nh,nh) or J (nh,h)"),
    "min_rcond": Metric((), "1", "smallest reciprocal condition number of K_l (nh,nh) or J (nh,h)"),
    "min_margin_platform": Metric((), "1", "smallest 1 - c l of the platform"),
    "min_margin_arm": Metric((), "1", "smallest 1 - c l_m of the (nh,nh) tip (inf: no arm Frenet frame)"),
}

# RK4's stability interval on the negative real axis is about [-2.785, 0]; on
# the imaginary axis it is [-2.828i, 2.828i]. We use the smaller.
RK4_STABILITY_BOUND = 2.78


@dataclasses.dataclass(frozen=True)
class SummaryConfig:
    """Static settings of the summaries (hashable; part of the compiled configuration).

    ``tol``: error norm below which a subsystem counts as converged (and above
    which it is "not settled"); ``tail_start``: fraction of the horizon after
    which samples enter the convergence-rate fit; ``log_floor``: errors below
    this are round-off and left out of the fit; ``lyapunov_tol``: an increase
    V_{n+1} - V_n > lyapunov_tol * (1 + V_n) counts as an increase;
    ``diverge_factor``: a final error above diverge_factor * max(initial error,
    tol) counts as diverged.
    """

    tol: float = 1e-3
    tail_start: float = 0.5
    log_floor: float = 1e-12
    lyapunov_tol: float = 1e-9
    diverge_factor: float = 10.0


@frozen
class Accumulator:
    diag: _diag.Diagnostics
    err0: jax.Array  # (2,)
    err_final: jax.Array  # (2,)
    err_peak: jax.Array  # (2,)
    last_above: jax.Array  # (2,) int32, last step with error > tol (-1: never)
    ls: jax.Array  # (5, 2): n, sum t, sum t^2, sum y, sum t y with y = log(error)
    lyap0: jax.Array  # the Lyapunov function at t = 0
    lyap_prev: jax.Array
    lyap_increases: jax.Array  # int32
    lyap_peak_increase: jax.Array  # largest V_{n+1} - V_n seen
    max_lam_dt: jax.Array
    lam_dt_unresolved: jax.Array  # |lambda dt| at first_unresolved (0: never): the stiffness that broke RK4
    first_unresolved: jax.Array  # int32, first step with |lambda dt| > RK4_STABILITY_BOUND (-1: never)
    first_blowup: jax.Array  # int32, first step with an error > diverge_factor * max(initial error, tol) (-1: never)
    tail_sq: jax.Array  # (2,) sum of error^2 over the tail
    tail_n: jax.Array  # (2,) int32, samples in that sum
    saturated: jax.Array  # (n_tau,) int32, evaluations where each input was clipped to its limit


def init(n_tau: int, dtype) -> Accumulator:
    z2 = jnp.zeros(2, dtype)
    return Accumulator(
        diag=_diag.init(n_tau, dtype), err0=z2, err_final=z2, err_peak=z2,
        last_above=jnp.full(2, -1, jnp.int32), ls=jnp.zeros((5, 2), dtype),
        lyap0=jnp.array(jnp.nan, dtype), lyap_prev=jnp.array(jnp.nan, dtype), lyap_increases=jnp.array(0, jnp.int32),
        lyap_peak_increase=jnp.array(-jnp.inf, dtype), max_lam_dt=jnp.zeros((), dtype),
        lam_dt_unresolved=jnp.zeros((), dtype),
        first_unresolved=jnp.array(-1, jnp.int32), first_blowup=jnp.array(-1, jnp.int32),
        tail_sq=z2, tail_n=jnp.zeros(2, jnp.int32), saturated=jnp.zeros(n_tau, jnp.int32),
    )  # fmt: skip


def update(acc: Accumulator, step, x, info, *, dt, t_tail, cfg: SummaryConfig, singular_tol, frenet_tol):
    """Fold the state at step index ``step`` (time step * dt) and its StepInfo into ``acc``."""
    err = info.errors
    t = jnp.asarray(step, err.dtype) * dt
    in_tail = (t >= t_tail) & jnp.isfinite(err)
    in_fit = in_tail & (err > cfg.log_floor)
    y = jnp.log(jnp.where(in_fit, err, 1.0))
    tt = jnp.where(in_fit, t - t_tail, 0.0)  # centred on the tail start: keeps the sums well scaled
    w = in_fit.astype(err.dtype)
    ls = acc.ls + jnp.stack([w, w * tt, w * tt**2, w * y, w * tt * y])
    err0 = jnp.where(step == 0, err, acc.err0)
    unresolved = info.stiffness * dt > RK4_STABILITY_BOUND
    blown = jnp.any(~(err <= cfg.diverge_factor * jnp.maximum(err0, cfg.tol)))  # NaN counts as blown up
    first = lambda prev, now: jnp.where((prev < 0) & now, step, prev).astype(jnp.int32)  # noqa: E731
    dV = info.lyapunov - acc.lyap_prev
    increased = jnp.isfinite(dV) & (dV > cfg.lyapunov_tol * (1.0 + jnp.abs(acc.lyap_prev)))
    return Accumulator(
        diag=_diag.update(acc.diag, step, x, info, singular_tol=singular_tol, frenet_tol=frenet_tol),
        err0=err0,
        err_final=err,
        err_peak=jnp.fmax(acc.err_peak, err),
        last_above=jnp.where(~(err <= cfg.tol), step, acc.last_above).astype(jnp.int32),
        ls=ls,
        lyap0=jnp.where(step == 0, info.lyapunov, acc.lyap0),
        lyap_prev=info.lyapunov,
        lyap_increases=acc.lyap_increases + increased.astype(jnp.int32),
        lyap_peak_increase=jnp.fmax(acc.lyap_peak_increase, jnp.where(jnp.isfinite(dV), dV, -jnp.inf)),
        max_lam_dt=jnp.fmax(acc.max_lam_dt, info.stiffness * dt),
        lam_dt_unresolved=jnp.where(
            (acc.first_unresolved < 0) & unresolved, info.stiffness * dt, acc.lam_dt_unresolved
        ),
        first_unresolved=first(acc.first_unresolved, unresolved),
        first_blowup=first(acc.first_blowup, blown),
        tail_sq=acc.tail_sq + jnp.where(in_tail, err, 0.0) ** 2,
        tail_n=acc.tail_n + in_tail.astype(jnp.int32),
        saturated=acc.saturated + (info.saturated > 0).astype(jnp.int32),
    )


def finalize(acc: Accumulator, *, dt, n_steps: int, cfg: SummaryConfig) -> dict:
    """Metrics of one rollout (arrays; batched accumulators give batched metrics).

    Keys: ``initial_error``, ``final_error``, ``peak_error`` ((2,): platform, arm), ``settling_time`` (last time above
    tol; 0 if never; the horizon if still above at the end), ``rate`` (minus the
    least-squares slope of log error over the tail: the exponential
    convergence rate, 1/s; NaN with fewer than 3 samples above the floor), ``tail_rms_error`` ((2,): the RMS
    of the error norm over the same tail, the steady-state level; NaN without a finite sample),
    ``lyapunov_increase_fraction`` (of steps), ``lyapunov_peak_increase``,
    ``lyapunov0`` (the Lyapunov function at t = 0), ``max_lam_dt``, ``unresolved_lam_dt`` (|lambda dt| at the
    first step beyond RK4's bound: the step dt * 2.78 * safety / unresolved_lam_dt would have resolved that
    stiffness; max_lam_dt may be far larger once the state has blown up), ``outcome`` (code, see
    :mod:`jaxmm.outcomes`), plus the diagnostics' fields and ``saturation_fraction`` ((n_tau,): the fraction
    of the n_steps + 1 evaluations, each step's start and the end, where the input was at its limit): the entries
    of :data:`METRICS`, in order.
    """
    n, s1, s2, sy, sty = (acc.ls[i] for i in range(5))
    denom = n * s2 - s1**2
    slope = (n * sty - s1 * sy) / jnp.where(denom > 0, denom, 1.0)
    rate = jnp.where((n >= 3) & (denom > 0), -slope, jnp.nan)
    settled_at = jnp.where(acc.last_above < 0, 0.0, (acc.last_above + 1).astype(acc.err_final.dtype) * dt)
    settling = jnp.where(acc.last_above >= n_steps, n_steps * dt, jnp.minimum(settled_at, n_steps * dt))
    dtype = acc.err_final.dtype
    tail_rms = jnp.where(acc.tail_n > 0, jnp.sqrt(acc.tail_sq / jnp.maximum(acc.tail_n, 1).astype(dtype)), jnp.nan)
    d = acc.diag
    converged = jnp.all(acc.err_final <= cfg.tol)
    blown = ~jnp.all(jnp.isfinite(acc.err_final)) | jnp.any(
        acc.err_final > cfg.diverge_factor * jnp.maximum(acc.err0, cfg.tol)
    )
    # The class is the cause met first: the earliest flag decides (a momentary
    # pass near a J singularity that still converges stays "converged"; one met
    # only after the errors blew up does not count).
    fs = d.first_step
    big = jnp.iinfo(jnp.int32).max
    first = lambda bit: jnp.where(fs[bit] >= 0, fs[bit], big)  # noqa: E731
    t_nonfinite = first(0)
    t_frenet = jnp.minimum(first(1), first(2))
    t_blow = jnp.where(acc.first_blowup >= 0, acc.first_blowup, big)
    # A singularity met after the errors blew up is a consequence, not the cause: a state thrown about by a
    # divergence passes through det K_l = 0 (or det J = 0) on the way (seen between steps, diagnostics.update).
    t_singular = jnp.where(converged | (t_blow < first(3)), big, first(3))
    earliest = jnp.minimum(jnp.minimum(t_nonfinite, t_frenet), t_singular)
    flagged_outcome = jnp.where(
        t_singular == earliest, SINGULAR, jnp.where(t_frenet == earliest, LEFT_FRENET, DIVERGED)
    )
    # Unresolved only if the step became too stiff for RK4 while the solution was
    # still sane: a genuine divergence drives the stiffness estimate up too, but
    # only after the errors have blown up (or the state has gone non-finite).
    t_unres = jnp.where(acc.first_unresolved >= 0, acc.first_unresolved, big)
    unresolved = (t_unres < big) & (t_unres <= jnp.minimum(t_blow, earliest))
    outcome = jnp.where(
        unresolved,
        UNRESOLVED,
        jnp.where(
            earliest < big, flagged_outcome, jnp.where(converged, CONVERGED, jnp.where(blown, DIVERGED, NOT_CONVERGED))
        ),
    ).astype(jnp.int32)
    return dict(
        initial_error=acc.err0, final_error=acc.err_final, peak_error=acc.err_peak, settling_time=settling, rate=rate,
        tail_rms_error=tail_rms, lyapunov_increase_fraction=acc.lyap_increases.astype(dtype) / max(n_steps, 1),
        lyapunov_peak_increase=acc.lyap_peak_increase, lyapunov0=acc.lyap0, max_lam_dt=acc.max_lam_dt,
        unresolved_lam_dt=acc.lam_dt_unresolved, outcome=outcome,
        flags=d.flags, peak_tau=d.peak_tau, saturation_fraction=acc.saturated.astype(dtype) / (n_steps + 1),
        max_kl_norm=d.max_kl_norm, min_rcond=d.min_rcond,
        min_margin_platform=d.min_margin_platform, min_margin_arm=d.min_margin_arm,
    )  # fmt: skip
