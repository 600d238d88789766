"""Devices, the ('data', 'fsdp') mesh, sharding rules and multi-host start-up.

One program for one CPU and for a multi-host pod: the batch is split over both
mesh axes; parameters and optimizer state are split over 'fsdp' by a shape rule
(each array along its largest axis that 'fsdp' divides) and replicated over
'data'. XLA inserts the all-gathers and reduce-scatters.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

import jax
import numpy as np
from absl import logging
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

MESH_AXES = ("data", "fsdp")
BATCH_AXES = MESH_AXES  # the leading (example) axis is split over every device

# Environment variables that say "this process is one of several" to jax's cluster detection.
_CLUSTER_SIZE_VARIABLES = ("SLURM_STEP_NUM_TASKS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
  """Joins a multi-process run when there is one; returns whether it did.

  Explicit `coordinator` ('host:port'), `num_processes` and `process_id` win.
  Otherwise jax's own detection runs under SLURM / Open MPI with more than
  one task, and on Cloud TPU VMs (libtpu installed). Must run before anything
  touches a device. CPU collectives use gloo, so processes on CPUs (tests, or
  hosts without accelerators) can all-reduce.
  """
  explicit = (coordinator, num_processes, process_id)
  if any(v is not None for v in explicit) and any(v is None for v in explicit):
    raise ValueError("--coordinator, --num_processes and --process_id go together; got "
                     f"coordinator={coordinator!r} num_processes={num_processes!r} process_id={process_id!r}")
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if coordinator is not None:
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=int(num_processes),
                               process_id=int(process_id))
  elif _under_cluster():
    jax.distributed.initialize()
  else:
    return False
  no_persistent_cache_across_cpu_processes()
  return True


def no_persistent_cache_across_cpu_processes() -> bool:
  """Turns jax's persistent compilation cache off in a multi-process CPU run
  (with one warning); returns whether it did. Before the first compile.

  jax keys a CPU program by its process's topology, which differs from process
  to process, and writes entries from process 0 only: on a filled cache,
  process 0 reads its programs back, the others compile theirs, and process 0
  reaches the first collective minutes ahead, past gloo's 30 s rendezvous.
  TPU and GPU runs keep the cache.
  """
  cache = jax.config.jax_compilation_cache_dir
  if (not cache or not jax.config.jax_enable_compilation_cache or jax.process_count() == 1
      or jax.default_backend() != "cpu"):
    return False
  logging.warning("msjax: the persistent compilation cache (%s) is off in this multi-process CPU run: jax keys "
                  "CPU programs per process and writes them from process 0 only, so process 0 would reach the "
                  "first collective ahead of the others, past gloo's 30 s wait", cache)
  jax.config.update("jax_enable_compilation_cache", False)
  return True


def _under_cluster() -> bool:
  if any(int(os.environ.get(name, "1") or 1) > 1 for name in _CLUSTER_SIZE_VARIABLES):
    return True
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    return True
  return importlib.util.find_spec("libtpu") is not None


def make_mesh(data: int = -1, fsdp: int = 1, devices=None) -> Mesh:
  """A Mesh(('data', 'fsdp')) over all (global) devices; -1 means "the rest".

  Devices keep jax's order (process-major), so 'fsdp' groups neighbours on one
  host and 'data' spans hosts.
  """
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  if data == -1 and fsdp == -1:
    raise ValueError("mesh: at most one of data, fsdp may be -1")
  if data == -1:
    data = n // fsdp if fsdp > 0 and n % fsdp == 0 else 0
  if fsdp == -1:
    fsdp = n // data if data > 0 and n % data == 0 else 0
  if data * fsdp != n or data < 1:
    raise ValueError(f"mesh: data={data} x fsdp={fsdp} does not match the {n} devices")
  return Mesh(np.asarray(devices).reshape(data, fsdp), MESH_AXES)


def fsdp_spec(shape: tuple[int, ...], fsdp_size: int, min_size_to_shard: int = 0) -> P:
  """The PartitionSpec of an array of `shape` under the fsdp rule.

  Split along the largest axis divisible by `fsdp_size` (the first of equals);
  replicated when fsdp_size is 1, no axis divides, or the array has fewer than
  `min_size_to_shard` elements (small arrays are cheaper to replicate).
  """
  if fsdp_size <= 1 or int(np.prod(shape, dtype=np.int64)) < max(min_size_to_shard, 1):
    return P()
  candidates = [(size, -axis) for axis, size in enumerate(shape) if size % fsdp_size == 0 and size >= fsdp_size]
  if not candidates:
    return P()
  _, neg_axis = max(candidates)
  spec = [None] * len(shape)
  spec[-neg_axis] = "fsdp"
  return P(*spec)


def tree_shardings(tree: Any, mesh: Mesh, min_size_to_shard: int = 0) -> Any:
  """NamedShardings for every array in `tree` (params or optimizer state) by the fsdp rule."""
  fsdp_size = mesh.shape["fsdp"]
  return jax.tree.map(
      lambda x: NamedSharding(mesh, fsdp_spec(tuple(np.shape(x)), fsdp_size, min_size_to_shard)), tree)


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Examples (the leading axis) split over every device of the mesh."""
  return NamedSharding(mesh, P(BATCH_AXES))


def check_batch_size(global_batch_size: int, mesh: Mesh) -> int:
  """The per-process batch size; a clear error when the global batch does not split evenly."""
  if global_batch_size % mesh.size:
    raise ValueError(f"batch_size={global_batch_size} is not divisible by the {mesh.size} devices of the mesh")
  return global_batch_size // jax.process_count()


def global_batch(local_batch: dict, mesh: Mesh) -> dict:
  """Assembles each process's rows into global arrays split over the mesh.

  `local_batch`: numpy arrays with this process's examples, [B_local, ...];
  process p's rows become the p-th block of the global batch.
  """
  sharding = batch_sharding(mesh)
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local_batch)


def is_main_process() -> bool:
  return jax.process_index() == 0
