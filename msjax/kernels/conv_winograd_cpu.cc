// A stride-1 3x3 (or 3x1) convolution by Winograd's minimal filtering,
// F(m x m, 3 x 3) (or F(m, 3) down the rows), on x86-64 CPUs (AVX2, FMA), as
// an XLA FFI custom call: msjax/kernels/conv.py is its JAX side, which also
// transforms the kernel.
//
// x [..., H, W, C] (channels last), the transformed kernel U [n, n, C, D]
// (n = m + 2; U[a, b] = (G K G^T)[a, b] over each (c, d)) and the conv's zero
// padding `top` and `left` -> y [..., Ho, Wo, D], the 3x3 conv of x with K:
//   y[y0, x0, d] = sum_{i, j, c} x_pad[y0 + i, x0 + j, c] K[i, j, c, d].
// For a [3, 1] kernel, U is [n, 1, C, D] (U[a, 0] = (G K[:, 0])[a]) and the
// tiles are m rows by one column: n / m multiplies per output where the
// direct conv has 3 (msjax/kernels/model/output_layers.py's conv before the column
// upsample).
//
// Why: the DPT heads' 3x3 convs ran at ~135-156 GFLOP/s in the direct kernel
// (conv_forward_cpu.cc), at the float32 matmul peak of this 2-core machine,
// so only fewer multiplies could make them faster. Each m x m output tile is
// read from its n x n input tile d as
//   Y = A^T [sum_c (B^T d_c B) * U_c] A,
// so the channel sum is n^2 products [tiles, C] x [C, D], one per point of
// the tile: n^2 / m^2 multiplies per output pixel and channel pair where the
// direct conv has 9 (4x fewer at m = 4, 2.25x at m = 2). The products run on
// msjax/kernels/simd.h's register tile; the transforms are adds and a few
// multiplies, 8 channels at a time.
//
// Rounding: the transforms' coefficients (up to 8 in A at m = 4) add float32
// rounding that the direct conv does not have: at m = 4 the error was ~10x
// the direct conv's, ~4e-6 of the output's largest value (tests/test_cpu_kernels.py).
//
// A work item is one row of output tiles of one image: its n padded input
// rows are copied once into the worker's scratch, its tiles are transformed
// and multiplied a chunk at a time (the chunk's transformed tiles stay in
// L2), and it writes only its own output rows, so the result does not
// depend on which thread ran what.
//
// Two more targets share the transforms and the products:
// - msjax_conv_winograd_fused: y = act(conv(x or max(x, 0)) + bias (+ a
//   residual)), a DPT residual conv unit's convs with its ReLUs, biases and
//   sum (msjax/kernels/model/residual_unit.py);
// - msjax_conv_upsample_output: a DPT output stage in one pass (below).

#include <algorithm>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "msjax/kernels/conv_shape.h"
#include "msjax/kernels/parallel_for.h"
#include "msjax/kernels/simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using msjax::kLanes;
using msjax::kTileCols;
using msjax::kTileRows;
using msjax::Tile;

// The transforms of F(m x m, 3 x 3): B^T [n, n] for the input tile, A^T [m, n]
// for the output tile (their G, for the kernel, is in conv.py). m = 4 on the
// points 0, 1, -1, 2, -2 and infinity, m = 2 on 0, 1, -1 and infinity
// (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016).
template <int M>
struct Transforms;

template <>
struct Transforms<4> {
  static constexpr int kN = 6;
  static constexpr float kBt[6][6] = {{4, 0, -5, 0, 1, 0},  {0, -4, -4, 1, 1, 0}, {0, 4, -4, -1, 1, 0},
                                      {0, -2, -1, 2, 1, 0}, {0, 2, -1, -2, 1, 0}, {0, 4, 0, -5, 0, 1}};
  static constexpr float kAt[4][6] = {{1, 1, 1, 1, 1, 0}, {0, 1, -1, 2, -2, 0}, {0, 1, 1, 4, 4, 0}, {0, 1, -1, 8, -8, 1}};
};

template <>
struct Transforms<2> {
  static constexpr int kN = 4;
  static constexpr float kBt[4][4] = {{1, 0, -1, 0}, {0, 1, 1, 0}, {0, -1, 1, 0}, {0, 1, 0, -1}};
  static constexpr float kAt[2][4] = {{1, 1, 1, 0}, {0, 1, -1, -1}};
};

