"""The Depth Anything V2 DPT head, optionally anchor-conditioned.

Names mirror the official `DPTHead` (`projects.{i}`, `resize_layers.{i}`,
`scratch.layer{n}_rn`, `scratch.refinenet{n}`, `scratch.output_conv2.{0,2}`).
Flax is channels-last: features are `[B, h, w, C]`. Convolutions pad
explicitly as torch does (Flax 'SAME' pads a stride-2 conv (0, 1), torch (1, 1)).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from msjax.models import conv, layers, output_layers
from msjax.models.vit import PATCH

HIDDEN_FEATURES = 32  # DAv2's head_features_2: width of the last hidden layer
PAD1 = ((1, 1), (1, 1))


def conv3x3(features, name, dtype, use_bias=True, strides=1):
  if strides == 1:  # conv.Conv: a kernel gradient XLA:CPU runs several times faster
    return conv.Conv(features, (3, 3), padding=PAD1, use_bias=use_bias, dtype=dtype, name=name)
  return nn.Conv(features, (3, 3), strides=(strides, strides), padding=PAD1,
                 use_bias=use_bias, dtype=dtype, name=name)


def conv1x1(features, name, dtype):
  return conv.Conv(features, (1, 1), dtype=dtype, name=name)


def resize_layer(i: int, channels: int, dtype):
  """DAv2's `resize_layers[i]`: 4x and 2x up (transposed convs), identity, 2x down."""
  if i == 2:
    return lambda x: x
  if i == 3:
    return conv3x3(channels, "resize_layers_3", dtype, strides=2)
  # nn.ConvTranspose(transpose_kernel=True): torch's ConvTranspose2d
  # orientation, and its kernel maps onto Flax's with the same permutation as
  # a Conv's; computed as a matmul (conv.BlockTransposedConv).
  return conv.BlockTransposedConv(channels, 4 if i == 0 else 2, dtype, name=f"resize_layers_{i}")


class ResidualConvUnit(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    c = x.shape[-1]
    out = conv3x3(c, "conv1", self.dtype)(nn.relu(x))
    out = conv3x3(c, "conv2", self.dtype)(nn.relu(out))
    return out + x


class FeatureFusionBlock(nn.Module):
  """Adds the (refined) skip feature, refines, upsamples (align_corners=True)
  to `size` (default 2x) and applies `out_conv`; with `upsample=False` it
  stops before the upsample (the last block: msjax/models/output_layers.py)."""
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, skip=None, size=None, upsample=True):  # [B, h, w, C]
    skip_unit = ResidualConvUnit(self.dtype, name="resConfUnit1")
    if skip is not None:
      x = x + skip_unit(skip)
    elif self.is_initializing():
      # The deepest block has no skip, but DAv2 checkpoints carry its unit:
      # create it so the parameter tree maps one-to-one onto theirs.
      skip_unit(x)
    x = ResidualConvUnit(self.dtype, name="resConfUnit2")(x)
    # DAv2 upsamples, then applies the 1x1 out_conv. The two commute (a 1x1
    # conv is linear per pixel; bilinear weights sum to 1): before the
    # upsample it costs a quarter, and its kernel gradient keeps the small map.
    x = conv1x1(x.shape[-1], "out_conv", self.dtype)(x)
    if not upsample:
      return x
    size = (2 * x.shape[1], 2 * x.shape[2]) if size is None else size
    return layers.resize_bilinear(x, size, align_corners=True)


class Scratch(nn.Module):
  """DAv2's `scratch`: the fusion path and the output convolutions.

  `__call__(feats, out_size, extra_outputs=())` -> `[B, H, W, 1 + len(extra_outputs)]`:
  the depth logit, then one logit per extra 1x1 conv (kernel `[1, 1, hidden_features, 1]`,
  bias `[1]`) on the last hidden feature (a near head's mask).
  """
  features: int
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES

  @nn.compact
  def __call__(self, feats, out_size, extra_outputs=()):
    f = self.features
    l1, l2, l3, l4 = (conv3x3(f, f"layer{i + 1}_rn", self.dtype, use_bias=False)(x)
                      for i, x in enumerate(feats))
    fusion = lambda n: FeatureFusionBlock(self.dtype, name=f"refinenet{n}")
    path = fusion(4)(l4, size=l3.shape[1:3])
    path = fusion(3)(path, l3, size=l2.shape[1:3])
    path = fusion(2)(path, l2, size=l1.shape[1:3])
    path = fusion(1)(path, l1, upsample=False)
    # refinenet1's 2x upsample, output_conv1 (3x3), the upsample to out_size
    # and output_conv2 (3x3, ReLU, 1x1): a band of rows at a time (msjax/models/output_layers.py).
    stages = (output_layers.Stage((2 * path.shape[1], 2 * path.shape[2]), relu=False),
              output_layers.Stage(out_size, relu=True))
    convs = [conv.ConvWeights(f // 2, (3, 3), name="output_conv1")(f),
             conv.ConvWeights(self.hidden_features, (3, 3), name="output_conv2_0")(f // 2)]
    heads = (conv.ConvWeights(1, (1, 1), name="output_conv2_2")(self.hidden_features), *extra_outputs)
    out_kernel = jnp.concatenate([kernel[0, 0] for kernel, _ in heads], axis=1)  # [hidden, n]
    out_bias = jnp.concatenate([bias for _, bias in heads])
    path, *weights = nn.dtypes.promote_dtype(path, *convs[0], *convs[1], out_kernel, out_bias,
                                             dtype=self.dtype)
    return output_layers.output_layers(path, stages, [weights[0:2], weights[2:4]], weights[4:])


class DPTHead(nn.Module):
  """Four encoder features -> depth logit (and mask logit) at 14x the grid.

  `__call__(feats, anchor_embedding=None)`: `feats` four `[B, h, w, D]`,
  `anchor_embedding` `[B, E]` or None (an unconditioned DAv2 head). Returns
  dict(depth=[B, 14h, 14w] logit, and mask=[B, 14h, 14w] logit if `with_mask`).
  Activations are left to the model: DAv2 relative uses ReLU, metric sigmoid.
  """
  features: int
  out_channels: Sequence[int]
  with_mask: bool = False
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES  # DAv2's 32; fewer make a small model's full-resolution tail cheaper

  @nn.compact
  def __call__(self, feats, anchor_embedding=None):
    _, h, w, d = feats[0].shape
    c = self.out_channels
    pyramid = []
    for i, x in enumerate(feats):
      if anchor_embedding is not None:
        # Zero-initialized: a head loaded from DAv2 starts unconditioned.
        shift = nn.Dense(d, kernel_init=nn.initializers.zeros, dtype=self.dtype,
                         name=f"anchor_proj_{i}")(anchor_embedding)
        x = x + shift[:, None, None, :]
      x = conv1x1(c[i], f"projects_{i}", self.dtype)(x)
      pyramid.append(resize_layer(i, c[i], self.dtype)(x))
    mask = [conv.ConvWeights(1, (1, 1), name="mask_conv")(self.hidden_features)] if self.with_mask else []
    logits = Scratch(self.features, self.dtype, self.hidden_features, name="scratch")(
        pyramid, (h * PATCH, w * PATCH), mask)
    out = {"depth": logits[..., 0]}
    if self.with_mask:
      out["mask"] = logits[..., 1]
    return out
