"""The CPU form of DINOv2 (msjax/models/vit.py), with the same parameters.

Each block is the reference's `x + ls1(attn(norm1(x)))`, `x + ls2(mlp(norm2(x)))`
with its pieces fused for XLA:CPU and msjax's kernels: each LayerNorm runs
inside the Dense layer after it (`NormDense`, whose gradient recomputes the
normed tokens instead of keeping them), the LayerScale and fc2's GELU inside
the Dense layer that feeds them (`ScaledDense`), and the attention is
msjax's kernel (`token_attention`, forward and backward).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from msjax.kernels.model import matmul
from msjax.kernels.model.attention import token_attention
from msjax.kernels.model.gelu import exact_gelu
from msjax.kernels.model.layer_norm import LayerNorm, LayerNormWeights, layer_norm, layer_norm_dense
from msjax.kernels.model.scaled_dense import scaled_dense
from msjax.kernels.options import KernelOptions
from msjax.models import vit
from msjax.models.vit import LN_EPS, SwiGLU, dense_init, swiglu_hidden



class Attention(nn.Module):
  heads: int
  dtype: Any = jnp.float32
  matmul_dtype: Any = None  # see msjax/kernels/model/matmul.py
  options: KernelOptions = KernelOptions()

  @nn.compact
  def __call__(self, x, norm, gamma):  # [B, N, D], norm1's (scale, bias), the LayerScale after proj [D]
    d = x.shape[-1]
    # The fused qkv's output axis is laid out (3, heads, head_dim), as in torch.
    qkv = NormDense(3 * d, self.dtype, self.matmul_dtype, name="qkv")(x, norm)
    return ScaledDense(d, None, self.dtype, self.matmul_dtype, name="proj")(
        token_attention(qkv, self.heads, self.options), gamma)


def _dense_parameters(module: nn.Module, in_features: int, features: int):
  """nn.Dense's parameters as `dense` makes them: kernel `[in, features]`, bias `[features]`."""
  return (module.param("kernel", dense_init, (in_features, features), jnp.float32),
          module.param("bias", nn.initializers.zeros, (features,), jnp.float32))


class NormDense(nn.Module):
  """`nn.Dense(features)(LayerNorm(x))` with nn.Dense's parameters (the norm's
  are the caller's), the gradient of layer_norm.py's layer_norm_dense."""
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
  the gradient of scaled_dense.py's scaled_dense (it keeps only a)."""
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
  # An accelerator's choice (msjax/models/vit.py); the same function here, which
  # msjax's attention computes on a CPU whatever the config says (a checkpoint
  # of a pod config predicts on a CPU as it is).
  attention: str = "xla"
  matmul_dtype: Any = None
  options: KernelOptions = KernelOptions()

  @nn.compact
  def __call__(self, x):  # [B, N, D]
    d = x.shape[-1]
    # The norms are applied inside the Dense layers after them (NormDense).
    norm = lambda name: LayerNormWeights(name=name)(d)
    x = x + Attention(self.heads, self.dtype, self.matmul_dtype, self.options, name="attn")(
        x, norm("norm1"), LayerScale(name="ls1")(d))
    if self.ffn == "swiglu":
      ffn = SwiGLU(swiglu_hidden(d, self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
      normed = layer_norm(x, *norm("norm2"), LN_EPS, jnp.dtype(self.dtype))
      return x + ffn(normed) * LayerScale(name="ls2")(d).astype(x.dtype)
    mlp = Mlp(int(d * self.mlp_ratio), self.dtype, self.matmul_dtype, name="mlp")
    return x + mlp(x, norm("norm2"), LayerScale(name="ls2")(d))


@functools.cache
def _block_with(options: KernelOptions):
  """`Block` with `options` as its default: msjax/models/vit.py's DINOv2
  builds its blocks with the reference's arguments only."""
  if options == KernelOptions():
    return Block
  return type("Block", (Block,), {"__annotations__": {"options": KernelOptions}, "options": options,
                                  "__module__": __name__})


class DINOv2(vit.DINOv2):
  """msjax/models/vit.py's DINOv2 with the fused Block and LayerNorm above;
  `options`: which of msjax's CPU kernels run (msjax/kernels/options.py)."""
  options: KernelOptions = KernelOptions()

  def block_class(self):
    return _block_with(self.options)

  def norm_class(self):
    return LayerNorm
