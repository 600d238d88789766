"""Checkpoint integrity: a byte-flipped or truncated array file and a truncated
JSON item are refused with one line naming the step directory and the part,
and the intact step beside them, by load_model, the Predictor, `msjax
predict`, `msjax convert --to torch`, eval.py and a resuming training run."""

import json
import os
import re
import subprocess
import sys

import cv2
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from msjax import checkpoint, checksums, cli
from msjax.inference import Predictor
from inference_fixtures import INPUT_SIZE, save_tiny_checkpoint
import training_run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _largest_array_file(step_dir):
  data = os.path.join(step_dir, "params", "ocdbt.process_0", "d")
  return max((os.path.join(data, f) for f in os.listdir(data)), key=os.path.getsize)


def _flip(path):
  data = bytearray(open(path, "rb").read())
  middle = len(data) // 2
  for i in range(64):
    data[middle + i] ^= 0xFF
  open(path, "wb").write(bytes(data))


def _truncate(path):
  size = os.path.getsize(path)
  with open(path, "r+b") as f:
    f.truncate(size // 2)


CORRUPTIONS = {
    # Where the flip lands in the compressed file (its layout varies from save to save),
    # the array decodes to other values or does not decode at all.
    "flipped": (lambda step: _flip(_largest_array_file(step)),
                r"params: array \S+ (does not match the checksum|unreadable)"),
    # The same for a cut: orbax names the array it failed on when its error does.
    "truncated": (lambda step: _truncate(_largest_array_file(step)),
                  r"params: (array \S+ )?(does not match the checksum|unreadable)"),
    "metadata": (lambda step: _truncate(os.path.join(step, "model_config", "metadata")),
                 r"model_config: unreadable"),
}


@pytest.fixture(params=sorted(CORRUPTIONS))
def corrupt(request, tmp_path):
  """A model directory with an intact step 10 and step 20 corrupted one way."""
  root = tmp_path / "model"
  save_tiny_checkpoint(root / "10", seed=1)  # written as a step of its own manager root, moved in place
  save_tiny_checkpoint(root, seed=2)
  os.replace(root / "10" / "0", root / "10.tmp")
  os.rmdir(root / "10")
  os.replace(root / "10.tmp", root / "10")
  os.replace(root / "0", root / "20")
  damage, pattern = CORRUPTIONS[request.param]
  damage(str(root / "20"))
  return root, pattern


def _expected_line(root, pattern):
  return rf"{root}/20/{pattern}.*; step 10 is intact \({root}/10\)"


def test_load_model_and_the_predictor_refuse_a_corrupt_step(corrupt):
  root, pattern = corrupt
  with pytest.raises(checkpoint.CorruptCheckpoint, match=_expected_line(root, pattern)):
    checkpoint.load_model(root)
  with pytest.raises(checkpoint.CorruptCheckpoint, match=_expected_line(root, pattern)):
    Predictor.from_checkpoint(str(root), input_size=INPUT_SIZE)
  params, config = checkpoint.load_model(root, step=10)  # the intact step still loads
  assert config.name == "metric_solver"


def test_predict_and_convert_refuse_a_corrupt_checkpoint_in_one_line(corrupt, tmp_path, capsys):
  root, pattern = corrupt
  image = tmp_path / "image.png"
  cv2.imwrite(str(image), np.full((28, 28, 3), 128, np.uint8))
  assert cli.main(["predict", "--checkpoint", str(root), "--out", str(tmp_path / "out"), str(image)]) == 2
  err = capsys.readouterr().err
  assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
  assert os.listdir(tmp_path / "out") == []
  assert re.search(_expected_line(root, pattern), err), err

  pytest.importorskip("torch")
  assert cli.main(["convert", "--to", "torch", str(root), "--out", str(tmp_path / "m.safetensors")]) == 1
  err = capsys.readouterr().err
  assert "Traceback" not in err and re.search(_expected_line(root, pattern), err), err
  assert not (tmp_path / "m.safetensors").exists()


def test_an_array_that_reads_back_other_values_fails_its_checksum(tmp_path):
  params = {"a": jnp.arange(12.0).reshape(3, 4), "b": jnp.ones((5,), jnp.bfloat16)}
  step = checkpoint.save_model(tmp_path, params, {"name": "one_head"}, step=1)
  path = os.path.join(step, "msjax_checksums.process_0.json")
  record = json.load(open(path))
  record["arrays"]["params"]["['b']"]["shards"][0]["crc32"] ^= 1  # what a changed value would give
  json.dump(record, open(path, "w"))
  with pytest.raises(checkpoint.CorruptCheckpoint,
                     match=r"/1/params: array \['b'\] does not match the checksum written when it was saved"):
    checkpoint.load_model(tmp_path)


def test_non_finite_parameters_are_refused_even_without_a_checksum_file(tmp_path):
  params = {"kernel": jnp.asarray(np.array([[1.0, np.nan]], np.float32))}
  step = checkpoint.save_model(tmp_path, params, {"name": "one_head"}, step=3)
  for name in os.listdir(step):
    if name.startswith("msjax_checksums"):
      os.remove(os.path.join(step, name))
  with pytest.raises(checkpoint.CorruptCheckpoint, match=r"/3/params: array \['kernel'\] holds NaN or inf"):
    checkpoint.load_model(tmp_path)


def test_checksums_cover_every_shard_of_a_sharded_save(tmp_path):
  # Saved from 4 devices with the kernel split in 2 (each half on 2 devices): one
  # checksum per distinct shard, each checked against the array read on one device.
  script = f"""
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from msjax import checkpoint
mesh = Mesh(np.array(jax.devices()).reshape(2, 2), ('data', 'fsdp'))
kernel = np.arange(48, dtype=np.float32).reshape(8, 6)
params = {{'kernel': jax.device_put(kernel, NamedSharding(mesh, P('fsdp', None)))}}
checkpoint.save_model({str(tmp_path)!r}, params, {{'name': 'one_head'}}, step=3)
"""
  env = dict(os.environ, XLA_FLAGS=training_run.xla_flags(4), JAX_PLATFORMS="cpu")
  subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=300)
  record = checksums.read_checksums(str(tmp_path / "3"))
  shards = record["arrays"]["params"]["['kernel']"]["shards"]
  assert sorted(s["index"] for s in shards) == [[[0, 4], [0, 6]], [[4, 8], [0, 6]]]
  params, _ = checkpoint.load_model(tmp_path)
  np.testing.assert_array_equal(np.asarray(params["kernel"]), np.arange(48, dtype=np.float32).reshape(8, 6))


