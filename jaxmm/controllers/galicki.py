"""Galicki's path parametrisation for the holonomic arm (paper (30)-(31))."""

from __future__ import annotations

import jax


def path_acceleration(s, sdot, e_p, path, s_max, gamma, Kd, Km, K2):
    """sddot = -Kd sdot - Km e_s (1/2 gamma'(s) e_s + gamma(s)) + 2 K2 e_p^T F(s).

    ``e_p = k(q_r) - Pi(s)`` (3,), ``e_s = s - s_max``, ``F = dPi/ds``; ``gamma``
    is a strictly positive scalar function of s (static).
    """
    e_s = s - s_max
    g, dg = jax.jvp(gamma, (s,), (1.0 + 0.0 * s,))
    return -Kd * sdot - Km * e_s * (0.5 * dg * e_s + g) + 2.0 * K2 * e_p @ path.tangent(s)
