// Kent, Ganeiber and Mardia (2013) rejection sampling for the Bingham on S^3
// (bpp/distributions/kent.py has the maths), as fused CPU loops.
//
// kent_envelope_b(z): the optimal envelope constant b per row, the Newton
//   solve of kent.optimal_envelope_b in double arithmetic.
// kent_sample(z, b, M, generator): one exact sample per row. With
//   lambda = -z and s_i = 1/(1 + 2 lambda_i / b), a proposal is four standard
//   normals e, y_i = e_i sqrt(s_i) (i <= 3), y_4 = e_4, w = y / |y|; with
//   q = w^T A w = sum_i lambda_i y_i^2 / |y|^2 it is accepted iff
//       u < (1 + 2 q / b)^2 exp(-q - log M*(b)) = (b/4 + q/2)^2 exp((4 - b)/2 - q),
//   the ratio f*(w) / (M* g*(w)), for a uniform u independent of w. That u
//   comes from e itself: w depends on e only through its direction, which is
//   independent of its length, and t = |e|^2 / 2 is Gamma(2, 1), so
//   u = exp(-t) (1 + t) = P(Gamma(2, 1) > t) is exactly uniform and
//   independent of w. (The accepted e's length is therefore not chi_4 given
//   acceptance; only its direction is used, by x and by
//   kent.propose_directions.) Rows take proposals from i.i.d. pools of
//   torch-generated normals in rounds; a row keeps the first accepted
//   proposal of its own sequence, so rejection is exact.
//
// All per-proposal and per-row arithmetic is SIMD (GCC vector extensions,
// one register of W lanes, lanes = proposals or rows), with a polynomial exp;
// on AVX-512 the compaction of pending rows uses its compress instructions.

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/randn.h>
#include <torch/library.h>

#include <algorithm>
#if defined(__AVX__)
#include <immintrin.h>
#endif
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <optional>
#include <sstream>
#include <tuple>
#include <type_traits>
#include <vector>

