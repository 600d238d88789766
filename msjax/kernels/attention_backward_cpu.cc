// The backward of a ViT block's softmax attention on x86-64 CPUs (AVX2, FMA),
// as an XLA FFI custom call: msjax/kernels/attention.py is its JAX side.
//
// qkv [..., N, 3 * H * D], the forward's out [..., N, H * D] and log-sum-exp
// [..., H, N, 1], and the gradient d_out [..., N, H * D] -> d_qkv
// [..., N, 3 * H * D], in the layouts of the forward (attention_cpu.cc).
// The weights are recomputed from q, k and the log-sum-exp, as in
// msjax/kernels/model/attention.py's backward:
//   P = exp(q k^T / sqrt(D) - lse),  d_v = P^T d_out,  dP = d_out v^T,
//   dS = P (dP - rowsum(d_out * out)),  d_q = dS k / sqrt(D),  d_k = dS^T q / sqrt(D).
//
// Why a kernel: XLA:CPU runs these five N x N x D products one head at a time
// with each N x N intermediate written out and read back (7.5 MB a head at
// 1370 tokens), ~90 GFLOP/s where a large matmul runs at ~160. Here a work
// item is one head and a group of its keys. For each block of 48 keys it
// walks the queries in chunks of 96: the chunk's weights and dS (96 x 48)
// are computed into L1/L2 and used at once for all four products, d_v and
// d_k of the block accumulate over the chunks, and d_q over the blocks. One
// head's keys in one item (or a few groups whose d_q are summed at the end)
// means no thread ever adds into another's d_q.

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

constexpr int64_t kKeyBlock = 48;     // keys per block: 3 panels of 16 (the logits' columns), 8 tiles of 6 (d_k's rows)
constexpr int64_t kQueryChunk = 96;   // queries per chunk: its weights and dS, 2 x 18 KB
constexpr int64_t kItemsPerThread = 2;  // key groups are split until there are this many items per thread

struct Problem : msjax::QkvShape {  // batch, tokens, heads, dim
  const float *qkv, *out, *log_sum_exp, *d_out;
  float* d_qkv;
  float* d_q_groups = nullptr;  // [batch * heads, groups, tokens, dim] where groups > 1
  int64_t padded;  // tokens rounded up to a tile's 6 rows
  int64_t blocks;  // key blocks per head
  int64_t groups;  // work items per head
  float scale;     // 1 / sqrt(dim)
  int64_t width() const { return heads * dim; }
  // Row n of head h of image b: part 0 q, 1 k, 2 v of qkv (and of d_qkv).
  int64_t qkv_offset(int64_t part, int64_t b, int64_t n, int64_t h) const {
    return (b * tokens + n) * 3 * width() + (part * heads + h) * dim;
  }
  int64_t merged_offset(int64_t b, int64_t n, int64_t h) const {  // of out and d_out
    return (b * tokens + n) * width() + h * dim;
  }
};

// One worker's copies of a head's queries (all of them) and of one key block.
struct Scratch {
  int64_t head = -1;                 // the (image, head) that q, d_out, lse, row hold
  std::vector<float> q;              // [padded, dim], scaled by 1 / sqrt(dim); rows past tokens 0
  std::vector<float> d_out;          // [padded, dim]; rows past tokens 0
  std::vector<float> lse;            // [padded], times log2(e); 0 past tokens
  std::vector<float> row;            // [padded]: sum_d d_out * out; 0 past tokens
  std::vector<float> k_rows;         // [kKeyBlock, dim]: the block's keys, rows past tokens 0
  std::vector<float> k_panels;       // [3, dim, 16]: the same keys transposed, 16 at a time
  std::vector<float> v_panels;       // [3, dim, 16]: the block's values, likewise
  std::vector<float> weights, d_logits;  // [kQueryChunk, kKeyBlock]
  std::vector<float> d_v, d_k;       // [kKeyBlock, dim]
  std::vector<float> d_q;            // [padded, dim], unscaled
  explicit Scratch(const Problem& p)
      : q(p.padded * p.dim), d_out(p.padded * p.dim), lse(p.padded), row(p.padded),
        k_rows(kKeyBlock * p.dim), k_panels(kKeyBlock * p.dim), v_panels(kKeyBlock * p.dim),
        weights(kQueryChunk * kKeyBlock), d_logits(kQueryChunk * kKeyBlock),
        d_v(kKeyBlock * p.dim), d_k(kKeyBlock * p.dim), d_q(p.padded * p.dim) {}
};

