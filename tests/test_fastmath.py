"""jaxmm.fastmath: accuracy against numpy at the bounds stated in the module docstring, special values,
derivatives, and the exactness of the pi splits (re-derived here from a high-precision pi)."""

from fractions import Fraction

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax import lax
from jax.test_util import check_grads

from jaxmm.fastpath import fastmath as fm

F64, F32 = np.float64, np.float32
RANGE = {F64: 1e5, F32: 1e4}  # stated argument ranges of sin/cos

jsin, jcos, jsincos, jatan2 = (jax.jit(f) for f in (fm.sin, fm.cos, fm.sincos, fm.atan2))


# --- helpers -----------------------------------------------------------------------------------------------------


def ulp_error(out, ref, dtype):
    """|out - ref| in units of the spacing of ref in dtype (ref given in float64)."""
    ref = np.asarray(ref, np.float64)
    spacing = np.spacing(np.abs(ref).astype(dtype)).astype(np.float64)
    return np.abs(np.asarray(out, np.float64) - ref) / spacing


def reference(fn, *args):
    """numpy reference, computed in float64 (for float32 arguments: ~exact)."""
    return fn(*(np.asarray(a, np.float64) for a in args))


def sincos_errors(f, g, x, dtype):
    """(max abs error, max ulp error, max ulp error where |ref| >= 1e-3) of f against numpy's g."""
    out = np.asarray(f(jnp.asarray(x.astype(dtype))))
    assert out.dtype == dtype
    ref = reference(g, x.astype(dtype))
    u = ulp_error(out, ref, dtype)
    return np.abs(out - ref).max(), u.max(), u[np.abs(ref) >= 1e-3].max(initial=0.0)


def check_sincos_accuracy(f, g, x, dtype):
    ab, u_all, u_big = sincos_errors(f, g, x, dtype)
    if dtype == F64:
        assert u_all <= 2.0, u_all  # <= 2 ulp of numpy everywhere, zeros included
        assert ab <= 2.3e-16, ab
    else:
        assert ab <= 1.2e-7, ab
        assert u_big <= 2.0, u_big


def check_atan2_accuracy(f, y, x, dtype):
    y, x = y.astype(dtype), x.astype(dtype)
    out = np.asarray(f(jnp.asarray(y), jnp.asarray(x)))
    assert out.dtype == dtype
    ref = reference(np.arctan2, y, x)
    # subnormal results are flushed to zero by XLA on CPU
    tiny = float(np.finfo(dtype).tiny)
    u = ulp_error(out, ref, dtype)
    ok = (u <= 3.0) | (np.abs(ref) < tiny)
    assert ok.all(), (y[~ok][:5], x[~ok][:5], u[~ok][:5])


