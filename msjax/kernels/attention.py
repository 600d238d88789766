"""The JAX side of `attention_cpu.cc` and `attention_backward_cpu.cc`: a ViT
block's attention forward and backward on CPU.

`token_attention_forward(qkv, heads)` takes the fused qkv projection
`[..., N, 3 * heads * head_dim]` (float32; head_dim a multiple of 16) and
returns the output `[..., N, heads * head_dim]` and the log-sum-exp
`[..., heads, N, 1]`, what msjax/kernels/model/attention.py's per-head forward
returns after its split and merge of the heads.
`token_attention_backward(qkv, out, log_sum_exp, d_out, heads)` returns
qkv's gradient, what that module's per-head backward returns. Only where
`supported(qkv, heads)`: the caller keeps XLA's form otherwise.

In a jit sharded over several CPU devices each device runs the kernels on
its own part of the leading (batch) axes, and under vmap the vmap axis joins
them (msjax/kernels/batched.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from msjax.kernels import library
from msjax.kernels.batched import batched


def supported(qkv, heads: int) -> bool:
  """Whether the kernels can run this qkv: float32, head_dim a multiple of
  16, a CPU backend and the library built. Whether they do is the caller's
  choice (msjax/kernels/options.py's `attention_forward`, `attention_backward`)."""
  return (jax.default_backend() == "cpu" and qkv.dtype == jnp.float32 and qkv.ndim >= 3
          and qkv.shape[-1] % (3 * heads) == 0 and (qkv.shape[-1] // (3 * heads)) % 16 == 0
          and library.available())


def token_attention_forward(qkv, heads: int):
  """qkv `[..., N, 3 * heads * head_dim]` -> (out `[..., N, heads * head_dim]`,
  log-sum-exp `[..., heads, N, 1]`)."""
  library.require()
  return _vmappable(_forward_ffi, int(heads))(qkv)


def token_attention_backward(qkv, out, log_sum_exp, d_out, heads: int):
  """`token_attention_forward`'s vjp: the forward's qkv, out and log-sum-exp
  and out's gradient `[..., N, heads * head_dim]` -> qkv's gradient
  `[..., N, 3 * heads * head_dim]`. The weights are recomputed from q, k and
  the log-sum-exp, which may be XLA's as well as the kernel's."""
  library.require()
  return _vmappable(_backward_ffi, int(heads))(qkv, out, log_sum_exp, d_out)


def _forward_ffi(heads: int, qkv):
  *lead, n, three_width = qkv.shape
  call = jax.ffi.ffi_call("msjax_token_attention_forward",
                          (jax.ShapeDtypeStruct((*lead, n, three_width // 3), jnp.float32),
                           jax.ShapeDtypeStruct((*lead, heads, n, 1), jnp.float32)))
  return call(qkv, heads=np.int64(heads))


def _backward_ffi(heads: int, qkv, out, log_sum_exp, d_out):
  call = jax.ffi.ffi_call("msjax_token_attention_backward", jax.ShapeDtypeStruct(qkv.shape, jnp.float32))
  return call(qkv, out, log_sum_exp, d_out, heads=np.int64(heads))


_SHARDING_RULES = {_forward_ffi: "... n c -> ... n d, ... h n o",
                   _backward_ffi: "... n c, ... n d, ... h n o, ... n d -> ... n c"}


@functools.cache
def _vmappable(ffi, heads: int):
  return batched(functools.partial(ffi, heads), _SHARDING_RULES[ffi], core_rank=2)
