"""Metric-Solver: DINOv2 encoder, an anchor-embedding table, near and far DPT heads.

Each head adds a projection of the anchor's embedding to every patch token of
the four encoder features it reads (msjax/models/conditioning.py; paper
Sec. 3.2, docs/METHOD.md). The near head predicts `d / a` (sigmoid) and the
mask logit of `1[d <= a]`; the far head predicts `exp(-k (d - a))` (sigmoid).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from msjax.models import impl as implementations
from msjax.models.dpt import HIDDEN_FEATURES


class MetricSolver(nn.Module):
  """`apply(variables, images [B, H, W, 3], anchor_idx int [B])` ->
  dict(near, mask_logit, far), each `[B, H, W]` float32;
  `apply(variables, images, method='multi_anchor')` -> the same keys
  `[B, A, H, W]` for every anchor of the pool, the encoder run once;
  `apply(variables, images, method='auto_heads')` -> what the `auto` rule
  reads: near and mask_logit `[B, A, H, W]` for every anchor, far `[B, H, W]`
  of the largest anchor only (9 heads instead of 16 for the default pool).
  `anchor_idx` indexes `anchors`; out of range gives NaN (a jitted lookup
  cannot raise).
  """
  encoder: dict
  head_features: int
  head_out_channels: tuple
  anchors: Sequence[float]
  anchor_dim: int | None = None
  interpolate_offset: float = 0.1
  dtype: Any = jnp.float32
  remat_policy: str = "none"
  head_hidden_features: int = HIDDEN_FEATURES
  matmul_dtype: Any = None  # the encoder's Dense layers: round to it, accumulate in float32
  attention: str = "xla"
  impl: str = "reference"  # msjax/models/impl.py
  cpu_kernels: tuple = ()  # (name, value) items: the CPU form's KernelOptions overrides
  anchor_conditioning: str = "add"  # or "film" (msjax/models/conditioning.py)

  def setup(self):
    encoder, dpt_head = implementations.modules(self.impl, self.cpu_kernels)
    self.pretrained = encoder(**self.encoder, interpolate_offset=self.interpolate_offset,
                              dtype=self.dtype, remat_policy=self.remat_policy,
                              attention=self.attention, matmul_dtype=self.matmul_dtype)
    self.anchor_embedding = nn.Embed(len(self.anchors),
                                     self.anchor_dim or self.encoder["width"])
    head = lambda with_mask: dpt_head(self.head_features, tuple(self.head_out_channels),
                                      with_mask=with_mask, dtype=self.dtype,
                                      hidden_features=self.head_hidden_features,
                                      anchor_conditioning=self.anchor_conditioning)
    self.near_head = head(True)
    self.far_head = head(False)

  def _embedding(self, anchor_idx):
    return self.anchor_embedding(anchor_idx).astype(self.dtype)  # [B, E]

  # `anchor_idx` `[A, B]`: A anchors at once, each head's image part computed
  # once for them all (DPTHead); outputs `[A, B, H, W]`.

  def near_outputs(self, feats, anchor_idx):
    """The near head for one anchor index per example `[B]`: near, mask_logit `[B, H, W]`."""
    near = self.near_head(feats, self._embedding(anchor_idx))
    return {"near": nn.sigmoid(near["depth"].astype(jnp.float32)),
            "mask_logit": near["mask"].astype(jnp.float32)}

  def far_output(self, feats, anchor_idx):
    """The far head for one anchor index per example `[B]`: far `[B, H, W]`."""
    far = self.far_head(feats, self._embedding(anchor_idx))
    return nn.sigmoid(far["depth"].astype(jnp.float32))

  def heads(self, feats, anchor_idx):
    """Both heads on encoder features for one anchor index per example `[B]`."""
    return dict(self.near_outputs(feats, anchor_idx), far=self.far_output(feats, anchor_idx))

  def __call__(self, images, anchor_idx):
    return self.heads(self.pretrained(images), jnp.asarray(anchor_idx, jnp.int32))

  def _every_anchor(self, method, feats, batch):
    """`method(feats, anchor_idx)` for every anchor of the pool at once: outputs `[B, A, ...]`."""
    num = len(self.anchors)
    idx = jnp.broadcast_to(jnp.arange(num, dtype=jnp.int32)[:, None], (num, batch))  # [A, B]
    return {key: jnp.moveaxis(value, 0, 1) for key, value in method(self, feats, idx).items()}

  def multi_anchor(self, images):
    feats = self.pretrained(images)
    return self._every_anchor(MetricSolver.heads, feats, images.shape[0])

  def auto_heads(self, images):
    feats = self.pretrained(images)
    b = images.shape[0]
    out = self._every_anchor(MetricSolver.near_outputs, feats, b)
    largest = max(range(len(self.anchors)), key=lambda i: self.anchors[i])
    out["far"] = self.far_output(feats, jnp.full((b,), largest, jnp.int32))
    return out
