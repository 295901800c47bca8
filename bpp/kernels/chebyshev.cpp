// log N and its gradient from the Tucker-compressed Chebyshev series of
// bpp/normalizers/chebyshev_table.py, as one fused CPU loop.
//
// For each point z (3 dispersions, float32) and each axis i:
//   x_i = shift + scale * log1p(-z_i / kappa)             (in [-1, 1])
//   T_k(x_i), k < K, by the three-term recurrence
//   [a_i | d_i] = T(x_i) @ factors                        (R values a_i, and
//                                                           d_i = scale * d a_i / d x_i)
// and then, with the symmetric core G (R x R x R),
//   log N      = sum_rst G[r,s,t] a_0[r] a_1[s] a_2[t]
//   g_0        = sum_rst G[r,s,t] d_0[r] a_1[s] a_2[t]   (and likewise for axes 1, 2)
//   d/dz_i     = g_i / (z_i - kappa),   since dx_i/dz_i = scale / (z_i - kappa).
// Everything is accumulated in float64 (the leading core entries are O(1),
// and float32 there would cost about 1e-5 in log N); results are float32.
// Points are processed in blocks of P, each quantity a vector of P lanes
// (GCC/Clang vector extensions), so that all arithmetic is SIMD across points.
// The caller (ChebyshevTable) passes only points inside the covered range
// [-Z_MAX, 0]^3, where |x_i| <= 1 and the recurrence is stable.

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <tuple>

namespace {

constexpr int K = 32;  // Chebyshev terms per axis
constexpr int R = 10;  // Tucker rank
// Points per block: one SIMD register of doubles.
#if defined(__AVX512F__)
constexpr int P = 8;
#else
constexpr int P = 4;
#endif

// P points' values of one quantity, one SIMD register wide.
typedef double Block __attribute__((vector_size(P * sizeof(double))));

std::tuple<at::Tensor, at::Tensor> chebyshev_log_normalizer(
    const at::Tensor& z, const at::Tensor& factors, const at::Tensor& core, double scale,
    double shift, double kappa) {
  TORCH_CHECK(z.device().is_cpu() && z.scalar_type() == at::kFloat && z.dim() == 2 &&
                  z.size(1) == 3 && z.is_contiguous(),
              "chebyshev_log_normalizer: z must be a contiguous float32 CPU tensor (B, 3)");
  TORCH_CHECK(factors.scalar_type() == at::kDouble && factors.is_contiguous() &&
                  factors.dim() == 2 && factors.size(0) == K && factors.size(1) == 2 * R,
              "chebyshev_log_normalizer: factors must be contiguous float64 (", K, ", ", 2 * R,
              ")");
  TORCH_CHECK(core.scalar_type() == at::kDouble && core.is_contiguous() && core.numel() == R * R * R,
              "chebyshev_log_normalizer: core must be contiguous float64 with ", R * R * R,
              " entries");
  const int64_t n = z.size(0);
  at::Tensor value = at::empty({n}, z.options());
  at::Tensor grad = at::empty({n, 3}, z.options());
  const float* zp = z.data_ptr<float>();
  const double* F = factors.data_ptr<double>();  // F[k * 2R + c]
  const double* G = core.data_ptr<double>();     // G[(r * R + s) * R + t]
  float* vp = value.data_ptr<float>();
  float* gp = grad.data_ptr<float>();

  for (int64_t start = 0; start < n; start += P) {
    const int count = static_cast<int>(std::min<int64_t>(P, n - start));
    double zz[3][P];
    double xs[3][P];
    for (int p = 0; p < P; ++p) {
      // Pad a short last block with its last point; padded results are dropped.
      const int64_t row = start + std::min(p, count - 1);
      for (int i = 0; i < 3; ++i) zz[i][p] = zp[row * 3 + i];
    }
    for (int i = 0; i < 3; ++i)
      for (int p = 0; p < P; ++p) xs[i][p] = shift + scale * std::log1p(-zz[i][p] / kappa);

    // ad[i][c]: c < R is a_i[c], c >= R is d_i[c - R].
    Block ad[3][2 * R];
    for (int i = 0; i < 3; ++i) {
      Block x;
      std::memcpy(&x, xs[i], sizeof(Block));
      Block t_prev = Block{} + 1.0;  // T_0
      Block t_cur = x;               // T_1
      for (int c = 0; c < 2 * R; ++c) ad[i][c] = F[c] * t_prev;
      for (int k = 1; k < K; ++k) {
        const double* Fk = F + k * 2 * R;
        for (int c = 0; c < 2 * R; ++c) ad[i][c] += Fk[c] * t_cur;
        const Block t_next = 2.0 * x * t_cur - t_prev;
        t_prev = t_cur;
        t_cur = t_next;
      }
    }
    const Block* a0 = ad[0];
    const Block* a1 = ad[1];
    const Block* a2 = ad[2];

    // q[r] = sum_st G[r,s,t] a1[s] a2[t]; h[s,t] = sum_r G[r,s,t] a0[r].
    Block pair[R * R];
    for (int s = 0; s < R; ++s)
      for (int t = 0; t < R; ++t) pair[s * R + t] = a1[s] * a2[t];
    Block q[R];
    Block h[R * R];
    for (int r = 0; r < R; ++r) {
      const double* Gr = G + r * R * R;
      Block acc = Gr[0] * pair[0];
      for (int st = 1; st < R * R; ++st) acc += Gr[st] * pair[st];
      q[r] = acc;
    }
    for (int st = 0; st < R * R; ++st) h[st] = G[st] * a0[0];
    for (int r = 1; r < R; ++r) {
      const double* Gr = G + r * R * R;
      for (int st = 0; st < R * R; ++st) h[st] += Gr[st] * a0[r];
    }
    Block v = a0[0] * q[0];
    Block g0 = a0[R] * q[0];
    for (int r = 1; r < R; ++r) {
      v += a0[r] * q[r];
      g0 += a0[R + r] * q[r];
    }
    Block g1 = {};
    Block g2 = {};
    for (int s = 0; s < R; ++s)
      for (int t = 0; t < R; ++t) {
        g1 += h[s * R + t] * a1[R + s] * a2[t];
        g2 += h[s * R + t] * a1[s] * a2[R + t];
      }
    for (int p = 0; p < count; ++p) {
      const int64_t row = start + p;
      vp[row] = static_cast<float>(v[p]);
      gp[row * 3 + 0] = static_cast<float>(g0[p] / (zz[0][p] - kappa));
      gp[row * 3 + 1] = static_cast<float>(g1[p] / (zz[1][p] - kappa));
      gp[row * 3 + 2] = static_cast<float>(g2[p] / (zz[2][p] - kappa));
    }
  }
  return {value, grad};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(bpp, m) {
  m.def(
      "chebyshev_log_normalizer(Tensor z, Tensor factors, Tensor core, float scale, "
      "float shift, float kappa) -> (Tensor, Tensor)",
      &chebyshev_log_normalizer);
}