namespace {

#if defined(__AVX512F__)
constexpr int kBytes = 64;
#else
constexpr int kBytes = 32;
#endif

// One register of lanes for each scalar type, and the matching integer vector.
template <typename T>
struct Simd;
template <>
struct Simd<float> {
  typedef float V __attribute__((vector_size(kBytes)));
  typedef int32_t I __attribute__((vector_size(kBytes)));
  static constexpr int W = kBytes / 4;
};
template <>
struct Simd<double> {
  typedef double V __attribute__((vector_size(kBytes)));
  typedef int64_t I __attribute__((vector_size(kBytes)));
  static constexpr int W = kBytes / 8;
};

template <typename V, typename S>
inline V splat(S s) {
  return V{} + s;
}

template <typename V, typename T>
inline V load(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}

template <typename V, typename T>
inline void store(T* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}

// exp(x), lane-wise: x = n ln2 + r with |r| <= ln2/2 (Cody-Waite split of
// ln2), e^r by its Taylor series (degree 7 in float: relative error 5e-9;
// degree 13 in double: 4e-18), times 2^n built in the exponent bits. Below
// the smallest normal result (x < -87 in float, -708 in double) it returns
// 0, above the largest (x > 88, 709) infinity. NaN propagates.
template <typename T>
struct ExpConstants;
template <>
struct ExpConstants<float> {
  static constexpr float lowest = -87.0f, highest = 88.0f;
  static constexpr float magic = 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
  static constexpr float log2e = 1.44269504088896341f;
  static constexpr float ln2_hi = 0.693145751953125f, ln2_lo = 1.428606765330187e-06f;
  static constexpr int degree = 7, bias = 127, mantissa_bits = 23;
};
template <>
struct ExpConstants<double> {
  static constexpr double lowest = -708.0, highest = 709.0;
  static constexpr double magic = 6755399441055744.0;  // 1.5 * 2^52
  static constexpr double log2e = 1.4426950408889634074;
  static constexpr double ln2_hi = 6.93147180369123816490e-01;
  static constexpr double ln2_lo = 1.90821492927058770002e-10;
  static constexpr int degree = 13, bias = 1023, mantissa_bits = 52;
};

constexpr int64_t factorial(int k) { return k <= 1 ? 1 : k * factorial(k - 1); }

template <typename T>
inline typename Simd<T>::V exp_lanes(typename Simd<T>::V x) {
  typedef typename Simd<T>::V V;
  typedef typename Simd<T>::I I;
  typedef ExpConstants<T> C;
  const I tiny = x < C::lowest;
  const I huge = x > C::highest;
  x = tiny ? splat<V>(C::lowest) : x;
  x = huge ? splat<V>(C::highest) : x;
  const V magic = splat<V>(C::magic);
  const V n = (x * C::log2e + magic) - magic;
  const V r = (x - n * C::ln2_hi) - n * C::ln2_lo;
  // Horner in 1/k!, k = degree .. 0 (each k! is exact in T).
  V p = splat<V>(T(1) / T(factorial(C::degree)));
  for (int k = C::degree - 1; k >= 0; --k) p = p * r + T(1) / T(factorial(k));
  const I bits = (__builtin_convertvector(n, I) + C::bias) << C::mantissa_bits;
  const V result = p * __builtin_bit_cast(V, bits);
  return tiny ? splat<V>(T(0)) : (huge ? splat<V>(T(INFINITY)) : result);
}

// 1/x and 1/sqrt(x) for positive finite x, lane-wise. On AVX-512: the 14-bit
// hardware estimate and Newton-Raphson steps (each doubles the bits: `steps`
// = 1 gives 2^-28, enough for float; 2 give 2^-56 for double), a fraction of
// the cost of a division or square root. Elsewhere: plain division and sqrt.
#if defined(__AVX512F__)
inline Simd<float>::V reciprocal_estimate(Simd<float>::V x) {
  return reinterpret_cast<Simd<float>::V>(_mm512_rcp14_ps(reinterpret_cast<__m512>(x)));
}
inline Simd<double>::V reciprocal_estimate(Simd<double>::V x) {
  return reinterpret_cast<Simd<double>::V>(_mm512_rcp14_pd(reinterpret_cast<__m512d>(x)));
}
inline Simd<float>::V rsqrt_estimate(Simd<float>::V x) {
  return reinterpret_cast<Simd<float>::V>(_mm512_rsqrt14_ps(reinterpret_cast<__m512>(x)));
}
inline Simd<double>::V rsqrt_estimate(Simd<double>::V x) {
  return reinterpret_cast<Simd<double>::V>(_mm512_rsqrt14_pd(reinterpret_cast<__m512d>(x)));
}
#endif

template <int steps, typename V>
inline V reciprocal(V x) {
#if defined(__AVX512F__)
  V r = reciprocal_estimate(x);
  for (int s = 0; s < steps; ++s) r = r * (2 - x * r);
  return r;
#else
  return 1 / x;
#endif
}

template <int steps, typename V>
inline V rsqrt(V x) {
#if defined(__AVX512F__)
  V r = rsqrt_estimate(x);
  for (int s = 0; s < steps; ++s) r = r * (1.5 - 0.5 * x * r * r);
  return r;
#else
  for (int p = 0; p < int(sizeof(V) / sizeof(x[0])); ++p) x[p] = 1 / std::sqrt(x[p]);
  return x;
#endif
}

// Newton-Raphson steps for full precision in T.
template <typename T>
constexpr int kSteps = std::is_same<T, float>::value ? 1 : 2;

// Bit p set where a[p] < b[p] (false for NaN).
inline uint32_t less_mask(Simd<float>::V a, Simd<float>::V b) {
#if defined(__AVX512F__)
  return _mm512_cmp_ps_mask(reinterpret_cast<__m512>(a), reinterpret_cast<__m512>(b), _CMP_LT_OQ);
#else
  uint32_t m = 0;
  for (int p = 0; p < Simd<float>::W; ++p) m |= uint32_t(a[p] < b[p]) << p;
  return m;
#endif
}

inline uint32_t less_mask(Simd<double>::V a, Simd<double>::V b) {
#if defined(__AVX512F__)
  return _mm512_cmp_pd_mask(reinterpret_cast<__m512d>(a), reinterpret_cast<__m512d>(b),
                            _CMP_LT_OQ);
#else
  uint32_t m = 0;
  for (int p = 0; p < Simd<double>::W; ++p) m |= uint32_t(a[p] < b[p]) << p;
  return m;
#endif
}

// Writes the lanes of src[0 .. W) selected by mask, in order, to dst[0 ..
// popcount(mask)); may write anything to dst[popcount .. W). In place
// (dst <= src) is fine.
template <typename T, int W>
inline void compress(T* dst, const T* src, uint32_t mask) {
#if defined(__AVX512F__)
  if constexpr (sizeof(T) * W == 64 && sizeof(T) == 4) {
    _mm512_storeu_si512(dst, _mm512_maskz_compress_epi32(static_cast<__mmask16>(mask),
                                                         _mm512_loadu_si512(src)));
    return;
  } else if constexpr (sizeof(T) * W == 64 && sizeof(T) == 8) {
    _mm512_storeu_si512(dst, _mm512_maskz_compress_epi64(static_cast<__mmask8>(mask),
                                                         _mm512_loadu_si512(src)));
    return;
  }
#if defined(__AVX512VL__)
  if constexpr (sizeof(T) * W == 32 && sizeof(T) == 4) {
    const __m256i lanes = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(src));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst),
                        _mm256_maskz_compress_epi32(static_cast<__mmask8>(mask), lanes));
    return;
  }
