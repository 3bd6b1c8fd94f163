"""Samson's path-following controller for the unicycle (paper (18), (22))."""

from __future__ import annotations

import jax.numpy as jnp

from ..paths import Frenet


def sinc(a):
    """sin(a) / a with sinc(0) = 1 (and smooth derivatives there)."""
    return jnp.sinc(a / jnp.pi)


def samson(fr: Frenet, v, k2, k3):
    """Reference platform velocities eta_r = (v, omega_r), shape (2,).

    omega_r = -k2 l v sinc(theta~) - k3 theta~ + v cos(theta~) c / (1 - c l).
    """
    omega = -k2 * fr.l * v * sinc(fr.theta) - k3 * fr.theta + v * jnp.cos(fr.theta) * fr.c / fr.margin
    return jnp.stack([v + 0.0 * omega, omega])
