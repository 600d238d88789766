"""The Predictor on a mesh of 8 CPU devices equals the one-device Predictor.

The device count is fixed when jax starts, so the 8-device part runs this
file as a script in a subprocess (XLA_FLAGS=--xla_force_host_platform_device_count=8)
that writes every depth map to an .npz; the comparison runs here.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import training_run

HERE = os.path.dirname(os.path.abspath(__file__))
# (name, anchor, flip_tta) for each call; every call sees the same images.
CALLS = (("auto", "auto", False), ("fixed", 10.0, True))
SHAPES = ((50, 70), (50, 70), (50, 70), (64, 64), (64, 64))  # 3 + 2 images: both batches padded to 8


def _images():
  rng = np.random.default_rng(3)
  return [rng.integers(0, 256, (*shape, 3)).astype(np.uint8) for shape in SHAPES]


def _with_sky(model, params, config, image_size):
  """`params` with the far head's output bias shifted so that about half its pixels are sky."""
  import jax
  x = np.random.default_rng(5).uniform(size=(1, *image_size, 3)).astype(np.float32)
  far = np.asarray(jax.jit(model.apply)({"params": params}, x, np.array([2], np.int32))["far"], np.float64)
  shift = np.median(np.log(far) - np.log1p(-far)) - np.log(1e-7)
  bias = params["far_head"]["scratch"]["output_conv2_2"]["bias"]
  params["far_head"]["scratch"]["output_conv2_2"]["bias"] = (bias - shift).astype(np.float32)
  return params


def child(out_path):
  import jax

  from msjax import checkpoint, models, parallel
  from msjax.inference import Predictor
  from inference_fixtures import INPUT_SIZE, random_params, tiny_model_config

  assert jax.device_count() == 8, jax.devices()
  config = tiny_model_config()
  model = models.build_model(config)
  params = _with_sky(model, random_params(config, seed=4), config, (INPUT_SIZE, INPUT_SIZE))
  directory = os.path.join(os.path.dirname(out_path), "checkpoint")  # in the test's tmp_path
  checkpoint.save_model(directory, params, config)
  meshes = {
      "one": parallel.make_mesh(1, 1, devices=jax.devices()[:1]),
      "default": None,  # every local device, data-parallel
      "fsdp": parallel.make_mesh(4, 2),
  }
  images = _images()
  results = {}
  for mesh_name, mesh in meshes.items():
    kwargs = {} if mesh is None else dict(mesh=mesh)
    predictor = Predictor.from_checkpoint(directory, input_size=INPUT_SIZE, **kwargs)
    results[f"{mesh_name}/devices"] = np.array(predictor.mesh.size)
    leaves = jax.tree.leaves(predictor.params)
    # Whether some parameter is really split (fsdp) rather than copied to every device.
    results[f"{mesh_name}/split_params"] = np.array(any(
        not leaf.sharding.is_fully_replicated for leaf in leaves))
    for call, anchor, flip in CALLS:
      if mesh_name == "fsdp" and call != "auto":
        continue  # one program is enough to show the split parameters give the same depth
      depths = predictor(images, anchor=anchor, flip_tta=flip)
      for i, depth in enumerate(depths):
        results[f"{mesh_name}/{call}/{i}"] = depth
  np.savez(out_path, **results)


@pytest.mark.slow  # a process with 8 devices and a dozen compiles
def test_sharded_predictor_equals_one_device_predictor(tmp_path, cache_dir):
  out = tmp_path / "depths.npz"
  env = dict(training_run.environment(8, cache_dir), PYTHONPATH=os.pathsep.join([HERE, os.path.dirname(HERE)]))
  run = subprocess.run([sys.executable, __file__, str(out)], env=env, capture_output=True, text=True,
                       timeout=900)
  assert run.returncode == 0, run.stderr[-3000:]
  got = np.load(out)
  assert int(got["one/devices"]) == 1 and int(got["default/devices"]) == 8 and int(got["fsdp/devices"]) == 8
  assert not got["default/split_params"] and got["fsdp/split_params"]
  saw_sky = saw_ground = False
  for call, _, _ in CALLS:
    for i, shape in enumerate(SHAPES):
      expected = got[f"one/{call}/{i}"]
      assert expected.shape == shape and expected.dtype == np.float32
      sky = np.isinf(expected)
      saw_sky |= sky.any()
      saw_ground |= (~sky).any()
      for mesh_name in ("default", "fsdp"):
        key = f"{mesh_name}/{call}/{i}"
        if key not in got:
          continue
        depth = got[key]
        assert depth.shape == shape and depth.dtype == np.float32, key
        np.testing.assert_array_equal(np.isinf(depth), sky, err_msg=key)
        np.testing.assert_allclose(depth[~sky], expected[~sky], rtol=1e-5, err_msg=key)
  assert saw_sky and saw_ground  # the inf pattern is a real test: both kinds of pixel occur


@pytest.mark.slow  # two eval.py processes
def test_eval_py_on_a_mesh_writes_the_one_device_results(tmp_path, cache_dir):
  """eval.py over 8 CPU devices, parameters split over fsdp=2, scores what one device scores."""
  sys.path.insert(0, HERE)
  from inference_fixtures import INPUT_SIZE, save_tiny_checkpoint
  save_tiny_checkpoint(tmp_path / "ckpt")
  results = {}
  for name, devices, mesh in (("one", 1, []), ("mesh", 8, ["--mesh_data=4", "--mesh_fsdp=2"])):
    env = training_run.environment(devices, cache_dir)
    run = subprocess.run(
        [sys.executable, "eval.py", "--config=configs/eval.py:benchmark=synthetic", f"--checkpoint={tmp_path / 'ckpt'}",
         f"--workdir={tmp_path / name}", f"--input_size={INPUT_SIZE}", "--limit=3", "--noprogress", *mesh],
        cwd=os.path.dirname(HERE), env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    results[name] = json.loads((tmp_path / name / "results.json").read_text())["datasets"]
  assert set(results["mesh"]) == set(results["one"]) and results["one"]
  for dataset, expected in results["one"].items():
    got = results["mesh"][dataset]
    assert got["images"] == expected["images"] > 0, dataset
    for key, value in expected["metrics"].items():
      assert np.isclose(got["metrics"][key], value, rtol=1e-5), (dataset, key)


if __name__ == "__main__":
  child(sys.argv[1])
