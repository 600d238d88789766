"""The JAX side of `attention_cpu.cc`: a ViT block's attention forward on CPU.

`token_attention_forward(qkv, heads)` takes the fused qkv projection
`[..., N, 3 * heads * head_dim]` (float32; head_dim a multiple of 16) and
returns the output `[..., N, heads * head_dim]` and the log-sum-exp
`[..., heads, N, 1]`, what msjax/models/attention.py's per-head forward
returns after its split and merge of the heads. Only where
`supported(qkv, heads)`: the caller keeps XLA's form otherwise.
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp

from msjax.kernels import library

ENABLED = True  # read when a program is traced: False keeps XLA's op (an A/B in one process)


def supported(qkv, heads: int) -> bool:
  """Whether the kernel runs this qkv: float32, head_dim a multiple of 16,
  a CPU backend and the library built (`ENABLED` read each time)."""
  return (ENABLED and jax.default_backend() == "cpu" and qkv.dtype == jnp.float32 and qkv.ndim >= 3 and qkv.shape[-1] % (3 * heads) == 0
          and (qkv.shape[-1] // (3 * heads)) % 16 == 0 and library.available())


def token_attention_forward(qkv, heads: int):
  if not library.available():
    raise RuntimeError("msjax's CPU kernels are not available (see the warning above); check supported() first")
  *lead, n, three_width = qkv.shape
  width = three_width // 3
  call = jax.ffi.ffi_call(
      "msjax_token_attention_forward",
      (jax.ShapeDtypeStruct((*lead, n, width), jnp.float32),
       jax.ShapeDtypeStruct((*lead, heads, n, 1), jnp.float32)),
      vmap_method="broadcast_all")  # the kernel folds leading axes into the batch
  return call(qkv, heads=np.int64(heads))
