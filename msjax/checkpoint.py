"""Checkpoints on disk (orbax): self-describing model directories and training state.

A checkpoint directory is an orbax `CheckpointManager` root; each step is a
subdirectory with one item per part:

  params        the model's `params` collection (apply as {'params': params})
  model_config  the model config as JSON (enough for `msjax.models.build_model`)
  opt_state     optimizer state                                  (training only)
  progress      step, RNG key, fault counters                    (training only)
  data          the grain iterator state, one file per process   (training only)
  config        the full training config as JSON                 (training only)

`save_model` writes the first two; a training run writes all of them under
`WORKDIR/checkpoints`. `load_model` reads either, so inference and conversion
take a model directory or a training workdir alike.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import grain
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINTS_SUBDIR = "checkpoints"

_JSON_ITEMS = ("model_config", "config")


def config_to_json(config: Any) -> dict:
  """A ConfigDict / dict / nested tuples as plain JSON-serializable data."""
  if isinstance(config, ml_collections.ConfigDict):
    config = config.to_dict()
  return json.loads(json.dumps(config, default=_json_default))


def config_from_json(data: Mapping) -> ml_collections.ConfigDict:
  """Inverse of `config_to_json`; JSON lists come back as tuples (hashable, as configs write them)."""
  return ml_collections.ConfigDict(_lists_to_tuples(dict(data)))


def _json_default(value):
  if isinstance(value, (np.generic,)):
    return value.item()
  raise TypeError(f"config value {value!r} of type {type(value).__name__} is not JSON-serializable")


def _lists_to_tuples(value):
  if isinstance(value, dict):
    return {k: _lists_to_tuples(v) for k, v in value.items()}
  if isinstance(value, list):
    return tuple(_lists_to_tuples(v) for v in value)
  return value


def _item_handlers() -> dict:
  return {
      "params": ocp.StandardCheckpointHandler(),
      "opt_state": ocp.StandardCheckpointHandler(),
      "progress": ocp.StandardCheckpointHandler(),
      "model_config": ocp.JsonCheckpointHandler(),
      "config": ocp.JsonCheckpointHandler(),
      "data": grain.checkpoint.CheckpointHandler(),
  }


def checkpoint_root(directory: str) -> str:
  """The manager root of a model directory or a training workdir."""
  directory = os.path.abspath(os.fspath(directory))
  nested = os.path.join(directory, CHECKPOINTS_SUBDIR)
  return nested if os.path.isdir(nested) else directory


def _is_step_directory(directory: str) -> bool:
  metadata = os.path.join(directory, "_CHECKPOINT_METADATA")  # orbax writes it in every step directory
  return os.path.basename(directory).isdigit() and os.path.isfile(metadata)


def save_model(directory: str, params: Any, model_config: Any, step: int = 0) -> str:
  """Writes `params` and `model_config` as a self-describing checkpoint; returns the step path.

  `params` is the `params` collection (a pytree of arrays); `model_config` a
  ConfigDict or dict as `msjax.models.build_model` takes it.
  """
  directory = os.path.abspath(os.fspath(directory))
  options = ocp.CheckpointManagerOptions(enable_async_checkpointing=False)
  with ocp.CheckpointManager(directory, options=options, item_handlers=_item_handlers()) as manager:
    manager.save(
        int(step),
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            model_config=ocp.args.JsonSave(config_to_json(model_config)),
        ),
        force=True,
    )
  return os.path.join(directory, str(int(step)))


def load_model(directory: str, step: int | None = None,
               sharding: Any = None) -> tuple[Any, ml_collections.ConfigDict]:
  """Reads (params, model_config) from a model directory, a training workdir or one step of either.

  Without `step`, the latest checkpoint. `sharding` (default: the first local
  device) places every restored array, whatever topology saved it.
  """
  directory = os.path.abspath(os.fspath(directory))
  if step is None and _is_step_directory(directory):
    directory, step = os.path.dirname(directory), int(os.path.basename(directory))
  root = checkpoint_root(directory)
  if not os.path.isdir(root):
    raise FileNotFoundError(f"{directory}: no such checkpoint directory")
  options = ocp.CheckpointManagerOptions(create=False)
  with ocp.CheckpointManager(root, options=options, item_handlers=_item_handlers()) as manager:
    step = manager.latest_step() if step is None else int(step)
    if step is None or step not in manager.all_steps():
      raise FileNotFoundError(f"{directory}: no checkpoint{'' if step is None else f' at step {step}'} "
                              f"(steps found: {list(manager.all_steps())})")
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = _abstract_like_metadata(manager, step, "params", sharding)
    restored = manager.restore(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardRestore(target),
            model_config=ocp.args.JsonRestore(),
        ),
    )
  return restored["params"], config_from_json(restored["model_config"])


def _abstract_like_metadata(manager, step: int, item: str, sharding: Any) -> Any:
  """ShapeDtypeStructs of a saved item, all placed by `sharding`."""
  metadata = manager.item_metadata(step)[item]
  if metadata is None:
    raise FileNotFoundError(f"{manager.directory}/{step}: checkpoint has no {item!r}")
  return jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding), metadata)


class TrainCheckpoints:
  """The training run's CheckpointManager: async saves, the last `keep` plus the best.

  `best_metric` names a validation metric passed to `save(..., metrics=...)`;
  `best_mode` is 'min' (errors such as abs_rel) or 'max' (accuracies such as d1).
  """

  def __init__(self, workdir: str, keep: int = 3, best_metric: str | None = None,
               best_mode: str = "min", async_save: bool = True):
    if best_mode not in ("min", "max"):
      raise ValueError(f"best_mode must be 'min' or 'max', got {best_mode!r}")
    policies = [ocp.checkpoint_managers.LatestN(n=keep)]
    if best_metric:
      policies.append(ocp.checkpoint_managers.BestN(
          get_metric_fn=lambda metrics: metrics[best_metric],
          reverse=best_mode == "min",
          n=1,
          keep_checkpoints_without_metrics=False,
      ))
    options = ocp.CheckpointManagerOptions(
        enable_async_checkpointing=async_save,
        preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
        cleanup_tmp_directories=True,
    )
    self.directory = os.path.join(os.path.abspath(workdir), CHECKPOINTS_SUBDIR)
    self._manager = ocp.CheckpointManager(self.directory, options=options,
                                          item_handlers=_item_handlers())

  def latest_step(self) -> int | None:
    return self._manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self._manager.all_steps())

  def save(self, step: int, *, params, opt_state, progress, data_iterator, config, model_config,
           metrics: Mapping[str, float] | None = None) -> None:
    """Starts an async save of everything a run needs to resume at `step`."""
    items = dict(
        params=ocp.args.StandardSave(params),
        opt_state=ocp.args.StandardSave(opt_state),
        progress=ocp.args.StandardSave(progress),
        config=ocp.args.JsonSave(config_to_json(config)),
        model_config=ocp.args.JsonSave(config_to_json(model_config)),
    )
    if data_iterator is not None:
      items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    metrics = None if metrics is None else {k: float(v) for k, v in metrics.items()}
    self._manager.save(int(step), args=ocp.args.Composite(**items), metrics=metrics, force=True)

  def saved_config(self, step: int) -> dict:
    """The training config saved at `step` (JSON data)."""
    return self._manager.restore(int(step), args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]

  def restore(self, step: int, *, params, opt_state, progress, data_iterator) -> dict:
    """Restores into the structure and shardings of the given trees (jax arrays or ShapeDtypeStructs).

    The data iterator is restored in place. Returns dict(params, opt_state, progress, config).
    """
    items = dict(
        params=ocp.args.StandardRestore(_abstract(params)),
        opt_state=ocp.args.StandardRestore(_abstract(opt_state)),
        progress=ocp.args.StandardRestore(_abstract(progress)),
        config=ocp.args.JsonRestore(),
    )
    if data_iterator is not None:
      items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    restored = self._manager.restore(int(step), args=ocp.args.Composite(**items))
    return dict(params=restored["params"], opt_state=restored["opt_state"],
                progress=restored["progress"], config=restored["config"])

  def wait(self) -> None:
    """Blocks until the pending async save is on disk."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    self._manager.wait_until_finished()
    self._manager.close()


def _abstract(tree: Any) -> Any:
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)
