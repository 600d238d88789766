"""The exact GELU, `x * Phi(x)`, whose gradient keeps only its input.

Autodiff of `0.5 * x * erfc(-x / sqrt(2))` saves, besides x and the output
(which fc2's kernel gradient needs), two more `[tokens, 4 * width]` buffers
per MLP for the erfc and its derivative: 0.4 GB of the planned peak in the
ViT-S train step at 518x518, batch 2 (the live ranges behind
`bench/step_memory.py`). Here the backward recomputes `Phi(x)` and `phi(x)`
from x, elementwise and fused into the product with the incoming gradient,
and only x is saved. `gelu_dense` goes one step further for the MLP: fused
with fc2, whose kernel gradient needs the GELU's output, it recomputes that
too (0.2 GB less planned in the same step).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from msjax.models import recompute


@jax.custom_vjp
def exact_gelu(x):
  """`x * Phi(x)`, Phi the standard normal CDF: `jax.nn.gelu(x, approximate=False)`
  and torch's `nn.GELU()`, for any shape."""
  return jax.nn.gelu(x, approximate=False)


def _forward(x):
  return exact_gelu(x), x


def _backward(x, d_y):
  x = recompute.after(x, d_y)  # else XLA merges Phi(x) with the forward's erfc and keeps it
  # d/dx x Phi(x) = Phi(x) + x phi(x), phi the standard normal density.
  cdf = 0.5 * lax.erfc(-x * np.sqrt(0.5).astype(x.dtype))
  density = jnp.exp(-0.5 * x * x) * np.asarray(1 / np.sqrt(2 * np.pi), x.dtype)
  return (d_y * (cdf + x * density),)


exact_gelu.defvjp(_forward, _backward)


def _dense(dot_general, a, kernel):
  return dot_general(a, kernel, (((a.ndim - 1,), (0,)), ((), ())))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def gelu_dense(h, kernel, bias, dot_general=lax.dot_general):
  """`exact_gelu(h) @ kernel + bias` (an MLP's GELU and fc2): h `[..., k]`,
  kernel `[k, n]`, bias `[n]` -> `[..., n]`, the product by `dot_general`
  (msjax/models/matmul.py's for rounded matmuls). Its gradient keeps h and
  recomputes the GELU for fc2's kernel gradient: autodiff keeps both h and
  the GELU's output, `[tokens, 4 * width]` each."""
  return _dense(dot_general, exact_gelu(h), kernel) + bias


def _gelu_dense_forward(h, kernel, bias, dot_general):
  return gelu_dense(h, kernel, bias, dot_general), (h, kernel, jnp.zeros((), bias.dtype))


def _gelu_dense_backward(dot_general, residuals, d_y):
  h, kernel, bias_dtype = residuals
  h = recompute.after(h, d_y)  # else XLA computes the GELU again during the forward and keeps it
  a, gelu_vjp = jax.vjp(exact_gelu, h)
  _, dense_vjp = jax.vjp(functools.partial(_dense, dot_general), a, kernel)
  d_a, d_kernel = dense_vjp(d_y)
  d_bias = jnp.sum(d_y.reshape(-1, d_y.shape[-1]), 0, dtype=jnp.float32).astype(bias_dtype.dtype)
  return gelu_vjp(d_a)[0], d_kernel, d_bias


gelu_dense.defvjp(_gelu_dense_forward, _gelu_dense_backward)
