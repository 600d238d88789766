"""Losses: Metric-Solver's masked L2 + BCE, and the one-head baseline's SiLog
(or, for a loss-controlled ablation, the L2 that Metric-Solver's near head uses).

Each term is a sum over pixels divided by that term's pixel count over the
whole batch (clamped to >= 1). Inside a `jax.jit` over a sharded global batch
the sums are global, so the loss does not depend on the resolution or on how
the batch is split over devices. A term with no pixels is exactly 0 with a 0
gradient: pixels outside a term are removed with `where`, never multiplied by
0, so a NaN or inf target there cannot leak into the gradient.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax

from msjax import representation

DEFAULT_WEIGHTS = (1.0, 1.0, 0.05)  # (near L2, far L2, mask BCE), as in the paper


def masked_mean(values, mask):
  """sum(values over mask) / max(count(mask), 1); any shapes that broadcast."""
  mask = jnp.broadcast_to(mask, jnp.shape(values))
  total = jnp.sum(jnp.where(mask, values, 0.0))
  return total / jnp.maximum(jnp.sum(mask), 1).astype(total.dtype)


def metric_solver_loss(outputs, depth, valid, anchor, *, k: float = representation.DEFAULT_K,
                       weights=DEFAULT_WEIGHTS, truncated: bool = False):
  """The Metric-Solver loss for one anchor per example.

  Args:
    outputs: dict with `near` [B, H, W] in (0, 1), `far` [B, H, W] in (0, 1)
      and `mask_logit` [B, H, W] (unused when `truncated`).
    depth: [B, H, W] metres, inf for sky, anything where not valid.
    valid: [B, H, W] bool.
    anchor: [B] anchor depth of each example, metres.
    k: far-field rate.
    weights: (w_sn, w_tf, w_mask).
    truncated: the `no_mask` ablation: truncated targets on every valid pixel
      for both heads, no mask term.

  Returns:
    (loss, dict of loss, loss_sn, loss_tf, loss_mask), float32 scalars.
  """
  w_sn, w_tf, w_mask = weights
  anchor = jnp.asarray(anchor, jnp.float32)[:, None, None]  # [B, 1, 1]
  valid = jnp.asarray(valid, bool) & ~jnp.isnan(depth)
  near = outputs["near"].astype(jnp.float32)
  far = outputs["far"].astype(jnp.float32)
  if truncated:
    d_sn, d_tf, _ = representation.encode_targets_truncated(depth, anchor, k)
    loss_sn = masked_mean((near - d_sn) ** 2, valid)
    loss_tf = masked_mean((far - d_tf) ** 2, valid)
    loss_mask = jnp.zeros((), jnp.float32)
  else:
    d_sn, d_tf, m = representation.encode_targets(depth, anchor, k)
    is_near = m > 0
    loss_sn = masked_mean((near - d_sn) ** 2, valid & is_near)
    loss_tf = masked_mean((far - d_tf) ** 2, valid & ~is_near)
    bce = optax.sigmoid_binary_cross_entropy(outputs["mask_logit"].astype(jnp.float32), m)
    loss_mask = masked_mean(bce, valid)
  loss = w_sn * loss_sn + w_tf * loss_tf + w_mask * loss_mask
  return loss, dict(loss=loss, loss_sn=loss_sn, loss_tf=loss_tf, loss_mask=loss_mask)


def one_head_loss(depth_pred, depth, valid, *, min_depth: float = 1e-3, max_depth: float,
                  variance_focus: float = 0.5):
  """Depth Anything V2's metric fine-tuning loss (SiLog) over the global batch.

  sqrt(mean(g^2) - variance_focus * mean(g)^2), g = log(gt) - log(pred), on
  valid pixels with min_depth <= gt <= max_depth (sky is outside the range).

  Args:
    depth_pred: [B, H, W] metres, > 0.
    depth, valid: [B, H, W] ground truth and its mask.

  Returns:
    (loss, dict(loss=loss)).
  """
  depth = jnp.asarray(depth, jnp.float32)
  mask = jnp.asarray(valid, bool) & (depth >= min_depth) & (depth <= max_depth)
  pred = jnp.where(mask, depth_pred.astype(jnp.float32), 1.0)
  g = jnp.log(jnp.where(mask, depth, 1.0)) - jnp.log(jnp.maximum(pred, 1e-8))
  variance = masked_mean(g ** 2, mask) - variance_focus * masked_mean(g, mask) ** 2
  # The clamp keeps the gradient finite where the variance is 0 (sqrt'(0) = inf).
  loss = jnp.sqrt(jnp.maximum(variance, 1e-12))
  return loss, dict(loss=loss)


def one_head_l2_loss(depth_pred, depth, valid, *, min_depth: float = 1e-3, max_depth: float):
  """The one-head baseline under Metric-Solver's loss: L2 on depth / max_depth.

  mean((pred - gt)^2) / max_depth^2 on valid pixels with min_depth <= gt <= max_depth,
  as the near head's L2 on d / a with a = max_depth (docs/METHOD.md, "Loss"). It
  weights an error of e metres by 1 / max_depth^2 at every depth, where SiLog
  weights it by about 1 / gt^2: the loss-controlled twin of the ablation.

  Args:
    depth_pred: [B, H, W] metres.
    depth, valid: [B, H, W] ground truth and its mask.

  Returns:
    (loss, dict(loss=loss)).
  """
  depth = jnp.asarray(depth, jnp.float32)
  mask = jnp.asarray(valid, bool) & (depth >= min_depth) & (depth <= max_depth)
  error = (depth_pred.astype(jnp.float32) - jnp.where(mask, depth, 0.0)) / max_depth
  loss = masked_mean(error ** 2, mask)
  return loss, dict(loss=loss)
