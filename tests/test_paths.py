"""Paths and Frenet coordinates against hand-computed and brute-force references (docs/model.md section 5)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jaxmm.errors import InputError
from jaxmm.paths import (
    PLANAR_KINDS,
    SPATIAL_KINDS,
    Circle,
    Ellipse,
    Line,
    ParametricCurve,
    Sinusoid,
    SpatialCircle,
    SpatialCurve,
    SpatialLine,
    frenet,
    kind_of,
    wrap_angle,
)

HYP = settings(max_examples=60, deadline=None, derandomize=True)
# Frenet quantities are closed-form (Line, Circle) or Newton-converged (ParametricCurve) float64
# values of O(1): 1e-12 absolute is rounding level; anything wrong in a formula is O(1e-2) or more.
TOL = 1e-12


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@jax.jit
def _frenet(path, p, heading):
    return frenet(path, p, heading)


def _vec(path, p, heading):
    fr = frenet(path, p, heading)
    return jnp.stack([fr.l, fr.theta, fr.s])


# d(l, theta~, s)/dp, (3, 2), by forward-mode autodiff through the projection
_jac = jax.jit(jax.jacfwd(_vec, argnums=1))
# d2(l, theta~, s)/dp2, (3, 2, 2)
_hess = jax.jit(jax.jacfwd(jax.jacfwd(_vec, argnums=1), argnums=1))


def _wrap_ref(a):
    """(-pi, pi] by repeated shifts (independent of the modular formula under test)."""
    a = float(a)
    while a > np.pi:
        a -= 2 * np.pi
    while a <= -np.pi:
        a += 2 * np.pi
    return a


def _assert_frenet(fr, l, theta, s, c, margin, tol=TOL):
    np.testing.assert_allclose(fr.l, l, rtol=0, atol=tol)
    # theta~ in (-pi, pi]; compared on the circle so that an exact +-pi cannot flip the test
    assert -np.pi < float(fr.theta) <= np.pi
    assert abs(np.angle(np.exp(1j * (float(fr.theta) - theta)))) <= tol
    np.testing.assert_allclose(fr.s, s, rtol=0, atol=tol)
    np.testing.assert_allclose(fr.c, c, rtol=0, atol=tol)
    np.testing.assert_allclose(fr.margin, margin, rtol=0, atol=tol)


# --------------------------------------------------------------------------------------------------
# wrap_angle
# --------------------------------------------------------------------------------------------------
def test_wrap_angle_hand_values():
    pi = np.pi
    cases = {0.0: 0.0, pi: pi, -pi: pi, 0.5 * pi: 0.5 * pi, 1.5 * pi: -0.5 * pi, -1.5 * pi: 0.5 * pi, 7.0: 7.0 - 2 * pi}
    for a, expected in cases.items():
        # exact inputs; 1e-15 allows the last-bit error of 2 pi - a
        np.testing.assert_allclose(wrap_angle(jnp.array(a)), expected, rtol=0, atol=1e-15)
    # the interval is half-open: +pi stays +pi and -pi maps to +pi, exactly
    assert float(wrap_angle(jnp.array(pi))) == pi
    assert float(wrap_angle(jnp.array(-pi))) == pi


@HYP
@given(a=_floats(-60.0, 60.0))
def test_wrap_angle_random(a):
    assume(abs(abs(_wrap_ref(a)) - np.pi) > 1e-9)  # away from the +-pi cut, where rounding decides
    w = float(wrap_angle(jnp.array(a)))
    assert -np.pi < w <= np.pi
    # |a| <= 60: the shift by 2 pi k loses at most ~60 eps ~ 1e-14
    np.testing.assert_allclose(w, _wrap_ref(a), rtol=0, atol=1e-13)


# --------------------------------------------------------------------------------------------------
# Line
# --------------------------------------------------------------------------------------------------
def test_line_hand_values():
    h = np.sqrt(2.0) / 2
    paper = Line(point=jnp.array([0.0, h]), angle=jnp.array(0.0))  # y = sqrt2/2 towards +x (docs/model.md 5)
    # paper initial posture (0, 2, 3pi/4): 2 - sqrt2/2 to the left of the path
    _assert_frenet(_frenet(paper, jnp.array([0.0, 2.0]), jnp.array(0.75 * np.pi)), 2 - h, 0.75 * np.pi, 0.0, 0.0, 1.0)
    # below the line is the right side: l < 0; heading -pi/2 is theta~ = -pi/2
    _assert_frenet(_frenet(paper, jnp.array([3.0, 0.0]), jnp.array(-0.5 * np.pi)), -h, -0.5 * np.pi, 3.0, 0.0, 1.0)
    # the same line traversed towards -x: left and right swap, s runs backwards
    back = Line(point=jnp.array([0.0, h]), angle=jnp.array(np.pi))
    _assert_frenet(_frenet(back, jnp.array([3.0, 2.0]), jnp.array(0.0)), -(2 - h), np.pi, -3.0, 0.0, 1.0)
    # a vertical line x = 1 going up: the point (0, 5) is on its left at distance 1
    up = Line(point=jnp.array([1.0, 0.0]), angle=jnp.array(0.5 * np.pi))
    _assert_frenet(_frenet(up, jnp.array([0.0, 5.0]), jnp.array(0.5 * np.pi)), 1.0, 0.0, 5.0, 0.0, 1.0)


@HYP
@given(
    px=_floats(-3, 3), py=_floats(-3, 3), angle=_floats(-4, 4), a=_floats(-5, 5), b=_floats(-5, 5),
    heading=_floats(-10, 10),
)  # fmt: skip
def test_line_random(px, py, angle, a, b, heading):
    # p = point + a t + b n (t the direction, n the left normal): s = a, l = b exactly
    t = np.array([np.cos(angle), np.sin(angle)])
    n = np.array([-np.sin(angle), np.cos(angle)])
    p = np.array([px, py]) + a * t + b * n
    line = Line(point=jnp.array([px, py]), angle=jnp.array(angle))
    # coordinates up to ~10: 1e-12 absolute is rounding
    _assert_frenet(_frenet(line, jnp.asarray(p), jnp.array(heading)), b, _wrap_ref(heading - angle), a, 0.0, 1.0)
    np.testing.assert_allclose(line.position(jnp.array(a)), p - b * n, rtol=0, atol=TOL)


# --------------------------------------------------------------------------------------------------
# Circle
# --------------------------------------------------------------------------------------------------
def test_circle_hand_values():
    # The (nh,nh) arm path: Pi(s) = (0.25 cos 4s + 1, -0.25 sin 4s + 0.6), clockwise, c = -4.
    arm = Circle(center=jnp.array([1.0, 0.6]), radius=jnp.array(0.25), phase=jnp.array(0.0), clockwise=True)
    for s in np.linspace(-0.7, 0.7, 9):
        expected = [0.25 * np.cos(4 * s) + 1.0, -0.25 * np.sin(4 * s) + 0.6]
        np.testing.assert_allclose(arm.position(jnp.array(s)), expected, rtol=0, atol=TOL)
    # Above the centre at radius 0.35: the clockwise circle there runs towards +x (theta_r = 0), the
    # point is outside = on the left, l = +0.1; margin 1 - (-4)(0.1) = 1.4; s = -(pi/2) R.
    fr = _frenet(arm, jnp.array([1.0, 0.95]), jnp.array(0.3))
    _assert_frenet(fr, 0.1, 0.3, -0.125 * np.pi, -4.0, 1.4)
    # Inside, to the right of the centre (radius 0.05): theta_r = -pi/2 (running down), l = -0.2,
    # margin 1 - (-4)(-0.2) = 0.2.
    fr = _frenet(arm, jnp.array([1.05, 0.6]), jnp.array(np.pi))
    _assert_frenet(fr, -0.2, np.pi + 0.5 * np.pi, 0.0, -4.0, 0.2)
    # Counter-clockwise unit circle: (0, 0.5) is inside = on the left, l = +0.5, theta_r = pi,
    # c = +1, margin 0.5; s = (pi/2) R.
    ccw = Circle(center=jnp.array([0.0, 0.0]), radius=jnp.array(1.0), phase=jnp.array(0.0), clockwise=False)
    _assert_frenet(_frenet(ccw, jnp.array([0.0, 0.5]), jnp.array(0.0)), 0.5, -np.pi, 0.5 * np.pi, 1.0, 0.5)


@HYP
@given(
    cx=_floats(-2, 2), cy=_floats(-2, 2), R=_floats(0.1, 3.0), phase=_floats(-4, 4), alpha=_floats(-4, 4),
    ratio=_floats(0.05, 1.95), heading=_floats(-10, 10), clockwise=st.booleans(),
)  # fmt: skip
def test_circle_random(cx, cy, R, phase, alpha, ratio, heading, clockwise):
    rel = _wrap_ref(alpha - phase)
    assume(abs(abs(rel) - np.pi) > 1e-6)  # s is defined in (-pi R, pi R]: keep off the cut
    rho = ratio * R
    p = np.array([cx, cy]) + rho * np.array([np.cos(alpha), np.sin(alpha)])
    circle = Circle(center=jnp.array([cx, cy]), radius=jnp.array(R), phase=jnp.array(phase), clockwise=clockwise)
    if clockwise:
        # travel direction at polar angle alpha is alpha - pi/2; the left normal points outwards
        s, th_r, l, c = -R * rel, alpha - 0.5 * np.pi, rho - R, -1.0 / R
    else:
        s, th_r, l, c = R * rel, alpha + 0.5 * np.pi, R - rho, 1.0 / R
    fr = _frenet(circle, jnp.asarray(p), jnp.array(heading))
    # margin = 1 - c l = rho / R on both orientations; 1e-11: c = 1/R is up to 10 for R = 0.1
    _assert_frenet(fr, l, _wrap_ref(heading - th_r), s, c, rho / R, tol=1e-11)
    np.testing.assert_allclose(circle.position(fr.s), p - l * np.array([-np.sin(th_r), np.cos(th_r)]), atol=1e-12)


# --------------------------------------------------------------------------------------------------
# ParametricCurve
# --------------------------------------------------------------------------------------------------
CENTER, RADIUS = np.array([1.0, 0.6]), 0.25


def _cw_fn(s):
    return jnp.asarray(CENTER) + RADIUS * jnp.stack([jnp.cos(-s / RADIUS), jnp.sin(-s / RADIUS)])


CW_CIRCLE = Circle(center=jnp.asarray(CENTER), radius=jnp.array(RADIUS), phase=jnp.array(0.0), clockwise=True)
CW_CURVE = ParametricCurve(fn=_cw_fn, lo=jnp.array(-np.pi * RADIUS), hi=jnp.array(np.pi * RADIUS))


def _circle_point(alpha, ratio):
    return jnp.asarray(CENTER + ratio * RADIUS * np.array([np.cos(alpha), np.sin(alpha)]))


@HYP
@given(alpha=_floats(-2.8, 2.8), ratio=_floats(0.3, 1.7), heading=_floats(-4, 4))
def test_parametric_circle_matches_circle(alpha, ratio, heading):
    # alpha stays 0.34 rad off the seam at +-pi where the parameter interval [lo, hi] ends.
    p, h = _circle_point(alpha, ratio), jnp.array(heading)
    fc, fp = _frenet(CW_CIRCLE, p, h), _frenet(CW_CURVE, p, h)
    # Newton on a 257-point grid converges quadratically to machine precision in 6 steps: 1e-12.
    for name in ("l", "theta", "s", "c", "margin"):
        np.testing.assert_allclose(getattr(fp, name), getattr(fc, name), rtol=0, atol=TOL, err_msg=name)
    # tangent angles are equal modulo 2 pi (Circle does not wrap its angle, atan2 does)
    dth = float(CW_CURVE.tangent_angle(fp.s) - CW_CIRCLE.tangent_angle(fc.s))
    assert abs(np.angle(np.exp(1j * dth))) <= TOL


@HYP
@given(alpha=_floats(-2.8, 2.8), ratio=_floats(0.3, 1.7), heading=_floats(-4, 4))
def test_parametric_projection_derivative_is_implicit_function_one(alpha, ratio, heading):
    p, h = _circle_point(alpha, ratio), jnp.array(heading)
    Jc, Jp = np.asarray(_jac(CW_CIRCLE, p, h)), np.asarray(_jac(CW_CURVE, p, h))
    # Analytic (clockwise circle, d = p - O, rho = |d|): l = rho - R so dl/dp = d / rho; theta~ = heading
    # - (alpha - pi/2) so dtheta~/dp = -dalpha/dp = (d_y, -d_x) / rho^2; s = -R alpha so ds/dp = -R dalpha/dp.
    d = np.asarray(p) - CENTER
    rho2 = d @ d
    dalpha = np.array([-d[1], d[0]]) / rho2
    J_ref = np.stack([d / np.sqrt(rho2), -dalpha, -RADIUS * dalpha])
    # entries up to 1/rho ~ 13 (ratio >= 0.3): 1e-11 is rounding
    np.testing.assert_allclose(Jc, J_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(Jp, J_ref, rtol=0, atol=1e-11)


@HYP
@given(alpha=_floats(-2.8, 2.8), ratio=_floats(0.3, 1.7))
def test_parametric_projection_second_derivative(alpha, ratio):
    # The (nh,nh) controller differentiates u_r = -K_l^-1 Lambda xi_m along the motion, and K_l already
    # holds first derivatives of theta~: the exact reference rate (docs/model.md 6) needs second derivatives
    # of the projection. The circle's are analytic; a ParametricCurve of the same circle must agree.
    p, h = _circle_point(alpha, ratio), jnp.array(0.3)
    Hc, Hp = np.asarray(_hess(CW_CIRCLE, p, h)), np.asarray(_hess(CW_CURVE, p, h))
    # Analytic Hessian of alpha(p) = atan2(d_y, d_x): [[2 d_x d_y, d_y^2 - d_x^2], [., -2 d_x d_y]] / rho^4.
    d = np.asarray(p) - CENTER
    rho2 = d @ d
    H_alpha = np.array([[2 * d[0] * d[1], d[1] ** 2 - d[0] ** 2], [d[1] ** 2 - d[0] ** 2, -2 * d[0] * d[1]]]) / rho2**2
    np.testing.assert_allclose(Hc[1], -H_alpha, rtol=0, atol=1e-9)  # theta~ = heading - alpha + pi/2
    # entries up to 1/rho^2 ~ 180: 1e-9 is rounding; the two paths must agree on l, theta~ and s.
    np.testing.assert_allclose(Hp, Hc, rtol=0, atol=1e-9)


def _brute_force_signed_distance(fn_np, lo, hi, p, n=400_001):
    """Signed nearest distance of p to the sampled curve (left of the parameter direction positive)."""
    t = np.linspace(lo, hi, n)
    pts = fn_np(t)  # (n, 2)
    e = p - pts
    k = int(np.argmin(np.sum(e**2, axis=1)))
    k_n = min(k + 1, n - 1)
    k_p = max(k - 1, 0)
    tangent = pts[k_n] - pts[k_p]
    side = np.sign(tangent[0] * e[k, 1] - tangent[1] * e[k, 0])
    return side * np.hypot(*e[k])


CURVES = {
    # non-unit-speed curves: sigma is not arc length
    "sine": dict(
        fn=lambda t: jnp.stack([t, 0.5 * jnp.sin(1.5 * t)]),
        fn_np=lambda t: np.stack([t, 0.5 * np.sin(1.5 * t)], axis=-1),
        d1=lambda t: np.array([1.0, 0.75 * np.cos(1.5 * t)]),
        d2=lambda t: np.array([0.0, -1.125 * np.sin(1.5 * t)]),
        lo=-3.0, hi=3.0, t0=(-2.5, 2.5),
    ),
    "ellipse": dict(
        fn=lambda t: jnp.stack([2.0 * jnp.cos(t), jnp.sin(t)]),
        fn_np=lambda t: np.stack([2.0 * np.cos(t), np.sin(t)], axis=-1),
        d1=lambda t: np.array([-2.0 * np.sin(t), np.cos(t)]),
        d2=lambda t: np.array([-2.0 * np.cos(t), -np.sin(t)]),
        lo=0.0, hi=2 * np.pi, t0=(0.3, 2 * np.pi - 0.3),
    ),
}  # fmt: skip


@pytest.mark.parametrize("name", list(CURVES))
def test_parametric_curve_against_brute_force(name):
    spec = CURVES[name]
    curve = ParametricCurve(fn=spec["fn"], lo=jnp.array(spec["lo"]), hi=jnp.array(spec["hi"]))
    rng = np.random.default_rng(42)
    # The smallest radius of curvature is 1/1.125 (sine) and 0.5 (ellipse): offsets up to 0.3 keep the
    # foot point the nearest one; |offset| >= 0.02 keeps the brute-force error small (below).
    for _ in range(20):
        t0 = rng.uniform(*spec["t0"])
        off = rng.choice([-1, 1]) * rng.uniform(0.02, 0.3)
        d1, d2 = spec["d1"](t0), spec["d2"](t0)
        n = np.array([-d1[1], d1[0]]) / np.hypot(*d1)
        p = spec["fn_np"](np.array(t0)) + off * n
        heading = rng.uniform(-np.pi, np.pi)
        fr = _frenet(curve, jnp.asarray(p), jnp.array(heading))
        # grid spacing ~1.5e-5 in sigma (speed <= 2): the nearest sample is within e ~ 1.5e-5 of the
        # foot point, so its distance exceeds the true one by ~e^2 / (2 |offset|) < 1e-8.
        l_bf = _brute_force_signed_distance(spec["fn_np"], spec["lo"], spec["hi"], p)
        np.testing.assert_allclose(fr.l, l_bf, rtol=0, atol=1e-8)
        # p was built on the normal at t0, so the exact Frenet coordinates are known in closed form;
        # the Newton-converged projection reproduces them to rounding.
        th_r = np.arctan2(d1[1], d1[0])
        c = (d1[0] * d2[1] - d1[1] * d2[0]) / np.hypot(*d1) ** 3
        _assert_frenet(fr, off, _wrap_ref(heading - th_r), t0, c, 1.0 - c * off, tol=1e-10)


# --------------------------------------------------------------------------------------------------
# Spatial paths
# --------------------------------------------------------------------------------------------------
def test_spatial_line():
    # The (nh,h) arm path Pi(s) = (0.4, 0.866 s, 0.5 s + 0.5) (docs/model.md 2)
    line = SpatialLine(point=jnp.array([0.4, 0.0, 0.5]), direction=jnp.array([0.0, 0.866, 0.5]))
    for s in (0.0, 0.1, 0.2, -0.3):
        np.testing.assert_allclose(line.position(jnp.array(s)), [0.4, 0.866 * s, 0.5 * s + 0.5], rtol=0, atol=1e-15)
        np.testing.assert_allclose(line.tangent(jnp.array(s)), [0.0, 0.866, 0.5], rtol=0, atol=0)
    # F = dPi/ds by autodiff of position agrees with tangent
    np.testing.assert_allclose(jax.jacfwd(line.position)(jnp.array(0.1)), line.tangent(jnp.array(0.1)), atol=1e-15)


@HYP
@given(s=_floats(-5, 5))
def test_spatial_curve_tangent(s):
    # Helix (cos 2s, sin 2s, 0.5 s): F = (-2 sin 2s, 2 cos 2s, 0.5)
    helix = SpatialCurve(fn=lambda u: jnp.stack([jnp.cos(2 * u), jnp.sin(2 * u), 0.5 * u]))
    np.testing.assert_allclose(helix.position(jnp.array(s)), [np.cos(2 * s), np.sin(2 * s), 0.5 * s], atol=1e-15)
    # forward-mode derivative of elementary functions: rounding only
    np.testing.assert_allclose(helix.tangent(jnp.array(s)), [-2 * np.sin(2 * s), 2 * np.cos(2 * s), 0.5], atol=1e-14)


# --------------------------------------------------------------------------------------------------
# The generatable kinds of issue 14: Ellipse, Sinusoid (Newton projection of fixed size), SpatialCircle,
# and the registry sweep files and the CLI choose them from
# --------------------------------------------------------------------------------------------------
ELLIPSES = {
    "ellipse ccw": Ellipse(center=jnp.array([1.0, -0.5]), a=jnp.array(3.0), b=jnp.array(1.5), angle=jnp.array(0.4)),
    "ellipse cw, thin": Ellipse(
        center=jnp.array([-2.0, 1.0]), a=jnp.array(2.5), b=jnp.array(0.8), angle=jnp.array(-1.1), clockwise=True
    ),  # fmt: skip
}
SINUSOIDS = {
    "sinusoid": Sinusoid(
        point=jnp.array([0.5, -1.0]), angle=jnp.array(0.3), amplitude=jnp.array(1.0), wavelength=jnp.array(12.0)
    ),  # fmt: skip
    "sinusoid, steep": Sinusoid(
        point=jnp.zeros(2), angle=jnp.array(2.0), amplitude=jnp.array(0.8), wavelength=jnp.array(3.0)
    ),  # fmt: skip
}
NEW_KINDS = {**ELLIPSES, **SINUSOIDS}


def _autodiff_twin(path):
    """The same curve as a ParametricCurve: tangent angle and curvature by autodiff of its position (an independent
    reference for the closed forms), projection by grid search and Newton."""
    lo, hi = (-np.pi, np.pi) if isinstance(path, Ellipse) else (-12.0, 12.0)
    return ParametricCurve(fn=path.position, lo=jnp.array(lo), hi=jnp.array(hi), n_grid=4097)


def _foot_points(path, n, seed):
    """(s, point on the normal at s, offset) with |offset| below half the local radius of curvature (and 1 m)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        s = rng.uniform(-2.8, 2.8) if isinstance(path, Ellipse) else rng.uniform(-6.0, 6.0)
        c = float(path.curvature(jnp.array(s)))
        th = float(path.tangent_angle(jnp.array(s)))
        off = rng.uniform(-1, 1) * min(0.5 / max(abs(c), 1e-9), 1.0)
        p = np.asarray(path.position(jnp.array(s))) + off * np.array([-np.sin(th), np.cos(th)])
        out.append((s, p, off))
    return out


