"""The exact GELU, `x * Phi(x)`, whose gradient keeps only its input.

Autodiff of `0.5 * x * erfc(-x / sqrt(2))` saves, besides x and the output
(which fc2's kernel gradient needs), two more `[tokens, 4 * width]` buffers
per MLP for the erfc and its derivative: 0.4 GB of the planned peak in the
ViT-S train step at 518x518, batch 2 (the live ranges behind
`bench/step_memory.py`). Here the backward recomputes `Phi(x)` and `phi(x)`
from x, elementwise and fused into the product with the incoming gradient,
and only x is saved. In the ViT's MLP, fc2 recomputes the GELU's output
too (msjax/kernels/model/scaled_dense.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from msjax.kernels.model import recompute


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

