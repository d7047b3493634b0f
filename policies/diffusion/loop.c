/* The whole reverse-diffusion loop of a batch-1 plan in one call (policies/diffusion/loop.py).
 *
 * A live plan (one episode, P = 16 rows) is a few MFLOP per network forward, too small for a
 * library's convolution to reach its matmul rate, and a loop driven from Python holds the
 * interpreter lock between its operations — the lock the study's control loop needs every frame.
 * Here the U-Net is a flat list of operations (convolution, transposed convolution, GroupNorm ->
 * Mish -> FiLM / + residual, concatenation) that Python builds once per weight set; this file
 * runs it for every level of the plan, with the DDPM step and the RePaint inpainting between
 * forwards, on activations that stay in L1 — and ctypes releases the interpreter lock for the
 * whole call.
 *
 * Activations are channels-last rows (L, C); every slot of the workspace has zero rows before and
 * after its L rows, so a convolution reads its zero padding instead of testing bounds. Weights
 * come as one float blob, each convolution's as [k][C_in][C_out] so VL output channels are one
 * vector. Vectors are GCC's generic vector type, as wide as the target's registers (VL below).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int disco_group_norm_mish(float *y, const float *x, int64_t B, int64_t L, int64_t C, int64_t G,
                          float eps, const float *restrict gamma, const float *restrict beta,
                          const float *restrict scale, const float *restrict shift,
                          int64_t film_stride, const float *res); /* kernels.c */

/* The vector: as wide as the target's registers (GCC splits a wider generic vector through the
 * stack: measured far slower for a 64-byte vector on an AVX2 target; docs/history.md). ACC is how many vector
 * accumulators a convolution tile keeps in registers beside its weight vectors (32 registers
 * with AVX-512, 16 otherwise). DISCO_PORTABLE (the test build of the plain paths) takes the
 * 8-lane AVX code where the CPU has it, so the narrower tiles are tested on AVX-512 machines too. */
#if defined(__AVX512F__) && !defined(DISCO_PORTABLE)
#define VL 16
#define ACC 16
#elif defined(__AVX__)
#define VL 8
#define ACC 12
#else
#define VL 4
#define ACC 12
#endif
/* rows per tile for NV vectors of output channels: ACC / NV accumulators, at most 8 rows */
#define ROWS(NV) ((ACC / (NV)) > 8 ? 8 : (ACC / (NV)))

typedef float vf __attribute__((vector_size(4 * VL)));

static inline vf loadv(const float *p) {
  vf v;
  memcpy(&v, p, sizeof v);
  return v;
}

static inline void storev(float *p, vf v) { memcpy(p, &v, sizeof v); }

int64_t disco_loop_vector_lanes(void) { return VL; }

/* Operation records: DISCO_OP_FIELDS int64 each (the layout loop.py writes). */
enum { OP_INPUT = 1, OP_CONV = 2, OP_CONVT = 3, OP_NORM = 4, OP_CAT = 5 };
enum {
  F_OP, F_SRC, F_SRC2, F_DST, F_LIN, F_LOUT, F_CIN, F_CIN2, F_COUT,
  F_K, F_STRIDE, F_PAD, F_W, F_B, F_GROUPS, F_FILM, F_GAMMA, F_BETA, F_EPS, F_RES,
  DISCO_OP_FIELDS
};

int64_t disco_op_fields(void) { return DISCO_OP_FIELDS; }

/* NR output rows x NV vectors of VL output channels from c0 on: every tap j, input channel ci
 * feeds NR x NV FMAs from NV weight loads (the accumulators stay in registers). */
static inline __attribute__((always_inline)) void conv_tile(
    float *out, const float *in, int64_t l0, const int NR, const int NV, int64_t c0, int64_t Cin,
    int64_t Cout, int64_t K, int64_t stride, int64_t pad, const float *W, const float *bias) {
  vf acc[8][4]; /* NR <= 8, NV <= 4: constants after inlining, so all in registers */
  for (int v = 0; v < NV; ++v) {
    const vf b = loadv(bias + c0 + VL * v);
    for (int r = 0; r < NR; ++r) acc[r][v] = b;
  }
  for (int64_t j = 0; j < K; ++j) {
    const float *rows[8];
    for (int r = 0; r < NR; ++r) rows[r] = in + ((l0 + r) * stride + j - pad) * Cin;
    const float *wj = W + j * Cin * Cout + c0;
    for (int64_t ci = 0; ci < Cin; ++ci) {
      vf w[4];
      for (int v = 0; v < NV; ++v) w[v] = loadv(wj + ci * Cout + VL * v);
      for (int r = 0; r < NR; ++r) {
        const float a = rows[r][ci];
        for (int v = 0; v < NV; ++v) acc[r][v] += a * w[v];
      }
    }
  }
  for (int r = 0; r < NR; ++r)
    for (int v = 0; v < NV; ++v) storev(out + (l0 + r) * Cout + c0 + VL * v, acc[r][v]);
}

