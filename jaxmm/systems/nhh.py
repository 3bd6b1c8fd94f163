"""(nh,h): unicycle + holonomic RTR arm; Samson + Galicki + dynamic controller (32).

State (13,): (x, y, theta, th1, th2, th3 | v, omega, th1dot, th2dot, th3dot | s, sdot);
s, sdot are the path-parametrisation controller's states (paper (31)).
Inputs tau (5,): (tau_R, tau_L, tau_1, f_2, tau_3).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .._pytree import array, frozen, static
from ..controllers import path_acceleration, samson
from ..linalg import det
from ..models.mobile_manipulator import RTRMobileManipulator, RTRParams
from ..paths import PLANAR_KINDS, SPATIAL_KINDS, Line, SpatialLine, frenet
from .base import System, conditioning, platform_rate, quadratic_root_max


@frozen
class NhhGains:
    """Gains of the (nh,h) loop. K2 is used both in K = diag(K1, K1, K2, K2, K2) of (32)
    and in the 2 K2 e_p^T F term of (31): the paper's Lyapunov function (34) needs them equal."""

    v: float = 1.0
    k2: float = 0.1
    k3: float = 1.0
    K1: float = 1.0
    K2: float = 0.01
    Kd: float = 1.0
    Km: float = 1.0


def unit_gamma(s):
    """gamma(s) = 1 (the paper's choice)."""
    return 1.0 + 0.0 * s


@frozen
class NhhTask:
    """Desired paths: the platform's planar path, the arm's spatial path Pi(s) in B, s_max, gamma(s); and how the
    rollout is run: ``start_margin`` (1 - c l of the platform's start as requested in Frenet coordinates of its
    path, ``init.*``; +inf for a start given as a pose; <= 0: outside the chart, flagged from step 0) and
    ``sensor`` (measurement noise, a :class:`~jaxmm.systems.base.Sensor`; None: exact measurements)."""

    platform_path: object
    arm_path: object
    s_max: float = array(0, 0.2)
    gamma: object = static(unit_gamma)
    start_margin: float = array(0, math.inf)
    sensor: object = None


class _NHH(System):
    name = "nhh"
    description = "unicycle + holonomic RTR arm, type (nh,h)"
    mechanism = RTRMobileManipulator()
    Params = RTRParams
    Gains = NhhGains
    Task = NhhTask
    q_names = ("x", "y", "theta", "th1", "th2", "th3")
    zeta_names = ("v", "omega", "th1dot", "th2dot", "th3dot")
    ctrl_names = ("s", "sdot")
    tau_names = ("tau_R", "tau_L", "tau_1", "f_2", "tau_3")
    path_kinds = {"platform": PLANAR_KINDS, "arm": SPATIAL_KINDS}  # Pi(s) is a curve in space, in the base frame

    def paper_state(self):
        return jnp.array([0.0, 2.0, 0.75 * jnp.pi, 0.0, 0.6732, -jnp.pi / 3] + [0.0] * 7)

    def paper_gains(self):
        return NhhGains()

    def paper_task(self):
        h = jnp.sqrt(2.0) / 2
        return NhhTask(
            platform_path=Line(point=jnp.array([0.0, h]), angle=jnp.array(0.0)),
            arm_path=SpatialLine(point=jnp.array([0.4, 0.0, 0.5]), direction=jnp.array([0.0, 0.866, 0.5])),
            s_max=jnp.array(0.2),
        )

    def K_diag(self, g):
        return jnp.stack([g.K1, g.K1, g.K2, g.K2, g.K2])

    def arm_errors(self, q_r, s, nominal, task):
        """e_p = k(q_r) - Pi(s) (3,) and J = dk/dq_r (3, 3), nominal kinematics."""
        k_fn = self.mechanism.end_effector
        J = jax.jacfwd(k_fn)(q_r, nominal)
        return k_fn(q_r, nominal) - task.arm_path.position(s), J

    def reference(self, q, c, g, nominal, task):
        fr = frenet(task.platform_path, q[:2], q[2])
        eta_r = samson(fr, g.v, g.k2, g.k3)
        s, sdot = c[0], c[1]
        e_p, J = self.arm_errors(q[3:6], s, nominal, task)
        sddot = path_acceleration(s, sdot, e_p, task.arm_path, task.s_max, task.gamma, g.Kd, g.Km, g.K2)
        # th1 turns the arm about Z_b: its column of J is horizontal and tangential, orthogonal to th2's
        # (vertical) and th3's (in the vertical plane through the arm); tests/test_models.py checks it
        rcond, norm = conditioning(J, first_column_orthogonal=True)
        e_s = s - task.s_max
        info = dict(
            # a start requested outside the Frenet chart (task.start_margin <= 0) is flagged from step 0
            margin_platform=jnp.minimum(fr.margin, task.start_margin), margin_arm=jnp.inf + 0.0 * s,
            rcond=rcond, kl_norm=norm, det=det(J),
            errors=jnp.stack([jnp.hypot(fr.l, fr.theta), jnp.sqrt(e_p @ e_p + e_s**2)]),
            # (34) without its velocity-error term 1/2 E^T Q* E (added by the caller)
            V_kin=0.5 * g.k2 * fr.l**2 + 0.5 * fr.theta**2 + 0.5 * sdot**2
            + 0.5 * task.gamma(s) * g.Km * e_s**2 + g.K2 * e_p @ e_p,
            # ideal arm loop: e_p dot = -J J^T e_p; s loop: roots of r^2 + Kd r + Km
            kin_rate=jnp.maximum(platform_rate(g), jnp.maximum(norm**2, quadratic_root_max(g.Kd, g.Km))),
        )  # fmt: skip
        return jnp.concatenate([eta_r, -J.T @ e_p]), jnp.stack([sdot, sddot]), info

    def signals(self, x, g, nominal, task, coriolis="christoffel"):
        """Error signals and Lyapunov functions at state x (dict of arrays)."""
        q, zeta, c = self.split(x)
        fr = frenet(task.platform_path, q[:2], q[2])
        zr, _, info = self.reference(q, c, g, nominal, task)
        e_p, _ = self.arm_errors(q[3:6], c[0], nominal, task)
        E = zeta - zr
        VE = 0.5 * E @ self.reduced(q, zeta, nominal, coriolis).Qs @ E
        return dict(
            l=fr.l, theta_err=fr.theta, s_platform=fr.s, margin_platform=fr.margin,
            e_x=e_p[0], e_y=e_p[1], e_z=e_p[2], e_s=c[0] - task.s_max, E=E,
            V1=0.5 * g.k2 * fr.l**2 + 0.5 * fr.theta**2, V_E=VE, lyapunov=info["V_kin"] + VE,  # (34)
        )  # fmt: skip


NHH = _NHH()