#endif
#endif
  T lanes[W];
  std::memcpy(lanes, src, sizeof(lanes));
  int k = 0;
  for (int p = 0; p < W; ++p) {
    dst[k] = lanes[p];
    k += (mask >> p) & 1;
  }
}

// out[l] = (pick[l] < W ? a : b)[pick[l] % W].
template <typename V, typename I>
inline V shuffle2(V a, V b, I pick) {
  return __builtin_shuffle(a, b, pick);
}

// Rows start .. start + W - 1 of z (3 planes) and b (if bp is not null) as
// lanes. Contiguous z is loaded as 3 registers and deinterleaved by shuffles,
// a z shared by all rows (row stride 0) is broadcast; otherwise, and for a
// short last block (padded with its last row, whose results are dropped),
// lane by lane.
template <typename T>
inline void load_rows(const T* zp, int64_t zs0, int64_t zs1, const T* bp, int64_t start,
                      int64_t n, typename Simd<T>::V (&z)[3], typename Simd<T>::V& b) {
  typedef typename Simd<T>::V V;
  typedef typename Simd<T>::I I;
  constexpr int W = Simd<T>::W;
  if (start + W <= n) {
    if (bp) b = load<V>(bp + start);
    if (zs0 == 3 && zs1 == 1) {
      const T* p = zp + 3 * start;
      const V r0 = load<V>(p), r1 = load<V>(p + W), r2 = load<V>(p + 2 * W);
      for (int i = 0; i < 3; ++i) {
        // Element 3l + i of the 3W loaded values into lane l: first from
        // (r0, r1), then the lanes whose element lies in r2.
        I first, second;
        for (int l = 0; l < W; ++l) {
          const int k = 3 * l + i;
          first[l] = k < 2 * W ? k : 0;
          second[l] = k < 2 * W ? l : W + (k - 2 * W);
        }
        z[i] = shuffle2(shuffle2(r0, r1, first), r2, second);
      }
      return;
    }
    if (zs0 == 0) {
      for (int i = 0; i < 3; ++i) z[i] = splat<V>(zp[i * zs1]);
      return;
    }
  }
  T lanes[4][W];
  for (int p = 0; p < W; ++p) {
    const int64_t row = std::min(start + p, n - 1);
    for (int i = 0; i < 3; ++i) lanes[i][p] = zp[row * zs0 + i * zs1];
    lanes[3][p] = bp ? bp[row] : T(0);
  }
  for (int i = 0; i < 3; ++i) z[i] = load<V>(lanes[i]);
  b = load<V>(lanes[3]);
}

// In-place transpose of W registers of W lanes (v[i][l] -> v[l][i]):
// log2(W) stages of two-register shuffles that swap blocks of s lanes.
template <typename V, typename I, int W>
inline void transpose(V (&v)[W]) {
  for (int s = W / 2; s >= 1; s /= 2) {
    I keep_a, keep_b;  // lanes of v[i] and v[i + s] after the stage
    for (int l = 0; l < W; ++l) {
      keep_a[l] = (l & s) ? W + (l ^ s) : l;
      keep_b[l] = (l & s) ? W + l : (l ^ s);
    }
    for (int i = 0; i < W; ++i) {
      if (i & s) continue;
      const V a = v[i], b = v[i + s];
      v[i] = shuffle2(a, b, keep_a);
      v[i + s] = shuffle2(a, b, keep_b);
    }
  }
}