def sample_args(dtype, seed=0, n=200_000):
    rng = np.random.default_rng(seed)
    R = RANGE[dtype]
    tiny = 1e-300 if dtype == F64 else 1e-30  # normal numbers only (XLA flushes subnormals)
    mags = np.exp(rng.uniform(np.log(tiny), np.log(R), n // 4)) * rng.choice([-1.0, 1.0], n // 4)
    return np.concatenate([np.linspace(-10.0, 10.0, n + 1), rng.uniform(-R, R, n), np.linspace(-R, R, n // 4), mags])


def near_multiples_of_pio2(dtype):
    k = np.arange(-int(RANGE[dtype] / 1.5708), int(RANGE[dtype] / 1.5708) + 1)
    return (k * (np.pi / 2)).astype(dtype)


# --- accuracy ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("name", ["sin", "cos"])
def test_sin_cos_accuracy_dense_and_random(name, dtype):
    f = {"sin": jsin, "cos": jcos}[name]
    g = {"sin": np.sin, "cos": np.cos}[name]
    check_sincos_accuracy(f, g, sample_args(dtype), dtype)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_sin_cos_near_multiples_of_pi_over_2(dtype):
    # Where sin or cos is ~0 the float64 result must still be within 2 ulp (the reduction is compensated).
    x = near_multiples_of_pio2(dtype)
    check_sincos_accuracy(jsin, np.sin, x, dtype)
    check_sincos_accuracy(jcos, np.cos, x, dtype)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_sincos_matches_sin_and_cos(dtype):
    x = jnp.asarray(sample_args(dtype, seed=1, n=20_000).astype(dtype))
    s, c = jsincos(x)
    np.testing.assert_array_equal(s, jsin(x))
    np.testing.assert_array_equal(c, jcos(x))
    s_eager, c_eager = fm.sincos(x[:2000])  # op-by-op (no fusion, no FMA contraction): same bounds
    check_sincos_accuracy(lambda _: s_eager, np.sin, np.asarray(x[:2000]), dtype)
    check_sincos_accuracy(lambda _: c_eager, np.cos, np.asarray(x[:2000]), dtype)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_atan2_accuracy(dtype):
    rng = np.random.default_rng(2)
    n = 200_000
    lo, hi = (-300, 300) if dtype == F64 else (-35, 35)
    mag = lambda: rng.standard_normal(n) * 10.0 ** rng.uniform(lo, hi, n)  # noqa: E731
    th = np.linspace(-4.0, 4.0, 40_001)
    y = np.concatenate([mag(), rng.uniform(-1, 1, n), np.sin(th), rng.uniform(-1, 1, 1000), np.zeros(1000)])
    x = np.concatenate([mag(), rng.uniform(-1, 1, n), np.cos(th), np.zeros(1000), rng.uniform(-1, 1, 1000)])
    check_atan2_accuracy(jatan2, y, x, dtype)
    check_atan2_accuracy(fm.atan2, y[:5000], x[:5000], dtype)  # eager


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(np.float64, 64, elements=st.floats(-1e5, 1e5, allow_subnormal=False)))
def test_sin_cos_hypothesis_f64(x):
    check_sincos_accuracy(jsin, np.sin, x, F64)
    check_sincos_accuracy(jcos, np.cos, x, F64)


@settings(max_examples=100, deadline=None)
@given(hnp.arrays(np.float32, 64, elements=st.floats(-1e4, 1e4, width=32, allow_subnormal=False)))
def test_sin_cos_hypothesis_f32(x):
    check_sincos_accuracy(jsin, np.sin, x, F32)
    check_sincos_accuracy(jcos, np.cos, x, F32)


_finite64 = st.floats(-1e307, 1e307, allow_subnormal=False)


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(np.float64, 64, elements=_finite64), hnp.arrays(np.float64, 64, elements=_finite64))
def test_atan2_hypothesis_f64(y, x):
    check_atan2_accuracy(jatan2, y, x, F64)


# --- special points and range ------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [F64, F32])
def test_special_points(dtype):
    pts = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi, -np.pi, 1.5 * np.pi, 2 * np.pi, 100 * np.pi], dtype)
    pts = np.concatenate([pts, np.array([RANGE[dtype], -RANGE[dtype]], dtype)])
    check_sincos_accuracy(jsin, np.sin, pts, dtype)
    check_sincos_accuracy(jcos, np.cos, pts, dtype)
    assert float(jsin(jnp.asarray(dtype(0.0)))) == 0.0
    assert float(jcos(jnp.asarray(dtype(0.0)))) == 1.0
    assert float(jsin(jnp.asarray(dtype(np.pi / 2)))) == 1.0
    assert float(jcos(jnp.asarray(dtype(np.pi)))) == -1.0


@pytest.mark.parametrize("dtype", [F64, F32])
def test_beyond_range_degrades_linearly_and_stays_bounded(dtype):
    rng = np.random.default_rng(4)
    eps = float(np.finfo(dtype).eps)
    R = RANGE[dtype]
    x = (10.0 ** rng.uniform(np.log10(R), np.log10(R) + (7 if dtype == F64 else 2), 20_000)).astype(dtype)
    for f, g in [(jsin, np.sin), (jcos, np.cos), (fm.sin, np.sin)]:  # fm.sin: eager, i.e. without FMA
        out = np.asarray(f(jnp.asarray(x)))
        err = np.abs(out - reference(g, x))
        assert (err <= eps * np.abs(x) + 2 * eps).all(), (err / np.abs(x)).max()
    huge = jnp.asarray(np.array([1e15, -3e18, 1e30, np.finfo(dtype).max], dtype))
    for f in (jsin, jcos):
        out = np.asarray(f(huge))
        assert np.isfinite(out).all() and (np.abs(out) <= 1.0).all()
        assert np.isnan(np.asarray(f(jnp.asarray(np.array([np.inf, -np.inf, np.nan], dtype))))).all()


@pytest.mark.parametrize("dtype", [F64, F32])
def test_atan2_special_values(dtype):
    vals = np.array([0.0, -0.0, 1.0, -1.0, 2.5, -3.0, np.inf, -np.inf], dtype)
    Y, X = (a.ravel() for a in np.meshgrid(vals, vals))
    out = np.asarray(jatan2(jnp.asarray(Y), jnp.asarray(X)))
    ref = reference(np.arctan2, Y, X).astype(dtype)  # correctly rounded (numpy's float32 atan2 is not)
    assert (ulp_error(out, ref, dtype) <= 1.0).all()
    exact = (np.abs(ref) == 0) | np.isin(np.abs(ref), np.array([np.pi, np.pi / 2, np.pi / 4, 3 * np.pi / 4], dtype))
    np.testing.assert_array_equal(out[exact], ref[exact])
    np.testing.assert_array_equal(np.signbit(out), np.signbit(ref))  # signed zeros as numpy
    assert float(jatan2(dtype(0.0), dtype(-1.0))) == float(dtype(np.pi))
    assert float(jatan2(dtype(2.0), dtype(0.0))) == float(dtype(np.pi / 2))
    assert float(jatan2(dtype(-2.0), dtype(0.0))) == float(dtype(-np.pi / 2))
    assert float(jatan2(dtype(0.0), dtype(0.0))) == 0.0
    assert np.isnan(np.asarray(jatan2(jnp.asarray(np.array([np.nan, 1.0], dtype)), dtype(1.0)))[0])


def test_dtypes_and_broadcasting():
    assert jsin(jnp.zeros(3, jnp.float16)).dtype == jnp.float16
    assert jcos(jnp.zeros(3, jnp.bfloat16)).dtype == jnp.bfloat16
    assert jsin(jnp.arange(3)).dtype == jnp.float64  # x64 is on in the tests
    np.testing.assert_allclose(jsin(jnp.arange(3)), np.sin(np.arange(3)), rtol=0, atol=2.3e-16)
    out = jatan2(jnp.ones((2, 1), jnp.float32), jnp.ones(3, jnp.float32))
    assert out.shape == (2, 3) and out.dtype == jnp.float32
    assert jatan2(1.0, jnp.ones(2, jnp.float32)).dtype == jnp.float32  # Python scalars are weak
    with pytest.raises(TypeError):
        fm.sin(jnp.ones(2, jnp.complex64))


# --- derivatives -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [F64, F32])
def test_derivatives_match_analytic(dtype):
    x = jnp.asarray(np.linspace(-20.0, 20.0, 4001).astype(dtype))
    xd = np.asarray(x, np.float64)
    tol = 2.3e-16 if dtype == F64 else 1.2e-7
    d_sin = jax.jit(jax.vmap(jax.grad(fm.sin)))(x)
    d_cos = jax.jit(jax.vmap(jax.grad(fm.cos)))(x)
    dd_sin = jax.jit(jax.vmap(jax.grad(jax.grad(fm.sin))))(x)
    assert d_sin.dtype == dtype
    np.testing.assert_allclose(d_sin, np.cos(xd), rtol=0, atol=tol)
    np.testing.assert_allclose(d_cos, -np.sin(xd), rtol=0, atol=tol)
    np.testing.assert_allclose(dd_sin, -np.sin(xd), rtol=0, atol=tol)
    (s, c), (ds, dc) = jax.jit(lambda v: jax.jvp(fm.sincos, (v,), (jnp.ones_like(v),)))(x)
    np.testing.assert_array_equal(ds, c)
    np.testing.assert_array_equal(dc, -s)
    rng = np.random.default_rng(5)
    y, xx = (jnp.asarray(rng.uniform(-3, 3, 1000).astype(dtype)) for _ in range(2))
    gy, gx = jax.jit(jax.vmap(jax.grad(fm.atan2, argnums=(0, 1))))(y, xx)
    r2 = np.asarray(y, np.float64) ** 2 + np.asarray(xx, np.float64) ** 2
    rtol = 1e-14 if dtype == F64 else 1e-6
    np.testing.assert_allclose(gy, np.asarray(xx, np.float64) / r2, rtol=rtol)
    np.testing.assert_allclose(gx, -np.asarray(y, np.float64) / r2, rtol=rtol)


def test_derivatives_by_finite_differences():
    # Independent of the custom_jvp rules: numerical differentiation, forward and reverse, up to order 2.
    x = jnp.array([-7.3, -1.0, 0.3, 2.0, 40.0])
    check_grads(fm.sin, (x,), order=2, modes=["fwd", "rev"])
    check_grads(fm.cos, (x,), order=1, modes=["fwd", "rev"])
    check_grads(lambda v: fm.sincos(v)[0] * fm.sincos(v)[1], (x,), order=1, modes=["rev"])
    check_grads(fm.atan2, (jnp.array([0.5, -2.0, 1.0]), jnp.array([1.5, 0.3, -4.0])), order=1, modes=["fwd", "rev"])


def test_gradient_through_scan_rollout_matches_jnp():
    def rollout(S, C, A):
        def loss(th0, w0):
            def step(carry, _):
                th, w = carry
                acc = -9.81 * S(th) + 0.3 * C(2.0 * th) * A(w, 1.0 + th * th)
                return (th + 0.01 * w, w + 0.01 * acc), None

            (th, w), _ = lax.scan(step, (th0, w0), None, length=200)
            return jnp.sum(th**2 + w**2)

        return jax.jit(jax.grad(loss, argnums=(0, 1)))

    rng = np.random.default_rng(6)
    th0, w0 = (jnp.asarray(rng.uniform(-3, 3, 256)) for _ in range(2))
    for a, b in zip(
        rollout(fm.sin, fm.cos, fm.atan2)(th0, w0), rollout(jnp.sin, jnp.cos, jnp.arctan2)(th0, w0), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)


# --- constants and the ability of the checks to fail -------------------------------------------------------------


def _pi(bits=300):
    """pi as a Fraction to ~bits bits (Machin: 16 atan(1/5) - 4 atan(1/239))."""

    def atan_inv(n):
        s, k, term = Fraction(0), 0, Fraction(1, n)
        while term > Fraction(1, 2**bits):
            s += (-1) ** k * term / (2 * k + 1)
            k += 1
            term /= n * n
        return s

    return 16 * atan_inv(5) - 4 * atan_inv(239)


def _truncate(v, bits):
    """v > 0 truncated to `bits` significant bits."""
    e = 0
    while v >= 2:
        v, e = v / 2, e + 1
    while v < 1:
        v, e = v * 2, e - 1
    scale = 2 ** (bits - 1)
    return Fraction(int(v * scale), scale) * Fraction(2) ** e


def _sig_bits(f):
    m = Fraction(f)
    while m.denominator != 1:
        m *= 2
    n = m.numerator
    while n % 2 == 0:
        n //= 2
    return n.bit_length()


def test_pi_splits_are_what_the_comments_say():
    pi = _pi()
    pio2 = pi / 2
    c = fm._F64
    assert Fraction(c.p1) == _truncate(pio2, 33)
    assert Fraction(c.p2) == _truncate(pio2 - Fraction(c.p1), 33)
    assert c.p3 == float(pio2 - Fraction(c.p1) - Fraction(c.p2))
    assert c.pio4_hi == float(pi / 4) and _sig_bits(c.pio4_hi) <= 50
    assert c.pio4_lo == float(pi / 4 - Fraction(c.pio4_hi))
    assert c.two_over_pi == float(2 / pi)
    c = fm._F32
    assert Fraction(c.p1) == _truncate(pio2, 11)
    assert Fraction(c.p2) == _truncate(pio2 - Fraction(c.p1), 11)
    assert c.p3 == float(np.float32(float(pio2 - Fraction(c.p1) - Fraction(c.p2))))
    assert Fraction(c.pio4_hi) == _truncate(pi / 4, 21)
    assert c.pio4_lo == float(np.float32(float(pi / 4 - Fraction(c.pio4_hi))))
    for cc in (fm._F64, fm._F32):
        assert abs(cc.tan_pi_8 - (2**0.5 - 1)) <= 2e-16  # a branch threshold: its last bit does not matter


@pytest.mark.parametrize(
    "table, field, index, factor",
    [(fm._F64, "sin", 3, 1 + 1e-7), (fm._F64, "cos", 5, 1.01), (fm._F64, "atan", 10, 1.01), (fm._F32, "sin", 2, 1.01)],
)
def test_checks_catch_a_wrong_coefficient(monkeypatch, table, field, index, factor):
    coeffs = list(getattr(table, field))
    coeffs[index] *= factor
    monkeypatch.setattr(table, field, tuple(coeffs))
    dtype = F64 if table is fm._F64 else F32
    with pytest.raises(AssertionError):
        if field == "atan":
            rng = np.random.default_rng(7)
            check_atan2_accuracy(
                jax.jit(lambda a, b: fm.atan2(a, b)), rng.uniform(-1, 1, 20_000), rng.uniform(-1, 1, 20_000), dtype
            )
        else:
            f = jax.jit(lambda v: getattr(fm, field)(v))  # a fresh function: retraced with the patched table
            check_sincos_accuracy(f, getattr(np, field), np.linspace(-10, 10, 20_001), dtype)
