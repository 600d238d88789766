// The forward of a ViT block's softmax attention on x86-64 CPUs (AVX2, FMA),
// as an XLA FFI custom call: msjax/kernels/attention.py is its JAX side.
//
// qkv [..., N, 3 * H * D] (torch's fused qkv layout: (3, heads, head_dim) on the
// last axis) -> out [..., N, H * D] (heads merged, the proj layer's input) and
// the per-query log-sum-exp [..., H, N, 1] that the backward recomputes the
// weights from (msjax/kernels/model/attention.py).
//
// Why a kernel: XLA:CPU runs each head as a `q k^T` product that writes all
// N x N logits (7.5 MB at 1370 tokens), a pass for their sum and a second
// product that reads them back: ~90-100 GFLOP/s against ~160 for a large
// matmul on the same machine. Here a block of 24 queries at a time has its
// logits (24 x N, ~130 KB at N = 1370) computed, exponentiated, summed and
// multiplied by v while they are in the core's L2 cache; k is packed once
// per head into 16-key panels that a register tile of 6 queries x 16 keys
// reads from L1. A block sees all keys at once, so the softmax is exact, not
// flash attention's running rescale.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#include "msjax/kernels/parallel_for.h"
#include "msjax/kernels/qkv_shape.h"
#include "msjax/kernels/simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using msjax::kLanes;
using msjax::kTileCols;
using msjax::kTileRows;
using msjax::Tile;

constexpr int64_t kBlockRows = 24;  // queries per block: 4 tiles share each k panel
constexpr int64_t kKeyChunk = 128;  // keys per pass of the weights x v product: v's rows in L1

struct Problem : msjax::QkvShape {  // batch, tokens, heads, dim
  const float* qkv;
  float* out;
  float* log_sum_exp;
  int64_t panels;     // ceil(tokens / 16)
  float* packed_k;    // [batch * heads, panels, dim, 16], keys past `tokens` zero
  float* packed_v;    // [batch * heads, dim / 16, panels * 16, 16]: 16 channels of each key in a row
  int64_t head_floats() const { return panels * kTileCols * dim; }  // one head's packed k or v
  int64_t token_stride() const { return 3 * heads * dim; }
  const float* row(int64_t part, int64_t b, int64_t n, int64_t h) const {  // part: 0 q, 1 k, 2 v
    return qkv + (b * tokens + n) * token_stride() + (part * heads + h) * dim;
  }
};

void PackKeysAndValues(const Problem& p, int64_t bh) {
  const int64_t b = bh / p.heads, h = bh % p.heads;
  float* k_panels = p.packed_k + bh * p.head_floats();
  float* v_slices = p.packed_v + bh * p.head_floats();
  const int64_t padded = p.panels * kTileCols;
  for (int64_t n = 0; n < padded; ++n) {
    float* k_dst = k_panels + (n / kTileCols) * p.dim * kTileCols + n % kTileCols;
    if (n >= p.tokens) {
      for (int64_t d = 0; d < p.dim; ++d) k_dst[d * kTileCols] = 0.0f;
      for (int64_t d = 0; d < p.dim; d += kTileCols) std::fill_n(v_slices + (d * padded + n * kTileCols), kTileCols, 0.0f);
      continue;
    }
    const float* k = p.row(1, b, n, h);
    for (int64_t d = 0; d < p.dim; ++d) k_dst[d * kTileCols] = k[d];
    // v's 16-channel slices of key n: contiguous 64-byte copies.
    const float* v = p.row(2, b, n, h);
    for (int64_t d = 0; d < p.dim; d += kTileCols) std::copy_n(v + d, kTileCols, v_slices + (d * padded + n * kTileCols));
  }
}

// Scratch of one worker: a block's q, its logits / weights and its output.
struct Scratch {
  std::vector<float> q, weights, out;
  explicit Scratch(const Problem& p)
      : q(kBlockRows * p.dim), weights(kBlockRows * p.panels * kTileCols), out(kBlockRows * p.dim) {}
};

