// The maps of a stride-1 conv that both conv kernels take: x [..., H, W, C]
// and an output-sized y [..., Ho, Wo, D] (the output, or its gradient),
// channels last, with the conv's zero padding `top` and `left`.
#ifndef MSJAX_KERNELS_CONV_SHAPE_H_
#define MSJAX_KERNELS_CONV_SHAPE_H_

#include <algorithm>
#include <cstdint>
#include <string>

#include "xla/ffi/api/ffi.h"

namespace msjax {

struct ConvShape {
  int64_t batch = 1;  // the product of the leading axes (a vmap's too)
  int64_t height = 0, width = 0, channels = 0;          // x
  int64_t out_height = 0, out_width = 0, out_channels = 0;  // y
  int64_t kh = 0, kw = 0, top = 0, left = 0;
};

// Reads x's and y's dimensions into `shape`; an error naming `target` and
// `y_name` where they do not fit a kh x kw kernel and that padding (bottom
// and right follow from Ho = H + top + bottom - kh + 1, likewise Wo).
inline xla::ffi::Error ReadConvShape(xla::ffi::Span<const int64_t> x, xla::ffi::Span<const int64_t> y, int64_t kh,
                                     int64_t kw, int64_t top, int64_t left, const std::string& target,
                                     const std::string& y_name, ConvShape& shape) {
  const size_t rank = x.size();
  if (rank < 3 || y.size() != rank) {
    return xla::ffi::Error::InvalidArgument(target + ": x and " + y_name + " must be [..., H, W, C] of the same rank");
  }
  shape.batch = 1;
  for (size_t a = 0; a + 3 < rank; ++a) {
    if (x[a] != y[a]) {
      return xla::ffi::Error::InvalidArgument(target + ": x and " + y_name + " differ in a leading axis");
    }
    shape.batch *= x[a];
  }
  shape.height = x[rank - 3], shape.width = x[rank - 2], shape.channels = x[rank - 1];
  shape.out_height = y[rank - 3], shape.out_width = y[rank - 2], shape.out_channels = y[rank - 1];
  shape.kh = kh, shape.kw = kw, shape.top = top, shape.left = left;
  if (kh <= 0 || kw <= 0 || top < 0 || left < 0 || shape.out_height + kh - 1 < shape.height + top ||
      shape.out_width + kw - 1 < shape.width + left) {
    return xla::ffi::Error::InvalidArgument(target + ": " + y_name +
                                            "'s shape does not match x, the kernel and the padding");
  }
  return xla::ffi::Error::Success();
}

// Padded input rows first - top .. first + count - 1 - top of image b, each
// `padded_width` pixels: zeros outside the image, in the left and right
// padding and past it.
inline void CopyPaddedRows(const ConvShape& p, const float* x, int64_t b, int64_t first, int64_t count,
                           int64_t padded_width, float* dst) {
  const int64_t row_floats = padded_width * p.channels;
  const int64_t x0 = std::max<int64_t>(0, -p.left), x1 = std::min(p.width, padded_width - p.left);
  for (int64_t r = 0; r < count; ++r, dst += row_floats) {
    const int64_t y = first + r - p.top;
    std::fill_n(dst, row_floats, 0.0f);
    if (y < 0 || y >= p.height || x1 <= x0) continue;
    std::copy_n(x + ((b * p.height + y) * p.width + x0) * p.channels, (x1 - x0) * p.channels,
                dst + (x0 + p.left) * p.channels);
  }
}

// The binding both forward kernels share (conv_forward_cpu.cc, conv_winograd_cpu.cc):
// the thread pool, x and the (possibly transformed) kernel, the padding `top`
// and `left`, and y.
inline auto ConvForwardBinding() {
  return xla::ffi::Ffi::Bind()
      .Ctx<xla::ffi::ThreadPool>()
      .Arg<xla::ffi::Buffer<xla::ffi::F32>>()
      .Arg<xla::ffi::Buffer<xla::ffi::F32>>()
      .Attr<int64_t>("top")
      .Attr<int64_t>("left")
      .Ret<xla::ffi::Buffer<xla::ffi::F32>>();
}

}  // namespace msjax

#endif  // MSJAX_KERNELS_CONV_SHAPE_H_
