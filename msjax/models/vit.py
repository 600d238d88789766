"""DINOv2 (Oquab et al. 2023) as Depth Anything V2 uses it, in stock Flax.

Read beside DINOv2's `vision_transformer.py` and `layers/`: module and
parameter names mirror the official PyTorch state_dict (`patch_embed.proj`,
`blocks.{i}.attn.qkv`, `blocks.{i}.ls1.gamma`, ...), so a checkpoint converts
by renaming. Patch 14, a class token, learned position embeddings for a
37x37 grid (518 px) interpolated to other grids, LayerScale, exact GELU,
LayerNorm eps 1e-6. This is the model TPUs and GPUs run
(`model.impl="reference"`); msjax/kernels/model/vit.py is its CPU form with
the same parameters.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from msjax.models import layers

PATCH = 14
LN_EPS = 1e-6
ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn", "blocked")
# Query rows per step of the "blocked" attention: 1370 tokens (518 px) in 3 steps.
ATTENTION_QUERY_CHUNK = 512
REMAT_POLICIES = ("none", "dots_saveable", "dots_with_no_batch_dims_saveable", "full")

dense_init = nn.initializers.truncated_normal(0.02)


def swiglu_hidden(width: int, mlp_ratio: float) -> int:
  """DINOv2's SwiGLU hidden width: 2/3 of the MLP's, rounded up to 8."""
  return (int(int(width * mlp_ratio) * 2 / 3) + 7) // 8 * 8


def interpolate_pos_embed(pos_embed, grid_hw, offset: float):
  """DINOv2's `interpolate_pos_encoding` on `[1, 1 + g*g, D]` -> `[1, 1 + h*w, D]`.

  Bicubic in float32 with torch's scale-factor coordinate mapping and the
  `+offset` (0.1 in DINOv2) that keeps the rounded-down output size exact.
  """
  n = pos_embed.shape[1] - 1
  g = int(round(n ** 0.5))
  h, w = grid_hw
  if (h, w) == (g, g):
    return pos_embed
  cls_pos = pos_embed[:, :1]
  grid = pos_embed[:, 1:].astype(jnp.float32).reshape(1, g, g, -1)
  scale = ((h + offset) / g, (w + offset) / g)
  grid = layers.resize_bicubic(grid, (h, w), scale_factor=scale)
  grid = grid.reshape(1, h * w, -1).astype(pos_embed.dtype)
  return jnp.concatenate([cls_pos, grid], axis=1)


def blocked_attention(q, k, v, chunk: int = ATTENTION_QUERY_CHUNK):
  """softmax(q k^T / sqrt(d)) v, `chunk` query rows at a time: `[B, N, heads, d]` each -> `[B, N, heads, d]`.

  The same function as `jax.nn.dot_product_attention`'s "xla" form, which
  holds float32 logits `[B, heads, N, N]` and keeps them for the backward
  pass. Here each chunk's logits `[B, heads, chunk, N]` are formed, soft-maxed
  in float32 and contracted with v; the chunk is under `jax.checkpoint`, so
  the backward pass recomputes them from q, k, v instead of storing them: no
  N x N array outlives its chunk. Chunks are static slices (the last may be
  shorter), unrolled, so nothing is padded and XLA sees no loop.

  The logits leave the dot in q's dtype (accumulated in float32 by the
  hardware), as under torch's autocast, and are soft-maxed in float32. In
  bfloat16 that halves the bytes of the chunks' logits, the largest HBM
  traffic of a ViT-L train step on TPU (docs/SCALING.md). In float32 the
  arithmetic is the "xla" form's.
  """
  scale = q.shape[-1] ** -0.5  # 1/8 for 64-wide heads: exact in bfloat16

  @jax.checkpoint
  def rows(q_chunk, k, v):
    logits = jnp.einsum("bqhd,bkhd->bhqk", q_chunk, k) * scale
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v)

  n = q.shape[1]
  return jnp.concatenate([rows(q[:, i:i + chunk], k, v) for i in range(0, n, chunk)], axis=1)


def dot_product_attention(qkv, heads: int, implementation: str = "xla"):
  """Multi-head softmax attention on DINOv2's fused projection.

  qkv `[B, N, 3 D]`, its last axis laid out (3, heads, D / heads) as torch's
  `qkv(x).reshape(B, N, 3, heads, D // heads)` -> `[B, N, D]`. `implementation`:
  "xla" or "cudnn" (NVIDIA GPUs) are `jax.nn.dot_product_attention`'s;
  "blocked" is `blocked_attention` (any platform; no N x N array kept).
  """
  if implementation not in ATTENTION_IMPLEMENTATIONS:
    raise ValueError(f"model config attention {implementation!r}: expected one of "
                     f"{ATTENTION_IMPLEMENTATIONS}")
  b, n, _ = qkv.shape
  q, k, v = (t[:, :, 0] for t in jnp.split(qkv.reshape(b, n, 3, heads, -1), 3, axis=2))
  if implementation == "blocked":
    out = blocked_attention(q, k, v)
  else:
    out = jax.nn.dot_product_attention(q, k, v, implementation=implementation)  # [B, N, heads, D / heads]
  return out.reshape(b, n, -1)


def matmul_dot_general(matmul_dtype):
  """nn.Dense's `dot_general` that rounds both operands to `matmul_dtype` and
  accumulates in float32 (None: XLA's own, in the layer's dtype)."""
  if matmul_dtype is None:
    return lax.dot_general

  def rounded(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    del preferred_element_type
    out = lax.dot_general(lhs.astype(matmul_dtype), rhs.astype(matmul_dtype), dimension_numbers,
                          precision, preferred_element_type=jnp.float32)
    return out.astype(jnp.result_type(lhs, rhs))

  return rounded


class PatchEmbed(nn.Module):
  width: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, images):  # [B, H, W, 3] -> [B, h, w, D]
    return nn.Conv(self.width, (PATCH, PATCH), strides=(PATCH, PATCH),
                   padding="VALID", dtype=self.dtype, name="proj")(images)


class Attention(nn.Module):
  heads: int
  dtype: Any = jnp.float32
  implementation: str = "xla"
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):  # [B, N, D]
    d = x.shape[-1]
    dense = functools.partial(nn.Dense, dtype=self.dtype, kernel_init=dense_init,
                              dot_general=matmul_dot_general(self.matmul_dtype))
    qkv = dense(3 * d, name="qkv")(x)
    return dense(d, name="proj")(dot_product_attention(qkv, self.heads, self.implementation))


class Mlp(nn.Module):
  hidden: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):
    dense = functools.partial(nn.Dense, dtype=self.dtype, kernel_init=dense_init,
                              dot_general=matmul_dot_general(self.matmul_dtype))
    h = nn.gelu(dense(self.hidden, name="fc1")(x), approximate=False)  # torch's nn.GELU is exact
    return dense(x.shape[-1], name="fc2")(h)


class SwiGLU(nn.Module):
  """DINOv2's SwiGLUFFNFused (vitg): w12 holds both halves, gate first."""
  hidden: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):
    dense = functools.partial(nn.Dense, dtype=self.dtype, kernel_init=dense_init,
                              dot_general=matmul_dot_general(self.matmul_dtype))
    gate, up = jnp.split(dense(2 * self.hidden, name="w12")(x), 2, axis=-1)
    return dense(x.shape[-1], name="w3")(nn.silu(gate) * up)


