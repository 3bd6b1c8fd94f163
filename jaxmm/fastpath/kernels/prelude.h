/* jaxmm generated-kernel prelude: vector types over BLK float64 lanes, fast sin/cos/atan2, FFI helpers.
   Package data of jaxmm.fastpath.c; BLK is defined before this file is included. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include "xla/ffi/api/c_api.h"

/* Always inlined: gcc -O2 otherwise keeps vsincos out of line, so sin(x) and cos(x) of one x cost two calls
   and two reductions instead of sharing one (measured: 22 calls in the (nh,h) kernels). */
#define JM_INLINE static inline __attribute__((always_inline))
/* One compiled body for a function called with different constant arguments: GCC would otherwise inline it or
   clone it per argument (IPA-CP) and compile each copy apart, which the two blocks of
   jaxmm.fastpath.c.pair_source must not be (clang has no noclone; the single-rollout path checks anyway). */
#if defined(__clang__)
#define JM_ONE_BODY __attribute__((noinline))
#else
#define JM_ONE_BODY __attribute__((noinline, noclone))
#endif

typedef double vd __attribute__((vector_size(8 * BLK)));
typedef int64_t vl __attribute__((vector_size(8 * BLK)));
typedef uint64_t vu __attribute__((vector_size(8 * BLK)));  /* logical shifts (AVX2 has no 64-bit arithmetic one) */
#define VD(c) ((vd){0} + (double)(c))
#define VL_TRUE ((vl){0} == (vl){0})
#define VL_FALSE ((vl){0} != (vl){0})

JM_INLINE vd vsel(vl m, vd a, vd b) { return (vd)((m & (vl)a) | (~m & (vl)b)); }
JM_INLINE vl vsel_l(vl m, vl a, vl b) { return (m & a) | (~m & b); }
#define LANEWISE1(name, f) \
  JM_INLINE vd name(vd x) { vd r; for (int i = 0; i < BLK; i++) r[i] = f(x[i]); return r; }
#define LANEWISE2(name, f) \
  JM_INLINE vd name(vd x, vd y) { vd r; for (int i = 0; i < BLK; i++) r[i] = f(x[i], y[i]); return r; }
/* sqrt, floor, trunc and nearbyint become one vector instruction each (-fno-math-errno); the others stay libm
   calls, one per lane: log and the inverse trigonometric functions, which the shipped loops and the summaries
   use every step, have vector forms below. */
LANEWISE1(vsqrt, sqrt) LANEWISE1(vfloor, floor) LANEWISE1(vtrunc, trunc) LANEWISE1(vrint, nearbyint)
LANEWISE1(vtan, tan) LANEWISE1(vexp, exp) LANEWISE1(vtanh, tanh) LANEWISE2(vpow, pow)

/* Whether every lane of in[0:n] holds lane 0's bits (one rollout, copied into every lane of a block). */
static inline int jm_same_lanes(const vd* in, int64_t n) {
  for (int64_t i = 0; i < n; i++) {
    vl v = (vl)in[i];
    for (int l = 1; l < BLK; l++) if (v[l] != v[0]) return 0;
  }
  return 1;
}
JM_INLINE vd vfabs(vd x) { return (vd)((vl)x & ((vl){0} + INT64_MAX)); }
JM_INLINE vl vsignbit(vd x) { return (vl)x < 0; }
JM_INLINE vd vmax(vd a, vd b) { return vsel((a > b) | (a != a), a, b); }  /* NaN-propagating, as XLA */
JM_INLINE vd vmin(vd a, vd b) { return vsel((a < b) | (a != a), a, b); }
JM_INLINE vd vsign(vd x) { return vsel(x > 0.0, VD(1.0), vsel(x < 0.0, VD(-1.0), x)); }
JM_INLINE vl visfinite(vd x) { return (x - x) == 0.0; }
/* Bit operations on integer values held as doubles: the generated code's int32 values (flag masks, step indices),
   exact. Without AVX-512 there is no vector double <-> int64 conversion (GCC converts lane by lane), so the bits
   are reached through the mantissa: for an integer |v| < 2^31, v + 1.5 * 2^52 holds v's 32-bit two's complement in
   its low word; the result's pattern r comes back as (2^52 + (r ^ 2^31)) - (2^52 + 2^31) = r. */