void PackQueries(const Problem& p, int64_t bh, Scratch& s) {
  const int64_t b = bh / p.heads, h = bh % p.heads;
  const float to_exp2 = static_cast<float>(M_LOG2E);
  // Only the padded rows (fewer than a tile's 6) are zeroed: the loop below writes the rest.
  std::fill(s.q.begin() + p.tokens * p.dim, s.q.end(), 0.0f);
  std::fill(s.d_out.begin() + p.tokens * p.dim, s.d_out.end(), 0.0f);
  std::fill(s.lse.begin() + p.tokens, s.lse.end(), 0.0f);
  std::fill(s.row.begin() + p.tokens, s.row.end(), 0.0f);
  for (int64_t n = 0; n < p.tokens; ++n) {
    const float* q = p.qkv + p.qkv_offset(0, b, n, h);
    const float* out = p.out + p.merged_offset(b, n, h);
    const float* d_out = p.d_out + p.merged_offset(b, n, h);
    float row = 0.0f;
    for (int64_t d = 0; d < p.dim; ++d) {
      s.q[n * p.dim + d] = q[d] * p.scale;
      s.d_out[n * p.dim + d] = d_out[d];
      row += d_out[d] * out[d];
    }
    s.row[n] = row;
    s.lse[n] = p.log_sum_exp[bh * p.tokens + n] * to_exp2;
  }
  s.head = bh;
}

void PackKeyBlock(const Problem& p, int64_t bh, int64_t first, Scratch& s) {
  const int64_t b = bh / p.heads, h = bh % p.heads;
  for (int64_t j = 0; j < kKeyBlock; ++j) {
    const int64_t n = first + j;
    float* k_row = s.k_rows.data() + j * p.dim;
    float* k_panel = s.k_panels.data() + (j / kTileCols) * p.dim * kTileCols + j % kTileCols;
    float* v_panel = s.v_panels.data() + (j / kTileCols) * p.dim * kTileCols + j % kTileCols;
    if (n >= p.tokens) {
      std::fill_n(k_row, p.dim, 0.0f);
      for (int64_t d = 0; d < p.dim; ++d) k_panel[d * kTileCols] = v_panel[d * kTileCols] = 0.0f;
      continue;
    }
    const float* k = p.qkv + p.qkv_offset(1, b, n, h);
    const float* v = p.qkv + p.qkv_offset(2, b, n, h);
    std::copy_n(k, p.dim, k_row);
    for (int64_t d = 0; d < p.dim; ++d) {
      k_panel[d * kTileCols] = k[d];
      v_panel[d * kTileCols] = v[d];
    }
  }
}

// One chunk of queries [first, first + rows) against the key block in
// scratch: its weights and dS, d_q's rows, and the chunk's part of the
// block's d_v and d_k. The padding (keys past the last, zero) gets weights
// too, but they reach only its own d_k and d_v rows, which are not written,
// and d_q through k = 0; the padded queries (zero) give dS = 0.
void QueryChunk(const Problem& p, int64_t first, int64_t rows, Scratch& s) {
  const int64_t dim = p.dim;
  const __m256 to_exp2 = _mm256_set1_ps(static_cast<float>(M_LOG2E));
  for (int64_t t = 0; t < rows; t += kTileRows) {
    const float* q = s.q.data() + (first + t) * dim;
    const float* d_out = s.d_out.data() + (first + t) * dim;
    float* weights = s.weights.data() + t * kKeyBlock;
    float* d_logits = s.d_logits.data() + t * kKeyBlock;
    for (int64_t panel = 0; panel < kKeyBlock / kTileCols; ++panel) {
      const int64_t at = panel * dim * kTileCols;
      Tile(q, dim, 1, s.k_panels.data() + at, kTileCols, dim, weights + panel * kTileCols, kKeyBlock, false);
      Tile(d_out, dim, 1, s.v_panels.data() + at, kTileCols, dim, d_logits + panel * kTileCols, kKeyBlock, false);
    }
    for (int64_t r = 0; r < kTileRows; ++r) {
      const __m256 lse = _mm256_set1_ps(s.lse[first + t + r]), row = _mm256_set1_ps(s.row[first + t + r]);
      for (int64_t j = 0; j < kKeyBlock; j += kLanes) {
        float* w = weights + r * kKeyBlock + j;
        float* ds = d_logits + r * kKeyBlock + j;
        const __m256 weight = msjax::Exp2NonPositive(_mm256_fmsub_ps(_mm256_loadu_ps(w), to_exp2, lse));
        _mm256_storeu_ps(w, weight);
        _mm256_storeu_ps(ds, _mm256_mul_ps(weight, _mm256_sub_ps(_mm256_loadu_ps(ds), row)));
      }
    }
    for (int64_t c = 0; c < dim; c += kTileCols) {  // d_q's rows += dS k
      Tile(d_logits, kKeyBlock, 1, s.k_rows.data() + c, dim, kKeyBlock, s.d_q.data() + (first + t) * dim + c, dim, true);
    }
  }
  // d_v += P^T d_out and d_k += dS^T q over the chunk: the weights and dS read transposed.
  const float* d_out = s.d_out.data() + first * dim;
  const float* q = s.q.data() + first * dim;
  for (int64_t c = 0; c < dim; c += kTileCols) {
    for (int64_t j = 0; j < kKeyBlock; j += kTileRows) {
      Tile(s.weights.data() + j, 1, kKeyBlock, d_out + c, dim, rows, s.d_v.data() + j * dim + c, dim, true);
      Tile(s.d_logits.data() + j, 1, kKeyBlock, q + c, dim, rows, s.d_k.data() + j * dim + c, dim, true);
    }
  }
}

