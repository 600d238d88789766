"""Keep a backward pass's recomputation in the backward pass.

A custom gradient that recomputes from its residuals (the attention weights
from q and k, the GELU's Phi(x) and, before fc2, its output, a LayerNorm's
normalized tokens, a conv's padded input for its kernel gradient) needs
nothing from the incoming gradient to start. XLA:CPU's
scheduler then runs the recomputation early, during the forward, and keeps
its result live until the backward needs it: in the ViT-S train step at
518x518, batch 2, that held every layer's `[B, heads, N, N]` logits at once
(1.08 GB). `lax.optimization_barrier` does not prevent it on CPU: XLA:CPU
expands the barrier before it schedules.
"""

from __future__ import annotations

import jax.numpy as jnp


def after(x, gradient):
  """x, made to depend on one element of `gradient`, so that what is computed
  from it waits for the gradient. The value is x's (`0 * g` is 0 for a finite
  g; XLA does not fold it for floats, since it is NaN for an infinite g). A
  non-finite first element makes all of x NaN: the gradient it feeds is then
  non-finite anyway, and the train step skips it."""
  first = gradient.reshape(-1)[0]
  return x + (0 * first).astype(x.dtype)
