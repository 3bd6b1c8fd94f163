"""Vectorisable sin, cos, sincos and atan2 for jit-compiled JAX code on CPU.

Why: XLA's CPU backend (jax 0.10) lowers ``sin``, ``cos`` and ``atan2`` -- float64 *and* float32 -- to one
scalar libm call per element (``llvm.sin.v4f64`` is scalarised into calls to ``sin``/``sinf``/``atan2``), which
costs ~8-25 ns per element and also breaks the SIMD loop of whatever fusion the call sits in. The functions here
are straight-line ``jnp`` arithmetic (Cody-Waite range reduction, polynomials, ``jnp.where`` selects; no
``lax.cond``, no gathers), so XLA fuses them with the surrounding elementwise code into one vectorised loop.

Where it wins (CPU, 2-core AVX-512 Xeon, process pinned to one core, ns per element, arrays of 11 x 4096):
float64 sin/cos ~14 -> ~2, atan2 ~21 -> ~2.3; float32 sin/cos ~8 -> ~1, atan2 ~26 -> ~1.5; a generated-RHS-like
fusion with six sin/cos and one atan2 is ~8-10x faster, also as a ``lax.scan`` body. Where it does not: a
*lone* call on one 4096-vector is dominated by the ~15 us dispatch (1.1-1.8x), and with two threads on a busy
machine it can be slower than ``jnp`` (0.4-0.6x measured), because XLA's cost model splits the (now
flop-heavy) fusion over two threads and waits for the second one; fused into bigger code it always won.
On GPU/TPU the native functions are already vectorised: don't use this module there. ``sqrt`` is not
provided: ``jnp.sqrt`` is a hardware vector instruction and cannot be beaten in pure ``jnp``. ``sin(x)`` and
``cos(x)`` of the same ``x`` in one jit share all work after XLA's CSE (as :func:`sincos` does explicitly).

Accuracy (each bound is checked by ``tests/test_fastmath.py``; "ulp" is the spacing of the reference value in
the argument's dtype; float64 reference: numpy, float32 reference: numpy in float64):

=========  ========  =================  ==============================================================
function   dtype     arguments          stated bound (measured max on ~10^6 samples)
=========  ========  =================  ==============================================================
sin, cos   float64   |x| <= 1e5         <= 2 ulp of numpy (1 ulp), so abs error <= 2.3e-16 (1.2e-16
                                        vs exact); holds near the zeros too (compensated reduction)
sin, cos   float32   |x| <= 1e4         abs error <= 1.2e-7 (9.2e-8); <= 2 ulp where |result| >= 1e-3
                                        (1.55); near the zeros only the abs bound holds
atan2      float64   finite, < 8.9e307  <= 3 ulp of numpy (2; 2.2 ulp vs exact)
atan2      float32   finite, < 3.4e38   <= 3 ulp (2.2)
=========  ========  =================  ==============================================================

Range: the reduction x = k pi/2 + r is exact for |k| < 2**20 (float64, |x| < 1.6e6) or 2**13 (float32,
|x| < 1.29e4). Beyond, without FMA the absolute error grows like |x| * 2**-53 (float64) / |x| * 2**-24
(float32) -- the order of the rounding of x itself. (Under jit on FMA hardware XLA contracts ``x - k * p1``
into an exact FMA, and float64 stays at ~1.3e-16 up to |x| ~ 1e10.) For |x| >~ 1e15 (float64) / 1e7
(float32) the result is meaningless, but always finite and in [-1, 1]; inf and nan give nan.
atan2 gives the IEEE/numpy results for signed zeros (atan2(0, -1) = pi, atan2(-0., -1) = -pi, atan2(+-y, 0) =
+-pi/2, atan2(0, +-0) = 0 / pi) and infinities; it needs |x| + |y| not to overflow. As everywhere in XLA on
CPU, subnormal inputs and results are flushed to zero.

Derivatives: every function has a ``jax.custom_jvp`` whose rule uses this
module's own functions (d sin = cos dx, d atan2 = (x dy - y dx) / (x^2 + y^2)),
so gradients have the same accuracy as the values (rather than the derivative
of a polynomial fit) and higher derivatives work too.

Inputs of any float dtype are accepted: float64 and float32 have their own
coefficients; float16/bfloat16 are computed in float32 and rounded back;
integer inputs are promoted to the default float dtype.

Coefficients and constants (all public-domain / BSD):

* float64 sin, cos kernels: fdlibm/FreeBSD msun ``k_sin.c`` (S1..S6, degree 13,
  |error| < 2**-58 on [-pi/4, pi/4]) and ``k_cos.c`` (C1..C6, degree 14),
  Sun Microsystems 1993; the pi/2 split (33 + 33 + 53 bits) is ``pio2_1``,
  ``pio2_2``, ``pio2_2t`` of msun ``e_rem_pio2.c``.
* float64 atan kernel: msun ``s_atan.c`` coefficients ``aT[0..10]`` (fit on
  |t| <= 7/16; used here on |t| <= tan(pi/8)).
* float32 sin, cos, atan kernels: Cephes ``sinf.c``/``atanf.c`` (S. L. Moshier,
  1989); the float32 pi/2 split is pi/2 truncated to 11 + 11 bits plus the
  rounded rest (equal to Cephes' DP1..DP3 times 2).

Errors of the kernels in exact arithmetic (mpmath, 3000 points): float64 sin 2**-57.8 (relative), cos
2**-59.8 (absolute), atan 2**-57.6 (relative, |t| <= tan(pi/8)); float32 sin 2**-26.9, cos 2**-32.9,
atan 2**-25.5. The tests re-derive every pi split from a high-precision pi and check it, so a
mistyped constant fails loudly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["sin", "cos", "sincos", "atan2"]


# --- constants ---------------------------------------------------------------------------------------------------


class _Consts:
    """Per-dtype constants (plain Python floats; they stay weakly typed in jnp arithmetic)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


