"""Unicycle platform, class (2,0) (docs/model.md section 1, paper (16)).

Coordinates q_m = (x, y, theta): M is the midpoint of the driving-wheel axle
and the platform's mass centre. Auxiliary velocities eta = (v, omega).
"""

from __future__ import annotations

import jax.numpy as jnp


def G1(q_m):
    """(3, 2): qdot_m = G1 eta, eta = (v, omega)."""
    c, s = jnp.cos(q_m[2]), jnp.sin(q_m[2])
    z = jnp.zeros_like(c)
    return jnp.array([[c, z], [s, z], [z, jnp.ones_like(c)]])


def B1(q_m, params):
    """(3, 2): generalized force on (x, y, theta) of wheel torques (tau_R, tau_L)."""
    c, s = jnp.cos(q_m[2]), jnp.sin(q_m[2])
    b = params.b
    return jnp.array([[c, c], [s, s], [b, -b]]) / params.r


def base_to_world(q_m, params, p_b):
    """World position of arm-base-frame points ``p_b`` (..., 3).

    The base frame B has its origin at platform point (d, 0, h), X_b along the
    heading, Z_b up.
    """
    x, y, th = q_m[0], q_m[1], q_m[2]
    c, s = jnp.cos(th), jnp.sin(th)
    xb, yb, zb = p_b[..., 0] + params.d, p_b[..., 1], p_b[..., 2]
    return jnp.stack([x + xb * c - yb * s, y + xb * s + yb * c, params.h + zb], axis=-1)


def platform_point(q_m):
    """(1, 3): the platform mass centre M, at world z = 0 (no potential energy)."""
    return jnp.stack([q_m[0], q_m[1], jnp.zeros_like(q_m[0])])[None, :]