void QueryBlock(const Problem& p, int64_t item, Scratch& scratch) {
  const int64_t blocks = (p.tokens + kBlockRows - 1) / kBlockRows;
  const int64_t bh = item / blocks, first = (item % blocks) * kBlockRows;
  const int64_t b = bh / p.heads, h = bh % p.heads;
  const int64_t rows = std::min(kBlockRows, p.tokens - first);
  const int64_t tiles = (rows + kTileRows - 1) / kTileRows;
  const int64_t stride = p.panels * kTileCols;  // of the logits
  float* q = scratch.q.data();
  float* logits = scratch.weights.data();
  float* out = scratch.out.data();

  std::fill(scratch.q.begin(), scratch.q.end(), 0.0f);  // rows past `rows` stay 0
  for (int64_t r = 0; r < rows; ++r) std::copy_n(p.row(0, b, first + r, h), p.dim, q + r * p.dim);

  const float* packed = p.packed_k + bh * p.head_floats();
  for (int64_t panel = 0; panel < p.panels; ++panel) {
    for (int64_t t = 0; t < tiles; ++t) {
      Tile(q + t * kTileRows * p.dim, p.dim, 1, packed + panel * p.dim * kTileCols, kTileCols, p.dim,
           logits + t * kTileRows * stride + panel * kTileCols, stride, /*accumulate=*/false);
    }
  }

  // Softmax over the `tokens` real keys (the padded ones are never read),
  // left unnormalized: the output is divided by the sum instead (N x D
  // divides, not N x N).
  const float scale = 1.0f / std::sqrt(static_cast<float>(p.dim));
  const float to_exp2 = scale * static_cast<float>(M_LOG2E);
  const int64_t vector_end = p.tokens / kLanes * kLanes;
  float inverse_sum[kBlockRows];
  for (int64_t r = 0; r < rows; ++r) {
    float* row = logits + r * stride;
    __m256 peak8 = _mm256_set1_ps(-INFINITY);
    for (int64_t j = 0; j < vector_end; j += kLanes) peak8 = _mm256_max_ps(peak8, _mm256_loadu_ps(row + j));
    float peak = msjax::HorizontalMax(peak8);
    for (int64_t j = vector_end; j < p.tokens; ++j) peak = std::max(peak, row[j]);
    // (logit - peak) first: exact for the logits near the peak, the weights
    // that matter most.
    const __m256 a = _mm256_set1_ps(to_exp2), peak8_all = _mm256_set1_ps(peak);
    __m256 sum8 = _mm256_setzero_ps();
    for (int64_t j = 0; j < vector_end; j += kLanes) {
      const __m256 w = msjax::Exp2NonPositive(_mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(row + j), peak8_all), a));
      _mm256_storeu_ps(row + j, w);
      sum8 = _mm256_add_ps(sum8, w);
    }
    float sum = msjax::HorizontalSum(sum8);
    for (int64_t j = vector_end; j < p.tokens; ++j) {
      row[j] = std::exp2((row[j] - peak) * to_exp2);
      sum += row[j];
    }
    inverse_sum[r] = 1.0f / sum;
    p.log_sum_exp[bh * p.tokens + first + r] = peak * scale + std::log(sum);
  }

  std::fill(scratch.out.begin(), scratch.out.end(), 0.0f);
  const float* v_slices = p.packed_v + bh * p.head_floats();
  for (int64_t key = 0; key < p.tokens; key += kKeyChunk) {
    const int64_t keys = std::min(kKeyChunk, p.tokens - key);
    for (int64_t channel = 0; channel < p.dim; channel += kTileCols) {
      const float* v = v_slices + (channel / kTileCols * stride + key) * kTileCols;
      for (int64_t t = 0; t < tiles; ++t) {
        Tile(logits + t * kTileRows * stride + key, stride, 1, v, kTileCols, keys,
             out + t * kTileRows * p.dim + channel, p.dim, /*accumulate=*/true);
      }
    }
  }
  for (int64_t r = 0; r < rows; ++r) {
    float* dst = p.out + (b * p.tokens + first + r) * p.heads * p.dim + h * p.dim;
    for (int64_t d = 0; d < p.dim; ++d) dst[d] = out[r * p.dim + d] * inverse_sum[r];
  }
}

ffi::Error TokenAttentionForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> qkv, int64_t heads,
                                 ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> log_sum_exp) {
  Problem p;
  if (ffi::Error error = msjax::ReadQkvShape(qkv.dimensions(), heads, "msjax_token_attention_forward", p);
      error.failure()) {
    return error;
  }
  p.qkv = qkv.typed_data();
  p.out = out->typed_data();
  p.log_sum_exp = log_sum_exp->typed_data();
  if (p.tokens == 0 || p.batch == 0) return ffi::Error::Success();
  p.panels = (p.tokens + kTileCols - 1) / kTileCols;
  // Left uninitialized (PackKeysAndValues writes every float, the padding's
  // zeros too): zeroing it first was a second pass over 4 MB a call at ViT-S's
  // batch 1. 64-byte aligned: each packed row of 16 floats is one cache line.
  std::unique_ptr<float[]> packed(new float[2 * p.batch * heads * p.head_floats() + kTileCols]);
  p.packed_k = reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(packed.get()) + 63) & ~uintptr_t{63});
  p.packed_v = p.packed_k + p.batch * heads * p.head_floats();

  msjax::ParallelFor(pool, p.batch * heads, [&] { return [&](int64_t bh) { PackKeysAndValues(p, bh); }; });
  const int64_t blocks = (p.tokens + kBlockRows - 1) / kBlockRows;
  msjax::ParallelFor(pool, p.batch * heads * blocks, [&] {
    return [&p, scratch = std::make_shared<Scratch>(p)](int64_t item) { QueryBlock(p, item, *scratch); };
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxTokenAttentionForward, TokenAttentionForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("heads")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
