/* C helpers of equibot.kernels.fewcol: the elementwise work around the few-column products of
   batch-1 inference (im2col, the VN nonlinearity with the U-Net's FiLM). Compiled together with
   the generated product kernel (fewcol.py) into one library; each is the body of a torch custom
   op (torch.ops.equibot_fewcol.*) with a torch twin that the tests compare it with
   (tests/test_fewcol.py).
   Tensor layouts are stated per function; all arrays are contiguous float32 unless said. */

#include <immintrin.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* Columns of a 1-D convolution: x rows (b, d) at x + b*sb + d*sd (time contiguous, length L) ->
   cols [C*k, B*D*Lo] with cols[(c, j), (b, d, t)] = x[c, b, d, t*stride + j - pad], zero outside 0..L-1. */
void equibot_im2col(const float* x, float* cols, int64_t C, int64_t B, int64_t D, int64_t L, int64_t sc, int64_t sb,
                    int64_t sd, int64_t k, int64_t stride, int64_t pad, int64_t Lo) {
  const int64_t n = B * D * Lo;
  int64_t lo[k], hi[k];  /* outputs lo[j]..hi[j]-1 of tap j read the input, the others the zero padding */
  for (int64_t j = 0; j < k; ++j) {
    lo[j] = pad - j > 0 ? (pad - j + stride - 1) / stride : 0;
    hi[j] = L - 1 + pad - j >= 0 ? (L - 1 + pad - j) / stride + 1 : 0;
    hi[j] = hi[j] > Lo ? Lo : (hi[j] < lo[j] ? lo[j] : hi[j]);
  }
  float* out = cols;
  for (int64_t c = 0; c < C; ++c)
    for (int64_t j = 0; j < k; ++j)
      for (int64_t b = 0; b < B; ++b)
        for (int64_t d = 0; d < D; ++d, out += Lo) {
          const float* row = x + c * sc + b * sb + d * sd + j - pad;
          int64_t t = 0;
          for (; t < lo[j]; ++t) out[t] = 0.0f;
          for (; t < hi[j]; ++t) out[t] = row[t * stride];
          for (; t < Lo; ++t) out[t] = 0.0f;
        }
}

/* Tap-major columns of a stride-1 convolution that keeps the length, for one sample: x [C, M]
   (C channels of D rows of length L back to back, M = D*L) -> cols [k, C, M] with
   cols[j, c, d*L + t] = x[c, d*L + t + j - pad], zero where t + j - pad falls outside 0..L-1.
   Each tap is one shifted copy of the whole input plus a few zeros at the row ends, instead of
   C*D*k copies of L floats. */
void equibot_im2col_taps(const float* x, float* cols, int64_t C, int64_t M, int64_t L, int64_t k, int64_t pad) {
  const int64_t total = C * M;
  for (int64_t j = 0; j < k; ++j) {
    float* out = cols + j * total;
    const int64_t s = j - pad, a = s < 0 ? -s : s;
    if (a >= L) { memset(out, 0, total * sizeof(float)); continue; }
    if (s >= 0) { memcpy(out, x + s, (total - s) * sizeof(float)); memset(out + total - s, 0, s * sizeof(float)); }
    else { memset(out, 0, a * sizeof(float)); memcpy(out + a, x, (total - a) * sizeof(float)); }
    if (s > 0) for (int64_t r0 = 0; r0 < total; r0 += L) for (int64_t t = L - s; t < L; ++t) out[r0 + t] = 0.0f;
    if (s < 0) for (int64_t r0 = 0; r0 < total; r0 += L) for (int64_t t = 0; t < a; ++t) out[r0 + t] = 0.0f;
  }
}

/* e^x for eight floats (Cephes' expf: range reduction by ln 2, degree-6 polynomial; ~1 ulp). */
static inline __m256 exp8(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.3f)), _mm256_set1_ps(88.3f));
  const __m256 f = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  x = _mm256_fnmadd_ps(f, _mm256_set1_ps(0.693359375f), x);
  x = _mm256_fnmadd_ps(f, _mm256_set1_ps(-2.12194440e-4f), x);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, x, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(x, x), _mm256_add_ps(x, _mm256_set1_ps(1.0f)));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(f), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(e));
}

/* mish(p) = p tanh(softplus(p)) = p n / (n + 2) with n = e^p (e^p + 2): one exponential;
   p above 20 is its own mish in float32. */
static inline __m256 mish8(__m256 p) {
  const __m256 e = exp8(_mm256_min_ps(p, _mm256_set1_ps(20.0f)));
  const __m256 n = _mm256_mul_ps(e, _mm256_add_ps(e, _mm256_set1_ps(2.0f)));
  const __m256 m = _mm256_div_ps(_mm256_mul_ps(p, n), _mm256_add_ps(n, _mm256_set1_ps(2.0f)));
  return _mm256_blendv_ps(m, p, _mm256_cmp_ps(p, _mm256_set1_ps(20.0f), _CMP_GT_OQ));
}

/* The VN nonlinearity q + (act(p) - p) k / |k|, p = <q, k> / |k| (|k| clamped to eps), for
   q, k, out [R, 3, L] (contiguous; R = batch x channels), then optionally FiLM:
   out = scale[r] * out + bias[r, xyz] when scale (and bias) are not NULL. act: 0 ReLU, 1 Mish.
   Blocks of 256 elements (r, t): the invariants |k| and p, then act eight at a time, then the output. */
void equibot_vn_act(const float* q, const float* k, float* out, int64_t R, int64_t L, int act, float eps,
                    const float* scale, const float* bias) {
  float nb[256], cb[256];
  const int64_t total = R * L;
  int64_t r = 0, t = 0;
  for (int64_t i0 = 0; i0 < total; i0 += 256) {
    const int64_t cnt = total - i0 < 256 ? total - i0 : 256;
    int64_t rr = r, tt = t;
    for (int64_t u = 0; u < cnt; ++u) {
      const int64_t o = rr * 3 * L + tt;
      const float k0 = k[o], k1 = k[o + L], k2 = k[o + 2 * L];
      float norm = sqrtf(k0 * k0 + k1 * k1 + k2 * k2);
      norm = norm < eps ? eps : norm;
      nb[u] = norm;
      cb[u] = (q[o] * k0 + q[o + L] * k1 + q[o + 2 * L] * k2) / norm;
      if (++tt == L) { tt = 0; ++rr; }
    }
    for (int64_t u = cnt; u < ((cnt + 7) & ~7); ++u) { nb[u] = 1.0f; cb[u] = 0.0f; }
    for (int64_t u = 0; u < cnt; u += 8) {
      const __m256 p = _mm256_loadu_ps(cb + u);
      const __m256 a = act ? mish8(p) : _mm256_max_ps(p, _mm256_setzero_ps());
      _mm256_storeu_ps(cb + u, _mm256_div_ps(_mm256_sub_ps(a, p), _mm256_loadu_ps(nb + u)));
    }
    for (int64_t u = 0; u < cnt; ++u) {
      const int64_t o = r * 3 * L + t;
      const float c = cb[u];
      float v0 = q[o] + c * k[o], v1 = q[o + L] + c * k[o + L], v2 = q[o + 2 * L] + c * k[o + 2 * L];
      if (scale) {
        const float s = scale[r];
        v0 = s * v0 + bias[3 * r]; v1 = s * v1 + bias[3 * r + 1]; v2 = s * v2 + bias[3 * r + 2];
      }
      out[o] = v0; out[o + L] = v1; out[o + 2 * L] = v2;
      if (++t == L) { t = 0; ++r; }
    }
  }
}
