"""The sliding-anchor depth representation: encode, decode, fuse (docs/METHOD.md).

Pure functions on arrays of any shape; `anchor` is a scalar or an array
that broadcasts against the depth (e.g. `[B, 1, 1]` for per-example anchors),
so they work per pixel, per image, under `jax.vmap` and inside `jax.jit`.

With `d` metric depth, `a` the anchor and `k` the far-field rate:

  near target  d_sn = d / a             where d <= a   (0 elsewhere)
  far target   d_tf = exp(-k (d - a))   where d >= a   (0 elsewhere; d = inf gives 0)
  mask target  m    = 1[d <= a]                        (0 where d is NaN)
  decode near  a * d_sn
  decode far   a - ln(clip(d_tf, eps, 1)) / k, and +inf where d_tf < eps
  fuse         near if m > 0.5 else far (hard),  or  m * near + (1 - m) * far (soft)
  fuse_auto    every anchor of the pool: each pixel takes the near depth of the
               smallest anchor whose mask says near; pixels no anchor calls near
               take the far depth of the largest anchor

One rule for "infinitely far": every decode here reports it as `+inf`. With the
default eps = 1e-6 the largest finite far depth is a + ln(1e6) / k ~ a + 552 m.

The `no_mask` ablation fuses without a mask by truncating at the anchor:
targets min(d, a) / a and exp(-k max(d - a, 0)) on every pixel, and depth
= a * d_sn + (-ln d_tf) / k, which is exactly min(d, a) + max(d - a, 0) = d.

Array namespace: the decode and fuse functions take `xp`, the module of array
functions they compute with: `jax.numpy` by default, or `torch` (the PyTorch
model in msjax/convert/torch_model.py runs this one definition on tensors) or
`numpy`. jax is imported only when `xp` is left to its default, so the PyTorch
model needs no jax. The targets are training-only and always `jax.numpy`.
"""

from __future__ import annotations

from typing import Sequence

DEFAULT_K = 0.025
DEFAULT_EPS = 1e-6


def _namespace(xp):
  """`xp`, or jax.numpy for None (imported here, not at module level: see the module docstring)."""
  if xp is None:
    import jax.numpy as jnp
    return jnp
  return xp


def _float32(x, xp):
  return xp.asarray(x, dtype=xp.float32)


def encode_targets(depth, anchor, k: float = DEFAULT_K):
  """Training targets of one anchor.

  Args:
    depth: metric depth, any shape; `inf` for sky, NaN for unknown.
    anchor: anchor depth in metres, broadcastable against `depth`.
    k: far-field rate.

  Returns:
    (d_sn, d_tf, m), float32 arrays of the broadcast shape: the near target
    (0 where d > a), the far target (0 where d < a) and the near mask.
  """
  jnp = _namespace(None)
  depth = jnp.asarray(depth, jnp.float32)
  anchor = jnp.asarray(anchor, jnp.float32)
  known = ~jnp.isnan(depth)
  near = known & (depth <= anchor)
  far = known & (depth >= anchor)
  d_sn = jnp.where(near, depth / anchor, 0.0)
  # exp(-k * inf) is exactly 0: sky needs no special case.
  d_tf = jnp.where(far, jnp.exp(-k * (jnp.where(far, depth, anchor) - anchor)), 0.0)
  return d_sn, d_tf, near.astype(jnp.float32)


def encode_targets_truncated(depth, anchor, k: float = DEFAULT_K):
  """Targets of the `no_mask` ablation: both heads see every pixel.

  Returns (d_sn, d_tf, m) as `encode_targets`, with d_sn = min(d, a) / a and
  d_tf = exp(-k max(d - a, 0)); NaN depth gives zeros.
  """
  jnp = _namespace(None)
  depth = jnp.asarray(depth, jnp.float32)
  anchor = jnp.asarray(anchor, jnp.float32)
  known = ~jnp.isnan(depth)
  d = jnp.where(known, depth, anchor)
  d_sn = jnp.where(known, jnp.minimum(d, anchor) / anchor, 0.0)
  d_tf = jnp.where(known, jnp.exp(-k * jnp.maximum(d - anchor, 0.0)), 0.0)
  m = (known & (depth <= anchor)).astype(jnp.float32)
  return d_sn, d_tf, m


