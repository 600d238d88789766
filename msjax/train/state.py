"""The train state: what one step reads and writes, created directly sharded."""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from msjax import checkpoint, models, parallel, xla_options


@flax.struct.dataclass
class TrainState:
  params: Any
  opt_state: Any
  step: jax.Array             # int32 []: micro-steps taken
  rng: jax.Array              # uint32 [2]: base key of the per-example anchor draw
  bad_steps: jax.Array        # int32 []: skipped (non-finite) steps in the run
  consecutive_bad: jax.Array  # int32 []: skipped steps since the last good one

  def progress(self) -> dict:
    """The small scalars checkpointed beside params and opt_state."""
    return dict(step=self.step, rng=self.rng, bad_steps=self.bad_steps, consecutive_bad=self.consecutive_bad)

  def replace_progress(self, progress: dict) -> "TrainState":
    return self.replace(**{k: progress[k] for k in ("step", "rng", "bad_steps", "consecutive_bad")})


def init_params(model, model_config, rng, image_size) -> Any:
  """The model's `params` collection for images of `image_size` (H, W)."""
  return models.initializer_module(model).init(rng, *models.init_inputs(model_config, image_size))["params"]


def _init_fn(model, model_config, optimizer, image_size):
  def init(param_key, anchor_key):
    params = init_params(model, model_config, param_key, image_size)
    return TrainState(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32),
                      rng=anchor_key, bad_steps=jnp.zeros((), jnp.int32),
                      consecutive_bad=jnp.zeros((), jnp.int32))
  return init


def _keys(seed: int):
  return jax.random.split(jax.random.PRNGKey(seed))


def abstract_train_state(model, model_config, optimizer, mesh, *, seed: int, image_size,
                         min_size_to_shard: int = 0) -> tuple[TrainState, TrainState]:
  """(ShapeDtypeStructs of the TrainState with their shardings, the shardings); no compute.

  Params and optimizer state follow the fsdp rule (parallel.tree_shardings);
  the scalars are replicated. A resumed run restores straight into this.
  """
  return _abstract(_init_fn(model, model_config, optimizer, image_size), _keys(seed), mesh, min_size_to_shard)


def _abstract(init, keys, mesh, min_size_to_shard: int) -> tuple[TrainState, TrainState]:
  abstract = jax.eval_shape(init, *keys)
  shardings = parallel.tree_shardings(abstract, mesh, min_size_to_shard)
  abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shardings)
  return abstract, shardings


def create_train_state(model, model_config, optimizer, mesh, *, seed: int, image_size,
                       min_size_to_shard: int = 0) -> tuple[TrainState, TrainState]:
  """A fresh TrainState initialized in place on the mesh, and its shardings.

  One jit with the output shardings of `abstract_train_state`, so no host
  ever holds the whole model. The shapes and the jit see one init function,
  so jax traces the model's init once for both.
  """
  init, keys = _init_fn(model, model_config, optimizer, image_size), _keys(seed)
  _, shardings = _abstract(init, keys, mesh, min_size_to_shard)
  options = xla_options.fast_compile_options(xla_options.mesh_platform(mesh))  # it runs once
  jitted = jax.jit(init, out_shardings=shardings)
  return jitted.lower(*keys).compile(compiler_options=options)(*keys), shardings


def load_initial_params(state: TrainState, shardings: TrainState, directory: str,
                        subtrees=None) -> TrainState:
  """Replaces params with those of a checkpoint (a model directory or a workdir).

  `subtrees`: top-level parameter names to take (e.g. ('pretrained',) for the
  encoder alone, as the paper starts from Depth Anything V2's encoder with
  random heads); None takes every parameter of the checkpoint. Each one taken
  must exist in the model with the same shape; the rest keep their random
  initialization (listed in the log).
  """
  loaded, _ = checkpoint.load_model(directory)
  def flat(tree):
    return {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}

  if subtrees is not None:
    missing = sorted(set(subtrees) - set(loaded))
    if missing:
      raise ValueError(f"init_from {directory}: the checkpoint has no {missing} (it has {sorted(loaded)})")
    loaded = {name: loaded[name] for name in subtrees}
  loaded_flat, current_flat = flat(loaded), flat(state.params)
  unknown = sorted(set(loaded_flat) - set(current_flat))
  if unknown:
    raise ValueError(f"init_from {directory}: parameters not in the model: {unknown[:5]}"
                     f"{' ...' if len(unknown) > 5 else ''}")
  for key, leaf in loaded_flat.items():
    if leaf.shape != current_flat[key].shape:
      raise ValueError(f"init_from {directory}: {key} has shape {leaf.shape}, the model wants "
                       f"{current_flat[key].shape}")
  kept = sorted(set(current_flat) - set(loaded_flat))
  if kept:
    logging.info("init_from %s: %d parameters keep their random init, e.g. %s", directory, len(kept), kept[:3])

  def pick(path, current, sharding):
    key = jax.tree_util.keystr(path)
    if key not in loaded_flat:
      return current
    value = np.asarray(loaded_flat[key]).astype(current.dtype)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

  params = jax.tree_util.tree_map_with_path(pick, state.params, shardings.params)
  return state.replace(params=params)