// out[i * out_step] = sum_k t[i][k] in[k * in_step], 8 lanes at a time. The
// coefficients are constants once unrolled, so the zeros and ones cost nothing.
template <int Rows, int Cols>
__attribute__((always_inline)) inline void Apply(const float (&t)[Rows][Cols], const __m256* in, int in_step,
                                                 __m256* out, int out_step) {
#pragma GCC unroll 8
  for (int i = 0; i < Rows; ++i) {
    __m256 acc = _mm256_setzero_ps();
#pragma GCC unroll 8
    for (int k = 0; k < Cols; ++k) {
      const float c = t[i][k];
      const __m256 v = in[k * in_step];
      if (c == 1.0f) {
        acc = _mm256_add_ps(acc, v);
      } else if (c == -1.0f) {
        acc = _mm256_sub_ps(acc, v);
      } else if (c != 0.0f) {
        acc = _mm256_fmadd_ps(_mm256_set1_ps(c), v, acc);
      }
    }
    out[i * out_step] = acc;
  }
}

constexpr int64_t kChunkBytes = 128 * 1024;  // a chunk's transformed tiles, and their products: both in L2

struct Problem : msjax::ConvShape {
  const float *x, *u;
  float* y;
  int64_t m = 0, n = 0;
  bool relu_input = false;  // the conv of max(x, 0)
  // Where set, the conv's input row g is interpolated from x's source_rows
  // rows: sum_t row_weight[g, t] x[row_index[g, t]] (2 taps; rows past the
  // conv's `height` input rows are zeros). Else x holds the rows.
  const int32_t* row_index = nullptr;
  const float* row_weight = nullptr;
  int64_t source_rows = 0;
  int64_t tile_width() const { return kw == 3 ? m : 1; }      // output columns per tile
  int64_t points() const { return kw == 3 ? n * n : n; }      // of a tile's transform
  int64_t tiles_wide() const { return (out_width + tile_width() - 1) / tile_width(); }
  int64_t tiles_high() const { return (out_height + m - 1) / m; }
  int64_t padded_width() const { return tiles_wide() * tile_width() + kw - 1; }  // every tile's window, past the padding too
  int64_t chunk() const {  // tiles per chunk: a multiple of the register tile's rows
    const int64_t fit = kChunkBytes / (points() * std::max(channels, out_channels) * 4) / kTileRows * kTileRows;
    const int64_t whole_row = (tiles_wide() + kTileRows - 1) / kTileRows * kTileRows;
    return std::clamp<int64_t>(fit, kTileRows, whole_row);
  }
};

struct Scratch {
  std::vector<float> rows;      // [n, padded_width, C]: the item's padded input rows
  std::vector<float> inputs;    // [points, chunk, C]: the chunk's transformed input tiles
  std::vector<float> products;  // [points, chunk, D]: their products with U
  explicit Scratch(const Problem& p)
      : rows(p.n * p.padded_width() * p.channels),
        inputs(p.points() * p.chunk() * p.channels),
        products(p.points() * p.chunk() * p.out_channels) {}
};

// Tiles first .. first + count - 1 of the item's row: B^T d B (KW = 3) or
// B^T d (KW = 1) into s.inputs.
template <int M, int KW>
void TransformInputs(const Problem& p, int64_t first, int64_t count, Scratch& s) {
  constexpr int N = Transforms<M>::kN;
  constexpr int NW = KW == 3 ? N : 1;  // a tile's input columns
  const int64_t c_all = p.channels, row_floats = p.padded_width() * c_all, chunk = p.chunk();
  for (int64_t t = 0; t < count; ++t) {
    const float* window = s.rows.data() + (first + t) * (KW == 3 ? M : 1) * c_all;
    for (int64_t c = 0; c < c_all; c += kLanes) {
      __m256 d[N][NW], bt_d[N][NW], v[N][NW];
      for (int i = 0; i < N; ++i)
        for (int j = 0; j < NW; ++j) d[i][j] = _mm256_loadu_ps(window + i * row_floats + j * c_all + c);
      for (int j = 0; j < NW; ++j) Apply(Transforms<M>::kBt, &d[0][j], NW, &bt_d[0][j], NW);  // B^T d
      if constexpr (KW == 3) {
        for (int i = 0; i < N; ++i) Apply(Transforms<M>::kBt, &bt_d[i][0], 1, &v[i][0], 1);  // (B^T d) B
      } else {
        for (int i = 0; i < N; ++i) v[i][0] = bt_d[i][0];
      }
      for (int i = 0; i < N; ++i)
        for (int j = 0; j < NW; ++j) {
          _mm256_storeu_ps(s.inputs.data() + ((i * NW + j) * chunk + t) * c_all + c, v[i][j]);
        }
    }
  }
}

