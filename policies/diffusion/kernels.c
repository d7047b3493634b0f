/* Fused element-wise kernels of the U-Net's batched inference engine (policies/diffusion/engine.py).
 *
 * One call does what the network spells as GroupNorm -> Mish -> FiLM (or -> + residual) in up
 * to eight ATen passes, on channels-last activations (B, L, C): a batch row's L x C values fit
 * in L1, so the group statistics and the output are computed in three passes over cached data.
 * Built at first use with -O3 -march=native (see engine.py); no Python headers, no torch
 * headers: the engine passes raw float32 pointers through ctypes.
 */
#include <math.h>
#include <stdint.h>
#if defined(__AVX512F__) && !defined(DISCO_PORTABLE)
#include <immintrin.h>
#define DISCO_AVX512 1
#else
#define DISCO_AVX512 0
#endif

#define DISCO_MAX_CHANNELS 4096

/* e^x for x in [-87, 20], vectorisable (no libm call): x = n ln2 + r, |r| <= ln2 / 2, e^r by a
 * degree-6 Horner polynomial (relative error < 2e-7), 2^n from the float's exponent bits. */
static inline float exp_small(float x) {
  x = fminf(fmaxf(x, -87.0f), 20.0f);
  const float n = __builtin_roundf(x * 1.44269504088896341f);
  /* two-constant (Cody-Waite) reduction as explicit FMAs, which -ffast-math may not
   * reassociate into one rounded ln 2 (that cost 4e-6 relative error near x = -80) */
  const float r = fmaf(n, 2.12194440e-4f, fmaf(-n, 0.693359375f, x));
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  union {
    int32_t i;
    float f;
  } s;
  s.i = ((int32_t)n + 127) << 23;
  return p * s.f;
}

/* Mish(x) = x tanh(softplus(x)) = x n / (n + 2) with n = e^x (e^x + 2); e^x is clamped at
 * e^20, where n / (n + 2) is 1 in float32. The ratio is formed first (x n overflows for huge
 * x), and below x = -87 the factor x is clamped too (Mish is ~0 there, not x e^-87). */
static inline float mish(float x) {
  const float e = exp_small(x);
  const float n = e * (e + 2.0f);
  const float xm = x < -87.0f ? -87.0f : x;
  return xm * (n / (n + 2.0f));
}

#if DISCO_AVX512
/* Mish of 16 floats with AVX-512: the same reduction and polynomial as exp_small (evaluated by
 * Estrin's scheme), 2^n by scalef (no exponent-bit arithmetic), and Mish as x n / (n + 2) with
 * n = e (e + 2) and one Newton step on rcp14 — relative error a few ulp for every x (the form
 * x - 2x / (n + 2) cancels for negative x). Measured: fewer cycles than what the compiler
 * makes of mish(). */
