"""The C kernels' vector math (jaxmm/fastpath/kernels/prelude.h) against NumPy's libm, compiled with the kernels'
own flags: ulp errors over dense and random arguments, special values, every lane width the CPU may use.

sin, cos and atan2 are jaxmm.fastpath.fastmath's algorithms (tests/test_fastmath.py checks those in JAX); here the
C forms of log, acos, asin and atan, which the summaries and the (nh,h) conditioning evaluate every step, and the
bit operations on integers held as doubles (the diagnostics' flag masks).
"""

import ctypes

import numpy as np
import pytest

from jaxmm.fastpath import c

EVAL = r"""
/* which: 0 log, 1 acos, 2 asin, 3 atan, 4 sin, 5 cos, 6 atan2(x, y), 7 x | y, 8 x & y (int32 values held as doubles).
   The last block is padded with its first value. */
void jm_eval(int which, const double* x, const double* y, double* out, long n) {
  for (long i = 0; i < n; i += BLK) {
    vd a, b, r;
    for (int l = 0; l < BLK; l++) { long j = i + l < n ? i + l : i; a[l] = x[j]; b[l] = y[j]; }
    switch (which) {
      case 0: r = vlog(a); break;
      case 1: r = vacos(a); break;
      case 2: r = vasin(a); break;
      case 3: r = vatan(a); break;
      case 4: r = vsin(a); break;
      case 5: r = vcos(a); break;
      case 6: r = vatan2(a, b); break;
      case 7: r = vbitor(a, b); break;
      default: r = vbitand(a, b); break;
    }
    for (int l = 0; l < BLK && i + l < n; l++) out[i + l] = r[l];
  }
}
"""
FUNCS = {"log": 0, "acos": 1, "asin": 2, "atan": 3, "sin": 4, "cos": 5, "atan2": 6, "or": 7, "and": 8}
NUMPY = {"log": np.log, "acos": np.arccos, "asin": np.arcsin, "atan": np.arctan, "sin": np.sin, "cos": np.cos}


# every width a CPU may get (c.lane_widths: 2, 4, 8), whichever this one has: GCC lowers wider vectors to narrower
@pytest.fixture(scope="module", params=sorted({2, 4, 8, *c.lane_widths()}))
def lib(request, tmp_path_factory):
    if c.compiler() is None:
        pytest.skip("no C compiler")
    path = c.build(EVAL, "prelude_math", tmp_path_factory.mktemp("prelude"), blk=request.param)
    so = ctypes.CDLL(str(path))
    so.jm_eval.argtypes = [ctypes.c_int, *[np.ctypeslib.ndpointer(np.float64, flags="C")] * 3, ctypes.c_long]
    return so


def evaluate(lib, name, x, y=None):
    x = np.ascontiguousarray(x, np.float64)
    y = np.zeros_like(x) if y is None else np.ascontiguousarray(np.broadcast_to(y, x.shape), np.float64)
    out = np.empty_like(x)
    lib.jm_eval(FUNCS[name], x, y, out, x.size)
    return out


def ulps(out, ref):
    return np.abs(out - ref) / np.spacing(np.abs(ref))


def test_log_within_two_ulp_of_libm(lib):
    # 2 ulp: fdlibm's order of the final sum is within 1; the kernels' -fassociative-math may regroup it (measured: a
    # few arguments in 10^6 at 2 ulp, at every width)
    rng = np.random.default_rng(0)
    x = np.concatenate([
        np.exp(rng.uniform(-700.0, 700.0, 200_000)),  # every binade of normal numbers
        rng.uniform(0.5, 2.0, 200_000),  # around 1, where log is smallest relative to its argument
        1.0 + np.ldexp(rng.uniform(-1.0, 1.0, 20_000), -30),
        np.ldexp(rng.uniform(1.0, 2.0, 1000), rng.integers(-1074, -1022, 1000)),  # subnormals
        [np.sqrt(0.5), np.sqrt(2.0), np.nextafter(1.0, 0.0), np.nextafter(1.0, 2.0), 5e-324, 2.2250738585072014e-308],
        [np.finfo(float).max, 1e-12, 1e-3],  # the summaries' floor and tolerance
    ])  # fmt: skip
    u = ulps(evaluate(lib, "log", x), np.log(x))
    assert u.max() <= 2.0, (x[np.argmax(u)], u.max())


def test_log_special_values(lib):
    x = np.array([1.0, 0.0, -0.0, -1.0, -np.inf, np.inf, np.nan, -5e-324])
    out = evaluate(lib, "log", x)
    assert out[0] == 0.0 and not np.signbit(out[0])  # log(1) = +0 exactly: the fit's masked samples add nothing
    assert out[1] == -np.inf and out[2] == -np.inf
    assert np.isnan(out[3]) and np.isnan(out[4]) and np.isnan(out[6]) and np.isnan(out[7])
    assert out[5] == np.inf


