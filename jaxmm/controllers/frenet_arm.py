"""Frenet controller for the nonholonomic 3-pendulum (paper (28)-(29))."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import linalg
from ..models.mobile_manipulator import PendulumMobileManipulator
from ..paths import Frenet, frenet


def arm_frenet(q_r, params, path) -> Frenet:
    """Frenet coordinates of the pendulum tip (in the X_b Z_b plane) against ``path``.

    xi_m = (fr.l, fr.theta) = (l_m, th~_m), th~_m = wrap(phi_3 - theta_rm).
    """
    p, th_m = PendulumMobileManipulator.end_effector(q_r, params)
    return frenet(path, p, th_m)


def frenet_arm_control(q_r, params, path, Lambda):
    """u_r = -K_l^-1 Lambda xi_m, (2,); also returns (xi_m (2,), K_l (2, 2), Frenet).

    K_l = (d xi_m / d q_r) G2(q_r), q_r = (th1, th2, th3, psi), computed by
    forward-mode autodiff through the projection (exact, not finite differences).
    """

    def xi(q):
        fr = arm_frenet(q, params, path)
        return jnp.stack([fr.l, fr.theta]), fr

    dxi, fr = jax.jacfwd(xi, has_aux=True)(q_r)
    xi_m = jnp.stack([fr.l, fr.theta])
    K_l = dxi @ PendulumMobileManipulator.G2(q_r, params)
    u_r = -linalg.solve(K_l, Lambda @ xi_m)
    return u_r, xi_m, K_l, fr