// The chunk's products, one [chunk, C] x [C, D] per point of the tile.
void Multiply(const Problem& p, int64_t count, Scratch& s) {
  const int64_t c_all = p.channels, d_all = p.out_channels, chunk = p.chunk();
  for (int64_t point = 0; point < p.points(); ++point) {
    const float* v = s.inputs.data() + point * chunk * c_all;
    const float* u = p.u + point * c_all * d_all;
    float* product = s.products.data() + point * chunk * d_all;
    // Output channels outermost: U's [C, 16] panel stays in L1 while every
    // row tile reads it.
    for (int64_t d = 0; d < d_all; d += kTileCols) {
      for (int64_t t = 0; t < count; t += kTileRows) {
        Tile(v + t * c_all, c_all, 1, u + d, d_all, c_all, product + t * d_all + d, d_all, /*accumulate=*/false);
      }
    }
  }
}

// What is done to each output value before it is stored: + bias[d], +
// residual (laid out as the output), then a ReLU; each where given.
struct Epilogue {
  const float* bias = nullptr;      // [D]
  const float* residual = nullptr;  // at the row of tiles' first output row
  bool relu = false;
};

// Tiles first .. first + count - 1 of a row of output tiles: A^T Y A (KW = 3)
// or A^T Y (KW = 1), its first `rows` rows and the columns inside the
// output, into dst (the row of tiles' first output row, `dst_row` floats a
// row), through the epilogue e.
template <int M, int KW>
void TransformOutputs(const Problem& p, int64_t rows, int64_t first, int64_t count, const Scratch& s, float* dst,
                      int64_t dst_row, const Epilogue& e = {}) {
  constexpr int N = Transforms<M>::kN;
  constexpr int NW = KW == 3 ? N : 1, MW = KW == 3 ? M : 1;  // a tile's input and output columns
  const int64_t d_all = p.out_channels, chunk = p.chunk();
  for (int64_t t = 0; t < count; ++t) {
    const int64_t x0 = (first + t) * MW, cols = std::min<int64_t>(MW, p.out_width - x0);
    for (int64_t d = 0; d < d_all; d += kLanes) {
      __m256 prod[N][NW], at_prod[M][NW], out[M][MW];
      for (int i = 0; i < N; ++i)
        for (int j = 0; j < NW; ++j) {
          prod[i][j] = _mm256_loadu_ps(s.products.data() + ((i * NW + j) * chunk + t) * d_all + d);
        }
      for (int j = 0; j < NW; ++j) Apply(Transforms<M>::kAt, &prod[0][j], NW, &at_prod[0][j], NW);  // A^T Y
      if constexpr (KW == 3) {
        for (int i = 0; i < M; ++i) Apply(Transforms<M>::kAt, &at_prod[i][0], 1, &out[i][0], 1);  // (A^T Y) A
      } else {
        for (int i = 0; i < M; ++i) out[i][0] = at_prod[i][0];
      }
      const __m256 bias = e.bias ? _mm256_loadu_ps(e.bias + d) : _mm256_setzero_ps();
      for (int64_t i = 0; i < rows; ++i)
        for (int64_t j = 0; j < cols; ++j) {
          const int64_t at = i * dst_row + (x0 + j) * d_all + d;
          __m256 v = e.bias ? _mm256_add_ps(out[i][j], bias) : out[i][j];
          if (e.residual) v = _mm256_add_ps(v, _mm256_loadu_ps(e.residual + at));
          if (e.relu) v = _mm256_max_ps(v, _mm256_setzero_ps());
          _mm256_storeu_ps(dst + at, v);
        }
    }
  }
}

