// A stride-1 2-D convolution on x86-64 CPUs (AVX2, FMA), as an XLA FFI
// custom call: msjax/kernels/conv.py is its JAX side.
//
// x [..., H, W, C] (channels last) and the kernel [kh, kw, C, D], with the
// conv's zero padding `top` and `left` (bottom and right follow from the
// output's Ho = H + top + bottom - kh + 1, likewise Wo) -> y [..., Ho, Wo, D]:
//   y[y0, x0, d] = sum_{i, j, c} x_pad[y0 + i, x0 + j, c] K[i, j, c, d].
//
// Why a kernel: XLA:CPU ran the DPT heads' 3x3 convs at 59-105 GFLOP/s
// here, against a float32 matmul peak of ~145-170. As in the kernel
// gradient (conv_kernel_gradient_cpu.cc), for a row i of taps the kw taps'
// C channels of one padded input pixel are kw * C contiguous floats, and
// the next output pixel's start C floats further on. So for an output row
// y0, its pixels times row i of the kernel ([kw * C, D]) is one product on
// msjax/kernels/simd.h's register tile, 6 pixels by 16 of the D channels,
// with the input read in place: rows C floats apart, overlapping. A work
// item is a block of output rows of one image: its padded input rows are
// copied once into the worker's scratch, and it writes only its own rows,
// so the result does not depend on which thread ran what.

#include <algorithm>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "msjax/kernels/conv_shape.h"
#include "msjax/kernels/parallel_for.h"
#include "msjax/kernels/simd.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using msjax::kTileCols;
using msjax::kTileRows;
using msjax::Tile;

constexpr int64_t kMaxRowsPerItem = 8;  // output rows per work item, at most
constexpr int64_t kMinItems = 16;       // fewer rows per item below this many items
// The kernel's part a tile reads at once, [kChunk, 16] floats (24 KiB): it
// stays in L1 while every tile of the row reads it.
constexpr int64_t kChunk = 384;

struct Problem : msjax::ConvShape {
  const float *x, *kernel;
  float* y;
  int64_t tiles() const { return (out_width + kTileRows - 1) / kTileRows; }  // pixel tiles of a row
  // A scratch row holds the last tile's whole window, past the padding too.
  int64_t padded_width() const { return tiles() * kTileRows + kw - 1; }
  int64_t rows_per_item() const {  // enough items for the threads where the maps are small
    return std::clamp<int64_t>(batch * out_height / kMinItems, 1, kMaxRowsPerItem);
  }
  int64_t blocks() const { return (out_height + rows_per_item() - 1) / rows_per_item(); }  // items per image
};

struct Scratch {
  std::vector<float> rows;  // [rows_per_item + kh - 1, padded_width, C]: the item's padded input rows
  std::vector<float> tail;  // [kTileRows, D]: a row's last tile, where the row ends within it
  explicit Scratch(const Problem& p)
      : rows((p.rows_per_item() + p.kh - 1) * p.padded_width() * p.channels), tail(kTileRows * p.out_channels) {}
};

void RowBlock(const Problem& p, int64_t item, Scratch& s) {
  const int64_t blocks = p.blocks(), per_item = p.rows_per_item();
  const int64_t b = item / blocks, first = (item % blocks) * per_item;
  const int64_t rows = std::min(per_item, p.out_height - first);
  const int64_t row_floats = p.padded_width() * p.channels;
  msjax::CopyPaddedRows(p, p.x, b, first, rows + p.kh - 1, p.padded_width(), s.rows.data());
  const int64_t block = p.kw * p.channels;  // one output pixel's inputs for one row of taps
  const int64_t d_channels = p.out_channels;
  const int64_t last = p.tiles() - 1;
  const bool ragged = p.out_width % kTileRows != 0;
  for (int64_t r = 0; r < rows; ++r) {
    float* y_row = p.y + (b * p.out_height + first + r) * p.out_width * d_channels;
    // Output channels outermost: a [kChunk, 16] part of the kernel is read
    // by every tile of the row while it is in L1.
    for (int64_t d = 0; d < d_channels; d += kTileCols) {
      for (int64_t i = 0; i < p.kh; ++i) {
        const float* x_row = s.rows.data() + (r + i) * row_floats;
        for (int64_t k0 = 0; k0 < block; k0 += kChunk) {
          const float* k = p.kernel + (i * block + k0) * d_channels + d;
          const int64_t count = std::min(kChunk, block - k0);
          for (int64_t t = 0; t <= last; ++t) {
            float* c = (t == last && ragged) ? s.tail.data() : y_row + t * kTileRows * d_channels;
            Tile(x_row + t * kTileRows * p.channels + k0, p.channels, 1, k, d_channels, count, c + d, d_channels,
                 /*accumulate=*/i > 0 || k0 > 0);
          }
        }
      }
    }
    if (ragged) {
      std::copy_n(s.tail.data(), (p.out_width - last * kTileRows) * d_channels, y_row + last * kTileRows * d_channels);
    }
  }
}

ffi::Error ConvForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> kernel, int64_t top,
                       int64_t left, ffi::ResultBuffer<ffi::F32> y) {
  const auto kd = kernel.dimensions();
  const std::string name = "msjax_conv_forward";
  if (kd.size() != 4) return ffi::Error::InvalidArgument(name + ": the kernel must be [kh, kw, C_in, C_out]");
  Problem p;
  if (ffi::Error error = msjax::ReadConvShape(x.dimensions(), y->dimensions(), kd[0], kd[1], top, left, name, "y", p);
      error.failure()) {
    return error;
  }
  if (kd[2] != p.channels || kd[3] != p.out_channels || p.out_channels % kTileCols != 0) {
    return ffi::Error::InvalidArgument(name + ": the kernel must be [kh, kw, C_in, C_out] with C_out a multiple of 16");
  }
  p.x = x.typed_data();
  p.kernel = kernel.typed_data();
  p.y = y->typed_data();
  if (p.batch == 0 || p.out_height == 0 || p.out_width == 0) return ffi::Error::Success();
  msjax::ParallelFor(pool, p.batch * p.blocks(), [&] {
    return [&p, scratch = std::make_shared<Scratch>(p)](int64_t item) { RowBlock(p, item, *scratch); };
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxConvForward, ConvForward, msjax::ConvForwardBinding());
