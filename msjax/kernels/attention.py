"""The JAX side of `attention_cpu.cc`: a ViT block's attention forward on CPU.

`token_attention_forward(qkv, heads)` takes the fused qkv projection
`[..., N, 3 * heads * head_dim]` (float32; head_dim a multiple of 16) and
returns the output `[..., N, heads * head_dim]` and the log-sum-exp
`[..., heads, N, 1]`, what msjax/models/attention.py's per-head forward
returns after its split and merge of the heads. Only where
`supported(qkv, heads)`: the caller keeps XLA's form otherwise.

In a jit sharded over several CPU devices each device runs the kernel on its
own part of the leading (batch) axes: the sharding rule says the other axes
are never split, so XLA neither gathers the batch nor splits a head.
Under vmap the vmap axis joins the leading axes: one call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding, PartitionSpec

from msjax.kernels import library

ENABLED = True  # read when a program is traced: False keeps XLA's op (an A/B in one process)


def supported(qkv, heads: int) -> bool:
  """Whether the kernel runs this qkv: float32, head_dim a multiple of 16,
  a CPU backend and the library built (`ENABLED` read each time)."""
  return (ENABLED and jax.default_backend() == "cpu" and qkv.dtype == jnp.float32 and qkv.ndim >= 3
          and qkv.shape[-1] % (3 * heads) == 0 and (qkv.shape[-1] // (3 * heads)) % 16 == 0
          and library.available())


def token_attention_forward(qkv, heads: int):
  if not library.available():
    raise RuntimeError("msjax's CPU kernels are not available (see the warning above); check supported() first")
  return _vmappable(int(heads))(qkv)


def _ffi(qkv, heads: int):
  *lead, n, three_width = qkv.shape
  call = jax.ffi.ffi_call(
      "msjax_token_attention_forward",
      (jax.ShapeDtypeStruct((*lead, n, three_width // 3), jnp.float32),
       jax.ShapeDtypeStruct((*lead, heads, n, 1), jnp.float32)))
  return call(qkv, heads=np.int64(heads))


def _shardings(mesh, arg_shapes):
  """(qkv's, (out's, log-sum-exp's)): the leading axes as qkv has them, the
  rest whole."""
  (qkv,) = arg_shapes
  lead = (tuple(qkv.sharding.spec) + (None,) * qkv.ndim)[:qkv.ndim - 2]
  return (NamedSharding(mesh, PartitionSpec(*lead, None, None)),
          (NamedSharding(mesh, PartitionSpec(*lead, None, None)),
           NamedSharding(mesh, PartitionSpec(*lead, None, None, None))))


def _infer(heads, mesh, arg_shapes, result_shape):
  return _shardings(mesh, arg_shapes)[1]


def _partition(heads, mesh, arg_shapes, result_shape):
  qkv_sharding, result_shardings = _shardings(mesh, arg_shapes)
  return mesh, lambda qkv: _ffi(qkv, heads), result_shardings, (qkv_sharding,)


@functools.cache
def _vmappable(heads: int):
  @custom_partitioning
  def sharded(qkv):
    return _ffi(qkv, heads)

  sharded.def_partition(
      partition=functools.partial(_partition, heads),
      infer_sharding_from_operands=functools.partial(_infer, heads),
      sharding_rule="... n c -> ... n d, ... h n o",
      need_replication_factors=("n", "c", "d", "h", "o"))

  @jax.custom_batching.custom_vmap
  def call(qkv):
    return sharded(qkv)

  @call.def_vmap
  def _(axis_size, in_batched, qkv):  # the vmap axis is one more leading axis
    return call(qkv), (True, True)

  return call
