"""A unicycle carrying an arm: the two mechanisms of docs/model.md sections 2 and 3.

Generalized coordinates q = (x, y, theta, q_r); q dot = G(q) zeta with
G = blockdiag(G1, G2) and zeta = (v, omega, arm velocities).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax.scipy.linalg import block_diag

from .._pytree import frozen
from . import platform as _platform

# The parameters that must be positive, and what each is (jaxmm.scenarios refuses an override making one zero or
# negative, naming its key): masses, inertias, link lengths, the wheel radius and the half track. The offsets d, h,
# the gear ratios a2, a3 and gravity g may take any finite value.
POSITIVE_PARAMS = {
    "m_p": "a mass", "m1": "a mass", "m2": "a mass", "m3": "a mass",
    "I_p": "an inertia", "I1": "an inertia", "I_w": "an inertia",
    "l1": "a link length", "l2": "a link length", "l3": "a link length",
    "r": "the wheel radius", "b": "the half track (half the distance between the wheels)",
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PlatformParams:
    """The unicycle's parameters (docs/model.md section 1), shared by both mobile manipulators. SI units.

    ``d``, ``h``: the arm base frame's origin at platform point (d, 0, h).
    """

    m_p: float = 10.0
    I_p: float = 0.5
    r: float = 0.1
    b: float = 0.25
    d: float = 0.2
    h: float = 0.3


@frozen
class RTRParams(PlatformParams):
    """Physical parameters of the unicycle + RTR arm, (nh,h), and its actuators' limits ``tau_max``. SI units."""

    l2: float = 0.3
    l3: float = 0.2
    m1: float = 2.0
    m2: float = 1.0
    m3: float = 0.5
    I1: float = 0.01
    g: float = 9.81
    # (5,) actuator saturation limits |tau_i| <= tau_max_i (N m; N for f_2), +inf for an unlimited input; None
    # (the default): no limits, and no clipping in the compiled loop (the pytree structure tells). A plant
    # property: the controller never reads it (a controller-nominal copy only mirrors the plant's).
    tau_max: object = None


@frozen
class PendulumParams(PlatformParams):
    """Physical parameters of the unicycle + nonholonomic 3-pendulum, (nh,nh). SI units.

    ``a2``, ``a3`` are the Nakamura gear ratios (paper (4)); ``I_w`` is the
    input wheel's inertia, reflected motor inertia included; ``tau_max`` the actuators' limits.
    """

    l1: float = 0.6
    l2: float = 0.75
    l3: float = 0.4
    m1: float = 1.0
    m2: float = 0.8
    m3: float = 0.4
    a2: float = 0.1
    a3: float = 0.2
    I_w: float = 0.05
    g: float = 9.81
    # (4,) actuator saturation limits |tau_i| <= tau_max_i (N m); None: none (see RTRParams.tau_max)
    tau_max: object = None


class RTRMobileManipulator:
    """Unicycle + RTR arm. q = (x, y, theta, th1, th2, th3), zeta = (v, omega, th1dot, th2dot, th3dot).

    Joints: th1 revolute about Z_b, th2 prismatic along Z_b (height of the
    horizontal link l2), th3 revolute: elevation of link l3.
    """

    n_q = 6
    n_zeta = 5
    n_tau = 5

    @staticmethod
    def end_effector(q_r, params):
        """k(q_r), (3,): end-effector position in the base frame B."""
        th1, th2, th3 = q_r[0], q_r[1], q_r[2]
        reach = params.l2 + params.l3 * jnp.cos(th3)
        return jnp.stack([reach * jnp.cos(th1), reach * jnp.sin(th1), th2 + params.l3 * jnp.sin(th3)])

    def masses(self, params):
        return jnp.stack([params.m_p, params.m1, params.m2, params.m3])

    def positions(self, q, params):
        th1, th2, th3 = q[3], q[4], q[5]
        c1, s1 = jnp.cos(th1), jnp.sin(th1)
        reach3 = params.l2 + 0.5 * params.l3 * jnp.cos(th3)
        zero = jnp.zeros_like(th1)
        arm = jnp.stack(
            [
                jnp.stack([zero, zero, zero]),  # link 1: column on Z_b at the base origin
                jnp.stack([0.5 * params.l2 * c1, 0.5 * params.l2 * s1, th2]),
                jnp.stack([reach3 * c1, reach3 * s1, th2 + 0.5 * params.l3 * jnp.sin(th3)]),
            ]
        )
        return jnp.concatenate([_platform.platform_point(q[:3]), _platform.base_to_world(q[:3], params, arm)])

    def rotations(self, q, params):
        th3 = q[5]
        z, o = jnp.zeros_like(th3), jnp.ones_like(th3)
        c3 = jnp.cos(th3)
        yaw = jnp.stack([z, z, o, o, z, z])  # thetadot + th1dot
        rows = jnp.stack(
            [
                jnp.stack([z, z, o, z, z, z]),  # platform yaw
                yaw,  # link 1
                yaw,  # link 2 (rod of length l2 turning about Z_b)
                c3 * yaw,  # link 3, about the vertical, projected
                jnp.stack([z, z, z, z, z, o]),  # link 3, elevation rate
            ]
        )
        rod2 = params.m2 * params.l2**2 / 12.0
        rod3 = params.m3 * params.l3**2 / 12.0
        return jnp.stack([params.I_p, params.I1, rod2, rod3, rod3]), rows

    def G(self, q, params):
        return block_diag(_platform.G1(q[:3]), jnp.eye(3, dtype=q.dtype))

    def B(self, q, params):
        return block_diag(_platform.B1(q[:3], params), jnp.eye(3, dtype=q.dtype))


