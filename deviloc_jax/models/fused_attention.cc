// Fused multi-head softmax attention for XLA:CPU (AVX-512), called through the XLA FFI.
//
// Each work item is one head and one tile of kTile query rows: the tile's logits
// [kTile, Nk] stay in L2 between the logits product, the softmax (shifted by the row
// maximum, as torch) and the value product, instead of going through memory three times.
// Work items are shared between the calling thread and XLA's intra-op thread pool.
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

constexpr int kTile = 48;  // query rows per work item (a multiple of both value-kernel row blocks)
constexpr int kKeys = 32;  // keys are padded to a multiple of this (two vectors)

// e^x for float32 lanes, ~1 ulp: 2^n p(r) with n = round(x log2 e), r = x - n ln 2
// (ln 2 split in two for an exact reduction) and a degree-6 minimax polynomial
// (the Cephes expf coefficients). NaN propagates (max/min return their second operand
// when one is NaN); below -127 the result is 0.
inline __m512 Exp(__m512 x) {
  x = _mm512_max_ps(_mm512_set1_ps(-127.0f), x);
  x = _mm512_min_ps(_mm512_set1_ps(88.7f), x);
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.9875691500e-4f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.3981999507e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.3334519073e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.1665795894e-2f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.6666665459e-1f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.0000001201e-1f));
  p = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.0f)));
  return _mm512_scalef_ps(p, n);
}

// s [kTile, nkp] = q [kTile, D] kt [D, nkp] + bias [nkp]; row_max [kTile] holds lane-wise maxima.
// Register block: 12 rows x 32 keys (24 accumulators).
template <int D>
void Logits(const float* q, const float* kt, const float* bias, int nkp, float* s, __m512* row_max) {
  constexpr int R = 12;
  for (int r = 0; r < kTile; ++r) row_max[r] = _mm512_set1_ps(-INFINITY);
  for (int r0 = 0; r0 < kTile; r0 += R) {
    const float* qr = q + r0 * D;
    for (int j = 0; j < nkp; j += kKeys) {
      __m512 acc[R][2];
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
      const float* kj = kt + j;
#pragma GCC unroll 4
      for (int d = 0; d < D; ++d) {
        const __m512 b0 = _mm512_loadu_ps(kj + d * nkp), b1 = _mm512_loadu_ps(kj + d * nkp + 16);
#pragma GCC unroll 12
        for (int r = 0; r < R; ++r) {
          const __m512 a = _mm512_set1_ps(qr[r * D + d]);
          acc[r][0] = _mm512_fmadd_ps(a, b0, acc[r][0]);
          acc[r][1] = _mm512_fmadd_ps(a, b1, acc[r][1]);
        }
      }
      const __m512 c0 = _mm512_loadu_ps(bias + j), c1 = _mm512_loadu_ps(bias + j + 16);
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r) {
        const __m512 x0 = _mm512_add_ps(acc[r][0], c0), x1 = _mm512_add_ps(acc[r][1], c1);
        _mm512_storeu_ps(s + (r0 + r) * nkp + j, x0);
        _mm512_storeu_ps(s + (r0 + r) * nkp + j + 16, x1);
        row_max[r0 + r] = _mm512_max_ps(row_max[r0 + r], _mm512_max_ps(x0, x1));
      }
    }
  }
}

// s <- exp(s - row maximum) in place; inv_sum [kTile] = 1 / row sum.
void Softmax(float* s, int nkp, const __m512* row_max, float* inv_sum) {
  for (int r = 0; r < kTile; ++r) {
    float* row = s + r * nkp;
    const __m512 m = _mm512_set1_ps(_mm512_reduce_max_ps(row_max[r]));
    __m512 sum = _mm512_setzero_ps();
    for (int j = 0; j < nkp; j += 16) {
      const __m512 e = Exp(_mm512_sub_ps(_mm512_loadu_ps(row + j), m));
      _mm512_storeu_ps(row + j, e);
      sum = _mm512_add_ps(sum, e);
    }
    inv_sum[r] = 1.0f / _mm512_reduce_add_ps(sum);
  }
}

// out [rows, D] (row stride ld) = p [kTile, nkp] v [nkp, D] * inv_sum.
// Register block: 6 rows x 64 columns (D = 64) or 12 rows x 32 columns (D = 32).
template <int D>
void Values(const float* p, const float* v, int nkp, const float* inv_sum, float* out, int ld, int rows) {
  constexpr int NV = D / 16;
  constexpr int R = NV == 4 ? 6 : 12;
  for (int r0 = 0; r0 < rows; r0 += R) {
    __m512 acc[R][NV];
#pragma GCC unroll 12
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
      for (int c = 0; c < NV; ++c) acc[r][c] = _mm512_setzero_ps();
    const float* pr = p + r0 * nkp;
#pragma GCC unroll 2
    for (int k = 0; k < nkp; ++k) {
      __m512 b[NV];
#pragma GCC unroll 4
      for (int c = 0; c < NV; ++c) b[c] = _mm512_loadu_ps(v + k * D + 16 * c);
#pragma GCC unroll 12
      for (int r = 0; r < R; ++r) {
        const __m512 a = _mm512_set1_ps(pr[r * nkp + k]);
#pragma GCC unroll 4
        for (int c = 0; c < NV; ++c) acc[r][c] = _mm512_fmadd_ps(a, b[c], acc[r][c]);
      }
    }
    for (int r = 0; r < R && r0 + r < rows; ++r) {
      const __m512 scale = _mm512_set1_ps(inv_sum[r0 + r]);
#pragma GCC unroll 4
      for (int c = 0; c < NV; ++c)
        _mm512_storeu_ps(out + static_cast<int64_t>(r0 + r) * ld + 16 * c, _mm512_mul_ps(acc[r][c], scale));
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
    __m512 row_max[kTile];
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