// The item's n conv input rows from `first` (no padding: top = left = 0),
// each interpolated from two of x's rows (Problem::row_index).
inline void InterpolateRows(const Problem& p, int64_t b, int64_t first, float* dst) {
  const int64_t row_floats = p.padded_width() * p.channels, x_floats = p.width * p.channels;
  for (int64_t r = 0; r < p.n; ++r, dst += row_floats) {
    const int64_t g = first + r;
    std::fill_n(dst, row_floats, 0.0f);
    if (g >= p.height) continue;
    const float* a = p.x + (b * p.source_rows + p.row_index[2 * g]) * x_floats;
    const float* c = p.x + (b * p.source_rows + p.row_index[2 * g + 1]) * x_floats;
    const __m256 wa = _mm256_set1_ps(p.row_weight[2 * g]), wc = _mm256_set1_ps(p.row_weight[2 * g + 1]);
    for (int64_t i = 0; i < x_floats; i += kLanes) {
      _mm256_storeu_ps(dst + i, _mm256_fmadd_ps(wc, _mm256_loadu_ps(c + i), _mm256_mul_ps(wa, _mm256_loadu_ps(a + i))));
    }
  }
}

// One row of output tiles (work item `item`: image b, tile row) a chunk of
// tiles at a time; finish(b, tile_row, rows, first, count) takes each
// chunk's products.
template <int M, int KW, typename Finish>
void TileRow(const Problem& p, int64_t item, Scratch& s, Finish&& finish) {
  const int64_t b = item / p.tiles_high(), tile_row = item % p.tiles_high();
  const int64_t rows = std::min<int64_t>(M, p.out_height - tile_row * M);
  if (p.row_index) {
    InterpolateRows(p, b, tile_row * M, s.rows.data());
  } else {
    msjax::CopyPaddedRows(p, p.x, b, tile_row * M, p.n, p.padded_width(), s.rows.data());
  }
  if (p.relu_input) {  // the padding stays 0
    const int64_t floats = p.n * p.padded_width() * p.channels;
    for (int64_t i = 0; i < floats; i += kLanes) {
      _mm256_storeu_ps(s.rows.data() + i, _mm256_max_ps(_mm256_loadu_ps(s.rows.data() + i), _mm256_setzero_ps()));
    }
  }
  const int64_t chunk = p.chunk(), tiles = p.tiles_wide();
  for (int64_t first = 0; first < tiles; first += chunk) {
    const int64_t count = std::min(chunk, tiles - first);
    TransformInputs<M, KW>(p, first, count, s);
    Multiply(p, count, s);
    finish(b, tile_row, rows, first, count);
  }
}

// `residual` (nullable) is laid out as y.
template <int M, int KW>
void ConvTileRow(const Problem& p, int64_t item, Scratch& s, Epilogue e, const float* residual) {
  const int64_t row_floats = p.out_width * p.out_channels;
  TileRow<M, KW>(p, item, s, [&](int64_t b, int64_t tile_row, int64_t rows, int64_t first, int64_t count) {
    const int64_t at = (b * p.out_height + tile_row * M) * row_floats;
    if (residual) e.residual = residual + at;
    TransformOutputs<M, KW>(p, rows, first, count, s, p.y + at, row_floats, e);
  });
}

ffi::Error RunWinograd(ffi::ThreadPool& pool, ffi::Buffer<ffi::F32>& x, ffi::Buffer<ffi::F32>& u, int64_t top,
                       int64_t left, ffi::ResultBuffer<ffi::F32>& y, const std::string& name, Problem& p,
                       const Epilogue& e, const float* residual) {
  const auto ud = u.dimensions();
  if (ud.size() != 4 || (ud[1] != ud[0] && ud[1] != 1) || (ud[0] != 4 && ud[0] != 6)) {
    return ffi::Error::InvalidArgument(name + ": the transformed kernel must be [n, n or 1, C_in, C_out], n 4 or 6");
  }
  const int64_t kw = ud[1] == 1 ? 1 : 3;
  if (ffi::Error error = msjax::ReadConvShape(x.dimensions(), y->dimensions(), 3, kw, top, left, name, "y", p);
      error.failure()) {
    return error;
  }
  if (ud[2] != p.channels || ud[3] != p.out_channels || p.channels % kLanes != 0 || p.out_channels % kTileCols != 0) {
    return ffi::Error::InvalidArgument(name + ": the transformed kernel must be [n, n or 1, C_in, C_out] with C_in a "
                                       "multiple of 8 and C_out of 16");
  }
  p.n = ud[0], p.m = ud[0] - 2;
  p.x = x.typed_data();
  p.u = u.typed_data();
  p.y = y->typed_data();
  if (p.batch == 0 || p.out_height == 0 || p.out_width == 0) return ffi::Error::Success();
  msjax::ParallelFor(pool, p.batch * p.tiles_high(), [&] {
    return [&p, &e, residual, scratch = std::make_shared<Scratch>(p)](int64_t item) {
      if (p.kw == 3) {
        p.m == 4 ? ConvTileRow<4, 3>(p, item, *scratch, e, residual)
                 : ConvTileRow<2, 3>(p, item, *scratch, e, residual);
      } else {
        p.m == 4 ? ConvTileRow<4, 1>(p, item, *scratch, e, residual)
                 : ConvTileRow<2, 1>(p, item, *scratch, e, residual);
      }
    };
  });
  return ffi::Error::Success();
}