void check_rows(const at::Tensor& z, const char* op) {
  TORCH_CHECK(z.device().is_cpu(), op, ": z must be a CPU tensor");
  TORCH_CHECK(z.scalar_type() == at::kFloat || z.scalar_type() == at::kDouble, op,
              ": z must be float32 or float64, got ", z.scalar_type());
  TORCH_CHECK(z.dim() == 2 && z.size(1) == 3, op, ": z must have shape (n, 3), got ", z.sizes());
}

// ------------------------------------------------------------ envelope b
// Solved for c = 1/b as in kent.optimal_envelope_b: one fixed-point step from
// c = 1/4, then Newton on g(c) = c (1 + sum_i 1/d_i) - 1, d_i = 1 + 2 lambda_i c,
// clamped to [1/4, 1]. The three 1/d_i come from one reciprocal of their
// product (2 lambda_i is capped at 1e90, where 1/d_i is 0 to within 1e-90, so
// that the product stays finite), and 1/x by estimate and Newton-Raphson.
template <typename T>
void envelope_b_rows(const at::Tensor& z, at::Tensor& b) {
  typedef Simd<double>::V V;
  // G independent registers of P rows each, interleaved step by step: one
  // Newton chain is a long run of dependent operations, and G of them keep
  // the vector units busy.
  constexpr int P = Simd<double>::W;
  constexpr int G = 4;
  // float32 results need 2^-28 reciprocals; float64 ones full precision.
  constexpr int steps = kSteps<T>;
  const int64_t n = z.size(0);
  const int64_t s0 = z.stride(0), s1 = z.stride(1);
  const T* zp = z.data_ptr<T>();
  T* bp = b.data_ptr<T>();
  // Same count as the torch path: 3 steps reach 2e-11 (ample for float32), 4 machine precision.
  const int iterations = std::is_same<T, float>::value ? 3 : 4;
  auto inverses = [](const V (&two_lam)[3], V c, V (&inv)[3]) {
    V d[3];
    for (int i = 0; i < 3; ++i) d[i] = two_lam[i] * c + 1.0;
    const V d01 = d[0] * d[1];
    const V r = reciprocal<steps>(d01 * d[2]);
    inv[0] = d[1] * d[2] * r;
    inv[1] = d[0] * d[2] * r;
    inv[2] = d01 * r;
  };
  for (int64_t start = 0; start < n; start += G * P) {
    const int count = static_cast<int>(std::min<int64_t>(G * P, n - start));
    // 2 lambda = -2 z, from blocks of rows in z's own type, widened to double.
    V two_lam[G][3], c[G];
    constexpr int TW = Simd<T>::W;
    for (int blk = 0; blk < G * P / TW; ++blk) {
      typename Simd<T>::V zl[3], unused;
      load_rows<T>(zp, s0, s1, nullptr, start + blk * TW, n, zl, unused);
      for (int i = 0; i < 3; ++i) {
        T lanes[TW];
        store(lanes, zl[i]);
        for (int h = 0; h < TW / P; ++h) {
          V wide;
          if constexpr (std::is_same<T, float>::value) {
            typedef float Narrow __attribute__((vector_size(P * sizeof(float))));
            wide = __builtin_convertvector(load<Narrow>(lanes + h * P), V);
          } else {
            wide = load<V>(lanes + h * P);
          }
          // Capped so that the product of three d_i stays finite (NaN passes).
          const V t = -2.0 * wide;
          two_lam[blk * (TW / P) + h][i] = t > 1e90 ? splat<V>(1e90) : t;
        }
      }
    }
    for (int g = 0; g < G; ++g) {
      V inv[3];
      inverses(two_lam[g], splat<V>(0.25), inv);
      c[g] = reciprocal<steps>(1.0 + (inv[0] + inv[1] + inv[2]));
    }
    for (int it = 0; it < iterations; ++it) {
      for (int g = 0; g < G; ++g) {
        V inv[3];
        inverses(two_lam[g], c[g], inv);
        const V residual = c[g] * (1.0 + (inv[0] + inv[1] + inv[2])) - 1.0;
        const V slope = 1.0 + (inv[0] * inv[0] + inv[1] * inv[1] + inv[2] * inv[2]);
        V next = c[g] - residual * reciprocal<steps>(slope);
        next = next < 0.25 ? splat<V>(0.25) : next;
        c[g] = next > 1.0 ? splat<V>(1.0) : next;
      }
    }
    double result[G * P];
    for (int g = 0; g < G; ++g) store(result + g * P, 1.0 / c[g]);
    for (int p = 0; p < count; ++p) bp[start + p] = static_cast<T>(result[p]);
  }
}

