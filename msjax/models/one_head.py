"""Depth Anything V2, exactly: DINOv2 encoder + one DPT head (the `one_head` baseline).

relative: ReLU output (DAv2's relative-depth models, disparity-like).
metric: `sigmoid * max_depth` (DAv2's metric_depth models).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from msjax.models import impl as implementations
from msjax.models.dpt import HIDDEN_FEATURES


class OneHead(nn.Module):
  """`apply(variables, images [B, H, W, 3])` -> dict(depth=[B, H, W]) float32."""
  encoder: dict
  head_features: int
  head_out_channels: tuple
  relative: bool = True
  max_depth: float | None = None
  interpolate_offset: float = 0.1
  dtype: Any = jnp.float32
  remat_policy: str = "none"
  head_hidden_features: int = HIDDEN_FEATURES
  matmul_dtype: Any = None  # the encoder's Dense layers: round to it, accumulate in float32
  attention: str = "xla"
  impl: str = "reference"  # msjax/models/impl.py
  cpu_kernels: tuple = ()  # (name, value) items: the CPU form's KernelOptions overrides

  def setup(self):
    encoder, dpt_head = implementations.modules(self.impl, self.cpu_kernels)
    self.pretrained = encoder(**self.encoder, interpolate_offset=self.interpolate_offset,
                              dtype=self.dtype, remat_policy=self.remat_policy,
                              attention=self.attention, matmul_dtype=self.matmul_dtype)
    self.depth_head = dpt_head(self.head_features, tuple(self.head_out_channels),
                              dtype=self.dtype, hidden_features=self.head_hidden_features)

  def __call__(self, images):
    logit = self.depth_head(self.pretrained(images))["depth"].astype(jnp.float32)
    if self.relative:
      return {"depth": nn.relu(logit)}
    return {"depth": nn.sigmoid(logit) * self.max_depth}