ffi::Error ConvWinograd(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> u, int64_t top,
                        int64_t left, ffi::ResultBuffer<ffi::F32> y) {
  Problem p;
  return RunWinograd(pool, x, u, top, left, y, "msjax_conv_winograd", p, Epilogue{}, nullptr);
}

// y = act(conv(x or max(x, 0)) + bias (+ residual)): a DPT residual conv
// unit's two convs with the ReLUs, biases and the residual sum that XLA ran
// as passes of their own over the maps (msjax/kernels/model/residual_unit.py).
ffi::Error ConvWinogradFused(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> u,
                             ffi::Buffer<ffi::F32> bias, std::optional<ffi::Buffer<ffi::F32>> residual, int64_t top,
                             int64_t left, bool relu_input, bool relu_output, ffi::ResultBuffer<ffi::F32> y) {
  const std::string name = "msjax_conv_winograd_fused";
  const auto yd = y->dimensions();
  if (bias.dimensions().size() != 1 || yd.size() == 0 || bias.dimensions()[0] != yd[yd.size() - 1]) {
    return ffi::Error::InvalidArgument(name + ": bias must be [C_out]");
  }
  if (residual && !std::equal(yd.begin(), yd.end(), residual->dimensions().begin(), residual->dimensions().end())) {
    return ffi::Error::InvalidArgument(name + ": the residual must have y's shape");
  }
  Problem p;
  p.relu_input = relu_input;
  Epilogue e;
  e.bias = bias.typed_data(), e.relu = relu_output;
  return RunWinograd(pool, x, u, top, left, y, name, p, e, residual ? residual->typed_data() : nullptr);
}

// A stage of a DPT head's output layers in one pass
// (msjax/kernels/model/output_layers.py, the forward's conv before the column
// upsample): the conv's input rows interpolated from x's (2 taps a row),
// the [3, 1] conv with K's column taps stacked as output channels (F(4, 3)
// down the rows, to y [rows, w, S D]), then per output pixel (row, q) of
// the W upsampled columns
//   z = act(bias + sum_t weight[q, t] y_flat[index[q, t]])   (y_flat: y as [rows, w S, D])
//   out[row, q, k] = out_bias[k] + sum_d z[d] out_kernel[k, d]   (the last stage: n = 1 or 2)
//   out[row, q, :] = z                                          (n = 0: the stage before)
// act a ReLU or none. Only out [..., rows, W, n or D] reaches memory: in
// the unfused form the interpolated rows, the conv's output (S D = 96
// channels at w = 296 columns) and the upsampled map (32 at 518) were each
// written and read again, ~0.25 s of the 16-head multi_anchor program's
// ~1.8 s. y of one row of tiles stays in the worker's scratch; an output
// column is written once the chunks up to the last column it reads are done.
struct OutputStage {
  const int32_t* index;      // [W, T]: into y_flat's w S columns
  const float* weight;       // [W, T]
  const float* bias;         // [D]
  const float* out_kernel;   // [n, D]
  const float* out_bias;     // [n]
  float* out;                // [..., rows, W, n], or [..., rows, W, D] for n = 0
  int64_t width = 0, taps = 0, channels = 0, outputs = 0;  // W, T, D, n
  bool relu = false;
};

constexpr int64_t kMaxStageTaps = 8;  // T

