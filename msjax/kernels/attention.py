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
its own part of the leading (batch) axes: the sharding rules say the other
axes are never split, so XLA neither gathers the batch nor splits a head.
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


def _whole_but_leading(mesh, lead, ndim):
  return NamedSharding(mesh, PartitionSpec(*lead, *(None,) * (ndim - len(lead))))


def _shardings(kind, mesh, arg_shapes):
  """(the arguments', the results'): the leading axes as qkv has them, the
  rest whole."""
  qkv = arg_shapes[0]
  lead = (tuple(qkv.sharding.spec) + (None,) * qkv.ndim)[:qkv.ndim - 2]
  args = tuple(_whole_but_leading(mesh, lead, x.ndim) for x in arg_shapes)
  if kind == _FORWARD:
    return args, (_whole_but_leading(mesh, lead, qkv.ndim), _whole_but_leading(mesh, lead, qkv.ndim + 1))
  return args, _whole_but_leading(mesh, lead, qkv.ndim)


def _infer(kind, heads, mesh, arg_shapes, result_shape):
  return _shardings(kind, mesh, arg_shapes)[1]


def _partition(kind, heads, mesh, arg_shapes, result_shape):
  arg_shardings, result_shardings = _shardings(kind, mesh, arg_shapes)
  return mesh, functools.partial(_ffi, kind, heads), result_shardings, arg_shardings


@functools.cache
def _vmappable(kind, heads: int):
  @custom_partitioning
  def sharded(*args):
    return _ffi(kind, heads, *args)

  sharded.def_partition(
      partition=functools.partial(_partition, kind, heads),
      infer_sharding_from_operands=functools.partial(_infer, kind, heads),
      sharding_rule=_SHARDING_RULES[kind],
      need_replication_factors=("n", "c", "d", "h", "o"))

  @jax.custom_batching.custom_vmap
  def call(*args):
    return sharded(*args)

  @call.def_vmap
  def _(axis_size, in_batched, *args):  # the vmap axis is one more leading axis
    args = [x if batched else jnp.broadcast_to(x, (axis_size, *x.shape)) for x, batched in zip(args, in_batched)]
    return call(*args), (True, True) if kind == _FORWARD else True

  return call
