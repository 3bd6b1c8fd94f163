"""What the two closed loops share: state layout, the plant, the mode switch.

A system is a static Python object (never traced). Its numerical methods are
pure functions of one instance: ``x`` (n_x,), a gains pytree, plant and
nominal parameter pytrees and a task pytree (the desired paths). Batching is
done by the caller (``jaxmm.simulate``) with ``vmap``.

The closed-loop right-hand side has two modes (static):
- ``"dynamic"``: the plant Q* zetadot + C* zeta + D* = B* tau (plant
  parameters) driven by the dynamic controller (nominal parameters);
- ``"kinematic"`` (ideal): zeta = zeta_r exactly; the velocity slots of the
  state then carry zeta_r (set at the start, advanced with its exact
  derivative) and are never read by the right-hand side.

Two departures from the ideal loop, both plant-side and unknown to the controller:
actuator limits (``plant.tau_max``: the plant receives clip(tau, -tau_max, tau_max); None, the default,
compiles the loop without the clip) and
measurement noise (``task.sensor``: the controller computes from q + n_q, zeta + n_zeta,
the plant moves with the true state; the error signals, margins and Lyapunov function the
summaries read are those of the true state).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import linalg
from .._pytree import array, frozen
from ..choices import MODES
from ..controllers import computed_torque
from ..linalg import extreme_singular_values
from ..models import lagrange
from ..paths import PLANAR_KINDS


@frozen
class StepInfo:
    """Per-evaluation by-products of the right-hand side (used for diagnostics and output).

    ``tau`` (n_tau,) applied torques (zeros in kinematic mode); ``zeta_r`` (m,)
    reference velocities; ``margin_platform``, ``margin_arm``: 1 - c l of the
    platform and of the arm's Frenet frame (+inf where the arm has none);
    ``rcond``: reciprocal condition number of K_l (nh,nh) or J (nh,h);
    ``kl_norm``: spectral norm of K_l (nh,nh) or J (nh,h); ``det``: the signed
    determinant of the same matrix (a sign change between two steps is a pass
    through a singularity that no sample of ``rcond`` need see); ``errors`` (2,):
    path-following error norms of (platform, arm): ||(l, theta~)|| and
    ||xi_m|| (nh,nh) or ||(e_p, e_s)|| (nh,h); ``lyapunov``: the paper's
    Lyapunov function, (34) for (nh,h), (39) for (nh,nh); ``stiffness``: an
    upper estimate of the largest |eigenvalue| of the closed loop's fast
    dynamics (see :func:`velocity_error_rate`), so that stiffness * dt is the
    |lambda dt| RK4 meets; ``saturated`` (n_tau,): 1 where the controller's torque exceeded the
    plant's limit (the plant then received the limit; ``tau`` is what it received), else 0.
    """

    tau: jax.Array
    zeta_r: jax.Array
    margin_platform: jax.Array
    margin_arm: jax.Array
    rcond: jax.Array
    kl_norm: jax.Array
    det: jax.Array
    errors: jax.Array
    lyapunov: jax.Array
    stiffness: jax.Array
    saturated: jax.Array


SEED_LIMIT = 2**24  # noise seeds are whole numbers below this: exact in float32 as well as float64


@frozen
class Sensor:
    """Measurement noise on what the controller sees: q_measured = q + n_q, zeta_measured = zeta + n_zeta.

    ``sigma``, ``bias`` (n_q + n_zeta,): per coordinate, in layout order (q, then zeta): the standard deviation
    of a Gaussian error and a constant offset. ``seed``: the rollout's noise seed (a whole number, 0 <= seed <
    2^24, held as a float like every leaf). ``sample`` (n_q + n_zeta,): the error of the current RK4 step,
    bias + sigma N(0, 1) with the normal draw of :func:`measurement_error`, written by the rollout before each
    step (:func:`jaxmm.integrate.rollout`'s ``perturb``) and held over its four stages, so that the step is an
    ordinary deterministic RK4 step. Controller states (the (nh,h) s, sdot) are internal: never noisy.
    """

    seed: jax.Array = array(0)
    sigma: jax.Array = array(1)
    bias: jax.Array = array(1)
    sample: jax.Array = array(1)


def measurement_error(sensor: Sensor, step):
    """The measurement error of RK4 step ``step`` (an int32 index): bias + sigma * N(0, I).

    Counter-based: the draw is a function of (seed, step) alone (``jax.random.fold_in`` of the seed's key by the
    step index), never of a carried generator state, so a rollout's noise is the same whatever the batch it runs
    in, its position there, the device or the scheduler.
    """
    key = jax.random.fold_in(jax.random.key(sensor.seed.astype(jnp.uint32)), step)
    return sensor.bias + sensor.sigma * jax.random.normal(key, sensor.sigma.shape, sensor.sigma.dtype)


def conditioning(M, first_column_orthogonal: bool = False):
    """(rcond, spectral norm) of a 2x2 or 3x3 matrix, in closed form (``first_column_orthogonal``: see
    :func:`jaxmm.linalg.extreme_singular_values`)."""
    lo, hi = extreme_singular_values(M, first_column_orthogonal)
    return lo / hi, hi


def quadratic_root_max(a, b):
    """max |r| over the roots of r^2 + a r + b (a, b >= 0)."""
    disc = a**2 - 4.0 * b
    return jnp.where(disc >= 0, 0.5 * (a + jnp.sqrt(jnp.maximum(disc, 0.0))), jnp.sqrt(jnp.abs(b)))


def platform_rate(g):
    """Largest |root| of the Samson loop linearised about the path: r^2 + k3 r + k2 v^2."""
    return quadratic_root_max(g.k3, g.k2 * g.v**2)


def velocity_error_rate(Qs, A, iterations=12):
    """Upper estimate of the spectral radius of Q*^-1 A (the velocity-error dynamics
    Q* Edot = -A E with A = K + C* + C_K, paper (33)).

    With Q* = L L^T, Q*^-1 A is similar to M = L^-1 A L^-T, whose spectral norm
    (>= its spectral radius, equal when M is normal, as it nearly is when K
    dominates) comes from ``iterations`` power iterations on M^T M started at
    (1, ..., 1). Cheap and free of iterative eigensolvers, which are slow inside
    the scan.

    The iterations are arranged for a short dependency chain, which is what they
    cost in the C kernels (a serial chain of 12 normalised matrix-vector products
    was half the time of the (nh,h) all-outputs kernel): B = M^T M / trace is
    prescaled once (its top eigenvalue is in [1/n, 1], so B^12 1 cannot overflow and
    shrinks by at most n^-12 along the top eigenvector: no per-iteration
    normalisation is needed unless (1, ..., 1) is orthogonal to that eigenvector,
    where every power iteration from it fails alike), B^4 comes
    from two squarings, and the Rayleigh quotient of v = B^iterations 1 is the
    estimate. The iterate's direction, hence the result, is that of the
    normalised power iteration; only rounding differs.
    """
    L = linalg.cholesky(Qs)  # jaxmm.linalg, not LAPACK: see there (a hang at large batches on XLA:CPU)
    tri = linalg.solve_triangular
    M = tri(L, tri(L, A.T, lower=True).T, lower=True)
    MtM = M.T @ M
    tiny = jnp.finfo(M.dtype).tiny
    B = MtM / jnp.maximum(jnp.trace(MtM), tiny)
    B4 = B @ B
    B4 = B4 @ B4
    v = jnp.ones(M.shape[0], M.dtype)
    for _ in range(iterations // 4):
        v = B4 @ v
    for _ in range(iterations % 4):
        v = B @ v
    return jnp.sqrt(jnp.maximum(v @ MtM @ v, 0.0) / jnp.maximum(v @ v, tiny))


class System:
    """Base class; see :mod:`jaxmm.systems.nhh` and :mod:`jaxmm.systems.nhnh`."""

    name: str
    description: str
    mechanism: object
    Params: type
    Gains: type
    Task: type
    q_names: tuple[str, ...]
    zeta_names: tuple[str, ...]
    ctrl_names: tuple[str, ...] = ()
    tau_names: tuple[str, ...]
    # The path kinds each part of the task may take, by name (jaxmm.paths.PLANAR_KINDS / SPATIAL_KINDS).
    path_kinds: dict = {"platform": PLANAR_KINDS}

    # --- layout ---------------------------------------------------------------
    @property
    def state_names(self) -> tuple[str, ...]:
        return self.q_names + self.zeta_names + self.ctrl_names

    @property
    def n_x(self) -> int:
        return len(self.state_names)

    def split(self, x):
        """(q, zeta, c): coordinates, auxiliary velocities, controller states."""
        nq, nz = len(self.q_names), len(self.zeta_names)
        return x[:nq], x[nq : nq + nz], x[nq + nz :]

    def __repr__(self):
        return f"<jaxmm system {self.name}>"

    # --- to be provided by subclasses -----------------------------------------
    def paper_state(self):
        raise NotImplementedError

    def paper_gains(self):
        raise NotImplementedError

    def paper_task(self):
        raise NotImplementedError

    def K_diag(self, gains):
        raise NotImplementedError

    def reference(self, q, c, gains, nominal, task):
        """(zeta_r, cdot, info): kinematic controller. ``cdot`` is the controller-state derivative."""
        raise NotImplementedError

    # --- shared ---------------------------------------------------------------
    def reduced(self, q, zeta, params, coriolis="christoffel"):
        return lagrange.reduce(self.mechanism, q, zeta, params, coriolis)

    def linearized_reference(self, q, c, gains, nominal, task):
        """(zeta_r, cdot, info, rate) where ``rate(qdot, cdot)`` is the exact time derivative of zeta_r.

        The reference depends on positions only (q and, for (nh,h), s), so the
        derivative along the motion is one forward-mode product (no finite
        differences, no second evaluation of the controller).
        """

        def ref(q_, c_):
            zr, cdot, info = self.reference(q_, c_, gains, nominal, task)
            return zr, (cdot, info)

        zr, lin, (cdot, info) = jax.linearize(ref, q, c, has_aux=True)
        return zr, cdot, info, lin

    def rhs(self, x, gains, plant, nominal, task, *, mode="dynamic", coriolis="christoffel", correction=True):
        """Closed-loop xdot (n_x,) and a StepInfo.

        The controller differentiates its reference along the motion it
        believes in, qdot = G(q; nominal) zeta; the plant moves with
        G(q; plant) zeta (they differ only under model mismatch in a2, a3).
        With a ``task.sensor`` the controller sees q and zeta plus the step's
        measurement error; with finite ``plant.tau_max`` the plant receives the
        controller's torques clipped to the limits.
        """
        q, zeta, c = self.split(x)
        mech = self.mechanism
        sensor = getattr(task, "sensor", None)
        if sensor is None:
            q_m, zeta_m = q, zeta
        else:
            nq = len(self.q_names)
            q_m, zeta_m = q + sensor.sample[:nq], zeta + sensor.sample[nq:]
        # One model, seen exactly: the controller's terms serve the plant too (G, the reduction).
        shared = plant is nominal and sensor is None
        zr, cdot, info, rate = self.linearized_reference(q_m, c, gains, nominal, task)
        if sensor is not None:  # what the summaries judge is the true motion, not what the controller saw
            info = self.reference(q, c, gains, nominal, task)[2]
        lyapunov, stiffness = info.pop("V_kin"), info.pop("kin_rate")
        if mode == "kinematic":
            G_c = mech.G(q_m, nominal)
            G_p = G_c if shared else mech.G(q, plant)
            zr_dot = rate(G_c @ zr, cdot)
            tau = jnp.zeros(mech.n_tau, x.dtype)
            saturated = tau
            xdot = jnp.concatenate([G_p @ zr, zr_dot, cdot])
        elif mode == "dynamic":
            red_c = self.reduced(q_m, zeta_m, nominal, coriolis)
            zr_dot = rate(red_c.G @ zeta_m, cdot)  # G(q; nominal), from the reduction
            K = self.K_diag(gains)
            # C_K = 1/2 (dQ*/dt - C* - C*^T) vanishes identically for the Christoffel C (Property 1;
            # tests/test_models.py checks it to rounding), so adding it only costs work: it is skipped.
            use_ck = correction and coriolis != "christoffel"
            tau_c = computed_torque(red_c, zeta_m, zr, zr_dot, K, use_ck)
            red_p = red_c if shared else self.reduced(q, zeta, plant, coriolis)
            # With an exact model B* tau_c is B* B*^-1 (...), which the generated form cancels exactly.
            free = red_p.Bs @ tau_c - red_p.Cs @ zeta - red_p.Ds
            if getattr(plant, "tau_max", None) is None:  # no limits (static: the pytree's structure)
                tau, saturated = tau_c, jnp.zeros_like(tau_c)
                zeta_dot = linalg.solve(red_p.Qs, free)
            else:
                # The actuators deliver at most tau_max (the controller does not know); min(max(.)): primitives
                # the generated form has rules for; +inf leaves an input's tau_c exactly.
                lim = jnp.asarray(plant.tau_max, x.dtype)
                tau = jnp.minimum(jnp.maximum(tau_c, -lim), lim)
                saturated = (jnp.abs(tau_c) > lim).astype(x.dtype)
                # Unsaturated, the plant's force is the unlimited loop's own (a run that never saturates is that of
                # tau_max = inf, bit for bit); saturated, B* tau itself (B* tau_c + B* (tau - tau_c) would cancel
                # large terms).
                held = red_p.Bs @ tau - red_p.Cs @ zeta - red_p.Ds
                zeta_dot = linalg.solve(red_p.Qs, jnp.where(jnp.max(saturated) > 0, held, free))
            xdot = jnp.concatenate([red_p.G @ zeta, zeta_dot, cdot])
            E = zeta - zr
            lyapunov = lyapunov + 0.5 * E @ red_c.Qs @ E
            A = jnp.diag(K) + red_c.Cs + (red_c.CK if use_ck else 0.0)
            stiffness = jnp.maximum(stiffness, velocity_error_rate(red_p.Qs, A))
        else:
            raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
        return xdot, StepInfo(tau=tau, zeta_r=zr, lyapunov=lyapunov, stiffness=stiffness, saturated=saturated,
                              **info)  # fmt: skip

    def plant_rhs(self, x, tau, plant, coriolis="christoffel"):
        """Open-loop plant: xdot (n_x,) under torques ``tau`` (n_tau,); controller states frozen.

        qdot = G zeta, zetadot = Q*^-1 (B* tau - C* zeta - D*).
        """
        q, zeta, c = self.split(x)
        red = self.reduced(q, zeta, plant, coriolis)
        zeta_dot = linalg.solve(red.Qs, red.Bs @ tau - red.Cs @ zeta - red.Ds)
        return jnp.concatenate([red.G @ zeta, zeta_dot, jnp.zeros_like(c)])

    def initial_state(self, x0, gains, nominal, task, mode):
        """The state a rollout starts from: x0, with zeta := zeta_r(x0) in kinematic mode."""
        if mode != "kinematic":
            return x0
        q, _, c = self.split(x0)
        zr, _, _ = self.reference(q, c, gains, nominal, task)
        return jnp.concatenate([q, zr, c])

    def energy(self, x, params):
        """T + U of the mechanism (potential from world z = 0)."""
        q, zeta, _ = self.split(x)
        qdot = self.mechanism.G(q, params) @ zeta
        return lagrange.kinetic_energy(self.mechanism, q, qdot, params) + lagrange.potential_energy(
            self.mechanism, q, params
        )
