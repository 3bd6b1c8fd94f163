"""(nh,nh): unicycle + nonholonomic 3-pendulum; Samson + Frenet arm controller (29) + dynamic controller (38).

State (11,): (x, y, theta, th1, th2, th3, psi | v, omega, u1, u2).
Inputs tau (4,): (tau_R, tau_L, tau_th1, tau_wheel).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .._pytree import array, frozen
from ..controllers import frenet_arm_control, samson
from ..linalg import det
from ..models.mobile_manipulator import PendulumMobileManipulator, PendulumParams
from ..paths import PLANAR_KINDS, Circle, Line, frenet
from .base import System, conditioning, platform_rate


@frozen
class NhnhGains:
    """Gains of the (nh,nh) loop; ``Lambda`` is the symmetric positive definite (2, 2) gain of (29)."""

    v: float = 1.0
    k2: float = 0.1
    k3: float = 1.0
    K1: float = 100.0
    K2: float = 100.0
    Lambda: object = None

    def __post_init__(self):
        if self.Lambda is None:
            object.__setattr__(self, "Lambda", jnp.diag(jnp.array([2.0, 2.0])))


@frozen
class NhnhTask:
    """Desired paths: the platform's planar path and the pendulum tip's path in the X_b Z_b plane; ``start_margin``
    and ``sensor`` as in :class:`~jaxmm.systems.nhh.NhhTask`."""

    platform_path: object
    arm_path: object
    start_margin: float = array(0, math.inf)
    sensor: object = None


class _NHNH(System):
    name = "nhnh"
    description = "unicycle + nonholonomic 3-pendulum, type (nh,nh)"
    mechanism = PendulumMobileManipulator()
    Params = PendulumParams
    Gains = NhnhGains
    Task = NhnhTask
    q_names = ("x", "y", "theta", "th1", "th2", "th3", "psi")
    zeta_names = ("v", "omega", "u1", "u2")
    ctrl_names = ()
    tau_names = ("tau_R", "tau_L", "tau_1", "tau_w")
    path_kinds = {"platform": PLANAR_KINDS, "arm": PLANAR_KINDS}  # the tip's path lies in the X_b Z_b plane

    def paper_state(self):
        return jnp.array([0.0, 2.0, 0.75 * jnp.pi, 0.0, 0.5 * jnp.pi, -0.5 * jnp.pi + 0.1, 0.0] + [0.0] * 4)

    def paper_gains(self):
        return NhnhGains()

    def paper_task(self):
        h = jnp.sqrt(2.0) / 2
        return NhnhTask(
            platform_path=Line(point=jnp.array([0.0, h]), angle=jnp.array(0.0)),
            # Pi(s) = (0.25 cos 4s + 1, -0.25 sin 4s + 0.6): clockwise, curvature -4
            arm_path=Circle(center=jnp.array([1.0, 0.6]), radius=jnp.array(0.25), phase=jnp.array(0.0), clockwise=True),
        )

    def K_diag(self, g):
        return jnp.stack([g.K1, g.K1, g.K2, g.K2])

    def reference(self, q, c, g, nominal, task):
        fr = frenet(task.platform_path, q[:2], q[2])
        eta_r = samson(fr, g.v, g.k2, g.k3)
        u_r, xi_m, K_l, fa = frenet_arm_control(q[3:7], nominal, task.arm_path, g.Lambda)
        rcond, norm = conditioning(K_l)
        info = dict(
            # a start requested outside the Frenet chart (task.start_margin <= 0) is flagged from step 0
            margin_platform=jnp.minimum(fr.margin, task.start_margin), margin_arm=fa.margin, rcond=rcond, kl_norm=norm,
            det=det(K_l),
            errors=jnp.stack([jnp.hypot(fr.l, fr.theta), jnp.sqrt(xi_m @ xi_m)]),
            V_kin=0.5 * g.k2 * fr.l**2 + 0.5 * fr.theta**2 + 0.5 * xi_m @ xi_m,  # (39) less 1/2 E^T Q* E
            kin_rate=jnp.maximum(platform_rate(g), conditioning(g.Lambda)[1]),  # ideal arm: xi_m dot = -Lambda xi_m
        )  # fmt: skip
        return jnp.concatenate([eta_r, u_r]), c, info

    def signals(self, x, g, nominal, task, coriolis="christoffel"):
        """Error signals and Lyapunov functions at state x (dict of arrays).

        ``lyapunov`` is (39) with the xi_m term written 1/2 xi_m^T xi_m: the
        paper prints xi_m^T xi_m but differentiates it as xi_m^T xi_m dot, and
        its gain conditions (Lambda > I/2, K2 > Kmax^2/2) follow from the
        1/2 form, so that is the one its authors' proof uses.
        """
        q, zeta, c = self.split(x)
        fr = frenet(task.platform_path, q[:2], q[2])
        zr, _, info = self.reference(q, c, g, nominal, task)
        _, xi_m, _, fa = frenet_arm_control(q[3:7], nominal, task.arm_path, g.Lambda)
        p_ee, _ = self.mechanism.end_effector(q[3:7], nominal)
        e = p_ee - task.arm_path.position(fa.s)
        E = zeta - zr
        VE = 0.5 * E @ self.reduced(q, zeta, nominal, coriolis).Qs @ E
        return dict(
            l=fr.l, theta_err=fr.theta, s_platform=fr.s, margin_platform=fr.margin,
            l_m=xi_m[0], theta_m_err=xi_m[1], s_m=fa.s, margin_arm=fa.margin, e_x=e[0], e_z=e[1],
            E=E, V1=0.5 * g.k2 * fr.l**2 + 0.5 * fr.theta**2, V_E=VE, lyapunov=info["V_kin"] + VE,  # (39)
            kl_norm=info["kl_norm"],
        )  # fmt: skip


NHNH = _NHNH()
