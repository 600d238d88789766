"""msjax.checkpoint: self-describing model directories and the training CheckpointManager."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from msjax import checkpoint

import training_run


def _params(seed=0):
  rng = np.random.default_rng(seed)
  return {
      "pretrained": {"blocks_0": {"kernel": jnp.asarray(rng.normal(size=(8, 6)), jnp.float32)}},
      "near_head": {"bias": jnp.asarray(rng.normal(size=(6,)), jnp.float32),
                    "scale": jnp.asarray(rng.normal(size=(3,)), jnp.bfloat16)},
  }


def _model_config():
  return ml_collections.ConfigDict(dict(
      name="metric_solver",
      encoder=dict(width=24, depth=2, heads=2, mlp_ratio=2.0, taps=(0, 1, 1, 1)),
      anchors=(2.0, 10.0, 80.0),
      k=0.025,
      dtype="float32",
  ))


def _assert_trees_equal(a, b):
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    assert x.dtype == y.dtype
    np.testing.assert_array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))


def test_save_load_model_roundtrip_is_exact(tmp_path):
  params, config = _params(), _model_config()
  path = checkpoint.save_model(tmp_path / "model", params, config, step=12)
  assert path == str(tmp_path / "model" / "12")
  loaded, loaded_config = checkpoint.load_model(tmp_path / "model")
  _assert_trees_equal(loaded, params)
  assert loaded_config.anchors == (2.0, 10.0, 80.0)  # tuples survive JSON
  assert loaded_config.encoder.taps == (0, 1, 1, 1)
  assert loaded_config.to_dict() == config.to_dict()
  # One step directory names itself too.
  loaded_step, _ = checkpoint.load_model(path)
  _assert_trees_equal(loaded_step, params)


def test_load_model_picks_latest_or_named_step(tmp_path):
  checkpoint.save_model(tmp_path, _params(0), _model_config(), step=1)
  checkpoint.save_model(tmp_path, _params(1), _model_config(), step=5)
  _assert_trees_equal(checkpoint.load_model(tmp_path)[0], _params(1))
  _assert_trees_equal(checkpoint.load_model(tmp_path, step=1)[0], _params(0))
  with pytest.raises(FileNotFoundError, match="at step 3"):
    checkpoint.load_model(tmp_path, step=3)


def test_load_model_errors_name_the_directory(tmp_path):
  with pytest.raises(FileNotFoundError, match="nowhere"):
    checkpoint.load_model(tmp_path / "nowhere")
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="empty: no checkpoint"):
    checkpoint.load_model(tmp_path / "empty")


def _train_save(manager, step, params, metrics=None):
  manager.save(step, params=params, opt_state={"mu": params}, progress={"step": jnp.int32(step)},
               data_iterator=None, config={"seed": 0, "crop_size": (28, 28)},
               model_config=_model_config(), metrics=metrics)


def test_train_checkpoints_keep_last_n_and_best(tmp_path):
  manager = checkpoint.TrainCheckpoints(tmp_path, keep=2, best_metric="abs_rel", best_mode="min")
  abs_rel = {1: 0.5, 2: 0.1, 3: 0.3, 4: 0.4, 5: None}
  for step, value in abs_rel.items():
    _train_save(manager, step, _params(step), None if value is None else {"abs_rel": value})
  manager.wait()
  assert manager.all_steps() == [2, 4, 5]
  restored = manager.restore(2, params=_params(0), opt_state={"mu": _params(0)},
                             progress={"step": jnp.int32(0)}, data_iterator=None)
  manager.close()
  _assert_trees_equal(restored["params"], _params(2))
  _assert_trees_equal(restored["opt_state"]["mu"], _params(2))
  assert int(restored["progress"]["step"]) == 2
  assert restored["config"] == {"seed": 0, "crop_size": [28, 28]}
  # A training workdir reads as a model directory: its latest checkpoint.
  params, config = checkpoint.load_model(tmp_path)
  _assert_trees_equal(params, _params(5))
  assert config.name == "metric_solver"


def test_load_model_reads_params_saved_sharded_over_other_devices(tmp_path):
  # Saved from 4 devices with the kernel split over 'fsdp'; read here on one device.
  script = textwrap.dedent(f"""
      import jax, numpy as np
      from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
      from msjax import checkpoint
      mesh = Mesh(np.array(jax.devices()).reshape(2, 2), ('data', 'fsdp'))
      kernel = np.arange(48, dtype=np.float32).reshape(8, 6)
      params = {{'kernel': jax.device_put(kernel, NamedSharding(mesh, P('fsdp', None)))}}
      checkpoint.save_model({str(tmp_path)!r}, params, {{'name': 'one_head'}}, step=3)
  """)
  env = dict(os.environ, XLA_FLAGS=training_run.xla_flags(4), JAX_PLATFORMS="cpu")
  subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=300)
  params, config = checkpoint.load_model(tmp_path)
  np.testing.assert_array_equal(np.asarray(params["kernel"]), np.arange(48, dtype=np.float32).reshape(8, 6))
  assert params["kernel"].sharding.device_set == {jax.local_devices()[0]}
  assert config.name == "one_head"


def test_config_json_rejects_unserializable_values():
  with pytest.raises(TypeError, match="not JSON-serializable"):
    checkpoint.config_to_json({"fn": object()})
