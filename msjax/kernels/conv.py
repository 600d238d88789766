"""The JAX side of `conv_kernel_gradient_cpu.cc`: a stride-1 conv's kernel
gradient on CPU.

`kernel_gradient(x, dy, kernel_shape, padding)` takes x `[..., H, W, C_in]`
and the output gradient dy `[..., Ho, Wo, C_out]` (float32) and returns dK
`[kh, kw, C_in, C_out]`, summed over the leading axes: what
msjax/models/conv.py's XLA form returns. The kernel writes each image's dK
and the sum is XLA's, so that in a batch-sharded jit each device runs its
own images and the sum is one all-reduce of dK (msjax/kernels/batched.py).
Only where `supported(...)`: the caller keeps XLA's form otherwise.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msjax.kernels import library
from msjax.kernels.batched import batched

ENABLED = True  # read when a program is traced: False keeps XLA's form (an A/B in one process)


def supported(x, dy, kernel_shape: Sequence[int], padding) -> bool:
  """Whether the kernel runs: float32, kw * C_in a multiple of 6, C_out of
  16, padding that is not negative, a CPU backend and the library built."""
  kh, kw, c_in, c_out = kernel_shape
  return (ENABLED and jax.default_backend() == "cpu" and x.dtype == jnp.float32 and dy.dtype == jnp.float32
          and x.ndim >= 3 and (kw * c_in) % 6 == 0 and c_out % 16 == 0
          and min(p for side in padding for p in side) >= 0 and library.available())


def kernel_gradient(x, dy, kernel_shape: Sequence[int], padding):
  """dK `[kh, kw, C_in, C_out]` float32 of a stride-1 conv with explicit
  padding ((top, bottom), (left, right))."""
  library.require()
  kh, kw, c_in, c_out = (int(n) for n in kernel_shape)
  (top, bottom), (left, right) = padding
  per_image = _vmappable(kh, kw, c_in, c_out, int(top), int(left))(x, dy)
  return per_image.reshape(-1, kh, kw, c_in, c_out).sum(0)


def _ffi(kh, kw, c_in, c_out, top, left, x, dy):
  call = jax.ffi.ffi_call("msjax_conv_kernel_gradient",
                          jax.ShapeDtypeStruct((*x.shape[:-3], kh, kw, c_in, c_out), jnp.float32))
  return call(x, dy, kh=np.int64(kh), kw=np.int64(kw), top=np.int64(top), left=np.int64(left))


@functools.cache
def _vmappable(kh, kw, c_in, c_out, top, left):
  return batched(functools.partial(_ffi, kh, kw, c_in, c_out, top, left),
                 "... h w c, ... y x d -> ... i j c d", core_rank=3)