static inline __m512 mish16(__m512 x) {
  const __m512 one = _mm512_set1_ps(1.0f), two = _mm512_set1_ps(2.0f);
  /* xm = max(-100, x) keeps a NaN (maxps returns its second operand then); below -100 Mish
   * is ~0 and xm stands in for x in the last product */
  const __m512 xm = _mm512_max_ps(_mm512_set1_ps(-100.0f), x);
  const __m512 xc = _mm512_min_ps(xm, _mm512_set1_ps(20.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(xc, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), xc);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  const __m512 r2 = _mm512_mul_ps(r, r);
  const __m512 c01 = _mm512_fmadd_ps(r, one, one);
  const __m512 c23 = _mm512_fmadd_ps(r, _mm512_set1_ps(1.0f / 6.0f), _mm512_set1_ps(0.5f));
  const __m512 c45 = _mm512_fmadd_ps(r, _mm512_set1_ps(1.0f / 120.0f), _mm512_set1_ps(1.0f / 24.0f));
  const __m512 hi = _mm512_fmadd_ps(r2, _mm512_set1_ps(1.0f / 720.0f), c45);
  const __m512 p = _mm512_fmadd_ps(r2, _mm512_fmadd_ps(r2, hi, c23), c01);
  const __m512 e = _mm512_scalef_ps(p, n);
  const __m512 n2 = _mm512_mul_ps(e, _mm512_add_ps(e, two));
  const __m512 d = _mm512_add_ps(n2, two);
  const __m512 q0 = _mm512_rcp14_ps(d);
  const __m512 q = _mm512_fmadd_ps(q0, _mm512_fnmadd_ps(d, q0, one), q0);
  return _mm512_mul_ps(xm, _mm512_mul_ps(n2, q));
}
#endif

float disco_exp(float x) { return exp_small(x); }
float disco_mish(float x) { return mish(x); }

/* y[i] = Mish(x[i]) by the path the kernel takes for rows of 16 channels (tests use it). */
void disco_mish_array(float *y, const float *x, int64_t n) {
  int64_t i = 0;
#if DISCO_AVX512
  for (; i + 16 <= n; i += 16) _mm512_storeu_ps(y + i, mish16(_mm512_loadu_ps(x + i)));
#endif
  for (; i < n; ++i) y[i] = mish(x[i]);
}

/* Which element-wise path this build takes (for the status line). */
const char *disco_kernel_path(void) { return DISCO_AVX512 ? "avx512" : "portable"; }

/* One batch row: y = Mish(GroupNorm(x)) * scale + shift + res over (L, C). Inlined into
 * callers with constant C and G (below), where the per-channel arrays live in registers and the
 * group sums vectorise. */
static inline __attribute__((always_inline)) void row(
    float *y, const float *x, int64_t L, int64_t C, int64_t G, float eps,
    const float *restrict gamma, const float *restrict beta, const float *restrict fs,
    const float *restrict fb, const float *rb) {
  const int64_t cg = C / G;
  float s1[DISCO_MAX_CHANNELS], s2[DISCO_MAX_CHANNELS];
  float m[DISCO_MAX_CHANNELS], a[DISCO_MAX_CHANNELS];
  /* One pass: per-channel sums of d = x - x[0, c] and d^2 (shifted, so no cancellation for a
   * channel whose mean is large against its spread), combined per group below. */
  const float *x0 = x;
  for (int64_t c = 0; c < C; ++c) s1[c] = s2[c] = 0.0f;
  for (int64_t l = 1; l < L; ++l)
    for (int64_t c = 0; c < C; ++c) {
      const float d = x[l * C + c] - x0[c];
      s1[c] += d;
      s2[c] += d * d;
    }
  /* Per group, relative to the mean m0 of the shifts: the mean and variance of x - m0 from the
   * per-channel sums and dc = x0[c] - m0. m0 is near the group mean ((m0 - mean)^2 <= L var),
   * so the variance does not cancel; each channel's share is divided by n before it is
   * summed, so float overflows only where the variance itself would (double here made the whole
   * kernel measurably slower). */
  const float inv_n = 1.0f / (float)(cg * L), inv_cg = 1.0f / (float)cg;
  for (int64_t g = 0; g < G; ++g) {
    const int64_t c0 = g * cg;
    float m0 = 0.0f;
    for (int64_t c = c0; c < c0 + cg; ++c) m0 += x0[c] * inv_cg;
    float dm = 0.0f, ex2 = 0.0f;
    for (int64_t c = c0; c < c0 + cg; ++c) {
      const float dc = x0[c] - m0;
      dm += s1[c] * inv_n + dc * inv_cg;
      ex2 += s2[c] * inv_n + dc * (2.0f * s1[c] * inv_n + dc * inv_cg);
    }
    float var = ex2 - dm * dm;
    var = var > 0.0f ? var : 0.0f;
    const float mean = m0 + dm, rstd = 1.0f / sqrtf(var + eps);
    for (int64_t c = c0; c < c0 + cg; ++c) {
      m[c] = mean;
      a[c] = rstd * gamma[c];
    }
  }
#if DISCO_AVX512
  if (C % 16 == 0) {
    for (int64_t l = 0; l < L; ++l) {
      const float *xr = x + l * C;
      float *yr = y + l * C;
      for (int64_t c = 0; c < C; c += 16) {
        __m512 v = _mm512_sub_ps(_mm512_loadu_ps(xr + c), _mm512_loadu_ps(m + c));
        v = mish16(_mm512_fmadd_ps(v, _mm512_loadu_ps(a + c), _mm512_loadu_ps(beta + c)));
        if (fs) v = _mm512_fmadd_ps(v, _mm512_loadu_ps(fs + c), _mm512_loadu_ps(fb + c));
        if (rb) v = _mm512_add_ps(v, _mm512_loadu_ps(rb + l * C + c));
        _mm512_storeu_ps(yr + c, v);
      }
    }
    return;
  }
#endif
  for (int64_t l = 0; l < L; ++l) {
    const float *xr = x + l * C;
    float *yr = y + l * C;
    if (fs && rb) {
      const float *rr = rb + l * C;
      for (int64_t c = 0; c < C; ++c) yr[c] = mish((xr[c] - m[c]) * a[c] + beta[c]) * fs[c] + fb[c] + rr[c];
    } else if (fs) {
      for (int64_t c = 0; c < C; ++c) yr[c] = mish((xr[c] - m[c]) * a[c] + beta[c]) * fs[c] + fb[c];
    } else if (rb) {
      const float *rr = rb + l * C;
      for (int64_t c = 0; c < C; ++c) yr[c] = mish((xr[c] - m[c]) * a[c] + beta[c]) + rr[c];
    } else {
      for (int64_t c = 0; c < C; ++c) yr[c] = mish((xr[c] - m[c]) * a[c] + beta[c]);
    }
  }
}

#define DISCO_ROWS(CC, GG)                                                                 \
  for (int64_t b = 0; b < B; ++b)                                                          \
    row(y + b * L * (CC), x + b * L * (CC), L, (CC), (GG), eps, gamma, beta,               \
        scale ? scale + b * film_stride : 0, shift ? shift + b * film_stride : 0,          \
        res ? res + b * L * (CC) : 0);                                                     \
  return 0

/* y = Mish(GroupNorm(x; G groups, gamma, beta, eps)) * scale + shift + res.
 *
 * x, y, res: (B, L, C) contiguous float32; y may be x (in place). gamma, beta: (C).
 * scale, shift: per (row, channel) at scale[b * film_stride + c] (NULL: 1 and 0).
 * res: NULL for none. Returns 0, or -1 for a shape the kernel does not take. */
int disco_group_norm_mish(float *y, const float *x, int64_t B, int64_t L, int64_t C, int64_t G,
                          float eps, const float *restrict gamma, const float *restrict beta,
                          const float *restrict scale, const float *restrict shift,
                          int64_t film_stride, const float *res) {
  if (B < 0 || L < 1 || C < 1 || C > DISCO_MAX_CHANNELS || G < 1 || C % G) return -1;
  if ((scale == 0) != (shift == 0)) return -1;
  if (G == 8) {  /* the U-Net's default groups, at its usual widths: constant shapes */
    switch (C) {
      case 16: DISCO_ROWS(16, 8);
      case 32: DISCO_ROWS(32, 8);
      case 64: DISCO_ROWS(64, 8);
      case 128: DISCO_ROWS(128, 8);
      case 256: DISCO_ROWS(256, 8);
      default: break;
    }
  }
  DISCO_ROWS(C, G);
}