@pytest.mark.parametrize("name", list(NEW_KINDS))
def test_new_kinds_tangent_and_curvature_against_autodiff_and_finite_differences(name):
    path = NEW_KINDS[name]
    twin = _autodiff_twin(path)
    h = 1e-5
    for s in np.linspace(-2.9, 2.9, 23):
        s_ = jnp.array(s)
        # closed form against forward-mode autodiff of the position: rounding
        dth = float(path.tangent_angle(s_) - twin.tangent_angle(s_))
        assert abs(np.angle(np.exp(1j * dth))) < 1e-12
        np.testing.assert_allclose(path.curvature(s_), twin.curvature(s_), rtol=1e-12, atol=1e-12)
        # ... and against central differences of the position (tangent) and of the tangent angle over arc length
        # (curvature): O(h^2) ~ 1e-10 relative
        d = np.asarray(path.position(jnp.array(s + h)) - path.position(jnp.array(s - h))) / (2 * h)
        assert abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - float(path.tangent_angle(s_)))))) < 1e-8
        turn = np.angle(np.exp(1j * float(path.tangent_angle(jnp.array(s + h)) - path.tangent_angle(jnp.array(s - h)))))
        np.testing.assert_allclose(turn / (2 * h) / np.hypot(*d), path.curvature(s_), rtol=1e-7, atol=1e-8)