JM_INLINE vl jm_int32_bits(vd a) { return (vl)(a + 0x1.8p52) & 0xffffffff; }
JM_INLINE vd jm_int32_value(vl r) { return (vd)((r ^ 0x80000000) | 0x4330000000000000) - (0x1p52 + 0x1p31); }
JM_INLINE vd vbitor(vd a, vd b) { return jm_int32_value(jm_int32_bits(a) | jm_int32_bits(b)); }
JM_INLINE vd vbitand(vd a, vd b) { return jm_int32_value(jm_int32_bits(a) & jm_int32_bits(b)); }
JM_INLINE vd vpowi(vd x, int n) { vd r = VD(1.0); for (int i = 0; i < n; i++) r *= x; return r; }
JM_INLINE vd vfmod(vd a, vd b) {  /* C fmod (= lax.rem) for moderate quotients, without libm */
  vd q = vtrunc(a / b), r = a - q * b;
  vd bb = vsel(vsignbit(a), -vfabs(b), vfabs(b));
  r = vsel((r != 0.0) & (vsignbit(r) != vsignbit(a)), r + bb, r);
  return vsel(vfabs(r) >= vfabs(b), r - bb, r);
}

JM_INLINE void vsincos(vd x, vd* sin_out, vd* cos_out) {
  const double p1 = 0x1.921fb54400000p+0, p2 = 0x1.0b4611a600000p-34, p3 = 0x1.3198a2e037073p-69;
  vd k = vrint(x * 0.63661977236758134308);
  vd t = x - k * p1, w = k * p2, r = t - w;
  vd w2 = k * p3 - ((t - r) - w);
  r = r - w2;
  r = vmin(vmax(r, VD(-1.0)), VD(1.0));
  vd q = k - 4.0 * vfloor(k * 0.25);
  vd z = r * r;
  vd ps = VD(1.58969099521155010221e-10);
  ps = ps * z + -2.50507602534068634195e-08; ps = ps * z + 2.75573137070700676789e-06;
  ps = ps * z + -1.98412698298579493134e-04; ps = ps * z + 8.33333333332248946124e-03;
  ps = ps * z + -1.66666666666666324348e-01;
  vd pc = VD(-1.13596475577881948265e-11);
  pc = pc * z + 2.08757232129817482790e-09; pc = pc * z + -2.75573143513906633035e-07;
  pc = pc * z + 2.48015872894767294178e-05; pc = pc * z + -1.38888888888741095749e-03;
  pc = pc * z + 4.16666666666666019037e-02;
  vd hz = 0.5 * z, ww = 1.0 - hz;
  vd s = r + (r * z) * ps;
  vd c = ww + (((1.0 - ww) - hz) + (z * z) * pc);
  vl odd = (q == 1.0) | (q == 3.0);
  vd sv = vsel(odd, c, s), cv = vsel(odd, s, c);
  *sin_out = vsel(q >= 2.0, -sv, sv);
  *cos_out = vsel((q == 1.0) | (q == 2.0), -cv, cv);
}
JM_INLINE vd vsin(vd x) { vd s, c; vsincos(x, &s, &c); return s; }
JM_INLINE vd vcos(vd x) { vd s, c; vsincos(x, &s, &c); return c; }
JM_INLINE vd vatan2(vd y, vd x) {
  const double pio4_hi = 0x1.921fb54442d18p-1, pio4_lo = 0x1.1a62633145c07p-55, tan_pi_8 = 0.41421356237309503;
  vd ax = vfabs(x), ay = vfabs(y);
  vd n = vmin(ax, ay), d = vmax(ax, ay);
  vl both_inf = n == INFINITY;
  vl big = (n > tan_pi_8 * d) | both_inf;
  vd num = vsel(big, n - d, n), den = vsel(big, n + d, d);
  vd t = vsel((d == 0.0) | both_inf, VD(0.0), num / den);
  vd z = t * t;
  vd pa = VD(1.62858201153657823623e-02);
  pa = pa * z + -3.65315727442169155270e-02; pa = pa * z + 4.97687799461593236017e-02;
  pa = pa * z + -5.83357013379057348645e-02; pa = pa * z + 6.66107313738753120669e-02;
  pa = pa * z + -7.69187620504482999495e-02; pa = pa * z + 9.09088713343650656196e-02;
  pa = pa * z + -1.11111104054623557880e-01; pa = pa * z + 1.42857142725034663711e-01;
  pa = pa * z + -1.99999999998764832476e-01; pa = pa * z + 3.33333333333329318027e-01;
  vd p = t - (t * z) * pa;
  vd m = vsel(big, VD(1.0), VD(0.0));
  vl swap = ay > ax, xneg = vsignbit(x);
  m = vsel(swap, 2.0 - m, m);
  m = vsel(xneg, 4.0 - m, m);
  p = vsel(swap != xneg, -p, p);
  vd res = m * pio4_hi + (m * pio4_lo + p);
  return vsel(vsignbit(y), -res, res);
}

