"""Depth Anything V2, exactly: DINOv2 encoder + one DPT head (the `one_head` baseline).

relative: ReLU output (DAv2's relative-depth models, disparity-like).
metric: `sigmoid * max_depth` (DAv2's metric_depth models).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from msjax.models.dpt import HIDDEN_FEATURES, DPTHead
from msjax.models.vit import DINOv2


class OneHead(nn.Module):
  """`apply(variables, images [B, H, W, 3])` -> dict(depth=[B, H, W]) float32."""
  encoder: dict
  head_features: int
  head_out_channels: tuple
  relative: bool = True
  max_depth: float | None = None
  interpolate_offset: float = 0.1
  dtype: Any = jnp.float32
  remat: bool = False
  head_hidden_features: int = HIDDEN_FEATURES
  matmul_dtype: Any = None  # the encoder's Dense layers (msjax/models/matmul.py)

  def setup(self):
    self.pretrained = DINOv2(**self.encoder, interpolate_offset=self.interpolate_offset,
                             dtype=self.dtype, remat=self.remat,
                             matmul_dtype=self.matmul_dtype)
    self.depth_head = DPTHead(self.head_features, tuple(self.head_out_channels),
                              dtype=self.dtype, hidden_features=self.head_hidden_features)

  def __call__(self, images):
    logit = self.depth_head(self.pretrained(images))["depth"].astype(jnp.float32)
    if self.relative:
      return {"depth": nn.relu(logit)}
    return {"depth": nn.sigmoid(logit) * self.max_depth}
