"""LayerNorm whose gradient keeps its input and two values per token.

Autodiff of flax's `nn.LayerNorm` saves the normalized tokens besides the
input: in the ViT-S train step at 518x518, batch 2, two `[B, N, width]`
buffers per LayerNorm, 0.2 GB of the planned peak over 24 norms (the live
ranges behind `bench/step_memory.py`). Here the backward recomputes
`(x - mean) * rstd` from x, the mean and the reciprocal standard deviation,
fused into the gradient's elementwise work.

Same parameters (`scale`, `bias`) and arithmetic as `flax.linen.LayerNorm`
with its defaults: float32 statistics, variance as `E[x^2] - E[x]^2` clipped
at 0. `layer_norm_dense` is a LayerNorm and the Dense layer after it (the
ViT blocks' norm1 -> qkv and norm2 -> fc1): the normalized tokens, which the
kernel's gradient reads, are recomputed as well (0.1 GB of the same plan).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from msjax.kernels.model import matmul, recompute


def _statistics(x, epsilon):
  x = x.astype(jnp.float32)
  mean = jnp.mean(x, axis=-1, keepdims=True)
  variance = jnp.maximum(jnp.mean(x * x, axis=-1, keepdims=True) - mean * mean, 0.0)
  return mean, jax.lax.rsqrt(variance + epsilon)


def _normalize(x, scale, bias, mean, rstd, dtype):
  y = (x.astype(jnp.float32) - mean) * rstd * scale.astype(jnp.float32) + bias.astype(jnp.float32)
  return y.astype(dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def layer_norm(x, scale, bias, epsilon: float, dtype):
  """`(x - mean) / sqrt(var + epsilon) * scale + bias` over the last axis of
  x `[..., width]`; scale and bias `[width]`; the result in `dtype`."""
  return _normalize(x, scale, bias, *_statistics(x, epsilon), dtype)


def _forward(x, scale, bias, epsilon, dtype):
  mean, rstd = _statistics(x, epsilon)
  return _normalize(x, scale, bias, mean, rstd, dtype), (x, scale, mean, rstd)


def _backward(epsilon, dtype, residuals, d_y):
  del epsilon, dtype
  x, scale, mean, rstd = residuals
  d_y = d_y.astype(jnp.float32)
  # Tied to d_y as `recompute.after` does, but elementwise: fused into this
  # loop, it planned 20 MB less in the ViT-S step than the one-element tie.
  normalized = (x.astype(jnp.float32) + 0 * d_y - mean) * rstd
  d_normalized = d_y * scale.astype(jnp.float32)
  # d_x = rstd * (d_n - mean(d_n) - n * mean(d_n * n)) over the normalized axis.
  d_x = rstd * (d_normalized - jnp.mean(d_normalized, axis=-1, keepdims=True)
                - normalized * jnp.mean(d_normalized * normalized, axis=-1, keepdims=True))
  batch_axes = tuple(range(x.ndim - 1))
  d_scale = jnp.sum(d_y * normalized, axis=batch_axes)
  d_bias = jnp.sum(d_y, axis=batch_axes)
  # bias and scale share a dtype.
  return d_x.astype(x.dtype), d_scale.astype(scale.dtype), d_bias.astype(scale.dtype)


layer_norm.defvjp(_forward, _backward)


class LayerNorm(nn.Module):
  """`flax.linen.LayerNorm(epsilon, dtype=dtype)` with `layer_norm`'s gradient."""
  epsilon: float = 1e-6
  dtype: Any = None

  @nn.compact
  def __call__(self, x):
    scale, bias = LayerNormWeights.parameters(self, x.shape[-1])
    dtype = self.dtype or jnp.result_type(x, jnp.float32)
    return layer_norm(x, scale, bias, float(self.epsilon), jnp.dtype(dtype))


class LayerNormWeights(nn.Module):
  """A LayerNorm's parameters without the normalization, for a caller that
  normalizes them itself (`layer_norm_dense`): `__call__(width)` -> (scale, bias)."""

  @staticmethod
  def parameters(module: nn.Module, width: int):
    return (module.param("scale", nn.initializers.ones, (width,), jnp.float32),
            module.param("bias", nn.initializers.zeros, (width,), jnp.float32))

  @nn.compact
  def __call__(self, width: int):
    return self.parameters(self, width)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7))
def layer_norm_dense(x, scale, bias, kernel, dense_bias, epsilon: float, dtype, dot_general=lax.dot_general):
  """`layer_norm(x, scale, bias) @ kernel + dense_bias`: x `[..., width]`,
  kernel `[width, n]` and dense_bias `[n]` in `dtype` -> `[..., n]`, the
  product by `dot_general` (msjax/kernels/model/matmul.py's for rounded matmuls).
  The gradient keeps what layer_norm's keeps, not the normalized tokens,
  which the kernel's gradient reads: it recomputes them."""
  return matmul.dense_product(dot_general, layer_norm(x, scale, bias, epsilon, dtype), kernel) + dense_bias


def _dense_forward(x, scale, bias, kernel, dense_bias, epsilon, dtype, dot_general):
  mean, rstd = _statistics(x, epsilon)
  y = _normalize(x, scale, bias, mean, rstd, dtype)
  out = matmul.dense_product(dot_general, y, kernel) + dense_bias
  return out, (x, scale, bias, kernel, mean, rstd, dense_bias)


def _dense_backward(epsilon, dtype, dot_general, residuals, d_out):
  x, scale, bias, kernel, mean, rstd, dense_bias = residuals
  # Tied to d_out: else XLA normalizes again during the forward and keeps it.
  y = _normalize(recompute.after(x, d_out), scale, bias, mean, rstd, dtype)
  (d_kernel,) = jax.vjp(lambda k: matmul.dense_product(dot_general, y, k), kernel)[1](d_out)
  (d_y,) = jax.vjp(lambda t: matmul.dense_product(dot_general, t, kernel), y)[1](d_out)
  d_dense_bias = jnp.sum(d_out.astype(jnp.float32).reshape(-1, d_out.shape[-1]), 0)
  d_x, d_scale, d_bias = _backward(epsilon, dtype, (x, scale, mean, rstd), d_y)
  return d_x, d_scale, d_bias, d_kernel, d_dense_bias.astype(dense_bias.dtype)


layer_norm_dense.defvjp(_dense_forward, _dense_backward)
