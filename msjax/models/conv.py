"""A stride-1 convolution with a faster kernel gradient on CPU.

XLA:CPU differentiates `lax.conv_general_dilated` with respect to its kernel
as a convolution over `[C, H, W, B]` layouts: the input and the output
gradient are both transposed so that the batch is the minor axis, and that
convolution runs at ~15 GFLOP/s (bench/conv_grad.py). For the DPT heads'
convs at full resolution it was the largest part of the train step.

The kernel gradient is a sum of shifted products,

  dK[i, j] = sum_{b, h, w} x_pad[b, h + i, w + j, :]^T dy[b, h, w, :].

With both maps flattened channels-last (dy padded to x's padded width) a
shift by (i, j) is a shift of the flattened row index by i * W_pad + j, so
each tap is a `[rows, C_in]^T [rows, C_out]` matmul over contiguous rows: no
transposes. The rows are taken a cache-sized chunk at a time, all taps per
chunk: over the whole map, each tap would read all of x from memory, and on
this machine memory, not arithmetic, was the limit. The forward and the
input gradient stay XLA's: they run at the forward's speed.

Only on CPU (`lax.platform_dependent`), and only for maps of at least
`MIN_CHUNKS` chunks per image; elsewhere the kernel gradient is XLA's.

`Conv` is a drop-in for `flax.linen.Conv` with stride 1: the same parameter
names, shapes and initializers, so checkpoints and the DAv2 converter do
not change. A 1x1 `Conv` is a matmul over channels, which XLA:CPU runs 2-5x
faster than the same convolution, forward and backward.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from msjax.models import recompute

CHUNK_BYTES = 512 * 1024  # one chunk of x per kernel-gradient step: fits in L2 with its dy
MIN_CHUNKS = 4  # smaller maps (per image) keep XLA's kernel gradient
Padding = tuple[tuple[int, int], tuple[int, int]]
_NHWC = ("NHWC", "HWIO", "NHWC")


def _conv(x, kernel, padding: Padding):
  return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=_NHWC)


def kernel_gradient(x, dy, kernel_shape: Sequence[int], padding: Padding, chunk: int | None = None):
  """dK `[kh, kw, C_in, C_out]` (float32) of a stride-1 conv, from x
  `[B, H, W, C_in]` and the output gradient dy `[B, Ho, Wo, C_out]`, `chunk`
  flattened rows of each image at a time (default: ~512 KB of x)."""
  kh, kw = kernel_shape[:2]
  b, c, d = x.shape[0], x.shape[-1], dy.shape[-1]
  xp = jnp.pad(x, ((0, 0), *padding, (0, 0)))
  hp, wp = xp.shape[1:3]
  ho, wo = dy.shape[1:3]
  rows = hp * wp  # per image: the batch stays its own axis, so it can stay sharded
  shifts = [i * wp + j for i in range(kh) for j in range(kw)]
  # dy on the padded grid, zeros in the extra rows and columns: their products
  # with whatever a shifted x holds there (the next row) vanish. Its last
  # nonzero row is `rows - 1 - largest shift`, so its first `n` rows meet
  # every shifted x without reading past the end.
  n = rows - shifts[-1]
  chunk = min(chunk or _chunk_rows(c), n)  # a map smaller than a chunk is one chunk
  steps = -(-n // chunk)
  dy_flat = jnp.pad(dy, ((0, 0), (0, hp - ho), (0, wp - wo), (0, 0))).reshape(b, rows, d)
  dy_flat = jnp.pad(dy_flat[:, :n], ((0, 0), (0, steps * chunk - n), (0, 0)))
  x_flat = jnp.pad(xp.reshape(b, rows, c), ((0, 0), (0, steps * chunk + shifts[-1] - rows), (0, 0)))
  per_image = (((1,), (1,)), ((0,), (0,)))  # contract rows, batch over images

  def add_chunk(total, step):
    xs = lax.dynamic_slice_in_dim(x_flat, step * chunk, chunk + shifts[-1], axis=1)
    dys = lax.dynamic_slice_in_dim(dy_flat, step * chunk, chunk, axis=1)
    taps = [lax.dot_general(xs[:, s:s + chunk], dys, per_image, preferred_element_type=jnp.float32)
            for s in shifts]
    return total + jnp.stack(taps, axis=1), None

  total, _ = lax.scan(add_chunk, jnp.zeros((b, kh * kw, c, d), jnp.float32), jnp.arange(steps))
  return total.sum(0).reshape(kh, kw, c, d)


def _chunk_rows(channels: int) -> int:
  """Rows per chunk: ~512 KB of x (a power of two, 512-8192 rows)."""
  return int(np.clip(2 ** round(np.log2(CHUNK_BYTES / (4 * channels))), 512, 8192))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x, kernel, padding: Padding, in_loop: bool = False):
  """Stride-1 conv: x `[B, H, W, C_in]`, kernel `[kh, kw, C_in, C_out]`, explicit
  padding ((top, bottom), (left, right)) -> `[B, Ho, Wo, C_out]`.

  `in_loop`: the conv runs inside a loop body (msjax/models/output_layers.py).
  There XLA:CPU ran its own kernel gradient 40-100x slower than at the top
  level (bench numbers in docs/BENCHMARKS.md), so the chunked one is used
  for maps of any size."""
  return _conv(x, kernel, padding)


def _conv2d_fwd(x, kernel, padding, in_loop):
  return _conv(x, kernel, padding), (x, kernel)


def input_gradient(dy, kernel, padding: Padding):
  """dx of a stride-1 conv: dy `[B, Ho, Wo, C_out]` convolved with the flipped,
  transposed kernel. Written out, not taken from autodiff: inside a loop body
  (msjax/models/output_layers.py) XLA:CPU ran autodiff's form, a reversed
  kernel with swapped feature dimensions, ~40x slower than this."""
  kh, kw = kernel.shape[:2]
  flipped = jnp.flip(kernel, (0, 1)).swapaxes(2, 3)  # [kh, kw, C_out, C_in]
  (top, bottom), (left, right) = padding
  return _conv(dy, flipped, ((kh - 1 - top, kh - 1 - bottom), (kw - 1 - left, kw - 1 - right)))


def _conv2d_bwd(padding, in_loop, residuals, dy):
  x, kernel = residuals
  dx = input_gradient(dy, kernel, padding)
  xla_gradient = lambda x, dy: jax.vjp(lambda k: _conv(x, k, padding), kernel)[1](dy)[0]
  if not in_loop and x.shape[1] * x.shape[2] < MIN_CHUNKS * _chunk_rows(x.shape[-1]):
    return dx, xla_gradient(x, dy)  # a small map: XLA's is as fast (bench/conv_grad.py)
  # Only XLA:CPU's kernel gradient is slow; GPUs and TPUs keep their own.
  # x tied to dy: else XLA pads and flattens x during the forward and keeps
  # that copy beside x until the backward (msjax/models/recompute.py).
  dk = lax.platform_dependent(
      x, dy,
      cpu=lambda x, dy: kernel_gradient(recompute.after(x, dy), dy, kernel.shape, padding).astype(kernel.dtype),
      default=xla_gradient)
  return dx, dk


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def convolve(x, kernel, padding: Padding):
  """What `Conv` computes: `conv2d`, or for an unpadded 1x1 kernel a matmul
  over channels (2-5x faster on XLA:CPU, forward and gradients)."""
  if kernel.shape[:2] == (1, 1) and padding == ((0, 0), (0, 0)):
    return jnp.einsum("bhwc,cd->bhwd", x, kernel[0, 0])
  return conv2d(x, kernel, padding)


def _parameters(module: nn.Module, kernel_size, in_channels: int, features: int, use_bias: bool):
  """nn.Conv's parameters, made in `module`: kernel `[kh, kw, C_in, features]`, bias or None."""
  kernel = module.param("kernel", nn.initializers.lecun_normal(),
                        (*kernel_size, in_channels, features), jnp.float32)
  bias = module.param("bias", nn.initializers.zeros, (features,), jnp.float32) if use_bias else None
  return kernel, bias