def test_ellipse_of_equal_axes_is_the_circle():
    R = 1.7
    for cw in (False, True):
        e = Ellipse(center=jnp.array([0.3, -0.2]), a=jnp.array(R), b=jnp.array(R), angle=jnp.array(0.0), clockwise=cw)
        c = Circle(center=jnp.array([0.3, -0.2]), radius=jnp.array(R), phase=jnp.array(0.0), clockwise=cw)
        for alpha, ratio, heading in ((0.4, 0.5, 1.0), (-2.0, 1.6, -2.5), (2.9, 0.2, 0.0)):
            p = jnp.array([0.3 + ratio * R * np.cos(alpha), -0.2 + ratio * R * np.sin(alpha)])
            fe, fc = _frenet(e, p, jnp.array(heading)), _frenet(c, p, jnp.array(heading))
            for k in ("l", "theta", "c", "margin"):
                np.testing.assert_allclose(getattr(fe, k), getattr(fc, k), rtol=0, atol=TOL, err_msg=k)
            np.testing.assert_allclose(fe.s * R, fc.s, rtol=0, atol=TOL)  # the parameter angle: s = arc length / R


@pytest.mark.parametrize("name", list(NEW_KINDS))
def test_new_kinds_frenet_coordinates_of_points_on_the_normals(name):
    """A point built at offset l on the normal at s, whose nearest curve point is that foot point (a dense
    brute-force search says so), has Frenet coordinates (s, l, theta - theta_r(s)), c(s), 1 - c l: the fixed-size
    projection converges to the foot point, to rounding. Any other point gets the brute-force nearest distance."""
    path = NEW_KINDS[name]
    lo, hi = (-np.pi, np.pi) if isinstance(path, Ellipse) else (-30.0, 30.0)
    grid = np.linspace(lo, hi, 600_001)
    dense = np.asarray(jax.vmap(path.position)(jnp.asarray(grid)))
    n_feet = 0
    for s, p, off in _foot_points(path, 30, seed=len(name)):
        heading = 0.7
        fr = _frenet(path, jnp.asarray(p), jnp.array(heading))
        dist = np.sqrt(np.min(np.sum((dense - p) ** 2, axis=1)))
        # the nearest distance, whichever point it is: the grid's spacing e is below 1.2e-4 m, so its distance
        # exceeds the true one by less than e^2 / (2 dist)
        np.testing.assert_allclose(abs(float(fr.l)), dist, rtol=0, atol=1e-9 + 1e-8 / dist)
        if dist < abs(off) - 1e-6:
            continue  # the normal at s crosses the medial axis before reaching p: another point is nearer
        n_feet += 1
        c = float(path.curvature(jnp.array(s)))
        th_r = float(path.tangent_angle(jnp.array(s)))
        _assert_frenet(fr, off, _wrap_ref(heading - th_r), s, c, 1.0 - c * off, tol=1e-10)
    assert n_feet >= 20


