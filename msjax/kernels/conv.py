"""The JAX side of `conv_forward_cpu.cc` and `conv_kernel_gradient_cpu.cc`:
a stride-1 conv and its kernel gradient on CPU.

`forward(x, kernel, padding)` takes x `[..., H, W, C_in]` and the kernel
`[kh, kw, C_in, C_out]` (float32) and returns `[..., Ho, Wo, C_out]`, what
`lax.conv_general_dilated` returns with that explicit padding.

`kernel_gradient(x, dy, kernel_shape, padding)` takes x `[..., H, W, C_in]`
and the output gradient dy `[..., Ho, Wo, C_out]` (float32) and returns dK
`[kh, kw, C_in, C_out]`, summed over the leading axes: what
msjax/models/conv.py's XLA form returns. The kernel writes each image's dK
and the sum is XLA's, so that in a batch-sharded jit each device runs its
own images and the sum is one all-reduce of dK (msjax/kernels/batched.py).

Each runs only where its `..._supported(...)` says: the caller keeps XLA's
op otherwise.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msjax.kernels import library
from msjax.kernels.batched import batched

ENABLED = True  # read when a program is traced: False keeps XLA's ops for both (an A/B in one process)
FORWARD = True  # the same for the forward kernel alone


def _runs(x, kernel_shape: Sequence[int], padding) -> bool:
  return (jax.default_backend() == "cpu" and x.dtype == jnp.float32 and x.ndim >= 3
          and kernel_shape[-1] % 16 == 0 and min(p for side in padding for p in side) >= 0
          and library.available())


def forward_supported(x, kernel, padding) -> bool:
  """Whether the forward kernel runs: float32 x and kernel, C_out a multiple
  of 16, padding that is not negative, a CPU backend and the library built."""
  return ENABLED and FORWARD and kernel.dtype == jnp.float32 and _runs(x, kernel.shape, padding)


def supported(x, dy, kernel_shape: Sequence[int], padding) -> bool:
  """Whether the kernel gradient runs: float32, kw * C_in a multiple of 6,
  C_out of 16, padding that is not negative, a CPU backend and the library built."""
  kh, kw, c_in, c_out = kernel_shape
  return ENABLED and dy.dtype == jnp.float32 and (kw * c_in) % 6 == 0 and _runs(x, kernel_shape, padding)


def forward(x, kernel, padding):
  """A stride-1 conv with explicit padding ((top, bottom), (left, right)):
  x `[..., H, W, C_in]`, kernel `[kh, kw, C_in, C_out]` -> `[..., Ho, Wo, C_out]`."""
  library.require()
  (top, bottom), (left, right) = ((int(a), int(b)) for a, b in padding)
  kh, kw = kernel.shape[:2]
  out = (x.shape[-3] + top + bottom - kh + 1, x.shape[-2] + left + right - kw + 1)
  if min(out) <= 0:
    raise ValueError(f"conv: x {x.shape} with kernel {kernel.shape} and padding {padding} has no output")
  return _vmappable_forward(out, kernel.shape[-1], top, left)(x, kernel)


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


def _forward_ffi(out, c_out, top, left, x, kernel):
  call = jax.ffi.ffi_call("msjax_conv_forward", jax.ShapeDtypeStruct((*x.shape[:-3], *out, c_out), jnp.float32))
  return call(x, kernel, top=np.int64(top), left=np.int64(left))


@functools.cache
def _vmappable_forward(out, c_out, top, left):
  return batched(functools.partial(_forward_ffi, out, c_out, top, left),
                 "... h w c, i j c d -> ... y x d", core_rank=3, shared=(1,))


@functools.cache
def _vmappable(kh, kw, c_in, c_out, top, left):
  return batched(functools.partial(_ffi, kh, kw, c_in, c_out, top, left),
                 "... h w c, ... y x d -> ... i j c d", core_rank=3)
