"""A Dense layer and DINOv2's LayerScale after it, whose gradient keeps only the input.

Each ViT block ends both of its branches with `(a @ kernel + bias) * gamma`
(attn.proj then ls1, mlp.fc2 then ls2), and the MLP's fc2 reads GELU(h).
Autodiff keeps the Dense layer's output for gamma's gradient and, in the
MLP, the GELU's output beside h for fc2's kernel gradient: 25 MB per ViT-S
block at 518x518, batch 2 (the live ranges behind bench/step_memory.py).
Here only the input is kept:

- gamma's gradient, `sum_m d_y[m, n] * z[m, n]` with `z = x @ kernel + bias`,
  is `sum_k kernel[k, n] * H[k, n] + bias[n] * sum_m d_y[m, n]` with
  `H = x^T d_y`, and `H * gamma` is the kernel's gradient: no extra product;
- the GELU is recomputed from h in the backward, tied to the incoming
  gradient (msjax/kernels/model/recompute.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from msjax.kernels.model import matmul, recompute


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def scaled_dense(a, kernel, bias, gamma, activation=None, dot_general=lax.dot_general):
  """`(activation(a) @ kernel + bias) * gamma`: a `[..., k]`, kernel `[k, n]`,
  bias and gamma `[n]` -> `[..., n]`; `activation` None or an elementwise
  function (msjax/kernels/model/gelu.py's exact_gelu); the product by `dot_general`
  (msjax/kernels/model/matmul.py's for rounded matmuls)."""
  x = a if activation is None else activation(a)
  return (matmul.dense_product(dot_general, x, kernel) + bias) * gamma


def _forward(a, kernel, bias, gamma, activation, dot_general):
  return scaled_dense(a, kernel, bias, gamma, activation, dot_general), (a, kernel, bias, gamma)


def _backward(activation, dot_general, residuals, d_y):
  a, kernel, bias, gamma = residuals
  if activation is None:
    x, activation_vjp = a, None
  else:  # tied: else XLA computes the activation again during the forward and keeps it
    x, activation_vjp = jax.vjp(activation, recompute.after(a, d_y))
  f32 = lambda t: t.astype(jnp.float32)
  (h,) = jax.vjp(lambda k: matmul.dense_product(dot_general, x, k), kernel)[1](d_y)  # x^T d_y, [k, n]
  (d_x,) = jax.vjp(lambda t: matmul.dense_product(dot_general, t, kernel), x)[1](d_y * gamma)
  d_y_sum = jnp.sum(f32(d_y).reshape(-1, d_y.shape[-1]), 0)
  d_gamma = jnp.sum(f32(kernel) * f32(h), 0) + f32(bias) * d_y_sum
  d_kernel = (f32(h) * f32(gamma)).astype(kernel.dtype)
  d_bias = (d_y_sum * f32(gamma)).astype(bias.dtype)
  d_a = d_x if activation_vjp is None else activation_vjp(d_x)[0]
  return d_a, d_kernel, d_bias, d_gamma.astype(gamma.dtype)


scaled_dense.defvjp(_forward, _backward)
