"""Resampling by gathers, for the CPU form of the DPT head.

msjax/models/layers.py resamples an axis as a product with its dense
`[out, in]` interpolation matrix, the form accelerators run well. On a CPU
that costs out*in per pixel where the taps are 2 (bilinear): here the
forward is layers.gather_sum and the gradient the transposed resampling by
gathers too (autodiff of a gather gives a scatter-add, which XLA:CPU runs
slowly).
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np

from msjax.models import layers


def _transposed_taps(indices: np.ndarray, weights: np.ndarray, in_size: int):
  """The taps of the transposed resampling: for each input pixel, the output
  pixels that read it and their weights, zero-padded to the largest count."""
  out_idx = np.repeat(np.arange(indices.shape[0]), indices.shape[1])
  in_idx, w = indices.ravel(), weights.ravel()
  order = np.argsort(in_idx, kind="stable")
  counts = np.bincount(in_idx, minlength=in_size)
  rank = np.arange(in_idx.size) - np.repeat(np.cumsum(counts) - counts, counts)
  t_indices = np.zeros((in_size, counts.max()), np.int64)
  t_weights = np.zeros((in_size, counts.max()), np.float32)
  t_indices[in_idx[order], rank] = out_idx[order]
  t_weights[in_idx[order], rank] = w[order]
  return t_indices, t_weights


def resample_axis(x, axis: int, indices: np.ndarray, weights: np.ndarray):
  """layers.resample_axis's values, forward and gradient by gathers."""
  t_indices, t_weights = _transposed_taps(indices, weights, x.shape[axis])

  @jax.custom_vjp
  def resample(x):
    return layers.gather_sum(x, axis, indices, weights)

  def resample_fwd(x):
    return resample(x), None

  def resample_bwd(_, grad):
    return (layers.gather_sum(grad, axis, t_indices, t_weights),)

  resample.defvjp(resample_fwd, resample_bwd)
  return resample(x)


def resize_bilinear(x, size: Sequence[int], align_corners: bool):
  """layers.resize_bilinear (`[B, H, W, C]` -> `[B, *size, C]`) by gathers."""
  (in_h, in_w), (out_h, out_w) = x.shape[1:3], (int(s) for s in size)
  x = resample_axis(x, 1, *layers.linear_taps(in_h, out_h, align_corners, None))
  return resample_axis(x, 2, *layers.linear_taps(in_w, out_w, align_corners, None))