_F64 = _Consts(
    two_over_pi=0.63661977236758134308,  # 0x3FE45F306DC9C883
    # pi/2 = p1 + p2 + p3 (msun e_rem_pio2.c: pio2_1, pio2_2, pio2_2t). p1, p2 have 33 significant bits, so k * p1
    # and k * p2 are exact for |k| < 2**20 (|x| < 1.6e6).
    p1=float.fromhex("0x1.921fb54400000p+0"),  # 1.57079632673412561417e+00
    p2=float.fromhex("0x1.0b4611a600000p-34"),  # 6.07710050630396597660e-11
    p3=float.fromhex("0x1.3198a2e037073p-69"),  # 2.02226624879595063154e-21
    # sin(r) = r + r z (S1 + S2 z + ... + S6 z^5), z = r^2 (msun k_sin.c)
    sin=(
        -1.66666666666666324348e-01,  # 0xBFC55555 55555549
        8.33333333332248946124e-03,  # 0x3F811111 1110F8A6
        -1.98412698298579493134e-04,  # 0xBF2A01A0 19C161D5
        2.75573137070700676789e-06,  # 0x3EC71DE3 57B1FE7D
        -2.50507602534068634195e-08,  # 0xBE5AE5E6 8A2B9CEB
        1.58969099521155010221e-10,  # 0x3DE5D93A 5ACFD57C
    ),
    # cos(r) = 1 - z/2 + z^2 (C1 + C2 z + ... + C6 z^5) (msun k_cos.c)
    cos=(
        4.16666666666666019037e-02,  # 0x3FA55555 5555554C
        -1.38888888888741095749e-03,  # 0xBF56C16C 16C15177
        2.48015872894767294178e-05,  # 0x3EFA01A0 19CB1590
        -2.75573143513906633035e-07,  # 0xBE927E4F 809C52AD
        2.08757232129817482790e-09,  # 0x3E21EE9E BDB4B1C4
        -1.13596475577881948265e-11,  # 0xBDA8FAE9 BE8838D4
    ),
    # atan(t) = t - t (aT0 z + aT1 z^2 + ... + aT10 z^11) (msun s_atan.c)
    atan=(
        3.33333333333329318027e-01,  # 0x3FD55555 5555550D
        -1.99999999998764832476e-01,  # 0xBFC99999 9998EBC4
        1.42857142725034663711e-01,  # 0x3FC24924 920083FF
        -1.11111104054623557880e-01,  # 0xBFBC71C6 FE231671
        9.09088713343650656196e-02,  # 0x3FB745CD C54C206E
        -7.69187620504482999495e-02,  # 0xBFB3B0F2 AF749A6D
        6.66107313738753120669e-02,  # 0x3FB10D66 A0D03D51
        -5.83357013379057348645e-02,  # 0xBFADDE2D 52DEFD9A
        4.97687799461593236017e-02,  # 0x3FA97B4B 24760DEB
        -3.65315727442169155270e-02,  # 0xBFA2B444 2C6A6C2F
        1.62858201153657823623e-02,  # 0x3F90AD3A E322DA11
    ),
    # pi/4 = pio4_hi + pio4_lo (the double nearest pi/4 and the rest). pio4_hi ends in three zero bits (50
    # significant bits), so m * pio4_hi is exact for m = 0..4.
    pio4_hi=float.fromhex("0x1.921fb54442d18p-1"),  # 7.85398163397448279e-01
    pio4_lo=float.fromhex("0x1.1a62633145c07p-55"),  # 3.06161699786838302e-17
    tan_pi_8=0.41421356237309503,
)