@pytest.mark.parametrize("name", ["acos", "asin"])
def test_acos_asin_within_three_ulp_of_libm(lib, name):
    rng = np.random.default_rng(1)
    x = np.concatenate([
        np.linspace(-1.0, 1.0, 200_001), rng.uniform(-1.0, 1.0, 200_000),
        1.0 - np.ldexp(rng.uniform(0.0, 1.0, 20_000), -rng.integers(1, 52, 20_000)),  # close to +-1
        -1.0 + np.ldexp(rng.uniform(0.0, 1.0, 20_000), -rng.integers(1, 52, 20_000)),
        np.ldexp(rng.uniform(-1.0, 1.0, 20_000), -rng.integers(1, 1000, 20_000)),  # close to 0
    ])  # fmt: skip
    ref = NUMPY[name](x)
    u = ulps(evaluate(lib, name, x), ref)
    ok = (u <= 3.0) | (np.abs(ref) < np.finfo(float).tiny)
    assert ok.all(), (x[~ok][:5], u[~ok][:5])


def test_atan_within_three_ulp_of_libm(lib):
    rng = np.random.default_rng(2)
    x = np.concatenate([np.linspace(-10.0, 10.0, 200_001), np.exp(rng.uniform(-700.0, 700.0, 100_000)),
                        -np.exp(rng.uniform(-700.0, 700.0, 100_000))])  # fmt: skip
    ref = np.arctan(x)
    u = ulps(evaluate(lib, "atan", x), ref)
    ok = (u <= 3.0) | (np.abs(ref) < np.finfo(float).tiny)
    assert ok.all(), (x[~ok][:5], u[~ok][:5])


def test_inverse_trigonometric_special_values(lib):
    x = np.array([1.0, -1.0, 0.0, -0.0, 1.0 + 2**-52, -1.0 - 2**-52, 2.0, np.inf, -np.inf, np.nan])
    acos, asin, atan = (evaluate(lib, n, x) for n in ("acos", "asin", "atan"))
    assert acos[0] == 0.0 and acos[1] == np.pi and acos[2] == np.pi / 2
    assert asin[0] == np.pi / 2 and asin[1] == -np.pi / 2 and asin[2] == 0.0 and np.signbit(asin[3])
    assert np.isnan(acos[4:]).all() and np.isnan(asin[4:]).all()  # outside [-1, 1] and NaN: NaN, as libm
    assert atan[2] == 0.0 and np.signbit(atan[3]) and atan[7] == np.pi / 2 and atan[8] == -np.pi / 2
    assert np.isnan(atan[9])


def test_sin_cos_atan2_in_c_match_libm(lib):
    """The C forms of fastmath's sin, cos, atan2 under the kernels' flags (reassociation allowed): within the
    bounds tests/test_fastmath.py holds their JAX forms to."""
    rng = np.random.default_rng(3)
    x = np.concatenate([np.linspace(-10.0, 10.0, 100_001), rng.uniform(-1e5, 1e5, 100_000)])
    for name in ("sin", "cos"):
        out, ref = evaluate(lib, name, x), NUMPY[name](x)
        assert np.abs(out - ref).max() <= 2.3e-16, name
    y, z = rng.standard_normal(100_000), rng.standard_normal(100_000)
    ref = np.arctan2(y, z)
    u = ulps(evaluate(lib, "atan2", y, z), ref)
    assert u.max() <= 3.0, u.max()


def test_the_checks_see_a_one_ulp_change(lib):
    """Can these tests fail? A log off by three parts in 2^52 is past the bound."""
    x = np.exp(np.linspace(-10.0, 10.0, 1001))
    wrong = evaluate(lib, "log", x) * (1.0 + 3 * 2**-52)
    assert ulps(wrong, np.log(x)).max() > 2.0


def test_bit_operations_are_exact_on_int32_values(lib):
    """Flag masks and step indices are int32 values held as doubles: | and & on them equal NumPy's on int32."""
    rng = np.random.default_rng(4)
    lo, hi = np.iinfo(np.int32).min, np.iinfo(np.int32).max
    edges = np.array([0, 1, -1, 2, 15, 16, lo, hi, lo + 1, hi - 1, 2**30, -(2**30)], np.int32)
    a = np.concatenate([rng.integers(lo, hi, 100_000, endpoint=True), rng.integers(-64, 64, 10_000),
                        np.repeat(edges, edges.size)]).astype(np.int32)  # fmt: skip
    b = np.concatenate([rng.integers(lo, hi, 100_000, endpoint=True), rng.integers(-64, 64, 10_000),
                        np.tile(edges, edges.size)]).astype(np.int32)  # fmt: skip
    np.testing.assert_array_equal(evaluate(lib, "or", a, b), (a | b).astype(np.float64))
    np.testing.assert_array_equal(evaluate(lib, "and", a, b), (a & b).astype(np.float64))