@pytest.mark.parametrize("name", list(NEW_KINDS))
def test_new_kinds_projection_derivatives_against_finite_differences(name):
    """The controllers differentiate the Frenet coordinates once (Samson, the reference's rate) and twice (the
    (nh,nh) arm: K_l, then its rate): the implicit-function derivatives against central differences."""
    path = NEW_KINDS[name]
    h = 1e-6
    for _, p, _ in _foot_points(path, 6, seed=3):
        p = jnp.asarray(p)
        J = np.asarray(_jac(path, p, jnp.array(0.2)))
        H = np.asarray(_hess(path, p, jnp.array(0.2)))
        for i in range(2):
            e = np.zeros(2)
            e[i] = h
            fd = (np.asarray(_vec(path, p + e, 0.2)) - np.asarray(_vec(path, p - e, 0.2))) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, rtol=1e-6, atol=1e-7)
            jp, jm = np.asarray(_jac(path, p + e, jnp.array(0.2))), np.asarray(_jac(path, p - e, jnp.array(0.2)))
            fd2 = (jp - jm) / (2 * h)
            np.testing.assert_allclose(H[:, :, i], fd2, rtol=1e-5, atol=1e-6)


def test_projection_derivative_in_the_path_numbers():
    """ds/d(path number) is the implicit-function one too (a tuner may differentiate through the path)."""
    e = ELLIPSES["ellipse ccw"]
    p = jnp.array([3.0, 1.2])

    def s_of(b):
        return frenet(Ellipse(center=e.center, a=e.a, b=b, angle=e.angle), p, 0.0).l

    h = 1e-6
    fd = (s_of(e.b + h) - s_of(e.b - h)) / (2 * h)
    np.testing.assert_allclose(jax.grad(s_of)(e.b), fd, rtol=1e-6)


