"""A stride-1 convolution with a faster kernel gradient (and forward) on CPU.

XLA:CPU differentiates `lax.conv_general_dilated` with respect to its kernel
as a convolution over `[C, H, W, B]` layouts: the input and the output
gradient are both transposed so that the batch is the minor axis, and that
convolution runs far below the machine's matmul rate (bench/conv_grad.py,
docs/BENCHMARKS.md). For the DPT heads' convs at full resolution it was the
largest part of the train step.

The kernel gradient is a sum of shifted products,

  dK[i, j] = sum_{b, h, w} x_pad[b, h + i, w + j, :]^T dy[b, h, w, :].

With both maps flattened channels-last (dy padded to x's padded width) a
shift by (i, j) is a shift of the flattened row index by i * W_pad + j, so
each tap is a `[rows, C_in]^T [rows, C_out]` matmul over contiguous rows: no
transposes. All taps are one matmul: x stacked over its kh row shifts times
dy stacked over its kw column shifts (`kernel_gradient`). The rows are taken
a cache-sized chunk at a time: over the whole map, the product would read
its operands from memory, and on this machine memory, not arithmetic, was
the limit.

On x86-64 CPUs with AVX2 and FMA, msjax's own kernels replace XLA's ops
where the channels fit their register tile:
- the kernel gradient (msjax/kernels/conv_kernel_gradient_cpu.cc) this form,
  where kw * C_in is a multiple of 6 and C_out of 16;
- the forward and the input gradient (msjax/kernels/conv_forward_cpu.cc,
  or Winograd's form in conv_winograd_cpu.cc for most 3x3 and 3x1 kernels:
  msjax/kernels/conv.py's `winograd_tile`) XLA's convolution, where the
  output has a multiple of 16 channels.
All of the DPT heads' 3x3 convs qualify, where `KernelOptions`
(msjax/kernels/options.py) has them. Elsewhere on CPU (`lax.platform_dependent`)
this form runs for maps of at least `options.min_chunks` chunks per image;
smaller maps and GPUs and TPUs keep XLA's ops.

`Conv` is a drop-in for `flax.linen.Conv` with stride 1: the same parameter
names, shapes and initializers, so checkpoints and the DAv2 converter do
not change. A 1x1 `Conv` is a matmul over channels, which XLA:CPU runs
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

from msjax.kernels import conv as cpu_conv
from msjax.kernels.model import recompute
from msjax.kernels.options import KernelOptions

Padding = tuple[tuple[int, int], tuple[int, int]]
_NHWC = ("NHWC", "HWIO", "NHWC")


def _xla_conv(x, kernel, padding: Padding):
  return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=_NHWC)


def _conv(x, kernel, padding: Padding, options: KernelOptions):
  """The forward and the input gradient: msjax's kernels on CPU where they run
  (msjax/kernels/conv.py's `forward`), XLA's conv elsewhere."""
  if cpu_conv.forward_supported(x, kernel, padding, options):
    return lax.platform_dependent(x, kernel, cpu=lambda x, k: cpu_conv.forward(x, k, padding, options=options),
                                  default=lambda x, k: _xla_conv(x, k, padding))
  return _xla_conv(x, kernel, padding)


def kernel_gradient(x, dy, kernel_shape: Sequence[int], padding: Padding, chunk: int | None = None,
                    chunk_bytes: int = KernelOptions().chunk_bytes):
  """dK `[kh, kw, C_in, C_out]` (float32) of a stride-1 conv, from x
  `[B, H, W, C_in]` and the output gradient dy `[B, Ho, Wo, C_out]`, `chunk`
  flattened rows of each image at a time (default: ~`chunk_bytes` of the stacked x).

  With x padded and flattened channels-last, and dy on the same padded grid,
  a tap (i, j) pairs x's row r + i W_pad + j with dy's row r. Shifting dy by
  j instead, it pairs x's row r + i W_pad with dy's row r - j: so x stacked
  over its kh row shifts `[rows, kh C_in]` times dy stacked over its kw
  shifts `[rows, kw C_out]` is one product whose `[kh C_in, kw C_out]` blocks
  are all kh kw taps: one product with a `[96, 96]` output (3x3, 32
  channels in and out) runs nearer the matmul rate than nine `[32, 32]` ones."""
  kh, kw = kernel_shape[:2]
  b, c, d = x.shape[0], x.shape[-1], dy.shape[-1]
  xp = jnp.pad(x, ((0, 0), *padding, (0, 0)))
  hp, wp = xp.shape[1:3]
  ho, wo = dy.shape[1:3]
  rows = hp * wp  # per image: the batch stays its own axis, so it can stay sharded
  # dy on the padded grid, zeros in the extra rows and columns: their products
  # with whatever a shifted x holds there (the next row) vanish. Its first `n`
  # rows are all that can be nonzero; shifted by up to kw - 1, they span `m`.
  n = rows - (kh - 1) * wp - (kw - 1)
  m = n + kw - 1
  chunk = min(chunk or _chunk_rows(kh * c, chunk_bytes), m)  # a map smaller than a chunk is one chunk
  steps = -(-m // chunk)
  dy_flat = jnp.pad(dy, ((0, 0), (0, hp - ho), (0, wp - wo), (0, 0))).reshape(b, rows, d)
  # Row k of dy_shifted is dy's row k - (kw - 1), zero before the first.
  dy_shifted = jnp.pad(dy_flat[:, :n], ((0, 0), (kw - 1, steps * chunk - n), (0, 0)))
  x_flat = jnp.pad(xp.reshape(b, rows, c), ((0, 0), (0, steps * chunk + (kh - 1) * wp - rows), (0, 0)))
  per_image = (((1,), (1,)), ((0,), (0,)))  # contract rows, batch over images

  def add_chunk(total, step):
    xs = lax.dynamic_slice_in_dim(x_flat, step * chunk, chunk + (kh - 1) * wp, axis=1)
    dys = lax.dynamic_slice_in_dim(dy_shifted, step * chunk, chunk + kw - 1, axis=1)
    x_taps = jnp.concatenate([xs[:, i * wp:i * wp + chunk] for i in range(kh)], axis=-1)
    dy_taps = jnp.concatenate([dys[:, kw - 1 - j:kw - 1 - j + chunk] for j in range(kw)], axis=-1)
    return total + lax.dot_general(x_taps, dy_taps, per_image, preferred_element_type=jnp.float32), None

  total, _ = lax.scan(add_chunk, jnp.zeros((b, kh * c, kw * d), jnp.float32), jnp.arange(steps))
  return total.sum(0).reshape(kh, c, kw, d).transpose(0, 2, 1, 3)


def _chunk_rows(stacked_channels: int, chunk_bytes: int) -> int:
  """Rows per chunk: ~`chunk_bytes` of the stacked x (a power of two, 512-8192 rows)."""
  return int(np.clip(2 ** round(np.log2(chunk_bytes / (4 * stacked_channels))), 512, 8192))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv2d(x, kernel, padding: Padding, in_loop: bool = False, options: KernelOptions = KernelOptions()):
  """Stride-1 conv: x `[B, H, W, C_in]`, kernel `[kh, kw, C_in, C_out]`, explicit
  padding ((top, bottom), (left, right)) -> `[B, Ho, Wo, C_out]`; `options`:
  which kernels run (msjax/kernels/options.py).

  `in_loop`: the conv runs inside a loop body (msjax/kernels/model/output_layers.py).
  There XLA:CPU ran its own kernel gradient much slower than at the top
  level (docs/BENCHMARKS.md), so the chunked one is used for maps of any
  size, the map (a band) as one chunk."""
  return _conv(x, kernel, padding, options)


def _conv2d_fwd(x, kernel, padding, in_loop, options):
  return _conv(x, kernel, padding, options), (x, kernel)


def input_gradient(dy, kernel, padding: Padding, options: KernelOptions = KernelOptions()):
  """dx of a stride-1 conv: dy `[B, Ho, Wo, C_out]` convolved with the flipped,
  transposed kernel. Written out, not taken from autodiff: inside a loop body
  (msjax/kernels/model/output_layers.py) XLA:CPU ran autodiff's form, a reversed
  kernel with swapped feature dimensions, much slower than this."""
  kh, kw = kernel.shape[:2]
  flipped = jnp.flip(kernel, (0, 1)).swapaxes(2, 3)  # [kh, kw, C_out, C_in]
  (top, bottom), (left, right) = padding
  return _conv(dy, flipped, ((kh - 1 - top, kh - 1 - bottom), (kw - 1 - left, kw - 1 - right)), options)


def _conv2d_bwd(padding, in_loop, options, residuals, dy):
  x, kernel = residuals
  dx = input_gradient(dy, kernel, padding, options)
  xla_gradient = lambda x, dy: jax.vjp(lambda k: _xla_conv(x, k, padding), kernel)[1](dy)[0]
  if cpu_conv.supported(x, dy, kernel.shape, padding, options):
    # msjax's kernel (msjax/kernels/conv_kernel_gradient_cpu.cc) at every
    # map size, faster than the XLA form below at the DPT heads' shapes.
    # It reads x as it is, so nothing waits for dy.
    kernel_gradient_cpu = lambda x, dy: cpu_conv.kernel_gradient(x, dy, kernel.shape, padding).astype(kernel.dtype)
    return dx, lax.platform_dependent(x, dy, cpu=kernel_gradient_cpu, default=xla_gradient)
  if not in_loop and x.shape[1] * x.shape[2] < options.min_chunks * _chunk_rows(kernel.shape[0] * x.shape[-1],
                                                                               options.chunk_bytes):
    return dx, xla_gradient(x, dy)  # a small map: XLA's is as fast (bench/conv_grad.py)
  # In a loop body the map is a band (options.band_bytes), taken as one
  # chunk: in chunks, the inner loop of small copies cost more than it saved.
  whole_map = (x.shape[1] + sum(padding[0])) * (x.shape[2] + sum(padding[1]))
  # Only XLA:CPU's kernel gradient is slow; GPUs and TPUs keep their own.
  # x tied to dy: else XLA pads and flattens x during the forward and keeps
  # that copy beside x until the backward (msjax/kernels/model/recompute.py).
  dk = lax.platform_dependent(
      x, dy,
      cpu=lambda x, dy: kernel_gradient(recompute.after(x, dy), dy, kernel.shape, padding,
                                        whole_map if in_loop else None, options.chunk_bytes).astype(kernel.dtype),
      default=xla_gradient)
  return dx, dk


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)
# A jitted function is traced once per argument shapes (and so is its
# gradient), and the DPT heads call the same conv on the same shapes many
# times: two heads, two residual units a block. Inside the caller's jit, XLA
# inlines it: the compiled program is the same (docs/BENCHMARKS.md).
_conv2d_traced_once = jax.jit(conv2d, static_argnums=(2, 3, 4))


def convolve(x, kernel, padding: Padding, options: KernelOptions = KernelOptions()):
  """What `Conv` computes: `conv2d`, or for an unpadded 1x1 kernel a matmul
  over channels (faster on XLA:CPU, forward and gradients)."""
  if kernel.shape[:2] == (1, 1) and padding == ((0, 0), (0, 0)):
    return jnp.einsum("bhwc,cd->bhwd", x, kernel[0, 0])
  return _conv2d_traced_once(x, kernel, padding, False, options)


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
  options: KernelOptions = KernelOptions()

  @nn.compact
  def __call__(self, x):  # [B, H, W, C_in] -> [B, Ho, Wo, features]
    kernel, bias = _parameters(self, self.kernel_size, x.shape[-1], self.features, self.use_bias)
    x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
    padding = tuple(tuple(int(p) for p in side) for side in self.padding)
    y = convolve(x, kernel, padding, self.options)
    return y if bias is None else y + bias


class ConvWeights(nn.Module):
  """A `Conv`'s parameters without the convolution, for a caller that
  convolves them itself (msjax/kernels/model/output_layers.py): the same names,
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
