"""An FFI call over leading (batch) axes, as msjax's CPU kernels take them.

Every argument and result of such a kernel has the same leading axes, any
number of them, and the kernel folds them into one batch. `batched(fn,
rule, core_rank)` wraps `fn(*args)` (the `jax.ffi.ffi_call`):

- under vmap (`custom_vmap`) the vmap axis becomes one more leading axis:
  one call, with unbatched arguments broadcast to it;
- in a jit sharded over several devices (`custom_partitioning`) each device
  runs the kernel on its own part of the leading axes. `rule` (an einsum-like
  sharding rule, "..." for the leading axes) names the other axes, and none
  of them is ever split: left to XLA, the custom call had the whole batch
  gathered to every device.

`core_rank` is the number of the first argument's axes after the leading
ones. The arguments numbered in `shared` (weights) have no leading axes:
they are passed whole to every device, and under a vmap that batches one of
them the call runs once per element (`lax.map`).

The custom call of a sharded program names its kernel: `kernel_name(fn, ...)`
as the frontend attribute `msjax_kernel`. jax's partitioner finds the kernel
through a Python object id in the call's `backend_config`, which changes
every process; the name is what tells two such programs apart without it (the
tests' persistent compilation cache sets jax's
`jax_remove_custom_partitioning_ptr_from_cache_key`: tests/conftest.py).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import re

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental.custom_partitioning import custom_partitioning
from jax.experimental.xla_metadata import set_xla_metadata
from jax.sharding import NamedSharding, PartitionSpec


def batched(fn, rule: str, core_rank: int, shared: tuple[int, ...] = ()):
  name = kernel_name(fn, core_rank, shared)

  @custom_partitioning
  def sharded(*args):
    return fn(*args)

  sharded.def_partition(
      partition=functools.partial(_partition, fn, core_rank, shared),
      infer_sharding_from_operands=functools.partial(_infer, core_rank, shared),
      sharding_rule=rule,
      # In the order the rule names them: the verifier wants them sorted so.
      need_replication_factors=tuple(dict.fromkeys(re.findall(r"\b[a-z]\b", rule))))

  @jax.custom_batching.custom_vmap
  def call(*args):
    with set_xla_metadata(msjax_kernel=name):
      return sharded(*args)

  @call.def_vmap
  def _(axis_size, in_batched, *args):
    if any(in_batched[i] for i in shared):
      args = [x if is_batched else jnp.broadcast_to(x, (axis_size, *x.shape))
              for x, is_batched in zip(args, in_batched)]
      out = lax.map(lambda one: call(*one), args)
    else:
      args = [x if is_batched or i in shared else jnp.broadcast_to(x, (axis_size, *x.shape))
              for i, (x, is_batched) in enumerate(zip(args, in_batched))]
      out = call(*args)
    return out, jax.tree.map(lambda _: True, out)

  return call


def kernel_name(fn, core_rank: int, shared: tuple[int, ...] = ()) -> str:
  """What the partition callback of `batched(fn, ...)` depends on beyond the
  program's types, shardings and sharding rule, as one string: the FFI
  function with its static arguments (`fn` is a `functools.partial` of one),
  `core_rank`, `shared`, and a digest of the Python source that builds each
  device's call (this file and the function's module), so an edited wrapper
  never meets a program compiled from the old one. For example
  "msjax.kernels.attention._forward_ffi(6) core_rank=2 shared=() source=" and
  12 hex digits."""
  func = fn.func if isinstance(fn, functools.partial) else fn
  static = [repr(a) for a in getattr(fn, "args", ())]
  static += [f"{key}={value!r}" for key, value in sorted(getattr(fn, "keywords", {}).items())]
  source = _source_digest(inspect.getsourcefile(func), __file__)
  return (f"{func.__module__}.{func.__qualname__}({', '.join(static)}) core_rank={core_rank} "
          f"shared={tuple(shared)} source={source}")


@functools.cache
def _source_digest(*paths: str | None) -> str:
  """sha256 of the files' bytes, 12 hex digits (a function without a source
  file, None or "<string>", adds nothing)."""
  digest = hashlib.sha256()
  for path in paths:
    if path and os.path.isfile(path):
      with open(path, "rb") as f:
        digest.update(f.read())
  return digest.hexdigest()[:12]


def _whole_but_leading(mesh, lead, ndim):
  return NamedSharding(mesh, PartitionSpec(*lead, *(None,) * (ndim - len(lead))))


def _shardings(core_rank, shared, mesh, arg_shapes, result_shape):
  """(the arguments', the results'): the leading axes as the first argument
  has them, the rest whole; the shared arguments whole."""
  first = arg_shapes[0]
  lead = (tuple(first.sharding.spec) + (None,) * first.ndim)[:first.ndim - core_rank]
  args = tuple(_whole_but_leading(mesh, () if i in shared else lead, x.ndim)
               for i, x in enumerate(arg_shapes))
  return args, jax.tree.map(lambda r: _whole_but_leading(mesh, lead, len(r.shape)), result_shape)


def _infer(core_rank, shared, mesh, arg_shapes, result_shape):
  return _shardings(core_rank, shared, mesh, arg_shapes, result_shape)[1]


def _partition(fn, core_rank, shared, mesh, arg_shapes, result_shape):
  arg_shardings, result_shardings = _shardings(core_rank, shared, mesh, arg_shapes, result_shape)
  return mesh, fn, result_shardings, arg_shardings