def test_spatial_circle():
    u, w = jnp.array([0.0, 0.6, 0.8]), jnp.array([1.0, 0.0, 0.0])
    c = SpatialCircle(center=jnp.array([0.4, 0.1, 0.5]), radius=jnp.array(0.2), u=u, w=w)
    for s in (0.0, 0.1, -0.35, 1.0):
        a = s / 0.2
        want = np.array([0.4, 0.1, 0.5]) + 0.2 * (np.cos(a) * np.asarray(u) + np.sin(a) * np.asarray(w))
        np.testing.assert_allclose(c.position(jnp.array(s)), want, atol=1e-15)
        np.testing.assert_allclose(c.tangent(jnp.array(s)), jax.jacfwd(c.position)(jnp.array(s)), atol=1e-14)
        np.testing.assert_allclose(np.linalg.norm(c.tangent(jnp.array(s))), 1.0, atol=1e-15)  # s is arc length


def test_registry_builds_every_kind_with_its_defaults():
    for kinds, parts in ((PLANAR_KINDS, ("platform", "arm")), (SPATIAL_KINDS, ("arm",))):
        for kind in kinds.values():
            for part in parts:
                path = kind.build(kind.defaults[part], "cw" if kind.directed else None)
                assert type(path) is kind.cls and kind_of(path, kinds) is kind
                assert kind.values(path) == {k: (tuple(v) if isinstance(v, tuple) else v)
                                             for k, v in kind.defaults[part].items()}  # fmt: skip
                assert kind.direction(path) == ("cw" if kind.directed else None)


