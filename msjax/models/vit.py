"""DINOv2 ViT encoder (Oquab et al. 2023) as Depth Anything V2 uses it.

Module and parameter names mirror the official PyTorch state_dict
(`patch_embed.proj`, `blocks.{i}.attn.qkv`, `ls1.gamma`, ...) so that a
checkpoint converts by renaming. Patch 14, class token, learned position
embedding for a 37x37 grid (518 px), LayerScale, exact GELU, LayerNorm eps 1e-6.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from msjax.models import layers, matmul
from msjax.models.attention import token_attention
from msjax.models.gelu import exact_gelu
from msjax.models.layer_norm import LayerNorm, LayerNormWeights, layer_norm, layer_norm_dense
from msjax.models.scaled_dense import scaled_dense

PATCH = 14
LN_EPS = 1e-6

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


class PatchEmbed(nn.Module):
  width: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, images):  # [B, H, W, 3] -> [B, h, w, D]
    return nn.Conv(self.width, (PATCH, PATCH), strides=(PATCH, PATCH),
                   padding="VALID", dtype=self.dtype, name="proj")(images)


def dense(features: int, name: str, dtype, matmul_dtype):
  return nn.Dense(features, dtype=dtype, kernel_init=dense_init,
                  dot_general=matmul.dot_general(matmul_dtype), name=name)


class Attention(nn.Module):
  heads: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None  # see msjax/models/matmul.py

  @nn.compact
  def __call__(self, x, norm, gamma):  # [B, N, D], norm1's (scale, bias), the LayerScale after proj [D]
    d = x.shape[-1]
    # The fused qkv's output axis is laid out (3, heads, head_dim), as in torch.
    qkv = NormDense(3 * d, self.dtype, self.matmul_dtype, name="qkv")(x, norm)
    return ScaledDense(d, None, self.dtype, self.matmul_dtype, name="proj")(
        token_attention(qkv, self.heads), gamma)


def _dense_parameters(module: nn.Module, in_features: int, features: int):
  """nn.Dense's parameters as `dense` makes them: kernel `[in, features]`, bias `[features]`."""
  return (module.param("kernel", dense_init, (in_features, features), jnp.float32),
          module.param("bias", nn.initializers.zeros, (features,), jnp.float32))


class NormDense(nn.Module):
  """`nn.Dense(features)(LayerNorm(x))` with nn.Dense's parameters (the norm's
  are the caller's), the gradient of msjax.models.layer_norm.layer_norm_dense."""
  features: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x, norm):  # [..., k], (scale, bias) [k] -> [..., features]
    kernel, bias = _dense_parameters(self, x.shape[-1], self.features)
    kernel, bias = nn.dtypes.promote_dtype(kernel, bias, dtype=self.dtype)
    return layer_norm_dense(x, *norm, kernel, bias, LN_EPS, jnp.dtype(self.dtype),
                            matmul.dot_general(self.matmul_dtype))


class ScaledDense(nn.Module):
  """`nn.Dense(features)(activation(a)) * gamma` with nn.Dense's parameters and
  the gradient of msjax.models.scaled_dense (it keeps only a)."""
  features: int
  activation: Any = None
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, a, gamma):  # [..., k], [features] -> [..., features]
    kernel, bias = _dense_parameters(self, a.shape[-1], self.features)
    a, kernel, bias, gamma = nn.dtypes.promote_dtype(a, kernel, bias, gamma, dtype=self.dtype)
    return scaled_dense(a, kernel, bias, gamma, self.activation, matmul.dot_general(self.matmul_dtype))


class Mlp(nn.Module):
  hidden: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x, norm, gamma):  # [B, N, D], norm2's (scale, bias), the LayerScale after fc2 [D]
    h = NormDense(self.hidden, self.dtype, self.matmul_dtype, name="fc1")(x, norm)
    # torch's nn.GELU is exact; applied inside fc2, whose gradient then keeps h only.
    return ScaledDense(x.shape[-1], exact_gelu, self.dtype, self.matmul_dtype, name="fc2")(h, gamma)


class SwiGLU(nn.Module):
  """DINOv2's SwiGLUFFNFused (vitg): w12 holds both halves, gate first."""
  hidden: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):
    h = dense(2 * self.hidden, "w12", self.dtype, self.matmul_dtype)(x)
    gate, up = jnp.split(h, 2, axis=-1)
    return dense(x.shape[-1], "w3", self.dtype, self.matmul_dtype)(nn.silu(gate) * up)


