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
 * e^20, where n / (n + 2) is 1 in float32. */
static inline float mish(float x) {
  const float e = exp_small(x);
  const float n = e * (e + 2.0f);
  return x * n / (n + 2.0f);
}

float disco_exp(float x) { return exp_small(x); }
float disco_mish(float x) { return mish(x); }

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
   * channel whose mean is large against its spread), combined per group in double. */
  const float *x0 = x;
  for (int64_t c = 0; c < C; ++c) s1[c] = s2[c] = 0.0f;
  for (int64_t l = 1; l < L; ++l)
    for (int64_t c = 0; c < C; ++c) {
      const float d = x[l * C + c] - x0[c];
      s1[c] += d;
      s2[c] += d * d;
    }
  const double n = (double)(cg * L);
  for (int64_t g = 0; g < G; ++g) {
    double sx = 0.0, sxx = 0.0;
    for (int64_t c = g * cg; c < (g + 1) * cg; ++c) {
      const double sh = x0[c];
      sx += sh * (double)L + s1[c];
      sxx += sh * sh * (double)L + 2.0 * sh * s1[c] + s2[c];
    }
    const double mean = sx / n;
    double var = sxx / n - mean * mean;
    if (var < 0.0) var = 0.0;
    const float rstd = (float)(1.0 / sqrt(var + (double)eps));
    for (int64_t c = g * cg; c < (g + 1) * cg; ++c) {
      m[c] = (float)mean;
      a[c] = rstd * gamma[c];
    }
  }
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
