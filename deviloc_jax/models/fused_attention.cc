// Fused multi-head softmax attention for XLA:CPU (AVX-512 or AVX2 + FMA), called through the XLA FFI.
//
// Each work item is one head and one tile of kTile query rows: the tile's logits
// [kTile, Nk] stay in L2 between the logits product, the softmax (shifted by the row
// maximum, as torch) and the value product, instead of going through memory three times.
// Work items are shared between the calling thread and XLA's intra-op thread pool.
//
// One source, one build per instruction set: -DDEVILOC_AVX512 (16 float lanes, 32 vector
// registers) or -DDEVILOC_AVX2 (8 lanes, 16 registers). The vector helpers below are the
// only ISA-specific code; the register blocks are sized per ISA so that accumulators,
// loaded operands and the broadcast fit the register file.
//
// Handlers AttentionD32 / AttentionD64 (head width D):
//   q    [Nq, H*D]    queries before scaling (head h in columns h*D .. h*D+D-1)
//   kv   [Nk, 2*H*D]  keys (first H*D columns), then values, same head order
//   bias [Nk]         added to every logit (0 for a valid key, a large negative number for a masked one)
//   out  [Nq, H*D]    softmax(q k^T / sqrt(D) + bias) v per head
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// e^x for float32 lanes, ~1 ulp: 2^n p(r) with n = round(x log2 e), r = x - n ln 2
// (ln 2 split in two for an exact reduction) and a degree-6 minimax polynomial
// (the Cephes expf coefficients). NaN propagates (max/min return their second operand
// when one is NaN); below -87.3 (AVX2) or -127 (AVX-512) the result is 0 or subnormal.
constexpr float kLog2e = 1.44269504088896341f, kLn2Hi = 0.693359375f, kLn2Lo = -2.12194440e-4f;
constexpr float kExpP[6] = {1.9875691500e-4f, 1.3981999507e-3f, 8.3334519073e-3f,
                            4.1665795894e-2f, 1.6666665459e-1f, 5.0000001201e-1f};

#if defined(DEVILOC_AVX512)
using Vec = __m512;
constexpr int kLanes = 16;
inline Vec Load(const float* p) { return _mm512_loadu_ps(p); }
inline void Store(float* p, Vec x) { _mm512_storeu_ps(p, x); }
inline Vec Set1(float x) { return _mm512_set1_ps(x); }
inline Vec Zero() { return _mm512_setzero_ps(); }
inline Vec Fma(Vec a, Vec b, Vec c) { return _mm512_fmadd_ps(a, b, c); }
inline Vec Fnma(Vec a, Vec b, Vec c) { return _mm512_fnmadd_ps(a, b, c); }
inline Vec Add(Vec a, Vec b) { return _mm512_add_ps(a, b); }
inline Vec Sub(Vec a, Vec b) { return _mm512_sub_ps(a, b); }
inline Vec Mul(Vec a, Vec b) { return _mm512_mul_ps(a, b); }
inline Vec Max(Vec a, Vec b) { return _mm512_max_ps(a, b); }
inline Vec Min(Vec a, Vec b) { return _mm512_min_ps(a, b); }
inline float ReduceMax(Vec x) { return _mm512_reduce_max_ps(x); }
inline float ReduceAdd(Vec x) { return _mm512_reduce_add_ps(x); }
constexpr float kExpMin = -127.0f, kExpMax = 88.7f;
inline Vec RoundInt(Vec x) { return _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
inline Vec Scale2n(Vec p, Vec n) { return _mm512_scalef_ps(p, n); }                  // p 2^n
// register blocks: logits 12 rows x 2 vectors (24 accumulators); values 6 x 4 (D = 64) or 12 x 2
constexpr int kLogitRows = 12;
template <int D> constexpr int kValueVecs = D / kLanes;
template <int D> constexpr int kValueRows = kValueVecs<D> == 4 ? 6 : 12;
#elif defined(DEVILOC_AVX2)
using Vec = __m256;
constexpr int kLanes = 8;
inline Vec Load(const float* p) { return _mm256_loadu_ps(p); }
inline void Store(float* p, Vec x) { _mm256_storeu_ps(p, x); }
inline Vec Set1(float x) { return _mm256_set1_ps(x); }
inline Vec Zero() { return _mm256_setzero_ps(); }
inline Vec Fma(Vec a, Vec b, Vec c) { return _mm256_fmadd_ps(a, b, c); }
inline Vec Fnma(Vec a, Vec b, Vec c) { return _mm256_fnmadd_ps(a, b, c); }
inline Vec Add(Vec a, Vec b) { return _mm256_add_ps(a, b); }
inline Vec Sub(Vec a, Vec b) { return _mm256_sub_ps(a, b); }
inline Vec Mul(Vec a, Vec b) { return _mm256_mul_ps(a, b); }
inline Vec Max(Vec a, Vec b) { return _mm256_max_ps(a, b); }
inline Vec Min(Vec a, Vec b) { return _mm256_min_ps(a, b); }
inline float ReduceMax(Vec x) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  return _mm_cvtss_f32(_mm_max_ss(m, _mm_movehdup_ps(m)));
}
inline float ReduceAdd(Vec x) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}
// 2^n from the exponent bits, so n must stay in [-126, 127]: x in [-87.3, 88.3]
constexpr float kExpMin = -87.3f, kExpMax = 88.3f;
inline Vec RoundInt(Vec x) { return _mm256_round_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); }
inline Vec Scale2n(Vec p, Vec n) {
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}
// register blocks (16 registers): logits 6 rows x 2 vectors (12 accumulators); values 6 rows x
// 2 vectors, over D / 16 column blocks
constexpr int kLogitRows = 6;
template <int D> constexpr int kValueVecs = 2;
template <int D> constexpr int kValueRows = 6;
#else
#error "build with -DDEVILOC_AVX512 or -DDEVILOC_AVX2"
#endif