at::Tensor kent_envelope_b(const at::Tensor& z) {
  check_rows(z, "kent_envelope_b");
  at::Tensor b = at::empty({z.size(0)}, z.options());
  if (z.scalar_type() == at::kFloat) {
    envelope_b_rows<float>(z, b);
  } else {
    envelope_b_rows<double>(z, b);
  }
  return b;
}

// --------------------------------------------------------------- sampler
// Rounds before giving up; a valid envelope (acceptance >= 0.447) has had
// over 1700 proposals per row by then (see proposals_per_row).
constexpr int kMaxRounds = 40;
// Below this many pending rows, each gets several proposals per round.
constexpr int64_t kFewRows = 32;

// Proposals per pending row in a round. One while many rows are pending (no
// proposal is drawn that a row may not use); when few remain, enough to keep
// a round at about kFewRows proposals; and, after round 8, at least 2, 4, ...,
// 64, so that a row that stays pending among many is still bounded in rounds.
int64_t proposals_per_row(int64_t pending, int round) {
  if (round == 0) return 1;
  const int64_t floor = round < 8 ? 1 : (int64_t{1} << std::min(round - 7, 6));
  const int64_t few = pending >= kFewRows ? 1 : (kFewRows + pending - 1) / pending;
  return std::min<int64_t>(64, std::max(floor, few));
}