/* Inverse sine, cosine and tangent through vatan2 (a libm call per lane cost 4 x 20 ns per vector: the (nh,h)
   conditioning's arccos made 10 % of its kinematic loop's step). (1 - x)(1 + x) rather than 1 - x^2: exact
   factors near |x| = 1, where acos and asin are most sensitive; |x| > 1 gives a negative radicand, so NaN, as libm. */
JM_INLINE vd vacos(vd x) { return vatan2(vsqrt((1.0 - x) * (1.0 + x)), x); }
JM_INLINE vd vasin(vd x) { return vatan2(x, vsqrt((1.0 - x) * (1.0 + x))); }
JM_INLINE vd vatan(vd x) { return vatan2(x, VD(1.0)); }
/* Natural logarithm, lane-parallel (the summaries take two per step): fdlibm's reduction x = 2^k m, m in
   [sqrt(2)/2, sqrt(2)), and its minimax polynomial in s = f / (2 + f), f = m - 1; within 2 ulp of libm
   (tests/test_prelude_math.py). Subnormals are scaled by 2^54 first; log(1) = 0 exactly, log(+-0) = -inf,
   log(x < 0) = NaN, log(inf) = inf, NaN stays NaN. */
JM_INLINE vd vlog(vd x) {
  const double ln2_hi = 6.93147180369123816490e-01, ln2_lo = 1.90821492927058770002e-10;
  const double lg1 = 6.666666666666735130e-01, lg2 = 3.999999999940941908e-01, lg3 = 2.857142874366239149e-01,
               lg4 = 2.222219843214978396e-01, lg5 = 1.818357216161805012e-01, lg6 = 1.531383769920937332e-01,
               lg7 = 1.479819860511658591e-01;
  vl sub = x < 0x1p-1022;
  vd xs = vsel(sub, x * 0x1p54, x);
  vu bits = (vu)xs;  /* unsigned: x > 0 wherever the result is not replaced below */
  vu hx = (bits >> 32) + (0x3ff00000 - 0x3fe6a09e);
  /* k = (hx >> 20) - 1023 (- 54 for a subnormal) as a double, through the bits of 2^52 + (hx >> 20): no
     int64 -> double conversion, which AVX2 lacks */
  vd dk = ((vd)((hx >> 20) | 0x4330000000000000) - 0x1p52) - 1023.0 - vsel(sub, VD(54.0), VD(0.0));
  vu mb = (((hx & 0x000fffff) + 0x3fe6a09e) << 32) | (bits & 0xffffffff);
  vd f = (vd)mb - 1.0;
  vd hfsq = 0.5 * f * f, s = f / (2.0 + f), z = s * s, w = z * z;
  vd t1 = w * (lg2 + w * (lg4 + w * lg6)), t2 = z * (lg1 + w * (lg3 + w * (lg5 + w * lg7)));
  vd r = s * (hfsq + (t2 + t1)) + dk * ln2_lo - hfsq + f + dk * ln2_hi;
  r = vsel(x == INFINITY, x, r);
  r = vsel(x == 0.0, VD(-INFINITY), r);
  return vsel((x < 0.0) | (x != x), VD(NAN), r);
}