// Output columns q .. of the tile row's `rows` rows while their taps read
// only y's first `ready` columns; returns the next column. DV = D / 8.
template <int DV>
int64_t EmitColumns(const Problem& p, const OutputStage& o, const float* y, int64_t rows, float* out, int64_t q,
                    int64_t ready) {
  const int64_t stack = p.out_channels / (DV * kLanes), y_row = p.out_width * p.out_channels;
  for (; q < o.width; ++q) {
    const int32_t* index = o.index + q * o.taps;
    if (*std::max_element(index, index + o.taps) / stack >= ready) break;
    __m256 weight[kMaxStageTaps];
    for (int64_t t = 0; t < o.taps; ++t) weight[t] = _mm256_set1_ps(o.weight[q * o.taps + t]);
    for (int64_t i = 0; i < rows; ++i) {
      __m256 z[DV];
      for (int d = 0; d < DV; ++d) z[d] = _mm256_loadu_ps(o.bias + d * kLanes);
      for (int64_t t = 0; t < o.taps; ++t) {
        const float* tap = y + i * y_row + index[t] * DV * kLanes;
        for (int d = 0; d < DV; ++d) z[d] = _mm256_fmadd_ps(weight[t], _mm256_loadu_ps(tap + d * kLanes), z[d]);
      }
      if (o.relu) {
        for (int d = 0; d < DV; ++d) z[d] = _mm256_max_ps(z[d], _mm256_setzero_ps());
      }
      if (o.outputs == 0) {
        for (int d = 0; d < DV; ++d) _mm256_storeu_ps(out + (i * o.width + q) * DV * kLanes + d * kLanes, z[d]);
        continue;
      }
      float* pixel = out + (i * o.width + q) * o.outputs;
      for (int64_t k = 0; k < o.outputs; ++k) {
        __m256 sum = _mm256_mul_ps(z[0], _mm256_loadu_ps(o.out_kernel + k * DV * kLanes));
        for (int d = 1; d < DV; ++d) {
          sum = _mm256_fmadd_ps(z[d], _mm256_loadu_ps(o.out_kernel + (k * DV + d) * kLanes), sum);
        }
        pixel[k] = o.out_bias[k] + msjax::HorizontalSum(sum);
      }
    }
  }
  return q;
}

void OutputStageTileRow(const Problem& p, const OutputStage& o, int64_t item, Scratch& s, std::vector<float>& y) {
  int64_t q = 0;
  TileRow<4, 1>(p, item, s, [&](int64_t b, int64_t tile_row, int64_t rows, int64_t first, int64_t count) {
    TransformOutputs<4, 1>(p, rows, first, count, s, y.data(), p.out_width * p.out_channels);
    const int64_t ready = first + count;  // y's columns so far: a tile is one column
    float* out = o.out + (b * p.out_height + tile_row * 4) * o.width * (o.outputs ? o.outputs : o.channels);
    switch (o.channels / kLanes) {
      case 1: q = EmitColumns<1>(p, o, y.data(), rows, out, q, ready); break;
      case 2: q = EmitColumns<2>(p, o, y.data(), rows, out, q, ready); break;
      case 4: q = EmitColumns<4>(p, o, y.data(), rows, out, q, ready); break;
      case 8: q = EmitColumns<8>(p, o, y.data(), rows, out, q, ready); break;
      default: q = EmitColumns<16>(p, o, y.data(), rows, out, q, ready); break;
    }
  });
}

