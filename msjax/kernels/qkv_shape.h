// The fused qkv [..., N, 3 * heads * head_dim] that both attention kernels take.
#ifndef MSJAX_KERNELS_QKV_SHAPE_H_
#define MSJAX_KERNELS_QKV_SHAPE_H_

#include <cstdint>
#include <string>

#include "xla/ffi/api/ffi.h"

namespace msjax {

struct QkvShape {
  int64_t batch = 1;  // the product of the leading axes (a vmap's too)
  int64_t tokens = 0, heads = 0, dim = 0;
};

// Reads qkv's dimensions into `shape`; an error naming `target` where they
// are not [..., N, 3 * heads * head_dim] with head_dim a multiple of 16 (the
// register tile's columns).
inline xla::ffi::Error ReadQkvShape(xla::ffi::Span<const int64_t> dims, int64_t heads, const std::string& target,
                                    QkvShape& shape) {
  const size_t rank = dims.size();
  if (rank < 3 || heads <= 0 || dims[rank - 1] % (3 * heads) != 0) {
    return xla::ffi::Error::InvalidArgument(target + ": qkv must be [..., B, N, 3 * heads * head_dim]");
  }
  shape.batch = 1;
  for (size_t i = 0; i + 2 < rank; ++i) shape.batch *= dims[i];
  shape.tokens = dims[rank - 2];
  shape.heads = heads;
  shape.dim = dims[rank - 1] / (3 * heads);
  if (shape.dim % 16 != 0) {
    return xla::ffi::Error::InvalidArgument(target + ": head_dim must be a multiple of 16");
  }
  return xla::ffi::Error::Success();
}

}  // namespace msjax

#endif  // MSJAX_KERNELS_QKV_SHAPE_H_
