"""The JAX side of `conv_forward_cpu.cc`, `conv_winograd_cpu.cc` and
`conv_kernel_gradient_cpu.cc`: a stride-1 conv and its kernel gradient on CPU,
the Winograd conv with its bias, ReLUs and a residual (`fused_forward`), and
a DPT output stage in one pass (`upsample_output`).

`forward(x, kernel, padding)` takes x `[..., H, W, C_in]` and the kernel
`[kh, kw, C_in, C_out]` (float32) and returns `[..., Ho, Wo, C_out]`, what
`lax.conv_general_dilated` returns with that explicit padding. A 3x3
(or 3x1) conv runs by Winograd's F(m x m, 3 x 3) (or F(m, 3)) where
`winograd_tile` says (4x or 2.25x fewer multiplies; 2x for 3x1 at m = 4; float32
rounding ~10x the direct conv's at m = 4, ~5e-6 of the output's largest
value), any other the direct kernel.

`kernel_gradient(x, dy, kernel_shape, padding)` takes x `[..., H, W, C_in]`
and the output gradient dy `[..., Ho, Wo, C_out]` (float32) and returns dK
`[kh, kw, C_in, C_out]`, summed over the leading axes: what
msjax/kernels/model/conv.py's XLA form returns. The kernel writes each image's dK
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
from msjax.kernels.options import KernelOptions

# G of F(m x m, 3 x 3), the kernel's transform U = G K G^T (its B^T and A^T
# are in conv_winograd_cpu.cc), on the same points.
_WINOGRAD_G = {
    2: np.array([[1, 0, 0], [1 / 2, 1 / 2, 1 / 2], [1 / 2, -1 / 2, 1 / 2], [0, 0, 1]]),
    4: np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
                 [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]]),
}


def _runs(x, kernel_shape: Sequence[int], padding) -> bool:
  return (jax.default_backend() == "cpu" and x.dtype == jnp.float32 and x.ndim >= 3
          and kernel_shape[-1] % 16 == 0 and min(p for side in padding for p in side) >= 0
          and library.available())


def forward_supported(x, kernel, padding, options: KernelOptions = KernelOptions()) -> bool:
  """Whether the forward kernel runs: `options.conv_forward`, float32 x and
  kernel, C_out a multiple of 16, padding that is not negative, a CPU
  backend and the library built."""
  return options.conv_forward and kernel.dtype == jnp.float32 and _runs(x, kernel.shape, padding)


def winograd_supported(x, kernel, padding, options: KernelOptions = KernelOptions()) -> bool:
  """Whether the Winograd kernel can run: where the forward kernel runs, for
  a 3x3 or 3x1 kernel with C_in a multiple of 8."""
  return (kernel.shape[:2] in ((3, 3), (3, 1)) and kernel.shape[2] % 8 == 0
          and forward_supported(x, kernel, padding, options))


def winograd_tile(x, kernel, padding, options: KernelOptions = KernelOptions()) -> int:
  """The output tile m of the Winograd form F(m x m, 3 x 3) that `forward`
  runs by default, or 0 for the direct kernel: Winograd where it can run and
  `options.winograd`, with at most `options.winograd_max_channels` input
  channels; m = 4 for a 3x1 kernel (tiles of m rows by 1 column, F(m, 3)
  down the rows) and for a 3x3 one with outputs at least
  `options.winograd_wide` wide, else 2.

  Why (the timings are bench/conv_winograd.py's, in docs/BENCHMARKS.md):
  both tiles beat the direct kernel on the heads' large maps, m = 4 the
  more; the transformed kernel (590 KB for 64 to 64 channels at m = 4,
  262 KB at m = 2) is read again for each row of tiles, which costs more
  than it saves where the map is narrow or, with many input channels
  (layer4_rn's 384: 3.5 MB transformed), where it leaves the cache.
  """
  if not (options.winograd and kernel.shape[2] <= options.winograd_max_channels
          and winograd_supported(x, kernel, padding, options)):
    return 0
  out_width = x.shape[-2] + sum(padding[1]) - kernel.shape[1] + 1
  return 4 if kernel.shape[1] == 1 or out_width >= options.winograd_wide else 2


def winograd_kernel(kernel, tile: int):
  """U = G K G^T `[n, n, C_in, C_out]` (n = tile + 2) of a 3x3 kernel `[3, 3,
  C_in, C_out]`, or G K `[n, 1, C_in, C_out]` of a 3x1 one."""
  g = jnp.asarray(_WINOGRAD_G[tile], kernel.dtype)
  if kernel.shape[1] == 1:
    return jnp.einsum("ai,ijcd->ajcd", g, kernel, precision=jax.lax.Precision.HIGHEST)
  return jnp.einsum("ai,ijcd,bj->abcd", g, kernel, g, precision=jax.lax.Precision.HIGHEST)


def supported(x, dy, kernel_shape: Sequence[int], padding, options: KernelOptions = KernelOptions()) -> bool:
  """Whether the kernel gradient runs: `options.conv_kernel_gradient`,
  float32, kw * C_in a multiple of 6, C_out of 16, padding that is not
  negative, a CPU backend and the library built."""
  kh, kw, c_in, c_out = kernel_shape
  return options.conv_kernel_gradient and dy.dtype == jnp.float32 and (kw * c_in) % 6 == 0 and _runs(x, kernel_shape, padding)


def forward(x, kernel, padding, tile: int | None = None, options: KernelOptions = KernelOptions()):
  """A stride-1 conv with explicit padding ((top, bottom), (left, right)):
  x `[..., H, W, C_in]`, kernel `[kh, kw, C_in, C_out]` -> `[..., Ho, Wo, C_out]`.

  `tile`: the Winograd kernel with m x m output tiles (2 or 4), or 0 for the
  direct kernel; None (the default) takes `winograd_tile`'s choice for `options`."""
  library.require()
  (top, bottom), (left, right) = ((int(a), int(b)) for a, b in padding)
  kh, kw = kernel.shape[:2]
  out = (x.shape[-3] + top + bottom - kh + 1, x.shape[-2] + left + right - kw + 1)
  if min(out) <= 0:
    raise ValueError(f"conv: x {x.shape} with kernel {kernel.shape} and padding {padding} has no output")
  tile = winograd_tile(x, kernel, padding, options) if tile is None else tile
  if tile:
    if tile not in _WINOGRAD_G or not winograd_supported(x, kernel, padding, options):
      raise ValueError(f"conv: no Winograd form with {tile}x{tile} tiles for x {x.shape}, kernel {kernel.shape}: "
                       "it takes 2 or 4, a 3x3 or 3x1 float32 kernel, C_in a multiple of 8 and C_out of 16")
    # The kernel's transform is plain JAX: under a vmap over kernels it is batched with them.
    return _vmappable_forward(out, kernel.shape[-1], top, left, "msjax_conv_winograd")(
        x, winograd_kernel(kernel, tile))
  return _vmappable_forward(out, kernel.shape[-1], top, left)(x, kernel)


def fused_supported(x, kernel, padding, options: KernelOptions = KernelOptions()) -> bool:
  """Whether `fused_forward` runs: `options.fused_residual_unit`, where
  `forward` would run the Winograd form."""
  return options.fused_residual_unit and winograd_tile(x, kernel, padding, options) > 0


def fused_forward(x, kernel, padding, bias, residual=None, relu_input: bool = False, relu_output: bool = False,
                  options: KernelOptions = KernelOptions()):
  """act(conv(x') + bias (+ residual)) in one pass: `forward`'s Winograd conv
  of x' = max(x, 0) if `relu_input` else x, the bias `[C_out]` and the
  residual (y's shape) added and a ReLU applied (if `relu_output`) as each
  value is stored. Where `fused_supported`."""
  library.require()
  if not fused_supported(x, kernel, padding, options):
    raise ValueError(f"conv: no fused Winograd form for x {x.shape}, kernel {kernel.shape}, padding {padding}")
  (top, bottom), (left, right) = ((int(a), int(b)) for a, b in padding)
  out = (x.shape[-3] + top + bottom - 2, x.shape[-2] + left + right - kernel.shape[1] + 1)
  u = winograd_kernel(kernel, winograd_tile(x, kernel, padding, options))
  call = _vmappable_fused(out, kernel.shape[-1], top, left, bool(relu_input), bool(relu_output), residual is not None)
  return call(x, u, bias) if residual is None else call(x, u, bias, residual)


def upsample_output_supported(x, kernel, bias, out_kernel=None, options: KernelOptions = KernelOptions()) -> bool:
  """Whether `upsample_output` runs: `options.fused_output_stage`, float32, a
  `[3, kw, C, D]` kernel with C a multiple of 8 and at most
  `options.winograd_max_channels`, D 8, 16, 32, 64 or 128 and kw D a
  multiple of 16, on a CPU backend with the library built."""
  _, kw, c, d = kernel.shape
  weights = (kernel, bias) if out_kernel is None else (kernel, bias, out_kernel)
  return (options.fused_output_stage and kernel.shape[0] == 3 and c % 8 == 0 and c <= options.winograd_max_channels
          and (kw * d) % 16 == 0 and d in (8, 16, 32, 64, 128) and all(a.dtype == jnp.float32 for a in weights)
          and _runs(x, (3, 1, c, kw * d), ((0, 0), (0, 0))))


def upsample_output(x, rows, kernel, taps, bias, outputs, relu: bool):
  """A stage of a DPT head's output layers on a band of rows, in one pass:
  x `[..., h, w, C]` -> `[..., R, W, n]` (or `[..., R, W, D]`):

    act(upsample_columns(conv3x3(upsample_rows(x))) + bias) @ out_kernel + out_bias

  `rows` (indices, weights `[R + 2, 2]`, into x's h rows) interpolate the
  conv's R + 2 input rows (its halo rows included, zero weights for its
  zero padding); None: x holds them (h = R + 2). The 3x3 kernel `[3, kw, C,
  D]`, its column padding and the bilinear column upsample are given by
  `taps` (indices, weights `[W, T]` from msjax/kernels/model/output_layers.py's
  `conv_column_taps`: into the conv of the w columns with its kw column taps
  stacked as channels); act is a ReLU if `relu`. `outputs` (out_kernel `[D,
  n]`, out_bias `[n]`): the 1x1 conv after the last stage; None for a stage
  before it. The conv runs by F(4, 3) down the rows (`winograd_kernel`);
  only the output is written."""
  library.require()
  kh, kw, c, d = kernel.shape
  if rows is None:
    count = x.shape[-3]
    rows = (np.repeat(np.arange(count, dtype=np.int32)[:, None], 2, 1), np.array([[1, 0]] * count, np.float32))
  row_indices, row_weights = jnp.asarray(rows[0], jnp.int32), jnp.asarray(rows[1], jnp.float32)
  if row_indices.shape[0] < 3:
    raise ValueError(f"upsample_output: {row_indices.shape[0]} conv input rows give no output row")
  stacked = jnp.transpose(kernel, (0, 2, 1, 3)).reshape(kh, 1, c, kw * d)  # [i, 1, c, (j, d)]
  indices, weights = (np.asarray(t) for t in taps)
  out_kernel, out_bias = (jnp.zeros((d, 0), jnp.float32), jnp.zeros((0,), jnp.float32)) if outputs is None else outputs
  out_shape = (row_indices.shape[0] - 2, indices.shape[0], out_kernel.shape[-1] or d)
  return _vmappable_upsample_output(out_shape, bool(relu), outputs is not None)(
      x, row_indices, row_weights, winograd_kernel(stacked, 4), jnp.asarray(indices, jnp.int32),
      jnp.asarray(weights, jnp.float32), bias, out_kernel.T, out_bias)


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


def _forward_ffi(out, c_out, top, left, target, x, kernel):
  call = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct((*x.shape[:-3], *out, c_out), jnp.float32))
  return call(x, kernel, top=np.int64(top), left=np.int64(left))


@functools.cache
def _vmappable_forward(out, c_out, top, left, target="msjax_conv_forward"):
  return batched(functools.partial(_forward_ffi, out, c_out, top, left, target),
                 "... h w c, i j c d -> ... y x d", core_rank=3, shared=(1,))


def _fused_ffi(out, c_out, top, left, relu_input, relu_output, x, u, bias, *residual):
  call = jax.ffi.ffi_call("msjax_conv_winograd_fused", jax.ShapeDtypeStruct((*x.shape[:-3], *out, c_out), jnp.float32))
  return call(x, u, bias, *residual, top=np.int64(top), left=np.int64(left), relu_input=relu_input,
              relu_output=relu_output)


@functools.cache
def _vmappable_fused(out, c_out, top, left, relu_input, relu_output, with_residual):
  rule = "... h w c, i j c d, d" + (", ... y x d" if with_residual else "") + " -> ... y x d"
  return batched(functools.partial(_fused_ffi, out, c_out, top, left, relu_input, relu_output), rule,
                 core_rank=3, shared=(1, 2))


def _upsample_output_ffi(out, relu, x, *args):
  call = jax.ffi.ffi_call("msjax_conv_upsample_output", jax.ShapeDtypeStruct((*x.shape[:-3], *out), jnp.float32))
  return call(x, *args, relu=relu)


@functools.cache
def _vmappable_upsample_output(out, relu, project):
  rule = "... h w c, g t, g t, a j c e, q s, q s, d, n d, n -> ... y q " + ("n" if project else "d")
  return batched(functools.partial(_upsample_output_ffi, out, relu), rule, core_rank=3, shared=tuple(range(1, 9)))


@functools.cache
def _vmappable(kh, kw, c_in, c_out, top, left):
  return batched(functools.partial(_ffi, kh, kw, c_in, c_out, top, left),
                 "... h w c, ... y x d -> ... i j c d", core_rank=3)