#define DISCO_TILES(NV)                                                                          \
  do {                                                                                           \
    int64_t l = 0;                                                                               \
    for (; l + ROWS(NV) <= Lout; l += ROWS(NV))                                                  \
      conv_tile(out, in, l, ROWS(NV), (NV), c0, Cin, Cout, K, stride, pad, W, bias);             \
    for (; l < Lout; ++l) conv_tile(out, in, l, 1, (NV), c0, Cin, Cout, K, stride, pad, W, bias); \
  } while (0)

/* out (Lout, Cout) = bias + sum_j in[l * stride + j - pad] . W[j]; rows outside 0 .. Lin - 1 read
 * the slot's zero padding. */
static void conv(float *out, const float *in, int64_t Lout, int64_t Cin, int64_t Cout, int64_t K,
                 int64_t stride, int64_t pad, const float *W, const float *bias) {
  int64_t c0 = 0;
  for (; c0 + 4 * VL <= Cout; c0 += 4 * VL) DISCO_TILES(4);
  switch ((Cout - c0) / VL) {
    case 3: DISCO_TILES(3); c0 += 3 * VL; break;
    case 2: DISCO_TILES(2); c0 += 2 * VL; break;
    case 1: DISCO_TILES(1); c0 += VL; break;
    default: break;
  }
  if (c0 == Cout) return;
  /* the last Cout % VL channels (the output layer's action dimensions, odd widths) */
  for (int64_t l = 0; l < Lout; ++l) {
    float *o = out + l * Cout;
    for (int64_t co = c0; co < Cout; ++co) o[co] = bias[co];
    for (int64_t j = 0; j < K; ++j) {
      const float *row = in + (l * stride + j - pad) * Cin;
      const float *wj = W + j * Cin * Cout;
      for (int64_t ci = 0; ci < Cin; ++ci) {
        const float a = row[ci];
        for (int64_t co = c0; co < Cout; ++co) o[co] += a * wj[ci * Cout + co];
      }
    }
  }
}

/* Transposed convolution: out[o] = bias + sum over (i, j) with o = i * stride + j - pad of
 * in[i] . W[j] (W as [k][C_in][C_out], torch's weight permuted). */
static void conv_transpose(float *out, const float *in, int64_t Lin, int64_t Lout, int64_t Cin,
                           int64_t Cout, int64_t K, int64_t stride, int64_t pad, const float *W,
                           const float *bias) {
  for (int64_t o = 0; o < Lout; ++o) {
    float *orow = out + o * Cout;
    memcpy(orow, bias, (size_t)Cout * sizeof(float));
    for (int64_t j = 0; j < K; ++j) {
      const int64_t t = o + pad - j;
      if (t < 0 || t % stride) continue;
      const int64_t i = t / stride;
      if (i >= Lin) continue;
      const float *irow = in + i * Cin;
      const float *wj = W + j * Cin * Cout;
      int64_t c0 = 0;
      for (; c0 + 2 * VL <= Cout; c0 += 2 * VL) {
        vf a0 = loadv(orow + c0), a1 = loadv(orow + c0 + VL);
        for (int64_t ci = 0; ci < Cin; ++ci) {
          const float a = irow[ci];
          a0 += a * loadv(wj + ci * Cout + c0);
          a1 += a * loadv(wj + ci * Cout + c0 + VL);
        }
        storev(orow + c0, a0);
        storev(orow + c0 + VL, a1);
      }
      for (int64_t ci = 0; ci < Cin; ++ci) {
        const float a = irow[ci];
        for (int64_t co = c0; co < Cout; ++co) orow[co] += a * wj[ci * Cout + co];
      }
    }
  }
}