def _train_save(manager, step, value):
  # Random values: the array is the largest file of its item (constants compress to nothing).
  noise = np.random.default_rng(step).normal(size=(64, 32)).astype(np.float32)
  params = {"w": jnp.asarray(noise).at[0, 0].set(value)}
  manager.save(step, params=params, opt_state={"mu": params}, progress={"step": jnp.int32(step)},
               data_iterator=None, config={"seed": 0}, model_config=ml_collections.ConfigDict({"name": "x"}))


def test_train_checkpoints_refuse_a_corrupt_step_and_set_it_aside(tmp_path):
  manager = checkpoint.TrainCheckpoints(tmp_path, keep=3)
  _train_save(manager, 1, 1.0)
  _train_save(manager, 2, 2.0)
  manager.wait()
  assert all(os.path.exists(os.path.join(manager.step_dir(s), "msjax_checksums.process_0.json")) for s in (1, 2))
  opt_state = manager.step_dir(2) + "/opt_state"
  data = os.path.join(opt_state, "ocdbt.process_0", "d")
  _flip(max((os.path.join(data, f) for f in os.listdir(data)), key=os.path.getsize))
  target = dict(params={"w": jnp.zeros((64, 32))}, opt_state={"mu": {"w": jnp.zeros((64, 32))}},
                progress={"step": jnp.int32(0)}, data_iterator=None)
  with pytest.raises(checkpoint.CorruptCheckpoint, match=r"/2/opt_state: array \S+ (does not match|unreadable)"):
    manager.restore(2, **target)
  assert float(manager.restore(1, **target)["params"]["w"][0, 0]) == 1.0
  moved = manager.set_aside([2])
  assert manager.all_steps() == [1]
  assert os.listdir(moved) == ["2"] and os.path.isdir(os.path.join(moved, "2", "opt_state"))
  _train_save(manager, 2, 3.0)  # the step number is free again
  manager.close()
  assert float(checkpoint.load_model(tmp_path)[0]["w"][0, 0]) == 3.0


@pytest.mark.slow
def test_eval_refuses_a_corrupt_checkpoint_in_one_line(corrupt, tmp_path):
  root, pattern = corrupt
  config = os.path.join(REPO, "configs", "eval.py")
  result = subprocess.run([sys.executable, os.path.join(REPO, "eval.py"), f"--config={config}:benchmark=synthetic",
                           f"--checkpoint={root}", f"--workdir={tmp_path / 'eval'}"],
                          capture_output=True, text=True, cwd=REPO, timeout=600,
                          env=dict(os.environ, JAX_PLATFORMS="cpu", HF_HUB_OFFLINE="1"))
  assert result.returncode == 1, result.stderr[-2000:]
  # No traceback through msjax or eval.py (asyncio may print orbax's own as the interpreter
  # exits). Frames by path: a checkout named msjax has its .venv's frames under msjax/ too.
  msjax_frame = rf'File "({re.escape(os.path.join(REPO, "msjax", ""))}|{re.escape(os.path.join(REPO, "eval.py"))}")'
  assert not re.search(msjax_frame, result.stderr), result.stderr[-2000:]
  assert re.search(_expected_line(root, pattern), result.stderr), result.stderr[-2000:]