constexpr int kTile = 48;             // query rows per work item (a multiple of every row block)
constexpr int kKeys = 2 * kLanes;     // keys are padded to a multiple of this (two vectors)

inline Vec Exp(Vec x) {
#if defined(DEVILOC_AVX2)
  const Vec x_in = x;
#endif
  x = Max(Set1(kExpMin), x);
  x = Min(Set1(kExpMax), x);
  const Vec n = RoundInt(Mul(x, Set1(kLog2e)));
  Vec r = Fnma(n, Set1(kLn2Hi), x);
  r = Fnma(n, Set1(kLn2Lo), r);
  Vec p = Set1(kExpP[0]);
  for (int i = 1; i < 6; ++i) p = Fma(p, r, Set1(kExpP[i]));
  p = Fma(p, Mul(r, r), Add(r, Set1(1.0f)));
  const Vec e = Scale2n(p, n);
#if defined(DEVILOC_AVX2)
  // below the clamp the result is 0, as AVX-512's scalef underflows to; NaN stays NaN (unordered
  // compares are true)
  return _mm256_and_ps(e, _mm256_cmp_ps(x_in, Set1(kExpMin), _CMP_NLT_UQ));
#else
  return e;
#endif
}

// s [kTile, nkp] = q [kTile, D] kt [D, nkp] + bias [nkp]; row_max [kTile] holds lane-wise maxima.
template <int D>
void Logits(const float* q, const float* kt, const float* bias, int nkp, float* s, Vec* row_max) {
  constexpr int R = kLogitRows;
  for (int r = 0; r < kTile; ++r) row_max[r] = Set1(-INFINITY);
  for (int r0 = 0; r0 < kTile; r0 += R) {
    const float* qr = q + r0 * D;
    for (int j = 0; j < nkp; j += kKeys) {
      Vec acc[R][2];
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = Zero();
      const float* kj = kt + j;
#pragma GCC unroll 4
      for (int d = 0; d < D; ++d) {
        const Vec b0 = Load(kj + d * nkp), b1 = Load(kj + d * nkp + kLanes);
#pragma GCC unroll 12
        for (int r = 0; r < R; ++r) {
          const Vec a = Set1(qr[r * D + d]);
          acc[r][0] = Fma(a, b0, acc[r][0]);
          acc[r][1] = Fma(a, b1, acc[r][1]);
        }
      }
      const Vec c0 = Load(bias + j), c1 = Load(bias + j + kLanes);
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r) {
        const Vec x0 = Add(acc[r][0], c0), x1 = Add(acc[r][1], c1);
        Store(s + (r0 + r) * nkp + j, x0);
        Store(s + (r0 + r) * nkp + j + kLanes, x1);
        row_max[r0 + r] = Max(row_max[r0 + r], Max(x0, x1));
      }
    }
  }
}

// s <- exp(s - row maximum) in place; inv_sum [kTile] = 1 / row sum.
void Softmax(float* s, int nkp, const Vec* row_max, float* inv_sum) {
  for (int r = 0; r < kTile; ++r) {
    float* row = s + r * nkp;
    const Vec m = Set1(ReduceMax(row_max[r]));
    Vec sum = Zero();
    for (int j = 0; j < nkp; j += kLanes) {
      const Vec e = Exp(Sub(Load(row + j), m));
      Store(row + j, e);
      sum = Add(sum, e);
    }
    inv_sum[r] = 1.0f / ReduceAdd(sum);
  }
}

// out [rows, D] (row stride ld) = p [kTile, nkp] v [nkp, D] * inv_sum, in column blocks of
// NV vectors and row blocks of R rows.
template <int D>
void Values(const float* p, const float* v, int nkp, const float* inv_sum, float* out, int ld, int rows) {
  constexpr int NV = kValueVecs<D>, R = kValueRows<D>, W = NV * kLanes;
  static_assert(D % W == 0 && kTile % R == 0, "register blocks must tile D and kTile");
  for (int c0 = 0; c0 < D; c0 += W) {
    for (int r0 = 0; r0 < rows; r0 += R) {
      Vec acc[R][NV];
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
        for (int c = 0; c < NV; ++c) acc[r][c] = Zero();
      const float* pr = p + r0 * nkp;
#pragma GCC unroll 2
      for (int k = 0; k < nkp; ++k) {
        Vec b[NV];
#pragma GCC unroll 4
        for (int c = 0; c < NV; ++c) b[c] = Load(v + k * D + c0 + kLanes * c);
#pragma GCC unroll 12
        for (int r = 0; r < R; ++r) {
          const Vec a = Set1(pr[r * nkp + k]);
#pragma GCC unroll 4
          for (int c = 0; c < NV; ++c) acc[r][c] = Fma(a, b[c], acc[r][c]);
        }
      }
      for (int r = 0; r < R && r0 + r < rows; ++r) {
        const Vec scale = Set1(inv_sum[r0 + r]);
#pragma GCC unroll 4
        for (int c = 0; c < NV; ++c)
          Store(out + static_cast<int64_t>(r0 + r) * ld + c0 + kLanes * c, Mul(acc[r][c], scale));
      }
    }
  }
}

