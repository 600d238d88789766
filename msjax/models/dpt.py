"""The Depth Anything V2 DPT head, optionally anchor-conditioned, in stock Flax.

Read beside DAv2's `dpt.py` (`DPTHead`) and `util/blocks.py`
(`FeatureFusionBlock`, `ResidualConvUnit`): the names mirror the official
state_dict (`projects.{i}`, `resize_layers.{i}`, `scratch.layer{n}_rn`,
`scratch.refinenet{n}`, `scratch.output_conv2.{0,2}`). Flax is channels-last:
maps are `[B, h, w, C]`. Convolutions pad explicitly as torch does (Flax's
'SAME' pads a stride-2 conv (0, 1), torch (1, 1)); bilinear upsampling is
torch's `align_corners=True` (msjax/models/layers.py). This is the head
TPUs and GPUs run; msjax/kernels/model/dpt.py is its CPU form with the same
parameters.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from msjax.models import layers
from msjax.models.conditioning import CONDITIONINGS, condition_on_anchor
from msjax.models.vit import PATCH

HIDDEN_FEATURES = 32  # DAv2's head_features_2: width of the last hidden layer
PAD1 = ((1, 1), (1, 1))


def upsample(x, size):
  """torch's `F.interpolate(x, size, mode="bilinear", align_corners=True)`."""
  return layers.resize_bilinear(x, size, align_corners=True)


def anchor_projections(width: int, conditioning: str, dtype):
  """The four features' shift projections (`anchor_proj_{i}`) and, for FiLM,
  scale projections (`anchor_scale_{i}`; None for "add"). A zero shift and a
  unit scale at initialisation: a head loaded from DAv2 starts unconditioned."""
  if conditioning not in CONDITIONINGS:
    raise ValueError(f"model config anchor_conditioning {conditioning!r}: expected one of {CONDITIONINGS}")
  shifts = [nn.Dense(width, kernel_init=nn.initializers.zeros, dtype=dtype, name=f"anchor_proj_{i}")
            for i in range(4)]
  if conditioning == "add":
    return shifts, [None] * 4
  scales = [nn.Dense(width, kernel_init=nn.initializers.zeros, bias_init=nn.initializers.ones,
                     dtype=dtype, name=f"anchor_scale_{i}") for i in range(4)]
  return shifts, scales


class ResidualConvUnit(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    conv = functools.partial(nn.Conv, x.shape[-1], (3, 3), padding=PAD1, dtype=self.dtype)
    out = conv(name="conv1")(nn.relu(x))
    out = conv(name="conv2")(nn.relu(out))
    return out + x


class FeatureFusionBlock(nn.Module):
  """Adds the refined skip feature, refines, upsamples to `size` (default 2x)
  and applies the 1x1 `out_conv`."""
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, skip=None, size=None):  # [B, h, w, C]
    skip_unit = ResidualConvUnit(self.dtype, name="resConfUnit1")
    if skip is not None:
      x = x + skip_unit(skip)
    elif self.is_initializing():
      # The deepest block has no skip, but DAv2 checkpoints carry its unit:
      # create it so the parameter tree maps one-to-one onto theirs.
      skip_unit(x)
    x = ResidualConvUnit(self.dtype, name="resConfUnit2")(x)
    x = upsample(x, (2 * x.shape[1], 2 * x.shape[2]) if size is None else size)
    return nn.Conv(x.shape[-1], (1, 1), dtype=self.dtype, name="out_conv")(x)