@pytest.mark.parametrize(
    "kind,values,direction,words",
    [("circle", dict(center=(0, 0), radius=-1.0, phase=0.0), None, "radius must be positive"),
     ("circle", dict(center=(0, 0), radius=1.0), None, "needs phase"),
     ("circle", dict(center=(0, 0, 1), radius=1.0, phase=0.0), None, "expected 2 numbers"),
     ("circle", dict(center=(0, 0), radius=1.0, phase=0.0), "up", "direction must be one of"),
     ("line", dict(point=(0, 0), angle=0.0), "cw", "has no direction"),
     ("sinusoid", dict(point=(0, 0), angle=0.0, amplitude=1.0, wavelength=0.0), None, "wavelength must be positive"),
     ("ellipse", dict(center=(0, 0), a=1.0, b=float("nan"), angle=0.0), None, "finite"),
     ("ellipse", dict(center=(0, 0), a=1.0, b=1.0, angle=0.0, r=1.0), None, "no parameter 'r'")],
)  # fmt: skip
def test_registry_refuses_bad_numbers(kind, values, direction, words):
    with pytest.raises(InputError, match=words):
        PLANAR_KINDS[kind].build(values, direction)


def test_spatial_circle_axes_must_be_orthonormal():
    k = SPATIAL_KINDS["circle"]
    with pytest.raises(InputError, match="orthonormal"):
        k.build(dict(center=(0, 0, 0), radius=0.1, u=(1, 0, 0), w=(0.5, 0.5, 0)))