/* One network forward: the output (P, A) is left in the last operation's slot, returned. */
static const float *forward(const int64_t *ops, int64_t n_ops, const int64_t *slots, float *ws,
                            const float *wb, const float *x, const float *film, int *rc) {
  float *dst = 0;
  for (int64_t n = 0; n < n_ops; ++n) {
    const int64_t *op = ops + n * DISCO_OP_FIELDS;
    const float *src = op[F_SRC] >= 0 ? ws + slots[op[F_SRC]] : 0;
    dst = ws + slots[op[F_DST]];
    switch (op[F_OP]) {
      case OP_INPUT: { /* the sample's rows, then the constant row encodings (if any) */
        const int64_t L = op[F_LOUT], A = op[F_CIN], pc = op[F_CIN2];
        for (int64_t l = 0; l < L; ++l) {
          memcpy(dst + l * (A + pc), x + l * A, (size_t)A * sizeof(float));
          if (pc) memcpy(dst + l * (A + pc) + A, wb + op[F_W] + l * pc, (size_t)pc * sizeof(float));
        }
        break;
      }
      case OP_CONV:
        conv(dst, src, op[F_LOUT], op[F_CIN], op[F_COUT], op[F_K], op[F_STRIDE], op[F_PAD],
             wb + op[F_W], wb + op[F_B]);
        break;
      case OP_CONVT:
        conv_transpose(dst, src, op[F_LIN], op[F_LOUT], op[F_CIN], op[F_COUT], op[F_K],
                       op[F_STRIDE], op[F_PAD], wb + op[F_W], wb + op[F_B]);
        break;
      case OP_NORM: { /* in place on dst: Mish(GroupNorm) [* scale + shift] [+ residual] */
        const int64_t C = op[F_COUT];
        const float *scale = op[F_FILM] >= 0 ? film + op[F_FILM] : 0;
        const float *res = op[F_RES] >= 0 ? ws + slots[op[F_RES]] : 0;
        if (disco_group_norm_mish(dst, dst, 1, op[F_LOUT], C, op[F_GROUPS], wb[op[F_EPS]],
                                  wb + op[F_GAMMA], wb + op[F_BETA], scale,
                                  scale ? scale + C : 0, 0, res)) {
          *rc = -3;
          return 0;
        }
        break;
      }
      case OP_CAT: {
        const float *src2 = ws + slots[op[F_SRC2]];
        const int64_t L = op[F_LOUT], c1 = op[F_CIN], c2 = op[F_CIN2];
        for (int64_t l = 0; l < L; ++l) {
          memcpy(dst + l * (c1 + c2), src + l * c1, (size_t)c1 * sizeof(float));
          memcpy(dst + l * (c1 + c2) + c1, src2 + l * c2, (size_t)c2 * sizeof(float));
        }
        break;
      }
      default:
        *rc = -1;
        return 0;
    }
  }
  return dst;
}

/* One forward of the network on sample x (P, A) with FiLM vector film (F): out (P, A).
 * Returns 0, -1 for an unknown operation, -2 if the workspace could not be allocated, -3 for a
 * shape the norm kernel refuses. */
int disco_unet_forward(const int64_t *ops, int64_t n_ops, const int64_t *slots, int64_t ws_floats,
                       const float *weights, int64_t P, int64_t A, const float *x,
                       const float *film, float *out) {
  float *ws = calloc((size_t)ws_floats, sizeof(float));
  if (!ws) return -2;
  int rc = 0;
  const float *eps = forward(ops, n_ops, slots, ws, weights, x, film, &rc);
  if (eps) memcpy(out, eps, (size_t)(P * A) * sizeof(float));
  free(ws);
  return rc;
}

/* The reverse loop of policies.sampler.ReverseLoop, in place on x (P, A): n steps; per step i
 * the FiLM vector films[i * F], the constants coef[5 i ..] = (sqrt(1 - abar), sqrt(abar), x0
 * coefficient, sample coefficient, std), the output kind prediction[i] (0 eps, 1 x0, 2 v) and
 * for i < n - 1 the step noise step_noise[i] (P, A). The first k_ip steps then set the first
 * n_known rows to ip_coef[2 i] known + ip_coef[2 i + 1] ip_noise[i] (rows ip_rows apart per
 * step), or to known itself after the last step. clip < 0: no clipping. Returns as above. */
int disco_reverse_loop(const int64_t *ops, int64_t n_ops, const int64_t *slots, int64_t ws_floats,
                       const float *weights, int64_t P, int64_t A, int64_t film_dim, float *x,
                       const float *films, int64_t n, const float *coef,
                       const int64_t *prediction, const float *step_noise, const float *known,
                       int64_t n_known, int64_t k_ip, const float *ip_coef, const float *ip_noise,
                       int64_t ip_rows, float clip) {
  float *ws = calloc((size_t)ws_floats, sizeof(float));
  if (!ws) return -2;
  int rc = 0;
  const int64_t m = P * A;
  for (int64_t i = 0; i < n; ++i) {
    const float *eps = forward(ops, n_ops, slots, ws, weights, x, films + i * film_dim, &rc);
    if (!eps) break;
    const float s1 = coef[5 * i], sa = coef[5 * i + 1], c0 = coef[5 * i + 2];
    const float c1 = coef[5 * i + 3], sd = coef[5 * i + 4];
    const float *z = i < n - 1 ? step_noise + i * m : 0;
    const int64_t kind = prediction[i];
    for (int64_t e = 0; e < m; ++e) {
      const float xk = x[e], out = eps[e];
      float x0 = kind == 1 ? out : kind == 2 ? xk * sa - s1 * out : (xk - s1 * out) / sa;
      if (clip >= 0.0f) x0 = x0 < -clip ? -clip : (x0 > clip ? clip : x0);
      float prev = x0 * c0 + c1 * xk;
      if (z) prev += sd * z[e];
      x[e] = prev;
    }
    if (i < k_ip && n_known > 0) {
      if (i < n - 1) {
        const float a = ip_coef[2 * i], s = ip_coef[2 * i + 1];
        const float *zi = ip_noise + i * ip_rows * A;
        for (int64_t e = 0; e < n_known * A; ++e) x[e] = a * known[e] + s * zi[e];
      } else {
        memcpy(x, known, (size_t)(n_known * A) * sizeof(float));
      }
    }
  }
  free(ws);
  return rc;
}