static XLA_FFI_Error* jm_error(const XLA_FFI_Api* api, const char* msg) {
  XLA_FFI_Error_Create_Args args;
  memset(&args, 0, sizeof(args));
  args.struct_size = XLA_FFI_Error_Create_Args_STRUCT_SIZE;
  args.message = msg;
  args.errc = XLA_FFI_Error_Code_INVALID_ARGUMENT;
  return api->XLA_FFI_Error_Create(&args);
}

/* Answers XLA's metadata query (API version the handler was built against); 1 if this was one. */
static int jm_metadata(XLA_FFI_CallFrame* frame) {
  XLA_FFI_Extension_Base* ext = frame->extension_start;
  if (ext == NULL || ext->type != XLA_FFI_Extension_Metadata) return 0;
  XLA_FFI_Metadata* md = ((XLA_FFI_Metadata_Extension*)ext)->metadata;
  md->api_version.struct_size = XLA_FFI_Api_Version_STRUCT_SIZE;
  md->api_version.extension_start = NULL;
  md->api_version.major_version = XLA_FFI_API_MAJOR;
  md->api_version.minor_version = XLA_FFI_API_MINOR;
  md->traits = 0;
  if (md->struct_size >= offsetof(XLA_FFI_Metadata, state_type_id) + sizeof(XLA_FFI_TypeId))
    md->state_type_id.type_id = 0;
  return 1;
}

/* Strides (in elements) of each leading batch dimension of a buffer whose trailing elements number `size`:
   0 where the buffer has extent 1 (an unbatched argument, vmap_method="expand_dims"). */
static int jm_batch_strides(const XLA_FFI_Buffer* buf, int64_t rank, const int64_t* dims, int64_t k,
                            int64_t size, int64_t* strides) {
  if (buf->rank != k + rank) return 0;
  int64_t s = size;
  for (int64_t j = 0; j < rank; j++) if (buf->dims[k + j] != dims[j]) return 0;
  for (int64_t j = k - 1; j >= 0; j--) { strides[j] = buf->dims[j] == 1 ? 0 : s; s *= buf->dims[j]; }
  return 1;
}

/* Flat index b -> its multi-index over the k batch dimensions (k divisions per rollout, shared by all leaves). */
static void jm_unravel(int64_t b, int64_t k, const int64_t* bdims, int64_t* idx) {
  if (k == 1) { idx[0] = b; return; }  /* the common case (one vmap): no integer divisions */
  for (int64_t j = k - 1; j >= 0; j--) { idx[j] = b % bdims[j]; b /= bdims[j]; }
}
#if BLK == 4
#define JM_GATHER(lp, e) ((vd){(lp)[0][e], (lp)[1][e], (lp)[2][e], (lp)[3][e]})
#else
JM_INLINE vd JM_GATHER(const double* const* lp, int64_t e) {
  vd v;
  for (int l = 0; l < BLK; l++) v[l] = lp[l][e];
  return v;
}
#endif
static int64_t jm_offset(int64_t k, const int64_t* idx, const int64_t* strides) {
  int64_t off = 0;
  for (int64_t j = 0; j < k; j++) off += idx[j] * strides[j];
  return off;
}