_F32 = _Consts(
    two_over_pi=0.63661977236758134308,  # rounded to float32 when used
    # pi/2 truncated to 11 significant bits, the remainder truncated to 11 bits, the rest rounded to float32
    # (= 2 * Cephes sinf.c DP1, DP2, DP3). k * p1, k * p2 are exact for |k| < 2**13 (|x| < 1.29e4).
    p1=float.fromhex("0x1.92p+0"),  # 1.5703125
    p2=float.fromhex("0x1.fb4p-12"),  # 4.837512969970703125e-4
    p3=float.fromhex("0x1.4442d2p-24"),  # 7.549789954891882e-8
    # Cephes sinf.c, coefficients in increasing order
    sin=(-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4),
    cos=(4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5),
    # Cephes atanf.c: atan(t) = t - t (a0 z + a1 z^2 + ...) with a_i = -(Cephes coefficient)
    atan=(3.33329491539e-1, -1.99777106478e-1, 1.38776856032e-1, -8.05374449538e-2),
    # pi/4 truncated to 21 significant bits (m * pio4_hi exact for m = 0..4) and the float32-rounded rest
    pio4_hi=float.fromhex("0x1.921fbp-1"),  # 0.785398006439209
    pio4_lo=float.fromhex("0x1.5110b4p-23"),  # 1.5695823663008923e-07
    tan_pi_8=0.41421356237309503,
)


def _consts(dtype):
    return _F64 if dtype == jnp.float64 else _F32


# --- helpers -----------------------------------------------------------------------------------------------------


def _horner(z, coeffs):
    """coeffs[0] + coeffs[1] z + ... (increasing order), evaluated by Horner's rule."""
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = acc * z + c
    return acc


def _as_float(x):
    """Array with a float dtype (ints -> default float)."""
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise TypeError("fastmath functions accept real inputs only")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _compute_dtype(dtype):
    return jnp.float64 if dtype == jnp.float64 else jnp.float32


def _reduce(x):
    """x = k pi/2 + r with |r| <= pi/4 (+ rounding); returns (r, q) with q = k mod 4 as a float in {0, 1, 2, 3}."""
    c = _consts(x.dtype)
    k = lax.round(x * c.two_over_pi, lax.RoundingMethod.TO_NEAREST_EVEN)
    if x.dtype == jnp.float64:
        t = x - k * c.p1  # exact for |k| < 2**20 (Sterbenz / exact product)
        w = k * c.p2  # exact for |k| < 2**20
        r = t - w
        # Fast-two-sum error of t - w (exact where |t| >= |w|; where |t| < |w| the subtraction itself is exact)
        w2 = k * c.p3 - ((t - r) - w)
        r = r - w2
    else:
        r = (x - k * c.p1) - k * c.p2  # both steps exact for |k| < 2**13
        r = r - k * c.p3
    # Keeps the polynomials bounded (so the result stays in [-1, 1]) for absurdly large |x|; never binds in range.
    r = jnp.clip(r, -1.0, 1.0)
    q = k - 4.0 * jnp.floor(k * 0.25)
    return r, q


def _kernels(r):
    """(sin r, cos r) for |r| <~ pi/4."""
    c = _consts(r.dtype)
    z = r * r
    s = r + (r * z) * _horner(z, c.sin)
    if r.dtype == jnp.float64:
        # 1 - z/2 rounded, plus its rounding error, plus the z^2 tail (as in msun k_cos.c).
        hz = 0.5 * z
        w = 1.0 - hz
        co = w + (((1.0 - w) - hz) + (z * z) * _horner(z, c.cos))
    else:
        co = (1.0 - 0.5 * z) + (z * z) * _horner(z, c.cos)
    return s, co


