// The kernel gradient of a stride-1 2-D convolution on x86-64 CPUs (AVX2,
// FMA), as an XLA FFI custom call: msjax/kernels/conv.py is its JAX side.
//
// x [..., H, W, C] and the output gradient dy [..., Ho, Wo, D] (channels
// last), with the conv's zero padding `top` and `left` (bottom and right
// follow from Ho = H + top + bottom - kh + 1, likewise Wo) -> dK per image
// [..., kh, kw, C, D]:
//   dK[i, j, c, d] = sum_{y, x} x_pad[y + i, x + j, c] dy[y, x, d].
//
// Why a kernel: XLA:CPU ran this at ~15 GFLOP/s, and msjax's XLA form
// (msjax/kernels/model/conv.py: all taps as one product of stacked copies) at
// ~50-70, against ~90 for PyTorch's. Here, for a row i of taps, the kw
// taps' C channels of one padded input pixel are kw * C contiguous floats,
// and the next output pixel's are C floats further on: so for an output row
// y the whole [kw * C, D] block of row i of dK is one product
// x_pad[y + i] (read with a step of C) times dy[y], on the register tile of
// msjax/kernels/simd.h: 6 of the kw * C values by 16 of the D channels,
// summed over the Wo pixels of the row. A work item is a block of output
// rows of one image: its padded input rows are copied once into the
// worker's scratch, and it sums into a dK of its own; these are added up at
// the end, in item order.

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

constexpr int64_t kRowsPerItem = 8;  // output rows per work item

struct Problem : msjax::ConvShape {
  const float *x, *dy;
  int64_t padded_width() const { return out_width + kw - 1; }
  int64_t taps_floats() const { return kh * kw * channels * out_channels; }  // one image's dK
};

// One worker's padded input rows.
struct Scratch {
  std::vector<float> rows;  // [kRowsPerItem + kh - 1, padded_width, C]
  explicit Scratch(const Problem& p) : rows((kRowsPerItem + p.kh - 1) * p.padded_width() * p.channels) {}
};

// Item's rows' part of its image's dK, into its own `d_kernel` [kh, kw * C, D].
void RowBlock(const Problem& p, int64_t item, Scratch& s, float* d_kernel) {
  const int64_t blocks = (p.out_height + kRowsPerItem - 1) / kRowsPerItem;
  const int64_t b = item / blocks, first = (item % blocks) * kRowsPerItem;
  const int64_t rows = std::min(kRowsPerItem, p.out_height - first);
  const int64_t row_floats = p.padded_width() * p.channels;
  msjax::CopyPaddedRows(p, p.x, b, first, rows + p.kh - 1, p.padded_width(), s.rows.data());
  const int64_t block = p.kw * p.channels;  // dK's rows for one row of taps
  std::fill_n(d_kernel, p.taps_floats(), 0.0f);
  for (int64_t r = 0; r < rows; ++r) {
    const float* dy_row = p.dy + (b * p.out_height + first + r) * p.out_width * p.out_channels;
    for (int64_t i = 0; i < p.kh; ++i) {
      float* taps = d_kernel + i * block * p.out_channels;
      const float* x = s.rows.data() + (r + i) * row_floats;
      for (int64_t j = 0; j < block; j += kTileRows) {
        for (int64_t d = 0; d < p.out_channels; d += kTileCols) {
          Tile(x + j, 1, p.channels, dy_row + d, p.out_channels, p.out_width, taps + j * p.out_channels + d,
               p.out_channels, /*accumulate=*/true);
        }
      }
    }
  }
}

ffi::Error ConvKernelGradient(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> dy,
                              int64_t kh, int64_t kw, int64_t top, int64_t left,
                              ffi::ResultBuffer<ffi::F32> d_kernel) {
  const std::string name = "msjax_conv_kernel_gradient";
  Problem p;
  if (ffi::Error error = msjax::ReadConvShape(x.dimensions(), dy.dimensions(), kh, kw, top, left, name, "dy", p);
      error.failure()) {
    return error;
  }
  if ((kw * p.channels) % kTileRows != 0 || p.out_channels % kTileCols != 0) {
    return ffi::Error::InvalidArgument(name + ": kw * C_in must be a multiple of 6 and C_out of 16");
  }
  p.x = x.typed_data();
  p.dy = dy.typed_data();
  float* out = d_kernel->typed_data();
  std::fill_n(out, p.batch * p.taps_floats(), 0.0f);
  if (p.batch == 0 || p.out_height == 0 || p.out_width == 0) return ffi::Error::Success();

  // Each item sums into a dK of its own, and these are added in item order:
  // the same sums in the same order whichever thread ran an item, so the
  // gradient is bit-exact from run to run (tests/test_resume.py). Sums per
  // worker differed in the last bit between two runs.
  const int64_t blocks = (p.out_height + kRowsPerItem - 1) / kRowsPerItem;
  std::unique_ptr<float[]> parts(new float[p.batch * blocks * p.taps_floats()]);
  msjax::ParallelFor(pool, p.batch * blocks, [&] {
    return [&p, &parts, scratch = std::make_shared<Scratch>(p)](int64_t item) {
      RowBlock(p, item, *scratch, parts.get() + item * p.taps_floats());
    };
  });
  // dK's layout [kh, kw * C, D] is [kh, kw, C, D].
  for (int64_t b = 0; b < p.batch; ++b) {
    float* image = out + b * p.taps_floats();
    for (int64_t block = 0; block < blocks; ++block) {
      const float* part = parts.get() + (b * blocks + block) * p.taps_floats();
      for (int64_t k = 0; k < p.taps_floats(); ++k) image[k] += part[k];
    }
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(MsjaxConvKernelGradient, ConvKernelGradient,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("kh")
                                  .Attr<int64_t>("kw")
                                  .Attr<int64_t>("top")
                                  .Attr<int64_t>("left")
                                  .Ret<ffi::Buffer<ffi::F32>>());
