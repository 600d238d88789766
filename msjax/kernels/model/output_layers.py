"""A DPT head's last two resolutions, computed a band of rows at a time.

DAv2's head ends with two upsample-then-conv stages: refinenet1's output is
upsampled 2x (bilinear, align_corners; `[B, 296, 296, 64]` for a 518x518
image) and goes through `output_conv1` (3x3, to 32 channels); that is
upsampled to the image's resolution and goes through `output_conv2` (3x3
to 32 channels, ReLU, 1x1 to the depth logit) and a near head's 1x1 mask
conv. Over the whole map each of those tensors is 45-69 MB at batch 2, and
the train step held ~8 at each resolution at once: both heads at the start
of their backward (the live ranges behind bench/step_memory.py).

Here the output is computed a band of rows at a time. A band reads only the
rows of the input that its rows, and each conv's one-row halo, interpolate
from. Under a gradient only the input and the weights are saved: the
backward recomputes each band and differentiates it before it goes on to
the next, so at most one band's tensors are live, and inference holds no
more either. The recomputation sits in a loop body, where XLA's scheduler
cannot move it into the forward (msjax/kernels/model/recompute.py).

A band's row interpolation is its rows of the `[H, h]` interpolation
matrix, whose zero rows above and below the image are the next conv's zero
padding: in the forward as their two taps a row (`row_taps`), in the
backward as a matmul. Its column interpolation is resample.resample_axis (gathers).

The forward upsamples a band's columns after the conv, not before: the
conv's column taps j and its channel mixing commute with the (linear,
per-channel) column interpolation `up`,

  out[:, q] = sum_j up(x)[:, q + j - 1] K[:, j] = sum_j up(x K[:, j])[:, q + j - 1],

so a conv with kernel `[3, 1, C, 3 D]` (K's column taps stacked as output
channels) runs on the w input columns, and one resampling of 6 taps (2
interpolation taps for each of the 3 column taps, `conv_column_taps`)
upsamples and sums. That is w / W of the conv's FLOPs: 0.5 and 0.57 at
the two stages of a DPT head, 3.8 of a ViT-S head's 22 GFLOP at 518x518.
On CPU each conv-first stage is one kernel, its row interpolation
included, and so is the 1x1 conv after the last (msjax/kernels/conv.py's
`upsample_output`): the interpolated rows, the conv's 3 D channels on the
w columns and the upsampled D channels on the W columns stay in the
worker's cache, and only the stage's output is written. Unfused, XLA wrote
and read each of them again (18-45 MB a band at batch 8).
The backward recomputes and differentiates the upsample-then-conv form: its
3x3 kernel gradient has msjax's CPU kernel, the [3, 1] conv's does not (kw
C_in is not a multiple of 6), and autodiff of the conv-first form was
slower, as was a custom VJP that recomputed conv first and took the
upsample-then-conv's gradients (docs/BENCHMARKS.md).

Band size, kernels and an unrolled loop for XLA's cost analysis are
`KernelOptions` fields (msjax/kernels/options.py).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from msjax.kernels import conv as cpu_conv
from msjax.models import layers
from msjax.kernels.model import conv, resample
from msjax.kernels.options import KernelOptions


class Stage(NamedTuple):
  """Upsample (bilinear, align_corners) to `size`, a 3x3 conv (padding 1), ReLU if `relu`."""
  size: tuple[int, int]
  relu: bool


class Windows(NamedTuple):
  """Per band k, `interpolation[k]` `[rows + 2, span]` maps the input rows
  `starts[k] .. starts[k] + span` onto the conv's input rows
  `out_starts[k] - 1 .. out_starts[k] + rows` (zero outside the image)."""
  interpolation: np.ndarray  # [bands, rows + 2, span] float32
  starts: np.ndarray  # [bands] int32


def interpolation_windows(in_rows: int, out_rows: int, out_starts: np.ndarray, rows: int) -> Windows:
  """The row windows of one stage, for bands of `rows` conv output rows from `out_starts`."""
  indices, weights = layers.linear_taps(in_rows, out_rows, True, None)
  # Row i + 1 holds upsampled row i: row 0 and the rows past the image are
  # the conv's zero padding (and the last band's rows past the image, cut off).
  matrix = np.zeros((max(out_rows, int(out_starts[-1]) + rows) + 2, in_rows), np.float32)
  np.add.at(matrix, (1 + np.arange(out_rows)[:, None], indices), weights)
  windows = [matrix[s:s + rows + 2] for s in out_starts]
  read = [np.flatnonzero(window.any(0)) for window in windows]
  span = max(r[-1] - r[0] + 1 for r in read)
  starts = np.array([min(r[0], in_rows - span) for r in read], np.int32)
  return Windows(np.stack([w[:, s:s + span] for w, s in zip(windows, starts)]), starts)


def plan(in_rows: int, stages: Sequence[Stage], row_bytes: int, band_bytes: int):
  """Bands of about `band_bytes` of the last stage (`row_bytes` per upsampled
  row of one image): (rows per band, one Windows per stage, first to last)."""
  out_rows = stages[-1].size[0]
  count = int(np.clip(-(-out_rows * row_bytes // band_bytes), 1, out_rows))
  rows = -(-out_rows // count)
  out_starts = np.arange(-(-out_rows // rows), dtype=np.int32) * rows
  sizes = [in_rows] + [s.size[0] for s in stages]
  windows, band_rows = [], rows
  for k in reversed(range(len(stages))):  # each stage's input rows are the previous stage's output
    w = interpolation_windows(sizes[k], sizes[k + 1], out_starts, band_rows)
    windows.insert(0, w)
    out_starts, band_rows = w.starts, w.interpolation.shape[-1]
  return rows, windows


def conv_column_taps(in_size: int, out_size: int, kernel_width: int = 3):
  """Taps (indices `[out, 2 kw]`, weights `[out, 2 kw]`) of the resampling
  that turns a conv's output on the `in_size` columns, its kw column taps
  as channel blocks (a `[.., in_size * kw, D]` map, index column * kw + j),
  into the conv of the upsampled map (align_corners; `kernel_width // 2`
  zero columns of padding on the left, the rest on the right)."""
  indices, weights = layers.linear_taps(in_size, out_size, True, None)
  q = np.arange(out_size)
  tap_indices, tap_weights = [], []
  for j in range(kernel_width):
    p = q + j - kernel_width // 2  # the upsampled column that tap j reads
    inside = ((p >= 0) & (p < out_size))[:, None]
    p = np.clip(p, 0, out_size - 1)
    tap_indices.append(indices[p] * kernel_width + j)
    tap_weights.append(np.where(inside, weights[p], 0))
  return np.concatenate(tap_indices, 1), np.concatenate(tap_weights, 1).astype(np.float32)


def _conv_then_upsample_columns(x_rows, kernel, taps, options: KernelOptions):
  """`[B, rows + 2, w, C]` -> `[B, rows, W, D]`: the 3x3 conv (column padding 1)
  of the column-upsampled map, as a `[3, 1, C, 3 D]` conv on the w columns
  and the 6-tap resampling of `conv_column_taps`."""
  kh, kw, c, d = kernel.shape
  stacked = jnp.transpose(kernel, (0, 2, 1, 3)).reshape(kh, 1, c, kw * d)  # [i, 1, c, (j, d)]
  y = conv.conv2d(x_rows, stacked, ((0, 0), (0, 0)), True, options)  # [B, rows, w, kw D], in the bands' loop
  y = y.reshape(*y.shape[:2], y.shape[2] * kw, d)
  return resample.resample_axis(y, 2, *taps)


def row_taps(interpolation: np.ndarray):
  """Dense row windows `[..., r, span]`, at most 2 taps a row, as indices and
  weights `[..., r, 2]` (a row with fewer has zero weights)."""
  nonzero = interpolation != 0
  if nonzero.sum(-1).max() > 2:
    raise ValueError(f"row_taps: a row of the {interpolation.shape} windows has more than 2 taps")
  indices = np.argsort(~nonzero, axis=-1, kind="stable")[..., :2]  # the nonzero columns first
  return indices.astype(np.int32), np.take_along_axis(interpolation, indices, -1).astype(np.float32)


def _interpolate_rows(x_rows, rows):
  """`[B, span, w, C]` -> `[B, r, w, C]` by a band's rows of the interpolation:
  the dense `[r, span]` matrix, or its taps (indices, weights `[r, 2]`,
  `row_taps`): two row reads per output row, the forward's way (faster than
  the matmul; its gradient would be a scatter, so the backward keeps the
  matmul)."""
  if isinstance(rows, tuple):
    return layers.gather_sum(x_rows, 1, *rows)
  return jnp.einsum("rs,bswc->brwc", rows.astype(x_rows.dtype), x_rows)


def _stage(x_rows, rows, kernel, taps, bias, relu: bool, conv_first: bool, options: KernelOptions):
  """One stage on a band, its ops one after another: `[B, span, w, C]` ->
  `[B, rows, W, D]`. `rows`: the stage's rows of the interpolation
  (`_interpolate_rows`). `conv_first`: the conv before the column upsample,
  with `taps` from `conv_column_taps` (else layers.linear_taps' taps)."""
  x_rows = _interpolate_rows(x_rows, rows)  # [B, rows + 2, w, C]
  if conv_first:
    x_rows = _conv_then_upsample_columns(x_rows, kernel, taps, options)
  else:
    x_rows = resample.resample_axis(x_rows, 2, *taps)  # [B, rows + 2, W, C]: the halo pads the rows
    x_rows = conv.conv2d(x_rows, kernel, ((0, 0), (1, 1)), True, options)  # in the bands' loop
  x_rows = x_rows + bias
  return nn.relu(x_rows) if relu else x_rows


def _project(x_rows, outputs):
  """The 1x1 conv after the last stage: `[B, rows, W, D]` -> `[B, rows, W, n]`."""
  return jnp.einsum("brwc,cn->brwn", x_rows, outputs[0]) + outputs[1]


def _fused_stage(x_rows, rows, kernel, taps, bias, outputs, relu, options: KernelOptions):
  """A conv-first stage on a band, `[B, span, w, C]` -> `[B, rows, W, D]`,
  and after the last stage the 1x1 conv `outputs` (-> `[B, rows, W, n]`),
  in one pass on CPU (msjax/kernels/conv.py's `upsample_output`: only its
  output is written); `_stage`'s ops on another platform."""
  def unfused(x, r, k, b, o):
    x = _stage(x, r, k, taps, b, relu, True, options)
    return x if o is None else _project(x, o)
  return lax.platform_dependent(
      x_rows, rows, kernel, bias, outputs,
      cpu=lambda x, r, k, b, o: cpu_conv.upsample_output(x, r, k, taps, b, o, relu), default=unfused)


def _band(x_rows, interpolations, weights, stages, column_taps, conv_first, options: KernelOptions):
  """One band: the input's rows `[B, span, w, C]` -> `[B, rows, W, n]`.
  `interpolations[k]`: stage k's rows of the interpolation (`_interpolate_rows`).
  `conv_first[k]`: stage k convolves before its column upsample, with
  `column_taps[k]` from `conv_column_taps` (else layers.linear_taps)."""
  *convs, outputs = weights
  for k, (stage, interpolation, (kernel, bias), taps, first) in enumerate(zip(stages, interpolations, convs,
                                                                               column_taps, conv_first)):
    last = k == len(stages) - 1
    if first and isinstance(interpolation, tuple) and cpu_conv.upsample_output_supported(
        x_rows, kernel, bias, outputs[0] if last else None, options):
      x_rows = _fused_stage(x_rows, interpolation, kernel, taps, bias, outputs if last else None, stage.relu,
                            options)
      if last:
        return x_rows
      continue
    x_rows = _stage(x_rows, interpolation, kernel, taps, bias, stage.relu, first, options)
  return _project(x_rows, outputs)


def output_layers(x, stages: Sequence[Stage], convs, outputs, options: KernelOptions = KernelOptions()):
  """x `[B, h, w, C]` -> `[B, H, W, n]`, (H, W) the last stage's size: each
  stage with its conv in `convs` (kernel `[3, 3, C_in, C_out]`, bias
  `[C_out]`), then a 1x1 conv with `outputs` = (kernel `[C_last, n]`, bias
  `[n]`); bands of `options.band_bytes`, the kernels `options` chooses."""
  stages = tuple(Stage(tuple(int(s) for s in st.size), bool(st.relu)) for st in stages)
  b, in_h, in_w, _ = x.shape
  out_h, out_w = stages[-1].size
  n = outputs[0].shape[-1]
  rows, windows = plan(in_h, stages, out_w * convs[-1][0].shape[2] * x.dtype.itemsize, options.band_bytes)
  widths = [in_w] + [s.size[1] for s in stages]
  upsample_first = [False] * len(stages)  # the backward's stages: upsample, then the 3x3 conv
  column_taps = [layers.linear_taps(widths[k], widths[k + 1], True, None) for k in range(len(stages))]
  # The forward's stages: conv first where the columns are upsampled (w < W).
  conv_first = [widths[k] < widths[k + 1] for k in range(len(stages))]
  forward_taps = [conv_column_taps(widths[k], widths[k + 1], convs[k][0].shape[1]) if first else taps
                  for k, (first, taps) in enumerate(zip(conv_first, column_taps))]
  interpolations = tuple(jnp.asarray(w.interpolation) for w in windows)
  forward_rows = tuple(tuple(map(jnp.asarray, row_taps(w.interpolation))) for w in windows)
  starts, span = jnp.asarray(windows[0].starts), windows[0].interpolation.shape[-1]
  rows_of = lambda a, start: lax.dynamic_slice_in_dim(a, start, span, axis=1)
  band = lambda x_rows, interpolation_k, weights: _band(x_rows, interpolation_k, weights, stages, column_taps,
                                                        upsample_first, options)
  forward_band = lambda x_rows, interpolation_k, weights: _band(x_rows, interpolation_k, weights, stages,
                                                                forward_taps, conv_first, options)

  @jax.custom_vjp
  def banded(x, weights):
    one = lambda k: forward_band(rows_of(x, k[0]), k[1], weights)
    if options.unrolled_bands:
      per_band = jnp.stack([one(jax.tree.map(lambda a: a[i], (starts, forward_rows)))
                            for i in range(len(windows[0].starts))])
    else:
      per_band = lax.map(one, (starts, forward_rows))
    per_band = jnp.moveaxis(per_band, 0, 1)  # [B, bands, rows, W, n]
    return per_band.reshape(b, -1, out_w, n)[:, :out_h]

  def forward(x, weights):
    return banded(x, weights), (x, weights)

  def backward(residuals, d_out):
    x, weights = residuals
    d_out = jnp.pad(d_out, ((0, 0), (0, len(windows[0].starts) * rows - out_h), (0, 0), (0, 0)))
    d_out = jnp.moveaxis(d_out.reshape(b, -1, rows, out_w, n), 1, 0)  # [bands, B, rows, W, n]

    def add_band(totals, band_inputs):  # float32 sums: most input rows are read by two bands
      d_x, d_weights = totals
      start, interpolation_k, d_out_k = band_inputs
      _, band_vjp = jax.vjp(lambda r, w: band(r, interpolation_k, w), rows_of(x, start), weights)
      d_rows, d_weights_k = band_vjp(d_out_k)
      d_x = lax.dynamic_update_slice_in_dim(d_x, rows_of(d_x, start) + d_rows.astype(jnp.float32),
                                            start, axis=1)
      return (d_x, jax.tree.map(lambda t, d: t + d.astype(jnp.float32), d_weights, d_weights_k)), None

    zeros = lambda a: jnp.zeros(a.shape, jnp.float32)
    (d_x, d_weights), _ = lax.scan(add_band, (zeros(x), jax.tree.map(zeros, weights)),
                                   (starts, interpolations, d_out))
    cast = lambda d, a: d.astype(a.dtype)
    return cast(d_x, x), jax.tree.map(cast, d_weights, weights)

  banded.defvjp(forward, backward)
  weights = (*(tuple(c) for c in convs), tuple(outputs))
  return banded(x, weights)