def _sincos_core(x):
    r, q = _reduce(x)
    s, co = _kernels(r)
    odd = (q == 1.0) | (q == 3.0)
    sin_v = jnp.where(odd, co, s)
    sin_v = jnp.where(q >= 2.0, -sin_v, sin_v)
    cos_v = jnp.where(odd, s, co)
    cos_v = jnp.where((q == 1.0) | (q == 2.0), -cos_v, cos_v)
    return sin_v, cos_v


def _in_compute_dtype(fn, x):
    x = _as_float(x)
    cd = _compute_dtype(x.dtype)
    if cd == x.dtype:
        return fn(x)
    out = fn(x.astype(cd))
    return jax.tree_util.tree_map(lambda o: o.astype(x.dtype), out)


# --- sin, cos, sincos --------------------------------------------------------------------------------------------


@jax.custom_jvp
def _sin(x):
    return _sincos_core(x)[0]


@jax.custom_jvp
def _cos(x):
    return _sincos_core(x)[1]


@jax.custom_jvp
def _sincos(x):
    return _sincos_core(x)


@_sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return s, c * dx


@_cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return c, -s * dx


@_sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x):
    """Elementwise sine. Accuracy: see the module docstring (float64: <= 2 ulp / 2.3e-16 abs for |x| <= 1e5)."""
    return _in_compute_dtype(_sin, x)


def cos(x):
    """Elementwise cosine. Accuracy: see the module docstring (float64: <= 2 ulp / 2.3e-16 abs for |x| <= 1e5)."""
    return _in_compute_dtype(_cos, x)


def sincos(x):
    """``(sin(x), cos(x))`` with one shared range reduction (same accuracy as :func:`sin` / :func:`cos`).

    Calling ``sin(x)`` and ``cos(x)`` separately inside one jit gives the same code after XLA's CSE; this
    function just makes the sharing explicit.
    """
    return _in_compute_dtype(_sincos, x)


# --- atan2 -------------------------------------------------------------------------------------------------------


def _atan2_core(y, x):
    c = _consts(x.dtype)
    ax, ay = jnp.abs(x), jnp.abs(y)
    n = jnp.minimum(ax, ay)
    d = jnp.maximum(ax, ay)
    both_inf = n == jnp.inf
    # atan(n/d) = pi/4 + atan((n - d)/(n + d)) when n/d > tan(pi/8), so |t| <= tan(pi/8) on both branches.
    # n - d is exact (Sterbenz) for n >= d/2 and has one rounding otherwise.
    big = (n > c.tan_pi_8 * d) | both_inf
    num = jnp.where(big, n - d, n)
    den = jnp.where(big, n + d, d)
    t = jnp.where((d == 0.0) | both_inf, 0.0, num / den)
    z = t * t
    p = t - (t * z) * _horner(z, c.atan)
    # Result = m pi/4 + sigma p with m in {0..4}, sigma = +-1.
    m = jnp.where(big, 1.0, 0.0)
    swap = ay > ax  # angle measured from the y axis: pi/2 - atan(|x|/|y|)
    m = jnp.where(swap, 2.0 - m, m)
    xneg = jnp.signbit(x)  # pi - angle (signbit so that atan2(0, -0) = pi as in numpy)
    m = jnp.where(xneg, 4.0 - m, m)
    p = jnp.where(swap != xneg, -p, p)
    res = m * c.pio4_hi + (m * c.pio4_lo + p)
    return jnp.where(jnp.signbit(y), -res, res)


@jax.custom_jvp
def _atan2(y, x):
    return _atan2_core(y, x)


@_atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    out = _atan2(y, x)
    return out, (x * dy - y * dx) / (x * x + y * y)


def atan2(y, x):
    """Elementwise ``arctan2(y, x)`` in [-pi, pi] (numpy conventions, signed zeros included).

    Accuracy: <= 3 ulp in float64 and float32 for all finite inputs with |x| + |y| < max float (module docstring).
    """
    y, x = _as_float(y), _as_float(x)
    dt = jnp.result_type(y, x)
    y, x = jnp.broadcast_arrays(y.astype(dt), x.astype(dt))
    cd = _compute_dtype(dt)
    if cd == dt:
        return _atan2(y, x)
    return _atan2(y.astype(cd), x.astype(cd)).astype(dt)