class Scratch(nn.Module):
  """DAv2's `scratch`: `layer{n}_rn`, the fusion path and the output convolutions."""
  features: int
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES

  def setup(self):
    f, dtype = self.features, self.dtype
    self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn = (
        nn.Conv(f, (3, 3), padding=PAD1, use_bias=False, dtype=dtype) for _ in range(4))
    self.refinenet1, self.refinenet2, self.refinenet3, self.refinenet4 = (
        FeatureFusionBlock(dtype) for _ in range(4))
    self.output_conv1 = nn.Conv(f // 2, (3, 3), padding=PAD1, dtype=dtype)
    self.output_conv2_0 = nn.Conv(self.hidden_features, (3, 3), padding=PAD1, dtype=dtype)
    self.output_conv2_2 = nn.Conv(1, (1, 1), dtype=dtype)

  def __call__(self, pyramid, out_size):
    """The four resized maps -> (depth logit `[B, *out_size]`, the last hidden
    feature `[B, *out_size, hidden_features]`)."""
    l1, l2, l3, l4 = (layer(x) for layer, x in
                      zip((self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn), pyramid))
    path = self.refinenet4(l4, size=l3.shape[1:3])
    path = self.refinenet3(path, l3, size=l2.shape[1:3])
    path = self.refinenet2(path, l2, size=l1.shape[1:3])
    path = self.refinenet1(path, l1)
    out = upsample(self.output_conv1(path), out_size)
    hidden = nn.relu(self.output_conv2_0(out))
    return self.output_conv2_2(hidden)[..., 0], hidden


class DPTHead(nn.Module):
  """Four encoder features -> depth logit (and mask logit) at 14x the grid.

  `__call__(feats, anchor_embedding=None)`: `feats` four `[B, h, w, D]`,
  `anchor_embedding` `[B, E]`, `[A, B, E]` (A anchors at once) or None (an
  unconditioned DAv2 head). Returns dict(depth=[B, 14h, 14w] logit, and
  mask=[B, 14h, 14w] logit if `with_mask`), `[A, B, 14h, 14w]` for A anchors.
  Activations are left to the model: DAv2 relative uses ReLU, metric sigmoid.
  """
  features: int
  out_channels: Sequence[int]
  with_mask: bool = False
  dtype: Any = jnp.float32
  hidden_features: int = HIDDEN_FEATURES  # DAv2's 32; fewer make a small model's full-resolution tail cheaper
  anchor_conditioning: str = "add"  # or "film" (msjax/models/conditioning.py)

  @nn.compact
  def __call__(self, feats, anchor_embedding=None):
    _, h, w, d = feats[0].shape
    c = self.out_channels
    if anchor_embedding is not None:
      projections, scales = anchor_projections(d, self.anchor_conditioning, self.dtype)
      feats = [condition_on_anchor(x, anchor_embedding, p, s).reshape(-1, h, w, d)  # [A B, h, w, D]
               for x, p, s in zip(feats, projections, scales)]
    resize_layers = [
        nn.ConvTranspose(c[0], (4, 4), strides=(4, 4), padding="VALID", transpose_kernel=True,
                         dtype=self.dtype, name="resize_layers_0"),
        nn.ConvTranspose(c[1], (2, 2), strides=(2, 2), padding="VALID", transpose_kernel=True,
                         dtype=self.dtype, name="resize_layers_1"),
        lambda x: x,
        nn.Conv(c[3], (3, 3), strides=(2, 2), padding=PAD1, dtype=self.dtype, name="resize_layers_3"),
    ]
    pyramid = [resize(nn.Conv(c[i], (1, 1), dtype=self.dtype, name=f"projects_{i}")(x))
               for i, (resize, x) in enumerate(zip(resize_layers, feats))]
    scratch = Scratch(self.features, self.dtype, self.hidden_features, name="scratch")
    depth, hidden = scratch(pyramid, (h * PATCH, w * PATCH))
    out = {"depth": depth}
    if self.with_mask:
      out["mask"] = nn.Conv(1, (1, 1), dtype=self.dtype, name="mask_conv")(hidden)[..., 0]
    if anchor_embedding is not None:  # [A B, ...] -> [A, B, ...] for A anchors
      out = {key: value.reshape(*anchor_embedding.shape[:-1], *value.shape[1:])
             for key, value in out.items()}
    return out