void KeyGroup(const Problem& p, int64_t item, Scratch& s) {
  const int64_t bh = item / p.groups, group = item % p.groups;
  const int64_t b = bh / p.heads, h = bh % p.heads;
  if (s.head != bh) PackQueries(p, bh, s);
  std::fill(s.d_q.begin(), s.d_q.end(), 0.0f);
  for (int64_t block = group * p.blocks / p.groups; block < (group + 1) * p.blocks / p.groups; ++block) {
    const int64_t first_key = block * kKeyBlock, keys = std::min(kKeyBlock, p.tokens - first_key);
    PackKeyBlock(p, bh, first_key, s);
    std::fill(s.d_v.begin(), s.d_v.end(), 0.0f);
    std::fill(s.d_k.begin(), s.d_k.end(), 0.0f);
    for (int64_t first = 0; first < p.padded; first += kQueryChunk) {
      QueryChunk(p, first, std::min(kQueryChunk, p.padded - first), s);
    }
    for (int64_t j = 0; j < keys; ++j) {
      std::copy_n(s.d_k.data() + j * p.dim, p.dim, p.d_qkv + p.qkv_offset(1, b, first_key + j, h));
      std::copy_n(s.d_v.data() + j * p.dim, p.dim, p.d_qkv + p.qkv_offset(2, b, first_key + j, h));
    }
  }
  if (p.groups == 1) {
    for (int64_t n = 0; n < p.tokens; ++n) {
      float* d_q = p.d_qkv + p.qkv_offset(0, b, n, h);
      for (int64_t d = 0; d < p.dim; ++d) d_q[d] = s.d_q[n * p.dim + d] * p.scale;
    }
  } else {
    std::copy_n(s.d_q.data(), p.tokens * p.dim, p.d_q_groups + item * p.tokens * p.dim);
  }
}

void SumQueryGroups(const Problem& p, int64_t bh) {
  const int64_t b = bh / p.heads, h = bh % p.heads;
  const float* groups = p.d_q_groups + bh * p.groups * p.tokens * p.dim;
  for (int64_t n = 0; n < p.tokens; ++n) {
    float* d_q = p.d_qkv + p.qkv_offset(0, b, n, h);
    for (int64_t d = 0; d < p.dim; ++d) {
      float sum = 0.0f;
      for (int64_t g = 0; g < p.groups; ++g) sum += groups[(g * p.tokens + n) * p.dim + d];
      d_q[d] = sum * p.scale;
    }
  }
}

ffi::Error TokenAttentionBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> qkv, ffi::Buffer<ffi::F32> out,
                                  ffi::Buffer<ffi::F32> log_sum_exp, ffi::Buffer<ffi::F32> d_out, int64_t heads,
                                  ffi::ResultBuffer<ffi::F32> d_qkv) {
  Problem p;
  if (ffi::Error error = msjax::ReadQkvShape(qkv.dimensions(), heads, "msjax_token_attention_backward", p);
      error.failure()) {
    return error;
  }
  p.qkv = qkv.typed_data();
  p.out = out.typed_data();
  p.log_sum_exp = log_sum_exp.typed_data();
  p.d_out = d_out.typed_data();
  p.d_qkv = d_qkv->typed_data();
  const int64_t merged = p.batch * p.tokens * p.width();
  if (out.element_count() != merged || d_out.element_count() != merged ||
      log_sum_exp.element_count() != p.batch * heads * p.tokens) {
    return ffi::Error::InvalidArgument("msjax_token_attention_backward: out, d_out or log_sum_exp does not match qkv");
  }
  if (p.tokens == 0 || p.batch == 0) return ffi::Error::Success();
  p.padded = (p.tokens + kTileRows - 1) / kTileRows * kTileRows;
  p.blocks = (p.tokens + kKeyBlock - 1) / kKeyBlock;
  p.scale = 1.0f / std::sqrt(static_cast<float>(p.dim));
  // Whole heads where there are enough of them; else each head's key blocks
  // split into groups, whose d_q are summed afterwards.
  const int64_t heads_total = p.batch * heads;
  const int64_t wanted = kItemsPerThread * static_cast<int64_t>(pool.num_threads());
  p.groups = std::clamp<int64_t>((wanted + heads_total - 1) / heads_total, 1, p.blocks);
  std::unique_ptr<float[]> d_q_groups;
  if (p.groups > 1) {
    d_q_groups.reset(new float[heads_total * p.groups * p.tokens * p.dim]);
    p.d_q_groups = d_q_groups.get();
  }
  msjax::ParallelFor(pool, heads_total * p.groups, [&] {
    return [&p, scratch = std::make_shared<Scratch>(p)](int64_t item) { KeyGroup(p, item, *scratch); };
  });
  if (p.groups > 1) {
    msjax::ParallelFor(pool, heads_total, [&] { return [&p](int64_t bh) { SumQueryGroups(p, bh); }; });
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxTokenAttentionBackward, TokenAttentionBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("heads")
                                  .Ret<ffi::Buffer<ffi::F32>>());