def decode_near(d_sn, anchor, *, xp=None):
  """Metres from the near representation: `a * d_sn`."""
  xp = _namespace(xp)
  return _float32(anchor, xp) * _float32(d_sn, xp)


def far_offset(d_tf, k: float = DEFAULT_K, eps: float = DEFAULT_EPS, *, xp=None):
  """Metres beyond the anchor, `-ln(d_tf) / k`; `+inf` where d_tf < eps."""
  xp = _namespace(xp)
  d_tf = _float32(d_tf, xp)
  offset = -xp.log(xp.clip(d_tf, eps, 1.0)) / k
  return xp.where(d_tf < eps, xp.inf, offset)


def decode_far(d_tf, anchor, k: float = DEFAULT_K, eps: float = DEFAULT_EPS, *, xp=None):
  """Metres from the far representation: `a - ln(clip(d_tf, eps, 1)) / k`, inf below eps."""
  xp = _namespace(xp)
  return _float32(anchor, xp) + far_offset(d_tf, k, eps, xp=xp)


def fuse(d_sn, d_tf, mask_prob, anchor, k: float = DEFAULT_K, eps: float = DEFAULT_EPS,
         hard: bool = False, *, xp=None):
  """Metric depth of one anchor from both heads and the near-mask probability.

  Hard (the paper's binary mask, Sec. 3.2; what every reported number uses):
  near where m > 0.5, else far. Soft: m * near + (1 - m) * far, which is
  `inf` wherever the far depth is infinite and m < 1 (and exactly `near` where
  m == 1, not NaN).
  """
  xp = _namespace(xp)
  near = decode_near(d_sn, anchor, xp=xp)
  far = decode_far(d_tf, anchor, k, eps, xp=xp)
  mask_prob = _float32(mask_prob, xp)
  if hard:
    return xp.where(mask_prob > 0.5, near, far)
  # Where m == 1 the far term must vanish even when far is inf (0 * inf is NaN).
  return mask_prob * near + (1.0 - mask_prob) * xp.where(mask_prob >= 1.0, 0.0, far)


def fuse_auto(d_sn, mask_prob, d_tf_largest, anchors: Sequence[float], k: float = DEFAULT_K,
              eps: float = DEFAULT_EPS, *, xp=None):
  """Metric depth from every anchor of the pool, with no anchor chosen beforehand.

  Each pixel takes the near depth of the smallest anchor whose mask says near
  (m > 0.5: the smallest anchor that still covers the pixel resolves it
  finest, Sec. 3.3); pixels that no anchor calls near take the far depth of
  the largest anchor. The rule is msjax's choice (docs/METHOD.md, "auto").

  Args:
    d_sn: [A, ...] the near head's output for anchors[0], ..., anchors[A-1].
    mask_prob: [A, ...] sigmoid(mask logit) for the same anchors.
    d_tf_largest: [...] the far head's output for the largest anchor, the only
      far output the rule reads.
    anchors: A anchor depths in metres, in any order (the rule goes by depth).
    k, eps: as `decode_far`.
    xp: the array namespace (see the module docstring).

  Returns:
    [...] metres, `inf` where infinitely far.
  """
  xp = _namespace(xp)
  anchors = [float(a) for a in anchors]
  if len(anchors) != d_sn.shape[0] or len(anchors) != mask_prob.shape[0]:
    raise ValueError(f"fuse_auto: {len(anchors)} anchors, but d_sn {tuple(d_sn.shape)} and mask_prob "
                     f"{tuple(mask_prob.shape)} need them on axis 0")
  by_depth = sorted(range(len(anchors)), key=lambda j: anchors[j])
  depth = decode_far(d_tf_largest, anchors[by_depth[-1]], k, eps, xp=xp)
  # Largest to smallest: a smaller anchor that says near overwrites a larger one.
  for j in reversed(by_depth):
    depth = xp.where(_float32(mask_prob[j], xp) > 0.5, decode_near(d_sn[j], anchors[j], xp=xp), depth)
  return depth


def fuse_truncated(d_sn, d_tf, anchor, k: float = DEFAULT_K, eps: float = DEFAULT_EPS, *, xp=None):
  """Depth of the `no_mask` ablation: a * d_sn + (-ln d_tf) / k (inf below eps)."""
  return decode_near(d_sn, anchor, xp=xp) + far_offset(d_tf, k, eps, xp=xp)
