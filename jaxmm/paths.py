"""Desired paths and Frenet coordinates (MODEL.md section 5, paper (12)-(15), (23)-(24)).

Planar paths implement ``position(s) (2,)``, ``tangent_angle(s)``,
``curvature(s)`` (signed, positive turning left) and ``project(p) -> s``.
Frenet coordinates of a point ``p`` with heading ``theta`` against a path:
``s`` = projection of ``p`` on the path, ``l = (p - P(s)) . n`` with the left
normal ``n = (-sin theta_r, cos theta_r)``, ``theta~ = wrap(theta - theta_r(s))``
in (-pi, pi]; the parametrisation is valid while ``1 - c(s) l > 0``.

Spatial paths (the holonomic arm's Pi(s), in the arm base frame) implement
``position(s) (3,)`` and ``tangent(s) = dPi/ds (3,)``.

All paths are frozen pytrees: their numbers are traced leaves, so changing a
path's numbers does not recompile; their kind (class) and any user function
are static.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ._pytree import frozen, static


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


@frozen
class Line:
    """Straight line through ``point`` (2,) with tangent angle ``angle``; s is arc length from ``point``."""

    point: jax.Array
    angle: jax.Array

    def _tangent(self):
        return jnp.stack([jnp.cos(self.angle), jnp.sin(self.angle)])

    def position(self, s):
        return jnp.asarray(self.point) + s * self._tangent()

    def tangent_angle(self, s):
        return self.angle + 0.0 * s

    def curvature(self, s):
        return 0.0 * s

    def project(self, p):
        return (p - jnp.asarray(self.point)) @ self._tangent()


@frozen
class Circle:
    """Circle of ``radius`` about ``center`` (2,); s is arc length.

    ``P(s) = center + R (cos a, sin a)`` with ``a = phase + s / R`` (counter-
    clockwise, curvature +1/R) or ``a = phase - s / R`` (clockwise, curvature
    -1/R). The projection of ``p`` is along the ray from the centre (undefined
    at the centre itself, where ``1 - c l = 0``); s is returned in
    (-pi R, pi R] about ``phase``.
    """

    center: jax.Array
    radius: jax.Array
    phase: jax.Array = 0.0
    clockwise: bool = static(False)

    @property
    def _sign(self):
        return -1.0 if self.clockwise else 1.0

    def _angle(self, s):
        return self.phase + self._sign * s / self.radius

    def position(self, s):
        a = self._angle(s)
        return jnp.asarray(self.center) + self.radius * jnp.stack([jnp.cos(a), jnp.sin(a)])

    def tangent_angle(self, s):
        return self._angle(s) + self._sign * 0.5 * jnp.pi

    def curvature(self, s):
        return self._sign / self.radius + 0.0 * s

    def project(self, p):
        d = p - jnp.asarray(self.center)
        a = jnp.arctan2(d[1], d[0])
        return self._sign * self.radius * wrap_angle(a - self.phase)


@frozen
class ParametricCurve:
    """Any smooth planar curve ``fn(sigma) -> (2,)``, sigma in [lo, hi].

    ``s`` for this kind is the curve's own parameter sigma (arc length only
    when ``fn`` has unit speed); the Frenet quantities l, theta~, c do not
    depend on the parametrisation. Tangent angle and signed curvature come from
    forward-mode autodiff of ``fn``. The projection is global then local: the
    nearest of ``n_grid`` samples, then ``newton_steps`` Newton iterations on
    (P(sigma) - p) . P'(sigma) = 0, clipped to [lo, hi]; its derivatives with
    respect to ``p`` (of every order) are the implicit-function ones (exact at
    the converged projection), not derivatives of the iteration.
    """

    fn: Callable = static()
    lo: jax.Array = 0.0
    hi: jax.Array = 1.0
    n_grid: int = static(257)
    newton_steps: int = static(6)

    def position(self, s):
        return self.fn(s)

    def _derivs(self, s):
        d1 = lambda t: jax.jvp(self.fn, (t,), (jnp.ones_like(t),))[1]  # noqa: E731
        p1, p2 = jax.jvp(d1, (s,), (jnp.ones_like(s),))
        return p1, p2

    def tangent_angle(self, s):
        p1, _ = self._derivs(s)
        return jnp.arctan2(p1[1], p1[0])

    def curvature(self, s):
        p1, p2 = self._derivs(s)
        return (p1[0] * p2[1] - p1[1] * p2[0]) / jnp.sum(p1**2) ** 1.5

    def project(self, p):
        lo, hi = jnp.asarray(self.lo, p.dtype), jnp.asarray(self.hi, p.dtype)

        @jax.custom_jvp
        def proj(p):
            grid = jnp.linspace(lo, hi, self.n_grid, dtype=p.dtype)
            s = grid[jnp.argmin(jnp.sum((jax.vmap(self.fn)(grid) - p) ** 2, axis=-1))]
            for _ in range(self.newton_steps):
                p1, p2 = self._derivs(s)
                e = self.fn(s) - p
                dg = p1 @ p1 + e @ p2
                s = jnp.clip(s - (e @ p1) / jnp.where(dg > 0, dg, 1.0), lo, hi)
            return s

        @proj.defjvp
        def proj_jvp(primals, tangents):
            # Implicit function theorem on g(s, p) = (P(s) - p) . P'(s) = 0:
            # ds = P'(s) . dp / (|P'|^2 + (P - p) . P''), written with differentiable
            # operations (and s itself through proj again), so that higher
            # derivatives are exact too. At a clipped end point s does not move.
            (p,), (dp,) = primals, tangents
            s = proj(p)
            p1, p2 = self._derivs(s)
            e = self.fn(s) - p
            ds = (p1 @ dp) / (p1 @ p1 + e @ p2)
            return s, jnp.where((s > lo) & (s < hi), ds, 0.0)

        return proj(p)


@frozen
class Frenet:
    """Frenet coordinates of a point against a planar path (all scalars).

    ``l``: signed distance (positive on the left of the path); ``theta``:
    orientation error theta~ in (-pi, pi]; ``s``: path parameter of the
    projection; ``c``: signed curvature there; ``margin = 1 - c l`` (valid > 0).
    """

    l: jax.Array
    theta: jax.Array
    s: jax.Array
    c: jax.Array
    margin: jax.Array


def frenet(path, p, heading) -> Frenet:
    """Frenet coordinates of point ``p`` (2,) with orientation ``heading`` against ``path``."""
    s = path.project(p)
    th_r = path.tangent_angle(s)
    c = path.curvature(s)
    n = jnp.stack([-jnp.sin(th_r), jnp.cos(th_r)])
    l = (p - path.position(s)) @ n
    return Frenet(l=l, theta=wrap_angle(heading - th_r), s=s, c=c, margin=1.0 - c * l)


@frozen
class SpatialLine:
    """Pi(s) = point + s direction (3-D, in the arm base frame); s_max bounds the task."""

    point: jax.Array
    direction: jax.Array

    def position(self, s):
        return jnp.asarray(self.point) + s * jnp.asarray(self.direction)

    def tangent(self, s):
        return jnp.asarray(self.direction) + 0.0 * s


@frozen
class SpatialCurve:
    """Any smooth spatial curve ``fn(s) -> (3,)``; F = dPi/ds by forward-mode autodiff."""

    fn: Callable = static()

    def position(self, s):
        return self.fn(s)

    def tangent(self, s):
        return jax.jvp(self.fn, (s,), (jnp.ones_like(s),))[1]