class PendulumMobileManipulator:
    """Unicycle + nonholonomic 3-pendulum (Nakamura gears).

    q = (x, y, theta, th1, th2, th3, psi), zeta = (v, omega, u1, u2). The
    pendulum is vertical in the X_b Z_b plane, angles measured from X_b towards
    Z_b; phi_i = th1 + ... + th_i. psi is the input wheel angle (psidot = u2).
    """

    n_q = 7
    n_zeta = 4
    n_tau = 4

    @staticmethod
    def joint_points(q_r, params):
        """(3, 2): (x_b, z_b) of each link's distal end, and the absolute angles phi (3,)."""
        phi = jnp.cumsum(q_r[:3])
        lengths = jnp.stack([params.l1, params.l2, params.l3])
        ends = jnp.cumsum(lengths[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1), axis=0)
        return ends, phi

    @classmethod
    def end_effector(cls, q_r, params):
        """(x_b, z_b) of the pendulum tip (paper (25)) and its orientation th_m = phi_3."""
        ends, phi = cls.joint_points(q_r, params)
        return ends[-1], phi[-1]

    def masses(self, params):
        return jnp.stack([params.m_p, params.m1, params.m2, params.m3])

    def positions(self, q, params):
        q_r = q[3:]
        ends, phi = self.joint_points(q_r, params)
        lengths = jnp.stack([params.l1, params.l2, params.l3])
        half = 0.5 * lengths[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
        centres = ends - half  # mid-link
        zero = jnp.zeros_like(phi)
        arm = jnp.stack([centres[:, 0], zero, centres[:, 1]], axis=-1)
        return jnp.concatenate([_platform.platform_point(q[:3]), _platform.base_to_world(q[:3], params, arm)])

    def rotations(self, q, params):
        phi = jnp.cumsum(q[3:6])
        z, o = jnp.zeros_like(phi[0]), jnp.ones_like(phi[0])
        rows = [jnp.stack([z, z, o, z, z, z, z])]  # platform yaw
        inertias = [params.I_p]
        lengths = (params.l1, params.l2, params.l3)
        masses = (params.m1, params.m2, params.m3)
        for i in range(3):
            rod = masses[i] * lengths[i] ** 2 / 12.0
            # rod i: thetadot about the vertical projected on the rod's normal ...
            rows.append(jnp.stack([z, z, jnp.cos(phi[i]), z, z, z, z]))
            # ... and its in-plane rate phi_i dot = th1dot + ... + th_idot
            rows.append(jnp.stack([z, z, z] + [o if j <= i else z for j in range(3)] + [z]))
            inertias += [rod, rod]
        rows.append(jnp.stack([z, z, z, z, z, z, o]))  # input wheel
        inertias.append(params.I_w)
        return jnp.stack(inertias), jnp.stack(rows)

    @staticmethod
    def G2(q_r, params):
        """(4, 2): (th1, th2, th3, psi) dot = G2 (u1, u2), paper (3)-(4)."""
        th1, th2 = q_r[0], q_r[1]
        z, o = jnp.zeros_like(th1), jnp.ones_like(th1)
        return jnp.array(
            [
                [o, z],
                [z, params.a2 * jnp.sin(th1)],
                [z, params.a3 * jnp.sin(th2) * jnp.cos(th1)],
                [z, o],
            ]
        )

    def G(self, q, params):
        return block_diag(_platform.G1(q[:3]), self.G2(q[3:], params))

    def B(self, q, params):
        B22 = jnp.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]], dtype=q.dtype)
        return block_diag(_platform.B1(q[:3], params), B22)