class LayerScale(nn.Module):
  """DINOv2's LayerScale parameter: `__call__(width)` -> gamma `[width]`,
  which the branch's last Dense layer multiplies by (ScaledDense)."""
  init_value: float = 1.0

  @nn.compact
  def __call__(self, width: int):
    return self.param("gamma", nn.initializers.constant(self.init_value), (width,), jnp.float32)


class Block(nn.Module):
  heads: int
  mlp_ratio: float
  ffn: str = "mlp"
  dtype: Any = jnp.float32
  matmul_dtype: Any = None

  @nn.compact
  def __call__(self, x):  # [B, N, D]
    d = x.shape[-1]
    # The norms are applied inside the Dense layers after them (NormDense).
    norm = lambda name: LayerNormWeights(name=name)(d)
    x = x + Attention(self.heads, self.dtype, self.matmul_dtype, name="attn")(
        x, norm("norm1"), LayerScale(name="ls1")(d))
    if self.ffn == "swiglu":
      ffn = SwiGLU(swiglu_hidden(d, self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
      normed = layer_norm(x, *norm("norm2"), LN_EPS, jnp.dtype(self.dtype))
      return x + ffn(normed) * LayerScale(name="ls2")(d).astype(x.dtype)
    mlp = Mlp(int(d * self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
    return x + mlp(x, norm("norm2"), LayerScale(name="ls2")(d))


def _on_explicit_axes(x) -> bool:
  """Whether x's type names a mesh with Explicit axes: there every op
  needs its operands' shardings to agree, which msjax's layers (written for
  Auto axes, where XLA propagates them) do not arrange."""
  mesh = getattr(getattr(jax.typeof(x), "sharding", None), "mesh", None)
  return any(axis == jax.sharding.AxisType.Explicit for axis in getattr(mesh, "axis_types", ()))


class DINOv2(nn.Module):
  """Returns the normed patch tokens of the tapped blocks, `taps` 0-based.

  `__call__(images [B, H, W, 3])` -> tuple of `[B, H/14, W/14, width]`, one per
  tap. H and W must be multiples of 14.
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
  remat: bool = False
  matmul_dtype: Any = None  # bfloat16: the Dense layers on AMX (msjax/models/matmul.py)

  @nn.compact
  def __call__(self, images):
    b, height, width, _ = images.shape
    if height % PATCH or width % PATCH:
      raise ValueError(f"images: height and width must be multiples of {PATCH}, "
                       f"got {height}x{width}")
    if _on_explicit_axes(images):
      raise ValueError(
          "images: sharded over a mesh with Explicit axes (jax.make_mesh's default, under jax.set_mesh); "
          "msjax's models run under Auto axes: msjax.parallel.make_mesh, or jax.make_mesh(..., "
          "axis_types=(jax.sharding.AxisType.Auto,) * len(axis_names))")
    if max(self.taps) != self.depth - 1:
      # Blocks after the last tap would be weights that never run.
      raise ValueError(f"encoder taps {tuple(self.taps)}: the last tap must be the "
                       f"last block ({self.depth - 1})")
    d = self.width
    x = PatchEmbed(d, self.dtype, name="patch_embed")(images.astype(self.dtype))
    h, w = x.shape[1], x.shape[2]
    x = x.reshape(b, h * w, d)

    cls_token = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, d))
    pos_embed = self.param("pos_embed", nn.initializers.truncated_normal(0.02),
                           (1, 1 + self.grid * self.grid, d))
    # Unused at inference; kept so the tree maps one-to-one onto DINOv2's.
    self.param("mask_token", nn.initializers.zeros, (1, d))
    x = jnp.concatenate([jnp.broadcast_to(cls_token, (b, 1, d)).astype(x.dtype), x], 1)
    x = x + interpolate_pos_embed(pos_embed, (h, w), self.interpolate_offset).astype(x.dtype)

    block = nn.remat(Block) if self.remat else Block
    norm = LayerNorm(LN_EPS, dtype=self.dtype, name="norm")
    outputs = []
    for i in range(self.depth):
      x = block(self.heads, self.mlp_ratio, self.ffn, self.dtype, self.matmul_dtype,
                name=f"blocks_{i}")(x)
      if i in self.taps:
        outputs.append(norm(x)[:, 1:].reshape(b, h, w, d))
    return tuple(outputs)