struct Progress {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
};

template <int D>
ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> kv,
                     ffi::Buffer<ffi::F32> bias, ffi::ResultBuffer<ffi::F32> out) {
  if (q.dimensions().size() != 2 || kv.dimensions().size() != 2 || bias.dimensions().size() != 1)
    return ffi::Error::InvalidArgument("fused attention: expected q [Nq, H*D], kv [Nk, 2*H*D], bias [Nk]");
  const int64_t nq = q.dimensions()[0], hd = q.dimensions()[1], nk = kv.dimensions()[0];
  if (hd % D != 0 || kv.dimensions()[1] != 2 * hd || bias.dimensions()[0] != nk || nk < 1)
    return ffi::Error::InvalidArgument("fused attention: shapes of q, kv and bias do not fit together");
  const int64_t h = hd / D;
  const int nkp = static_cast<int>((nk + kKeys - 1) / kKeys * kKeys);
  const int64_t tiles = (nq + kTile - 1) / kTile, items = h * tiles;
  const float scale = static_cast<float>(1.0 / std::sqrt(static_cast<double>(D)));

  // Per head: keys transposed [D, nkp], values [nkp, D]; padded keys are 0 with bias -inf.
  auto kt = std::make_shared<std::vector<float>>(static_cast<size_t>(h) * D * nkp, 0.0f);
  auto vp = std::make_shared<std::vector<float>>(static_cast<size_t>(h) * nkp * D, 0.0f);
  auto bp = std::make_shared<std::vector<float>>(nkp, -INFINITY);
  const float* kvd = kv.typed_data();
  for (int64_t j = 0; j < nk; ++j) {
    const float* row = kvd + j * 2 * hd;
    for (int64_t hh = 0; hh < h; ++hh)
      for (int d = 0; d < D; ++d) {
        (*kt)[(hh * D + d) * nkp + j] = row[hh * D + d];
        (*vp)[(hh * nkp + j) * D + d] = row[hd + hh * D + d];
      }
  }
  std::memcpy(bp->data(), bias.typed_data(), sizeof(float) * nk);

  const float* qd = q.typed_data();
  float* od = out->typed_data();
  auto progress = std::make_shared<Progress>();
  // Helpers may start after all items are taken (then they return at once): everything they
  // touch is owned by the shared pointers captured here.
  auto work = [=]() {
    thread_local std::vector<float> logits, q_tile;
    logits.resize(static_cast<size_t>(kTile) * nkp);
    q_tile.resize(static_cast<size_t>(kTile) * D);
    float inv_sum[kTile];
    Vec row_max[kTile];
    for (int64_t i; (i = progress->next.fetch_add(1)) < items;) {
      const int64_t hh = i / tiles, r0 = (i % tiles) * kTile;
      const int rows = static_cast<int>(std::min<int64_t>(kTile, nq - r0));
      std::fill(q_tile.begin(), q_tile.end(), 0.0f);
      for (int r = 0; r < rows; ++r)
        for (int d = 0; d < D; ++d) q_tile[r * D + d] = qd[(r0 + r) * hd + hh * D + d] * scale;
      Logits<D>(q_tile.data(), kt->data() + hh * D * nkp, bp->data(), nkp, logits.data(), row_max);
      Softmax(logits.data(), nkp, row_max, inv_sum);
      Values<D>(logits.data(), vp->data() + hh * nkp * D, nkp, inv_sum, od + r0 * hd + hh * D, hd, rows);
      progress->done.fetch_add(1);
    }
  };
  for (int64_t i = 1; i < pool.num_threads(); ++i) {
    auto task = work;
    pool.Schedule(std::move(task));
  }
  work();
  while (progress->done.load() < items) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

#define DEVILOC_ATTENTION_HANDLER(D)                                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(AttentionD##D, Attention<D>,                  \
                                ffi::Ffi::Bind()                              \
                                    .Ctx<ffi::ThreadPool>()                   \
                                    .Arg<ffi::Buffer<ffi::F32>>()             \
                                    .Arg<ffi::Buffer<ffi::F32>>()             \
                                    .Arg<ffi::Buffer<ffi::F32>>()             \
                                    .Ret<ffi::Buffer<ffi::F32>>());

DEVILOC_ATTENTION_HANDLER(32)
DEVILOC_ATTENTION_HANDLER(64)
