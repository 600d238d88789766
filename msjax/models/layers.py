"""Pure array functions shared by the models: torch-compatible resizing and
image normalization.

`jax.image.resize` maps coordinates with half-pixel centres and uses a cubic
kernel with a = -0.5; Depth Anything V2 was trained with PyTorch's
`F.interpolate`, whose bilinear `align_corners=True` mode and bicubic
(a = -0.75, scale-factor coordinate mapping) differ. These functions reproduce
PyTorch exactly. Arrays are channels-last: `[B, H, W, C]`.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# PyTorch's cubic convolution constant (upsample_bicubic2d); JAX uses -0.5.
TORCH_CUBIC_A = -0.75


def normalize_images(images):
  """uint8 RGB `[B, H, W, 3]` -> float32 ImageNet-normalized `[B, H, W, 3]`."""
  x = jnp.asarray(images, jnp.float32) / 255.0
  return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def _source_coords(in_size: int, out_size: int, align_corners: bool,
                   scale_factor: float | None) -> np.ndarray:
  """Source coordinate of each output pixel, as torch computes it (float32)."""
  dst = np.arange(out_size, dtype=np.float32)
  if align_corners:
    scale = np.float32((in_size - 1) / (out_size - 1)) if out_size > 1 else np.float32(0)
    return scale * dst
  # torch uses 1/scale_factor when one is given, not in/out: the two differ
  # when the output size was rounded down (DINOv2's position embeddings).
  scale = np.float32(1.0 / scale_factor if scale_factor else in_size / out_size)
  return scale * (dst + np.float32(0.5)) - np.float32(0.5)


def linear_taps(in_size, out_size, align_corners, scale_factor):
  """Indices `[out, 2]` and weights `[out, 2]` of 1-D linear interpolation."""
  src = _source_coords(in_size, out_size, align_corners, scale_factor)
  if not align_corners:
    src = np.maximum(src, 0)
  i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
  i1 = np.minimum(i0 + 1, in_size - 1)
  t = src - i0
  return np.stack([i0, i1], 1), np.stack([1 - t, t], 1)


def _cubic_taps(in_size, out_size, align_corners, scale_factor):
  """Indices `[out, 4]` and weights `[out, 4]` of 1-D cubic convolution."""
  src = _source_coords(in_size, out_size, align_corners, scale_factor)
  i0 = np.floor(src).astype(np.int64)
  t = (src - i0).astype(np.float32)
  a = np.float32(TORCH_CUBIC_A)

  def near(x):  # |x| <= 1
    return ((a + 2) * x - (a + 3)) * x * x + 1

  def far(x):  # 1 < |x| < 2
    return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

  weights = np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], 1)
  # Out-of-range taps read the border pixel (torch's upsample_get_value_bounded).
  indices = np.clip(i0[:, None] + np.arange(-1, 3)[None], 0, in_size - 1)
  return indices, weights


def gather_sum(x, axis: int, indices, weights):
  """out[..., j, ...] = sum_t weights[j, t] * x[..., indices[j, t], ...]: a
  resampling by its taps `[out, T]` (NumPy constants or traced arrays), as
  gathers."""
  shape = [1] * x.ndim
  shape[axis] = weights.shape[0]
  out = 0
  for t in range(indices.shape[1]):
    w = jnp.asarray(weights[:, t].reshape(shape), x.dtype)
    out = out + jnp.take(x, jnp.asarray(indices[:, t]), axis=axis) * w
  return out


def interpolation_matrix(indices: np.ndarray, weights: np.ndarray, in_size: int) -> np.ndarray:
  """The dense `[out, in]` matrix of a resampling given by its taps `[out, T]`."""
  matrix = np.zeros((indices.shape[0], in_size), np.float32)
  np.add.at(matrix, (np.arange(indices.shape[0])[:, None], indices), weights)
  return matrix


def resample_axis(x, axis: int, indices: np.ndarray, weights: np.ndarray):
  """Resampling along `axis` as a product with its `[out, in]` interpolation
  matrix: one MXU-friendly matmul on TPU and GPU, and its gradient the
  transposed product. HIGHEST precision keeps float32 inputs exact on TPU,
  whose default float32 matmul rounds to bfloat16."""
  matrix = jnp.asarray(interpolation_matrix(indices, weights, x.shape[axis]), x.dtype)
  moved = jnp.moveaxis(x, axis, -1)
  out = jnp.einsum("...i,oi->...o", moved, matrix, precision=jax.lax.Precision.HIGHEST)
  return jnp.moveaxis(out, -1, axis)


def _resize(x, size, taps_fn, align_corners, scale_factor):
  out_h, out_w = (int(s) for s in size)
  in_h, in_w = x.shape[1], x.shape[2]
  sh, sw = (None, None) if scale_factor is None else scale_factor
  x = resample_axis(x, 1, *taps_fn(in_h, out_h, align_corners, sh))
  return resample_axis(x, 2, *taps_fn(in_w, out_w, align_corners, sw))


def resize_bilinear(x, size: Sequence[int], align_corners: bool,
                    scale_factor: Sequence[float] | None = None):
  """`F.interpolate(mode='bilinear')` on `[B, H, W, C]` -> `[B, *size, C]`.

  `scale_factor` (per axis) only changes the coordinate mapping, as in torch
  when `scale_factor=` is passed instead of `size=`; `size` is the output size.
  """
  return _resize(x, size, linear_taps, align_corners, scale_factor)


def resize_bicubic(x, size: Sequence[int], align_corners: bool = False,
                   scale_factor: Sequence[float] | None = None):
  """`F.interpolate(mode='bicubic')` (a = -0.75) on `[B, H, W, C]`."""
  return _resize(x, size, _cubic_taps, align_corners, scale_factor)