ffi::Error ConvUpsampleOutput(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::S32> row_index,
                              ffi::Buffer<ffi::F32> row_weight, ffi::Buffer<ffi::F32> u, ffi::Buffer<ffi::S32> index,
                              ffi::Buffer<ffi::F32> weight, ffi::Buffer<ffi::F32> bias,
                              ffi::Buffer<ffi::F32> out_kernel, ffi::Buffer<ffi::F32> out_bias, bool relu,
                              ffi::ResultBuffer<ffi::F32> out) {
  const std::string name = "msjax_conv_upsample_output";
  const auto xd = x.dimensions(), ud = u.dimensions(), id = index.dimensions(), od = out->dimensions();
  const auto kd = out_kernel.dimensions(), rd = row_index.dimensions();
  if (ud.size() != 4 || ud[0] != 6 || ud[1] != 1 || id.size() != 2 || weight.dimensions().size() != 2 ||
      weight.dimensions()[0] != id[0] || weight.dimensions()[1] != id[1] || bias.dimensions().size() != 1 ||
      kd.size() != 2 || out_bias.dimensions().size() != 1 || kd[0] != out_bias.dimensions()[0] ||
      kd[1] != bias.dimensions()[0] || xd.size() < 3 || od.size() != xd.size() || rd.size() != 2 || rd[1] != 2 ||
      row_weight.dimensions().size() != 2 || row_weight.dimensions()[0] != rd[0] ||
      row_weight.dimensions()[1] != 2 || rd[0] < 3) {
    return ffi::Error::InvalidArgument(name + ": takes x [..., h, w, C], row_index and row_weight [R + 2, 2], U "
                                       "[6, 1, C, S D], index and weight [W, T], bias [D], out_kernel [n, D], "
                                       "out_bias [n] -> [..., R, W, n or D]");
  }
  OutputStage o;
  o.width = id[0], o.taps = id[1], o.channels = bias.dimensions()[0], o.outputs = kd[0], o.relu = relu;
  const size_t rank = xd.size();
  std::vector<int64_t> conv_in(xd.begin(), xd.end()), conv_out(xd.begin(), xd.end());
  conv_in[rank - 3] = rd[0];  // the interpolated rows
  conv_out[rank - 3] = rd[0] - 2, conv_out[rank - 1] = ud[3];  // y [..., R, w, S D]
  Problem p;
  if (ffi::Error error = msjax::ReadConvShape(conv_in, conv_out, 3, 1, 0, 0, name, "y", p); error.failure()) {
    return error;
  }
  for (size_t a = 0; a + 3 < rank; ++a) {
    if (od[a] != xd[a]) return ffi::Error::InvalidArgument(name + ": x and out differ in a leading axis");
  }
  if (od[rank - 3] != p.out_height || od[rank - 2] != o.width || od[rank - 1] != (o.outputs ? o.outputs : o.channels) ||
      ud[2] != p.channels || p.channels % kLanes != 0 || p.out_channels % kTileCols != 0 ||
      (o.channels & (o.channels - 1)) != 0 || o.channels < kLanes || o.channels > 16 * kLanes ||
      p.out_channels % o.channels != 0 || o.taps > kMaxStageTaps) {
    return ffi::Error::InvalidArgument(name + ": out must be [..., R, W, n or D], with C a multiple of 8, S D of 16, "
                                       "D 8, 16, 32, 64 or 128 and at most 8 taps");
  }
  const int64_t columns = p.out_width * (p.out_channels / o.channels);
  const int32_t* index_data = index.typed_data();
  if (std::any_of(index_data, index_data + o.width * o.taps, [&](int32_t i) { return i < 0 || i >= columns; })) {
    return ffi::Error::InvalidArgument(name + ": an index is outside y's w S columns");
  }
  const int32_t* row_data = row_index.typed_data();
  if (std::any_of(row_data, row_data + 2 * rd[0], [&](int32_t i) { return i < 0 || i >= xd[rank - 3]; })) {
    return ffi::Error::InvalidArgument(name + ": a row index is outside x's rows");
  }
  p.n = 6, p.m = 4;
  p.x = x.typed_data();
  p.u = u.typed_data();
  p.row_index = row_data, p.row_weight = row_weight.typed_data(), p.source_rows = xd[rank - 3];
  o.index = index_data, o.weight = weight.typed_data(), o.bias = bias.typed_data();
  o.out_kernel = out_kernel.typed_data(), o.out_bias = out_bias.typed_data(), o.out = out->typed_data();
  if (p.batch == 0 || p.out_height == 0 || o.width == 0) return ffi::Error::Success();
  msjax::ParallelFor(pool, p.batch * p.tiles_high(), [&] {
    return [&p, &o, scratch = std::make_shared<Scratch>(p),
            y = std::make_shared<std::vector<float>>(4 * p.out_width * p.out_channels)](int64_t item) {
      OutputStageTileRow(p, o, item, *scratch, *y);
    };
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxConvWinograd, ConvWinograd, msjax::ConvForwardBinding());
XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxConvWinogradFused, ConvWinogradFused,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .OptionalArg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("top")
                                  .Attr<int64_t>("left")
                                  .Attr<bool>("relu_input")
                                  .Attr<bool>("relu_output")
                                  .Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxConvUpsampleOutput, ConvUpsampleOutput,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("relu")
                                  .Ret<ffi::Buffer<ffi::F32>>());
