"""The CPU form of the DPT head (msjax/models/dpt.py), with the same parameters.

The same network, shaped for XLA:CPU and msjax's kernels: stride-1 convs
with msjax's forward and kernel gradient (conv.py), the resize layers'
transposed convs as one matmul, the residual units fused (residual_unit.py),
each fusion block's 1x1 `out_conv` before its upsample (they commute), the
last two resolutions a band of rows at a time (output_layers.py), and for
A anchors at once the anchor's term computed on a small grid
(anchor_term.py) instead of the whole head prefix per anchor.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from msjax.kernels.model import anchor_term, conv, output_layers, resample, residual_unit
from msjax.kernels.options import KernelOptions
from msjax.models.conditioning import condition_on_anchor
from msjax.models.dpt import HIDDEN_FEATURES, PAD1, anchor_projections
from msjax.models.vit import PATCH


def conv3x3(features, name, dtype, options: KernelOptions, use_bias=True, strides=1):
  if strides == 1:  # conv.Conv: a kernel gradient XLA:CPU runs several times faster
    return conv.Conv(features, (3, 3), padding=PAD1, use_bias=use_bias, dtype=dtype, options=options, name=name)
  return nn.Conv(features, (3, 3), strides=(strides, strides), padding=PAD1,
                 use_bias=use_bias, dtype=dtype, name=name)


def conv1x1(features, name, dtype):
  return conv.Conv(features, (1, 1), dtype=dtype, name=name)  # a matmul: no kernel to choose


# How each layer{n}_rn map repeats where the tokens are all the same
# (msjax/kernels/model/anchor_term.py): with the resize factor (4, 2, 1) as the
# period, except in the row at each end that reads layer_rn's padding; the
# 2x-down map has 2 such rows, from its own padding and then layer_rn's.
REPETITIONS = (anchor_term.Repetition(period=4, border=1), anchor_term.Repetition(period=2, border=1),
               anchor_term.Repetition(period=1, border=1), anchor_term.Repetition(period=1, border=2))


def resize_layer(i: int, channels: int, dtype, options: KernelOptions):
  """DAv2's `resize_layers[i]`: 4x and 2x up (transposed convs), identity, 2x down."""
  if i == 2:
    return lambda x: x
  if i == 3:
    return conv3x3(channels, "resize_layers_3", dtype, options, strides=2)
  # nn.ConvTranspose(transpose_kernel=True): torch's ConvTranspose2d
  # orientation, and its kernel maps onto Flax's with the same permutation as
  # a Conv's; computed as a matmul (conv.BlockTransposedConv).
  return conv.BlockTransposedConv(channels, 4 if i == 0 else 2, dtype, name=f"resize_layers_{i}")


class ResidualConvUnit(nn.Module):
  dtype: Any = jnp.float32
  options: KernelOptions = KernelOptions()

  @nn.compact
  def __call__(self, x):
    c = x.shape[-1]
    if self.dtype == jnp.float32 and x.dtype == jnp.float32:  # conv.Conv's parameters, one fused unit
      weights = [conv.ConvWeights(c, (3, 3), name=name)(c) for name in ("conv1", "conv2")]
      return residual_unit.residual_unit(x, *weights[0], *weights[1], self.options)
    out = conv3x3(c, "conv1", self.dtype, self.options)(nn.relu(x))
    out = conv3x3(c, "conv2", self.dtype, self.options)(nn.relu(out))
    return out + x


class FeatureFusionBlock(nn.Module):
  """Adds the (refined) skip feature, refines, upsamples (align_corners=True)
  to `size` (default 2x) and applies `out_conv`; with `upsample=False` it
  stops before the upsample (the last block: msjax/kernels/model/output_layers.py)."""
  dtype: Any = jnp.float32
  options: KernelOptions = KernelOptions()

  @nn.compact
  def __call__(self, x, skip=None, size=None, upsample=True):  # [B, h, w, C]
    skip_unit = ResidualConvUnit(self.dtype, self.options, name="resConfUnit1")
    if skip is not None:
      x = x + skip_unit(skip)
    elif self.is_initializing():
      # The deepest block has no skip, but DAv2 checkpoints carry its unit:
      # create it so the parameter tree maps one-to-one onto theirs.
      skip_unit(x)
    x = ResidualConvUnit(self.dtype, self.options, name="resConfUnit2")(x)
    # DAv2 upsamples, then applies the 1x1 out_conv. The two commute (a 1x1
    # conv is linear per pixel; bilinear weights sum to 1): before the
    # upsample it costs a quarter, and its kernel gradient keeps the small map.
    x = conv1x1(x.shape[-1], "out_conv", self.dtype)(x)
    if not upsample:
      return x
    size = (2 * x.shape[1], 2 * x.shape[2]) if size is None else size
    return resample.resize_bilinear(x, size, align_corners=True)