class LayerScale(nn.Module):
  init_value: float = 1.0

  @nn.compact
  def __call__(self, x):
    gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],), jnp.float32)
    return x * gamma.astype(x.dtype)


class Block(nn.Module):
  heads: int
  mlp_ratio: float
  ffn: str = "mlp"
  dtype: Any = jnp.float32
  attention: str = "xla"
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):  # [B, N, D]
    d = x.shape[-1]
    norm = functools.partial(nn.LayerNorm, epsilon=LN_EPS, dtype=self.dtype)
    if self.ffn == "swiglu":
      mlp = SwiGLU(swiglu_hidden(d, self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
    else:
      mlp = Mlp(int(d * self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
    attn = Attention(self.heads, self.dtype, self.attention, self.matmul_dtype, name="attn")
    x = x + LayerScale(name="ls1")(attn(norm(name="norm1")(x)))
    x = x + LayerScale(name="ls2")(mlp(norm(name="norm2")(x)))
    return x


def remat(block, policy: str):
  """`block` (a Module class) under `policy`: "none", "full" (recompute all of
  it in the backward), or a `jax.checkpoint_policies` name (what to keep)."""
  if policy not in REMAT_POLICIES:
    raise ValueError(f"model config remat_policy {policy!r}: expected one of {REMAT_POLICIES}")
  if policy == "none":
    return block
  if policy == "full":
    return nn.remat(block)
  return nn.remat(block, policy=getattr(jax.checkpoint_policies, policy))


def check_inputs(images, taps: Sequence[int], depth: int):
  """The errors both forms of the encoder give for inputs they cannot run."""
  height, width = images.shape[1:3]
  if height % PATCH or width % PATCH:
    raise ValueError(f"images: height and width must be multiples of {PATCH}, got {height}x{width}")
  mesh = getattr(getattr(jax.typeof(images), "sharding", None), "mesh", None)
  if any(axis == jax.sharding.AxisType.Explicit for axis in getattr(mesh, "axis_types", ())):
    # Under Explicit axes every op needs its operands' shardings to agree,
    # which layers written for Auto axes (XLA propagates them) do not arrange.
    raise ValueError(
        "images: sharded over a mesh with Explicit axes (jax.make_mesh's default, under jax.set_mesh); "
        "msjax's models run under Auto axes: msjax.parallel.make_mesh, or jax.make_mesh(..., "
        "axis_types=(jax.sharding.AxisType.Auto,) * len(axis_names))")
  if max(taps) != depth - 1:
    # Blocks after the last tap would be weights that never run.
    raise ValueError(f"encoder taps {tuple(taps)}: the last tap must be the last block ({depth - 1})")


class DINOv2(nn.Module):
  """The normed patch tokens of the tapped blocks, `taps` 0-based.

  `__call__(images [B, H, W, 3])` -> tuple of `[B, H/14, W/14, width]`, one per
  tap (DAv2's `get_intermediate_layers(..., norm=True)` without the class
  token). H and W must be multiples of 14.
  """
  width: int
  depth: int
  heads: int
  taps: Sequence[int]
  mlp_ratio: float = 4.0
  ffn: str = "mlp"
  grid: int = 37
  interpolate_offset: float = 0.1
  dtype: Any = jnp.float32
  remat_policy: str = "none"
  attention: str = "xla"
  matmul_dtype: Any = None

  # The CPU form (msjax/kernels/model/vit.py) is this module with its own two.
  def block_class(self):
    return Block

  def norm_class(self):
    return nn.LayerNorm

  @nn.compact
  def __call__(self, images):
    check_inputs(images, self.taps, self.depth)
    b = images.shape[0]
    d = self.width
    x = PatchEmbed(d, self.dtype, name="patch_embed")(images.astype(self.dtype))
    h, w = x.shape[1:3]
    x = x.reshape(b, h * w, d)

    cls_token = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, d))
    pos_embed = self.param("pos_embed", nn.initializers.truncated_normal(0.02),
                           (1, 1 + self.grid * self.grid, d))
    # Unused at inference; kept so the tree maps one-to-one onto DINOv2's.
    self.param("mask_token", nn.initializers.zeros, (1, d))
    x = jnp.concatenate([jnp.broadcast_to(cls_token, (b, 1, d)).astype(x.dtype), x], 1)
    x = x + interpolate_pos_embed(pos_embed, (h, w), self.interpolate_offset).astype(x.dtype)

    block = remat(self.block_class(), self.remat_policy)
    norm = self.norm_class()(epsilon=LN_EPS, dtype=self.dtype, name="norm")
    outputs = []
    for i in range(self.depth):
      x = block(heads=self.heads, mlp_ratio=self.mlp_ratio, ffn=self.ffn, dtype=self.dtype,
                attention=self.attention, matmul_dtype=self.matmul_dtype, name=f"blocks_{i}")(x)
      if i in self.taps:
        outputs.append(norm(x)[:, 1:].reshape(b, h, w, d))
    return tuple(outputs)
