"""The fsdp rule; two train steps and a NaN batch on (data=8), (data=4, fsdp=2) and (data=1); Auto and Explicit mesh axes.

The multi-device part runs this file as a script in a subprocess with 8 fake
CPU devices (the device count is fixed when jax starts), and compares here.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

import training_run
from msjax import parallel

MESHES = {"data8": (8, 1), "data4_fsdp2": (4, 2), "data1": (1, 1)}


@pytest.mark.parametrize("shape, fsdp, min_size, expected", [
    ((64, 32), 1, 0, P()),                 # fsdp = 1: replicated
    ((64, 32), 2, 0, P("fsdp", None)),     # the largest axis
    ((30, 64), 4, 0, P(None, "fsdp")),     # the largest axis that 4 divides
    ((3, 5), 2, 0, P()),                   # no axis divides
    ((16, 16), 2, 0, P("fsdp", None)),     # equal sizes: the first
    ((1, 2, 8), 8, 0, P(None, None, "fsdp")),
    ((), 2, 0, P()),                       # scalars
    ((64, 32), 2, 4096, P()),              # smaller than min_size_to_shard
    ((128, 32), 2, 4096, P("fsdp", None)),
])
def test_fsdp_rule(shape, fsdp, min_size, expected):
  assert parallel.fsdp_spec(shape, fsdp, min_size) == expected


def test_mesh_and_batch_size_errors_say_what_is_wrong():
  with pytest.raises(ValueError, match="data=3 x fsdp=1 does not match the 1 devices"):
    parallel.make_mesh(3, 1)
  mesh = parallel.make_mesh(-1, 1)
  assert mesh.axis_names == ("data", "fsdp") and mesh.size == 1
  with pytest.raises(ValueError, match="go together"):
    parallel.initialize_distributed(coordinator="localhost:1234")


@pytest.mark.parametrize("processes, backend, turned_off", [(2, "cpu", True), (1, "cpu", False), (2, "tpu", False)])
def test_a_multi_process_cpu_run_compiles_without_the_persistent_cache(tmp_path, monkeypatch, processes, backend,
                                                                       turned_off):
  """Only a multi-process CPU run loses the cache (tests/test_multiprocess.py
  says why it must)."""
  import jax
  from absl import logging

  monkeypatch.setattr(jax, "process_count", lambda: processes)
  monkeypatch.setattr(jax, "default_backend", lambda: backend)
  warnings = []
  monkeypatch.setattr(logging, "warning", lambda message, *args: warnings.append(message % args))
  before = jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache
  jax.config.update("jax_compilation_cache_dir", str(tmp_path))
  jax.config.update("jax_enable_compilation_cache", True)
  try:
    assert parallel.no_persistent_cache_across_cpu_processes() == turned_off
    assert jax.config.jax_enable_compilation_cache == (not turned_off)
  finally:
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_enable_compilation_cache", before[1])
  assert len(warnings) == turned_off
  if turned_off:
    assert warnings[0].startswith(f"msjax: the persistent compilation cache ({tmp_path}) is off in this "
                                  "multi-process CPU run"), warnings


def _worker(out_path):
  import jax
  import ml_collections

  from msjax import models
  from msjax.train import optimizer as optimizer_lib
  from msjax.train import state as state_lib
  from msjax.train import step as step_lib

  assert jax.device_count() == 8
  model_config = models.tiny_config()
  model = models.build_model(model_config)
  optimizer, _ = optimizer_lib.make_optimizer(
      ml_collections.ConfigDict(dict(lr=1e-3, grad_clip_norm=1.0, weight_decay=0.01)), total_steps=10)
  loss_fn = step_lib.make_loss_fn(model, model_config, {})
  one_device = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  initial, _ = state_lib.create_train_state(model, model_config, optimizer, one_device, seed=0,
                                            image_size=(28, 28))
  initial = jax.device_get(initial)
  results = {}
  for name, (data, fsdp) in MESHES.items():
    mesh = parallel.make_mesh(data, fsdp, devices=jax.devices()[:data * fsdp])
    _, shardings = state_lib.abstract_train_state(model, model_config, optimizer, mesh, seed=0,
                                                  image_size=(28, 28), min_size_to_shard=512)
    state = jax.device_put(initial, shardings)
    train_step = step_lib.jit_train_step(step_lib.train_step_fn(loss_fn, optimizer), mesh, shardings)
    good, nan = [training_run.random_batch(0), training_run.random_batch(1)], training_run.random_batch(2, nan=True)
    for i, batch in enumerate(good):
      state, metrics = train_step(state, parallel.global_batch(batch, mesh))
      results[f"{name}/loss{i}"] = np.asarray(metrics["loss"])
    specs = [leaf.sharding.spec for leaf in jax.tree.leaves(state.params)]
    results[f"{name}/fsdp_sharded_leaves"] = np.int64(sum("fsdp" in tuple(s) for s in specs))
    for path, leaf in jax.tree_util.tree_leaves_with_path(state.params):
      results[f"{name}/params{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    before = jax.device_get((state.params, state.opt_state))
    state, metrics = train_step(state, parallel.global_batch(nan, mesh))
    after = jax.device_get((state.params, state.opt_state))
    same = [np.asarray(a).tobytes() == np.asarray(b).tobytes()
            for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after))]
    results[f"{name}/nan_step_unchanged"] = np.bool_(all(same))
    results[f"{name}/nan_step_counts"] = np.array([bool(metrics["finite"]), int(metrics["bad_steps"]),
                                                   int(metrics["consecutive_bad"]), int(state.step)])
    draw = jax.jit(lambda rng, index: step_lib.sample_anchor_indices(rng, 5, index, 8),
                   in_shardings=(parallel.replicated(mesh), parallel.batch_sharding(mesh)),
                   out_shardings=parallel.replicated(mesh))
    index = jax.device_put(np.arange(1000, 1064), parallel.batch_sharding(mesh))
    results[f"{name}/anchors"] = np.asarray(draw(jax.random.PRNGKey(1), index))
  np.savez(out_path, **results)


@pytest.fixture(scope="module")
def mesh_results(tmp_path_factory, cache_dir):
  out = tmp_path_factory.mktemp("sharding") / "results.npz"
  env = training_run.environment(8, cache_dir)
  done = subprocess.run([sys.executable, os.path.abspath(__file__), str(out)], env=env, capture_output=True,
                        text=True, timeout=900)
  assert done.returncode == 0, done.stderr[-4000:]
  return dict(np.load(out))


def test_two_steps_agree_on_every_mesh(mesh_results):
  r = mesh_results
  assert r["data4_fsdp2/fsdp_sharded_leaves"] > 0 and r["data8/fsdp_sharded_leaves"] == 0
  params = lambda mesh: {k.split("/", 1)[1]: r[k] for k in r if k.startswith(f"{mesh}/params")}
  for other in ("data4_fsdp2", "data1"):
    for i in range(2):
      np.testing.assert_allclose(r[f"{other}/loss{i}"], r[f"data8/loss{i}"], rtol=1e-5)
    training_run.assert_params_close(params(other), params("data8"))
  assert not np.allclose(r["data8/loss0"], r["data8/loss1"])  # two different steps


def test_a_nan_batch_is_skipped_on_every_mesh(mesh_results):
  for name in MESHES:
    assert mesh_results[f"{name}/nan_step_unchanged"], name  # params and optimizer state bit-identical
    finite, bad_steps, consecutive_bad, step = mesh_results[f"{name}/nan_step_counts"]
    assert (finite, bad_steps, consecutive_bad, step) == (0, 1, 1, 3), name


def test_anchor_draw_does_not_depend_on_the_device_count(mesh_results):
  r = mesh_results
  np.testing.assert_array_equal(r["data4_fsdp2/anchors"], r["data8/anchors"])
  np.testing.assert_array_equal(r["data1/anchors"], r["data8/anchors"])
  assert len(np.unique(r["data8/anchors"])) > 4


if __name__ == "__main__":
  _worker(sys.argv[1])


_MESH_KINDS = """
import sys, jax, jax.numpy as jnp, numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P
sys.path.insert(0, {tests!r})
from inference_fixtures import INPUT_SIZE, random_params, tiny_model_config
from msjax import models
config = tiny_model_config()
model, params = models.build_model(config), random_params(config)
images = np.random.default_rng(0).normal(size=(2, INPUT_SIZE, INPUT_SIZE, 3)).astype(np.float32)
forward = jax.jit(lambda x: model.apply({{"params": params}}, x, jnp.zeros((2,), jnp.int32)))
alone = forward(images)
for axis_type in (AxisType.Auto, AxisType.Explicit):
  mesh = jax.make_mesh((2,), ("data",), axis_types=(axis_type,))
  with jax.set_mesh(mesh):
    try:
      out = forward(jax.device_put(images, NamedSharding(mesh, P("data"))))
      print(axis_type.name, max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(alone))))
    except ValueError as error:
      print(axis_type.name, "ValueError:", str(error).splitlines()[0])
"""


def test_models_run_on_auto_axes_and_say_so_on_explicit_ones():
  """jax.make_mesh's default axes are Explicit (jax 0.10), which msjax's
  layers do not support: one clear error there, and the same values as
  unsharded on the same mesh with Auto axes (two fake CPU devices)."""
  code = _MESH_KINDS.format(tests=os.path.dirname(os.path.abspath(__file__)))
  done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                        env={**os.environ, "XLA_FLAGS": training_run.xla_flags(2),
                             "JAX_PLATFORMS": "cpu"})
  auto, explicit = done.stdout.strip().splitlines()
  assert auto.startswith("Auto ") and float(auto.split()[1]) < 1e-5, done.stdout
  assert explicit.startswith("Explicit ValueError: images: sharded over a mesh with Explicit axes"), done.stdout