template <typename T>
std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_rows(
    const at::Tensor& z, const at::Tensor& b_in, const at::Tensor& M_in,
    const std::optional<at::Generator>& gen) {
  typedef typename Simd<T>::V V;
  typedef typename Simd<T>::I I;
  constexpr int W = Simd<T>::W;
  const int64_t n = z.size(0);
  const auto opts = z.options();
  at::Tensor x = at::empty({n, 4}, opts);
  at::Tensor eps = at::empty({4, n}, opts);
  at::Tensor proposals = at::empty({n}, opts.dtype(at::kLong));
  if (n == 0) return {x, eps, proposals};

  const at::Tensor b = b_in.contiguous();
  // Each row's 4x4 block contiguous; the row stride may be 0 (one M for all rows).
  const at::Tensor M = M_in.stride(2) == 1 && M_in.stride(1) == 4 ? M_in : M_in.contiguous();
  const T* zp = z.data_ptr<T>();
  const T* bp = b.data_ptr<T>();
  const T* Mp = M.data_ptr<T>();
  const int64_t zs0 = z.stride(0), zs1 = z.stride(1);
  const int64_t Ms0 = M.stride(0);
  T* xp = x.data_ptr<T>();
  T* ep = eps.data_ptr<T>();
  int64_t* np = proposals.data_ptr<int64_t>();

  // Per-row constants of the pending rows, compacted after each round, as
  // planes of length n + W (SIMD loads and stores may run W - 1 past the
  // last row): 0-2 lambda_i, 3-5 s_i = b / (b + 2 lambda_i), 6 b/4, 7 (4 - b)/2.
  const int64_t len = n + W;
  // Scratch buffers are left uninitialised (filling them cost as much as a
  // round) except for the padding lanes, which SIMD loads read.
  std::unique_ptr<T[]> cst(new T[8 * len]);
  for (int c = 0; c < 8; ++c) std::fill_n(&cst[c * len + n], W, T(1));
  std::unique_ptr<int32_t[]> rows(new int32_t[len]);
  std::fill_n(&rows[n], W, 0);
  for (int64_t r = 0; r < n; ++r) rows[r] = static_cast<int32_t>(r);
  for (int64_t start = 0; start < n; start += W) {
    V zl[3], bl;
    load_rows<T>(zp, zs0, zs1, bp, start, n, zl, bl);
    for (int i = 0; i < 3; ++i) {
      store(&cst[i * len + start], -zl[i]);
      store(&cst[(3 + i) * len + start], bl / (bl - T(2) * zl[i]));
    }
    store(&cst[6 * len + start], bl * T(0.25));
    store(&cst[7 * len + start], (T(4) - bl) * T(0.5));
  }
  // Accepted proposals in the order found: noise planes, row, proposal count.
  std::unique_ptr<T[]> found(new T[4 * len]);
  std::unique_ptr<int32_t[]> found_row(new int32_t[len]), found_count(new int32_t[len]);
  int64_t found_n = 0;

  // The proposal pool: planes of normals (4, cap + W).
  at::Tensor normals;
  const T* e = nullptr;
  int64_t cap = 0, plane = 0, used = 0;
  auto draw = [&](int64_t size) {
    plane = size + W;
    normals = at::randn({4, plane}, gen, opts);
    e = normals.data_ptr<T>();
    cap = size;
    used = 0;
  };
  // Acceptance of the proposals in slots slot .. slot + W - 1 for pending rows i .. i + W - 1.
  auto accept = [&](int64_t slot, int64_t i) -> uint32_t {
    const V e0 = load<V>(e + slot), e1 = load<V>(e + plane + slot);
    const V e2 = load<V>(e + 2 * plane + slot), e3 = load<V>(e + 3 * plane + slot);
    const V y0 = e0 * e0 * load<V>(&cst[3 * len + i]);
    const V y1 = e1 * e1 * load<V>(&cst[4 * len + i]);
    const V y2 = e2 * e2 * load<V>(&cst[5 * len + i]);
    const V norm2 = (y0 + y1) + (y2 + e3 * e3);
    const V quad = (y0 * load<V>(&cst[i]) + y1 * load<V>(&cst[len + i]) +
                    y2 * load<V>(&cst[2 * len + i])) /
                   norm2;  // w^T A w
    // u < ratio with u = exp(-t) (1 + t), ratio = root^2 exp((4 - b)/2 - q),
    // as one exp: (1 + t) exp(q - t - (4 - b)/2) < root^2. (An overflow to
    // infinity rejects, as the exact test would: root^2 <= (1 + q/2)^2 is far
    // below exp(88) <= exp(q) for any q below 1e19.)
    const V root = load<V>(&cst[6 * len + i]) + T(0.5) * quad;
    const V t = T(0.5) * ((e0 * e0 + e1 * e1) + (e2 * e2 + e3 * e3));
    const V lhs = (T(1) + t) * exp_lanes<T>(quad - t - load<V>(&cst[7 * len + i]));
    return less_mask(lhs, root * root);
  };

  std::vector<uint8_t> hits;  // per proposal, in rounds where rows get several
  int64_t pending = n;
  int64_t accepted_total = 0, proposed_total = 0;
  int32_t offered = 0;  // proposals each still-pending row has had so far
  for (int round = 0; round < kMaxRounds && pending > 0; ++round) {
    const int64_t k = proposals_per_row(pending, round);
    const int64_t need = pending * k;
    if (used + need > cap) {
      // Enough for the expected remaining demand at the acceptance seen so
      // far (the first round: exactly one proposal per row, or a small pool
      // that also covers the next rounds of a small batch).
      int64_t size = std::max<int64_t>(n, 4 * kFewRows);
      if (round > 0) {
        // Mean plus three standard deviations of the proposals the pending
        // rows need, and the few-row rounds at the end: a third draw (about
        // as costly as 300 proposals) is then rare.
        const double rate = std::max(0.05, double(accepted_total) / double(proposed_total));
        const double mean = pending / rate, sd = std::sqrt(pending * (1.0 - rate)) / rate;
        size = std::max<int64_t>(need, static_cast<int64_t>(std::ceil(mean + 3.0 * sd)) +
                                           4 * kFewRows);
      }
      draw(size);
    }
    int64_t kept = 0;
    if (k == 1) {
      // One proposal per row, W rows at a time: accepted ones are appended to
      // `found`, the others compacted in place.
      for (int64_t i = 0; i < pending; i += W) {
        const int lanes = static_cast<int>(std::min<int64_t>(W, pending - i));
        const uint32_t valid = (1u << lanes) - 1u;  // W <= 16
        const int64_t slot = used + i;
        const uint32_t hit = accept(slot, i) & valid;
        const uint32_t miss = ~hit & valid;
        for (int c = 0; c < 4; ++c)
          compress<T, W>(&found[c * len + found_n], e + c * plane + slot, hit);
        compress<int32_t, W>(&found_row[found_n], &rows[i], hit);
        std::fill_n(&found_count[found_n], W, offered + 1);
        found_n += __builtin_popcount(hit);
        for (int c = 0; c < 8; ++c) compress<T, W>(&cst[c * len + kept], &cst[c * len + i], miss);
        compress<int32_t, W>(&rows[kept], &rows[i], miss);
        kept += __builtin_popcount(miss);
      }
      accepted_total += pending - kept;
      proposed_total += pending;
    } else {
      // Few rows, several proposals each: keep each row's first accepted one.
      hits.resize(need + W);
      for (int64_t j = 0; j < k; ++j)
        for (int64_t i = 0; i < pending; i += W) {
          const uint32_t hit = accept(used + j * pending + i, i);
          for (int lane = 0; lane < W; ++lane) hits[j * pending + i + lane] = (hit >> lane) & 1;
        }
      for (int64_t i = 0; i < pending; ++i) {
        int64_t first = -1;
        for (int64_t j = 0; j < k && first < 0; ++j)
          if (hits[j * pending + i]) first = j;
        if (first >= 0) {
          const int64_t slot = used + first * pending + i;
          for (int c = 0; c < 4; ++c) found[c * len + found_n] = e[c * plane + slot];
          found_row[found_n] = rows[i];
          found_count[found_n] = offered + static_cast<int32_t>(first) + 1;
          ++found_n;
          proposed_total += first + 1;
          ++accepted_total;
        } else {
          proposed_total += k;
          for (int c = 0; c < 8; ++c) cst[c * len + kept] = cst[c * len + i];
          rows[kept] = rows[i];
          ++kept;
        }
      }
    }
    offered += static_cast<int32_t>(k);
    used += need;
    pending = kept;
  }
  if (pending > 0) {
    std::ostringstream first_rows;
    for (int64_t i = 0; i < std::min<int64_t>(pending, 3); ++i) {
      const int64_t r = rows[i];
      first_rows << (i ? ", " : "") << "row " << r << ": z = (" << zp[r * zs0] << ", "
                 << zp[r * zs0 + zs1] << ", " << zp[r * zs0 + 2 * zs1] << "), b = " << bp[r];
    }
    TORCH_CHECK(false, "Bingham sampler: ", pending, " rows had no accepted proposal after ",
                kMaxRounds, " rounds (first: ", first_rows.str(), "); the envelope bound failed");
  }
  {
    // Into row order. Restricted local pointers: the stores cannot alias the
    // sources, so nothing is reloaded per row.
    const T* __restrict f0 = found.get();
    const T* __restrict f1 = f0 + len;
    const T* __restrict f2 = f1 + len;
    const T* __restrict f3 = f2 + len;
    const int32_t* __restrict fr = found_row.get();
    const int32_t* __restrict fc = found_count.get();
    T* __restrict e0 = ep;
    T* __restrict e1 = ep + n;
    T* __restrict e2 = ep + 2 * n;
    T* __restrict e3 = ep + 3 * n;
    int64_t* __restrict counts = np;
    // Invert the permutation first (one small scattered store per row), then
    // gather: sequential stores and independent loads, where scattering all
    // five outputs stalled on stores.
    std::unique_ptr<int32_t[]> where(new int32_t[n]);
    int32_t* __restrict at = where.get();
    for (int64_t f = 0; f < n; ++f) at[fr[f]] = static_cast<int32_t>(f);
    for (int64_t row = 0; row < n; ++row) {
      const int32_t f = at[row];
      e0[row] = f0[f];
      e1[row] = f1[f];
      e2[row] = f2[f];
      e3[row] = f3[f];
      counts[row] = fc[f];
    }
  }

  // x = M w, w = y / |y|, y_i = eps_i / sqrt(1 - 2 z_i / b) (as kent.propose_directions).
  for (int64_t start = 0; start < n; start += W) {
    const bool full = start + W <= n;
    V zl[3], bl;
    load_rows<T>(zp, zs0, zs1, bp, start, n, zl, bl);
    V y[4];
    for (int c = 0; c < 4; ++c) {
      if (full) {
        y[c] = load<V>(ep + c * n + start);
      } else {
        T lanes[W] = {};
        std::copy(ep + c * n + start, ep + n + c * n, lanes);
        y[c] = load<V>(lanes);
      }
    }
    const V inv_b = reciprocal<kSteps<T>>(bl);
    for (int i = 0; i < 3; ++i) y[i] = y[i] * rsqrt<kSteps<T>>(T(1) - T(2) * zl[i] * inv_b);
    const V inv = rsqrt<kSteps<T>>(y[0] * y[0] + y[1] * y[1] + y[2] * y[2] + y[3] * y[3]);
    V w[4];
    for (int j = 0; j < 4; ++j) w[j] = y[j] * inv;
    if (full && (Ms0 == 16 || Ms0 == 0)) {
      // M[r, a, j] for the block's rows as 16 registers m[4a + j] (lane = row).
      V m[16];
      if (Ms0 == 0) {
        for (int q = 0; q < 16; ++q) m[q] = splat<V>(Mp[q]);
      } else {
        // The block's W x 16 entries as 16/W tiles of W x W, each transposed.
        const T* Mb = Mp + start * 16;
        for (int g = 0; g < 16 / W; ++g) {
          V tile[W];
          for (int p = 0; p < W; ++p) tile[p] = load<V>(Mb + p * 16 + g * W);
          transpose<V, I, W>(tile);
          for (int q = 0; q < W; ++q) m[g * W + q] = tile[q];
        }
      }
      V xa[4];
      for (int a = 0; a < 4; ++a)
        xa[a] = m[4 * a] * w[0] + m[4 * a + 1] * w[1] + m[4 * a + 2] * w[2] + m[4 * a + 3] * w[3];
      // Back to row-major: output register o holds rows oW/4 .. (o+1)W/4 - 1,
      // lane l = x[row oW/4 + l/4, l % 4].
      for (int o = 0; o < 4; ++o) {
        I pick01, pick23, pick;
        for (int l = 0; l < W; ++l) {
          const int src = o * (W / 4) + l / 4;  // lane of xa[l % 4]
          pick01[l] = (l % 4 == 1) ? W + src : src;
          pick23[l] = (l % 4 == 3) ? W + src : src;
          pick[l] = (l % 4 < 2) ? l : W + l;
        }
        const V x01 = shuffle2(xa[0], xa[1], pick01);
        const V x23 = shuffle2(xa[2], xa[3], pick23);
        store(xp + start * 4 + o * W, shuffle2(x01, x23, pick));
      }
    } else {
      T wl[4][W];
      for (int j = 0; j < 4; ++j) store(wl[j], w[j]);
      const int count = static_cast<int>(std::min<int64_t>(W, n - start));
      for (int p = 0; p < count; ++p) {
        const int64_t r = start + p;
        const T* Mr = Mp + r * Ms0;  // M[r, a, j] = Mr[4 a + j]
        for (int a = 0; a < 4; ++a)
          xp[r * 4 + a] = Mr[4 * a] * wl[0][p] + Mr[4 * a + 1] * wl[1][p] +
                          Mr[4 * a + 2] * wl[2][p] + Mr[4 * a + 3] * wl[3][p];
      }
    }
  }
  return {x, eps, proposals};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> kent_sample(const at::Tensor& z, const at::Tensor& b,
                                                           const at::Tensor& M,
                                                           std::optional<at::Generator> generator) {
  check_rows(z, "kent_sample");
  const int64_t n = z.size(0);
  TORCH_CHECK(n < (int64_t{1} << 31) - 64, "kent_sample: at most 2^31 - 64 rows, got ", n);
  TORCH_CHECK(b.device().is_cpu() && b.scalar_type() == z.scalar_type() && b.dim() == 1 &&
                  b.size(0) == n,
              "kent_sample: b must be a CPU tensor of shape (", n, ") and z's dtype, got ",
              b.sizes(), " ", b.scalar_type());
  TORCH_CHECK(M.device().is_cpu() && M.scalar_type() == z.scalar_type() && M.dim() == 3 &&
                  M.size(0) == n && M.size(1) == 4 && M.size(2) == 4,
              "kent_sample: M must be a CPU tensor of shape (", n, ", 4, 4) and z's dtype, got ",
              M.sizes(), " ", M.scalar_type());
  if (z.scalar_type() == at::kFloat) return sample_rows<float>(z, b, M, generator);
  return sample_rows<double>(z, b, M, generator);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(bpp, m) {
  m.def("kent_envelope_b(Tensor z) -> Tensor", &kent_envelope_b);
  m.def(
      "kent_sample(Tensor z, Tensor b, Tensor M, Generator? generator=None) -> (Tensor, Tensor, "
      "Tensor)",
      &kent_sample);
}
