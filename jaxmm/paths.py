"""Desired paths and Frenet coordinates (docs/model.md section 5, paper (12)-(15), (23)-(24)).

Planar paths implement ``position(s) (2,)``, ``tangent_angle(s)``,
``curvature(s)`` (signed, positive turning left) and ``project(p) -> s``.
Frenet coordinates of a point ``p`` with heading ``theta`` against a path:
``s`` = projection of ``p`` on the path, ``l = (p - P(s)) . n`` with the left
normal ``n = (-sin theta_r, cos theta_r)``, ``theta~ = wrap(theta - theta_r(s))``
in (-pi, pi]; the parametrisation is valid while ``1 - c(s) l > 0``.

Spatial paths (the holonomic arm's Pi(s), in the arm base frame) implement
``position(s) (3,)`` and ``tangent(s) = dPi/ds (3,)``.

Kinds (:data:`PLANAR_KINDS`, :data:`SPATIAL_KINDS`: what a sweep file or ``--path`` names):
:class:`Line`, :class:`Circle`, :class:`Ellipse` (closed, curvature of one sign) and
:class:`Sinusoid` (open, curvature changing sign) in the plane; :class:`SpatialLine` and
:class:`SpatialCircle` in space. Each has its tangent and signed curvature in closed
form, and a projection made of fixed-size operations only (closed form for lines and
circles, a fixed number of guarded Newton steps from a closed-form first guess for
ellipses and sinusoids), so that the generated right-hand side (:mod:`jaxmm.fastpath`)
can express it. :class:`ParametricCurve` (any user function, grid-search projection)
and :class:`SpatialCurve` stay available from Python but run on the autodiff reference.

All paths are frozen pytrees: their numbers are traced leaves, so changing a
path's numbers does not recompile; their kind (class), direction and any user
function are static.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from ._pytree import array, frozen, static


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


@frozen
class Line:
    """Straight line through ``point`` (2,) with tangent angle ``angle``; s is arc length from ``point``."""

    point: jax.Array = array(1)
    angle: jax.Array = array(0)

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

    center: jax.Array = array(1)
    radius: jax.Array = array(0)
    phase: jax.Array = array(0, 0.0)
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


NEWTON_STEPS = 8  # projection iterations of Ellipse and Sinusoid: converged to rounding from their first guess


def _newton_project(path, p):
    """The parameter s of the point of ``path`` nearest to ``p`` (2,): the nearest of a few fixed candidates
    (``path._candidates(p)``, chosen by a chain of selects, not an argmin), then ``NEWTON_STEPS`` guarded Newton
    steps on g(s) = (P(s) - p) . P'(s) = 0, each limited to ``path._max_step()``; a step where g is not locally
    increasing (beyond the evolute) is a damped gradient step instead. Fixed size, no data-dependent control
    flow: the generated right-hand side can express it.

    Its derivatives (of every order) with respect to ``p`` and to the path's own numbers are the implicit-function
    ones, ds = -dg / (|P'|^2 + (P - p) . P''), exact at the converged projection (not derivatives of the
    iteration), written with differentiable operations and s itself through the projection again.
    """

    @jax.custom_jvp
    def proj(path, p):
        cands = path._candidates(p)
        s, best = cands[0], jnp.sum((path.position(cands[0]) - p) ** 2)
        for i in range(1, cands.shape[0]):
            d = jnp.sum((path.position(cands[i]) - p) ** 2)
            s, best = jnp.where(d < best, cands[i], s), jnp.minimum(d, best)
        h = path._max_step()
        for _ in range(NEWTON_STEPS):
            d1, d2 = path._d1(s), path._d2(s)
            e = path.position(s) - p
            speed2 = d1 @ d1
            slope = jnp.maximum(speed2 + e @ d2, 0.25 * speed2)
            s = s - jnp.clip((e @ d1) / slope, -h, h)
        return path._wrap(s)

    @proj.defjvp
    def proj_jvp(primals, tangents):
        path, p = primals
        dpath, dp = tangents
        s = proj(path, p)

        def g(path_, p_):  # at fixed s: its partial derivatives in the path's numbers and in p
            return (path_.position(s) - p_) @ path_._d1(s)

        _, dg = jax.jvp(g, (path, p), (dpath, dp))
        d1, d2 = path._d1(s), path._d2(s)
        return s, -dg / (d1 @ d1 + (path.position(s) - p) @ d2)

    return proj(path, p)


def _rotate(angle, v):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


@frozen
class Ellipse:
    """Ellipse about ``center`` (2,) with semi-axes ``a`` (along the direction ``angle``) and ``b``.

    ``P(s) = center + Rot(angle) (a cos u, b sin u)`` with ``u = s`` (counter-clockwise)
    or ``u = -s`` (clockwise): s is the parameter angle in radians (not arc length),
    returned by the projection in (-pi, pi]. Signed curvature
    ``c = +-a b / (a^2 sin^2 u + b^2 cos^2 u)^(3/2)`` (+ counter-clockwise), between
    b/a^2 and a/b^2 in magnitude; a = b is a circle of radius a (its s is then the arc
    length divided by a). The projection starts from the nearest of 17 fixed candidates
    (16 parameter angles around the ellipse and that of the point scaled onto the unit
    circle); it is ill-posed only inside the evolute, where 1 - c l <= 0 anyway.
    """

    center: jax.Array = array(1)
    a: jax.Array = array(0)
    b: jax.Array = array(0)
    angle: jax.Array = array(0, 0.0)
    clockwise: bool = static(False)

    @property
    def _sign(self):
        return -1.0 if self.clockwise else 1.0

    def position(self, s):
        u = self._sign * s
        return jnp.asarray(self.center) + _rotate(self.angle, jnp.stack([self.a * jnp.cos(u), self.b * jnp.sin(u)]))

    def _d1(self, s):
        u = self._sign * s
        return self._sign * _rotate(self.angle, jnp.stack([-self.a * jnp.sin(u), self.b * jnp.cos(u)]))

    def _d2(self, s):
        u = self._sign * s
        return _rotate(self.angle, jnp.stack([-self.a * jnp.cos(u), -self.b * jnp.sin(u)]))

    def tangent_angle(self, s):
        u = self._sign * s
        return self.angle + jnp.arctan2(self._sign * self.b * jnp.cos(u), -self._sign * self.a * jnp.sin(u))

    def curvature(self, s):
        u = self._sign * s
        speed2 = (self.a * jnp.sin(u)) ** 2 + (self.b * jnp.cos(u)) ** 2
        return self._sign * self.a * self.b / (speed2 * jnp.sqrt(speed2))

    def _candidates(self, p):
        # the parameter angle of the point scaled onto the unit circle, and 16 angles around the ellipse (for
        # points off a thin ellipse's ends, where the scaled angle is far from the foot point)
        d = p - jnp.asarray(self.center)
        c, s = jnp.cos(self.angle), jnp.sin(self.angle)
        x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        scaled = self._sign * jnp.arctan2(self.a * y, self.b * x)
        ring = jnp.linspace(-jnp.pi, jnp.pi, 16, endpoint=False, dtype=scaled.dtype)
        return jnp.concatenate([scaled[None], ring])

    def _max_step(self):
        return 0.5  # rad

    def _wrap(self, s):
        return wrap_angle(s)

    def project(self, p):
        return _newton_project(self, p)


@frozen
class Sinusoid:
    """Sinusoid along the line through ``point`` (2,) with direction ``angle``: lateral offset
    ``amplitude sin(2 pi s / wavelength)`` (to the left of the direction), s the coordinate along that line (m,
    not arc length).

    ``P(s) = point + s e + A sin(k s) n``, e = (cos angle, sin angle), n its left normal,
    k = 2 pi / wavelength. Tangent angle ``angle + atan(A k cos ks)``; signed curvature
    ``-A k^2 sin(ks) / (1 + (A k cos ks)^2)^(3/2)``, largest in magnitude A k^2 at the
    crests (Frenet validity: |l| below 1 / (A k^2) there). The projection starts from the
    nearest of 9 candidates within half a wavelength of the point's coordinate along the
    line; Newton steps are limited to a tenth of a wavelength.
    """

    point: jax.Array = array(1)
    angle: jax.Array = array(0)
    amplitude: jax.Array = array(0)
    wavelength: jax.Array = array(0)

    def _k(self):
        return 2.0 * jnp.pi / self.wavelength

    def _frame(self):
        e = jnp.stack([jnp.cos(self.angle), jnp.sin(self.angle)])
        return e, jnp.stack([-e[1], e[0]])

    def position(self, s):
        e, n = self._frame()
        return jnp.asarray(self.point) + s * e + self.amplitude * jnp.sin(self._k() * s) * n

    def _d1(self, s):
        e, n = self._frame()
        k = self._k()
        return e + self.amplitude * k * jnp.cos(k * s) * n

    def _d2(self, s):
        _, n = self._frame()
        k = self._k()
        return -self.amplitude * k**2 * jnp.sin(k * s) * n

    def tangent_angle(self, s):
        k = self._k()
        return self.angle + jnp.arctan(self.amplitude * k * jnp.cos(k * s))

    def curvature(self, s):
        k = self._k()
        slope2 = (self.amplitude * k * jnp.cos(k * s)) ** 2
        return -self.amplitude * k**2 * jnp.sin(k * s) / ((1.0 + slope2) * jnp.sqrt(1.0 + slope2))

    def _candidates(self, p):
        # the point's coordinate along the centre line, and 8 more within half a wavelength of it
        s0 = (p - jnp.asarray(self.point)) @ self._frame()[0]
        return s0 + self.wavelength * jnp.arange(-4, 5, dtype=s0.dtype) / 8.0

    def _max_step(self):
        return 0.1 * self.wavelength

    def _wrap(self, s):
        return s

    def project(self, p):
        return _newton_project(self, p)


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
    lo: jax.Array = array(0, 0.0)
    hi: jax.Array = array(0, 1.0)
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

    point: jax.Array = array(1)
    direction: jax.Array = array(1)

    def position(self, s):
        return jnp.asarray(self.point) + s * jnp.asarray(self.direction)

    def tangent(self, s):
        return jnp.asarray(self.direction) + 0.0 * s


@frozen
class SpatialCircle:
    """Pi(s) = center + radius (cos(s / radius) u + sin(s / radius) w) (3-D, in the arm base frame); s is arc length.

    ``u`` and ``w`` (3,) must be orthonormal (checked where paths are built from a sweep file or the CLI):
    they span the circle's plane, Pi(0) = center + radius u, and the motion goes from u towards w.
    """

    center: jax.Array = array(1)
    radius: jax.Array = array(0)
    u: jax.Array = array(1)
    w: jax.Array = array(1)

    def position(self, s):
        a = s / self.radius
        u, w = jnp.asarray(self.u), jnp.asarray(self.w)
        return jnp.asarray(self.center) + self.radius * (jnp.cos(a) * u + jnp.sin(a) * w)

    def tangent(self, s):
        a = s / self.radius
        return -jnp.sin(a) * jnp.asarray(self.u) + jnp.cos(a) * jnp.asarray(self.w)


@frozen
class SpatialCurve:
    """Any smooth spatial curve ``fn(s) -> (3,)``; F = dPi/ds by forward-mode autodiff."""

    fn: Callable = static()

    def position(self, s):
        return self.fn(s)

    def tangent(self, s):
        return jax.jvp(self.fn, (s,), (jnp.ones_like(s),))[1]


# --- kinds by name: what sweep files and the CLI choose ---------------------------------------------------
DIRECTIONS = ("ccw", "cw")  # counter-clockwise (signed curvature > 0) or clockwise


@dataclasses.dataclass(frozen=True)
class PathParam:
    """A number (``size`` 0) or vector (``size`` n) of a path kind: unit, meaning; ``positive``: must be > 0."""

    name: str
    size: int
    unit: str
    doc: str
    positive: bool = False


@dataclasses.dataclass(frozen=True)
class PathKind:
    """A path class under the name a sweep file or ``--path`` gives it (``circle``), with its numbers.

    ``directed``: the kind has a static direction (``ccw`` / ``cw``: the class's ``clockwise`` field);
    ``s_doc``: what its path parameter s is; ``defaults``: per path part ("platform", "arm") the numbers it
    starts from when chosen by name.
    """

    name: str
    cls: type
    params: tuple
    directed: bool
    doc: str
    s_doc: str
    defaults: dict

    def param(self, name: str) -> PathParam | None:
        return next((p for p in self.params if p.name == name), None)

    def values(self, path) -> dict:
        """name -> float (scalars) or tuple of floats (vectors) of ``path`` (of this kind, unbatched)."""
        import numpy as np

        out = {}
        for p in self.params:
            v = np.asarray(getattr(path, p.name), dtype=float)
            out[p.name] = float(v) if p.size == 0 else tuple(float(x) for x in v.reshape(-1))
        return out

    def direction(self, path) -> str | None:
        return ("cw" if path.clockwise else "ccw") if self.directed else None

    def build(self, values: dict, direction: str | None = None, where: str = ""):
        """A path of this kind from ``values`` (name -> number or sequence; all of its params) and ``direction``.
        Raises InputError naming the parameter (prefixed by ``where``) for a missing, malformed or invalid one."""
        import numpy as np

        from .errors import InputError

        unknown = sorted(set(values) - {p.name for p in self.params})
        if unknown:
            raise InputError(f"{where}{self.name} has no parameter {unknown[0]!r}; it has "
                             f"{[p.name for p in self.params]}")  # fmt: skip
        kw = {}
        for p in self.params:
            if p.name not in values:
                raise InputError(f"{where}{self.name} needs {p.name} ({p.doc})")
            try:
                v = np.asarray(values[p.name], dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"{where}{p.name}: expected numbers, got {values[p.name]!r}") from None
            want = () if p.size == 0 else (p.size,)
            if v.shape != want:
                raise InputError(f"{where}{p.name}: expected {'one number' if not want else f'{p.size} numbers'}, "
                                 f"got {values[p.name]!r}")  # fmt: skip
            if not np.all(np.isfinite(v)):
                raise InputError(f"{where}{p.name}: expected finite numbers, got {values[p.name]!r}")
            if p.positive and not np.all(v > 0):
                raise InputError(f"{where}{p.name} must be positive, got {values[p.name]!r}")
            kw[p.name] = v
        if self.cls is SpatialCircle:
            u, w = kw["u"], kw["w"]
            if not (abs(u @ u - 1) < 1e-9 and abs(w @ w - 1) < 1e-9 and abs(u @ w) < 1e-9):
                raise InputError(f"{where}u and w must be orthonormal (unit length, perpendicular), got u = "
                                 f"{tuple(u)}, w = {tuple(w)}")  # fmt: skip
        if self.directed:
            direction = direction or "ccw"
            if direction not in DIRECTIONS:
                raise InputError(f"{where}direction must be one of {list(DIRECTIONS)}, got {direction!r}")
            kw["clockwise"] = direction == "cw"
        elif direction is not None:
            raise InputError(f"{where}{self.name} has no direction (its parameters set where it goes)")
        return self.cls(**kw)


_XY = "m"
PLANAR_KINDS = {
    k.name: k
    for k in (
        PathKind("line", Line, (PathParam("point", 2, _XY, "a point of the line, s = 0 there"),
                                PathParam("angle", 0, "rad", "direction of travel")),
                 False, "straight line", "arc length from point",
                 {"platform": dict(point=(0.0, 0.0), angle=0.0), "arm": dict(point=(1.0, 0.6), angle=0.0)}),
        PathKind("circle", Circle, (PathParam("center", 2, _XY, "centre"),
                                    PathParam("radius", 0, _XY, "radius", positive=True),
                                    PathParam("phase", 0, "rad", "polar angle of P(0) about the centre")),
                 True, "circle (direction ccw: curvature +1/radius; cw: -1/radius)",
                 "arc length from P(0), in (-pi R, pi R]",
                 {"platform": dict(center=(0.0, 0.0), radius=5.0, phase=0.0),
                  "arm": dict(center=(1.0, 0.6), radius=0.25, phase=0.0)}),
        PathKind("ellipse", Ellipse, (PathParam("center", 2, _XY, "centre"),
                                      PathParam("a", 0, _XY, "semi-axis along angle", positive=True),
                                      PathParam("b", 0, _XY, "the other semi-axis", positive=True),
                                      PathParam("angle", 0, "rad", "direction of the a semi-axis")),
                 True, "ellipse, a smooth closed curve (curvature a b / (a^2 sin^2 s + b^2 cos^2 s)^(3/2), "
                       "signed by direction)",
                 "parameter angle in rad, in (-pi, pi]",
                 {"platform": dict(center=(0.0, 0.0), a=6.0, b=4.0, angle=0.0),
                  "arm": dict(center=(1.0, 0.6), a=0.3, b=0.2, angle=0.0)}),
        PathKind("sinusoid", Sinusoid, (PathParam("point", 2, _XY, "a point of the centre line, s = 0 there"),
                                        PathParam("angle", 0, "rad", "direction of the centre line"),
                                        PathParam("amplitude", 0, _XY, "lateral amplitude (to the left)"),
                                        PathParam("wavelength", 0, _XY, "wavelength", positive=True)),
                 False, "sinusoid about a straight centre line (curvature changes sign)",
                 "coordinate along the centre line from point, m",
                 {"platform": dict(point=(0.0, 0.0), angle=0.0, amplitude=1.0, wavelength=20.0),
                  "arm": dict(point=(0.8, 0.6), angle=0.0, amplitude=0.05, wavelength=0.5)}),
    )
}  # fmt: skip
SPATIAL_KINDS = {
    k.name: k
    for k in (
        PathKind("line", SpatialLine, (PathParam("point", 3, _XY, "Pi(0), in the arm base frame"),
                                       PathParam("direction", 3, "1", "F = dPi/ds")),
                 False, "straight line in space", "path parameter (arc length when |direction| = 1)",
                 {"arm": dict(point=(0.4, 0.0, 0.5), direction=(0.0, 0.866, 0.5))}),
        PathKind("circle", SpatialCircle, (PathParam("center", 3, _XY, "centre, in the arm base frame"),
                                           PathParam("radius", 0, _XY, "radius", positive=True),
                                           PathParam("u", 3, "1", "unit vector from the centre to Pi(0)"),
                                           PathParam("w", 3, "1", "unit vector of the motion at Pi(0), "
                                                                  "perpendicular to u")),
                 False, "circle in space, in the plane of u and w", "arc length from Pi(0)",
                 {"arm": dict(center=(0.4, 0.0, 0.5), radius=0.1, u=(0.0, 1.0, 0.0), w=(0.0, 0.0, 1.0))}),
    )
}  # fmt: skip


def kind_of(path, kinds: dict) -> PathKind | None:
    """The entry of ``kinds`` whose class ``path`` is (None for a user curve or an unknown class)."""
    return next((k for k in kinds.values() if type(path) is k.cls), None)