class Conv(nn.Module):
  """`nn.Conv(features, kernel_size, padding=...)` with stride 1 and explicit padding."""
  features: int
  kernel_size: tuple[int, int]
  padding: Padding = ((0, 0), (0, 0))
  use_bias: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):  # [B, H, W, C_in] -> [B, Ho, Wo, features]
    kernel, bias = _parameters(self, self.kernel_size, x.shape[-1], self.features, self.use_bias)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    padding = tuple(tuple(int(p) for p in side) for side in self.padding)
    y = convolve(x, kernel, padding)
    return y if bias is None else y + bias


class ConvWeights(nn.Module):
  """A `Conv`'s parameters without the convolution, for a caller that
  convolves them itself (msjax/models/output_layers.py): the same names,
  shapes and initializers. `__call__(in_channels)` -> (kernel, bias)."""
  features: int
  kernel_size: tuple[int, int]

  @nn.compact
  def __call__(self, in_channels: int):
    return _parameters(self, self.kernel_size, in_channels, self.features, use_bias=True)


class BlockTransposedConv(nn.Module):
  """`nn.ConvTranspose(features, (s, s), strides=(s, s), padding="VALID",
  transpose_kernel=True)`, torch's ConvTranspose2d with the stride equal to
  the kernel, as one matmul: each input pixel writes its own s x s block of
  the output. XLA:CPU ran the transposed conv as a conv over the
  zero-dilated input, s^2 times the arithmetic (the DPT heads' 4x and 2x
  resize layers). The same parameters, initializers and values."""
  features: int
  factor: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):  # [B, h, w, C] -> [B, s h, s w, features]
    s = self.factor
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (s, s, self.features, x.shape[-1]),
                        jnp.float32)
    bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    b, h, w, _ = x.shape
    blocks = jnp.einsum("bijc,pqoc->bipjqo", x, kernel)  # output pixel (s i + p, s j + q)
    return blocks.reshape(b, s * h, s * w, self.features) + bias
