"""The JAX side of `attention_cpu.cc` and `attention_backward_cpu.cc`: a ViT
block's attention forward and backward on CPU.

`token_attention_forward(qkv, heads)` takes the fused qkv projection
`[..., N, 3 * heads * head_dim]` (float32; head_dim a multiple of 16) and
returns the output `[..., N, heads * head_dim]` and the log-sum-exp
`[..., heads, N, 1]`, what msjax/models/attention.py's per-head forward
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

# Read when a program is traced: False keeps XLA's ops (an A/B in one
# process). BACKWARD alone keeps XLA's backward behind the kernel's forward.
ENABLED = True
BACKWARD = True


def supported(qkv, heads: int) -> bool:
  """Whether the kernel runs this qkv: float32, head_dim a multiple of 16,
  a CPU backend and the library built (`ENABLED` read each time)."""
  return (ENABLED and jax.default_backend() == "cpu" and qkv.dtype == jnp.float32 and qkv.ndim >= 3
          and qkv.shape[-1] % (3 * heads) == 0 and (qkv.shape[-1] // (3 * heads)) % 16 == 0
          and library.available())


def token_attention_forward(qkv, heads: int):
  """qkv `[..., N, 3 * heads * head_dim]` -> (out `[..., N, heads * head_dim]`,
  log-sum-exp `[..., heads, N, 1]`)."""
  _check_available()
  return _vmappable(_FORWARD, int(heads))(qkv)


def token_attention_backward(qkv, out, log_sum_exp, d_out, heads: int):
  """`token_attention_forward`'s vjp: the forward's qkv, out and log-sum-exp
  and out's gradient `[..., N, heads * head_dim]` -> qkv's gradient
  `[..., N, 3 * heads * head_dim]`. The weights are recomputed from q, k and
  the log-sum-exp, which may be XLA's as well as the kernel's."""
  _check_available()
  return _vmappable(_BACKWARD, int(heads))(qkv, out, log_sum_exp, d_out)


def _check_available():
  if not library.available():
    raise RuntimeError("msjax's CPU kernels are not available (see the warning above); check supported() first")


_FORWARD, _BACKWARD = "forward", "backward"
_SHARDING_RULES = {_FORWARD: "... n c -> ... n d, ... h n o",
                   _BACKWARD: "... n c, ... n d, ... h n o, ... n d -> ... n c"}


def _ffi(kind, heads: int, *args):
  qkv = args[0]
  *lead, n, three_width = qkv.shape
  if kind == _FORWARD:
    results = ((*lead, n, three_width // 3), (*lead, heads, n, 1))
  else:
    results = (qkv.shape,)
  call = jax.ffi.ffi_call(f"msjax_token_attention_{kind}",
                          tuple(jax.ShapeDtypeStruct(shape, jnp.float32) for shape in results))
  out = call(*args, heads=np.int64(heads))
  return out if kind == _FORWARD else out[0]


@functools.cache
def _vmappable(kind, heads: int):
  return batched(functools.partial(_ffi, kind, heads), _SHARDING_RULES[kind], core_rank=2)