class Scratch(nn.Module):
  """DAv2's `scratch`: `layer{n}_rn`, the fusion path and the output convolutions.

  `layers_rn(pyramid)`: the four resized maps -> the four `[B, h_i, w_i, features]`
  the fusion path adds. `__call__(maps, out_size, extra_outputs=())` -> `[B, H, W,
  1 + len(extra_outputs)]`: the depth logit, then one logit per extra 1x1 conv
  (kernel `[1, 1, hidden_features, 1]`, bias `[1]`) on the last hidden feature
  (a near head's mask).
  """
  features: int
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES
  options: KernelOptions = KernelOptions()

  def setup(self):
    # Two methods (DPTHead adds the anchor's term between them), so submodules
    # are named by their attributes, as in the DAv2 checkpoints.
    f, dtype = self.features, self.dtype
    self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn = (
        conv3x3(f, None, dtype, self.options, use_bias=False) for _ in range(4))
    self.refinenet1, self.refinenet2, self.refinenet3, self.refinenet4 = (
        FeatureFusionBlock(dtype, self.options) for _ in range(4))
    self.output_conv1 = conv.ConvWeights(f // 2, (3, 3))
    self.output_conv2_0 = conv.ConvWeights(self.hidden_features, (3, 3))
    self.output_conv2_2 = conv.ConvWeights(1, (1, 1))

  def layers_rn(self, pyramid):
    return [layer(x) for layer, x in
            zip((self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn), pyramid)]

  def __call__(self, maps, out_size, extra_outputs=()):
    f = self.features
    l1, l2, l3, l4 = maps
    path = self.refinenet4(l4, size=l3.shape[1:3])
    path = self.refinenet3(path, l3, size=l2.shape[1:3])
    path = self.refinenet2(path, l2, size=l1.shape[1:3])
    path = self.refinenet1(path, l1, upsample=False)
    # refinenet1's 2x upsample, output_conv1 (3x3), the upsample to out_size
    # and output_conv2 (3x3, ReLU, 1x1): a band of rows at a time (output_layers.py).
    stages = (output_layers.Stage((2 * path.shape[1], 2 * path.shape[2]), relu=False),
              output_layers.Stage(out_size, relu=True))
    convs = [self.output_conv1(f), self.output_conv2_0(f // 2)]
    heads = (self.output_conv2_2(self.hidden_features), *extra_outputs)
    out_kernel = jnp.concatenate([kernel[0, 0] for kernel, _ in heads], axis=1)  # [hidden, n]
    out_bias = jnp.concatenate([bias for _, bias in heads])
    path, *weights = nn.dtypes.promote_dtype(path, *convs[0], *convs[1], out_kernel, out_bias,
                                             dtype=self.dtype)
    return output_layers.output_layers(path, stages, [weights[0:2], weights[2:4]], weights[4:], self.options)


class DPTHead(nn.Module):
  """Four encoder features -> depth logit (and mask logit) at 14x the grid.

  `__call__(feats, anchor_embedding=None)`: `feats` four `[B, h, w, D]`,
  `anchor_embedding` `[B, E]`, `[A, B, E]` (A anchors at once) or None (an
  unconditioned DAv2 head). Returns dict(depth=[B, 14h, 14w] logit, and
  mask=[B, 14h, 14w] logit if `with_mask`), `[A, B, 14h, 14w]` for A anchors.
  For A anchors and additive conditioning the anchor's term is added to the
  maps after the layers before the first ReLU instead of to the tokens, the
  same values up to rounding (anchor_term.py): the image's part is computed
  once, and the rest runs on the A B maps as one batch. FiLM scales the
  tokens, which that split does not allow: its A B maps are computed whole.
  Activations are left to the model: DAv2 relative uses ReLU, metric sigmoid.
  `options`: which of msjax's CPU kernels run (msjax/kernels/options.py).
  """
  features: int
  out_channels: Sequence[int]
  with_mask: bool = False
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES  # DAv2's 32; fewer make a small model's full-resolution tail cheaper
  options: KernelOptions = KernelOptions()
  anchor_conditioning: str = "add"  # or "film" (msjax/models/conditioning.py)

  @nn.compact
  def __call__(self, feats, anchor_embedding=None):
    _, h, w, d = feats[0].shape
    c = self.out_channels
    projects = [conv1x1(c[i], f"projects_{i}", self.dtype) for i in range(4)]
    resizes = [resize_layer(i, c[i], self.dtype, self.options) for i in range(4)]
    scratch = Scratch(self.features, self.dtype, self.hidden_features, self.options, name="scratch")

    def prefix(tokens):  # DAv2's layers before the first ReLU (anchor_term.py)
      return scratch.layers_rn([r(p(x)) for p, r, x in zip(projects, resizes, tokens)])

    if anchor_embedding is None:
      maps = prefix(feats)
    else:
      projections, scales = anchor_projections(d, self.anchor_conditioning, self.dtype)
      if anchor_embedding.ndim == 3 and self.anchor_conditioning == "add":
        # The same maps, the image's part free of the anchor.
        shifts = [p(anchor_embedding) for p in projections]
        maps = prefix(feats)
        terms = anchor_term.anchor_terms(prefix, [s.reshape(-1, d) for s in shifts], (h, w),
                                         [m.shape[1:3] for m in maps], REPETITIONS)  # [A B, ...]
        maps = [(m + t.reshape(-1, *m.shape).astype(m.dtype)).reshape(t.shape) for m, t in zip(maps, terms)]
      else:
        maps = prefix([condition_on_anchor(x, anchor_embedding, p, s).reshape(-1, h, w, d)  # [(A) B, h, w, D]
                       for x, p, s in zip(feats, projections, scales)])
    mask = [conv.ConvWeights(1, (1, 1), name="mask_conv")(self.hidden_features)] if self.with_mask else []
    logits = scratch(maps, (h * PATCH, w * PATCH), mask)
    if anchor_embedding is not None:  # [A B, ...] -> [A, B, ...] for A anchors
      logits = logits.reshape(*anchor_embedding.shape[:-1], *logits.shape[1:])
    out = {"depth": logits[..., 0]}
    if self.with_mask:
      out["mask"] = logits[..., 1]
    return out
