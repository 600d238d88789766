"""The optimizer, the per-example anchor draw, the train state and the training configs (no whole-model compilation)."""

import importlib.util
import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from msjax import checkpoint, models, parallel
from msjax.train import optimizer as optimizer_lib
from msjax.train import state as state_lib
from msjax.train import step as step_lib

CONFIGS = os.path.join(os.path.dirname(__file__), "..", "configs")
TRAIN_CONFIGS = ("demo", "pretrain_vitl", "finetune:datasets=nyu", "finetune:datasets=kitti", "finetune",
                 "ablation", "ablation:variant=fixed_anchor", "ablation:variant=no_mask",
                 "ablation:variant=one_head")


def _numpy_poly(step, base, total, warmup, power):
  if step < warmup:
    return base * step / warmup
  return base * (1 - min(step - warmup, total - warmup) / (total - warmup)) ** power


def test_lr_schedule_is_linear_warmup_then_poly():
  schedule = optimizer_lib.lr_schedule(5e-6, total_steps=100, warmup_steps=10, power=0.9)
  for step in (0, 5, 10, 11, 50, 99, 100, 150):
    want = _numpy_poly(step, 5e-6, 100, 10, 0.9)
    np.testing.assert_allclose(float(schedule(step)), want, rtol=1e-5, atol=1e-12)
  with pytest.raises(ValueError, match="warmup_steps"):
    optimizer_lib.lr_schedule(1e-3, total_steps=10, warmup_steps=10)


def _adamw_numpy(params, grads_per_step, lr_of_group, group_of, wd, clip, b1=0.9, b2=0.999, eps=1e-8):
  """Reference AdamW (decoupled decay) with global-norm clipping; lr_of_group(group, t)."""
  params = {k: v.astype(np.float64) for k, v in params.items()}
  mu = {k: np.zeros_like(v) for k, v in params.items()}
  nu = {k: np.zeros_like(v) for k, v in params.items()}
  for t, grads in enumerate(grads_per_step):
    norm = np.sqrt(sum(np.sum(g.astype(np.float64) ** 2) for g in grads.values()))
    scale = min(1.0, clip / norm) if clip else 1.0
    for k in params:
      g = grads[k] * scale
      mu[k] = b1 * mu[k] + (1 - b1) * g
      nu[k] = b2 * nu[k] + (1 - b2) * g ** 2
      m_hat, v_hat = mu[k] / (1 - b1 ** (t + 1)), nu[k] / (1 - b2 ** (t + 1))
      lr = lr_of_group(group_of[k], t)
      params[k] = params[k] - lr * (m_hat / (np.sqrt(v_hat) + eps) + wd * params[k])
  return params


def _toy_params_and_grads(steps):
  rng = np.random.default_rng(0)
  names = {"pretrained/w": "encoder", "near_head/w": "head", "anchor_embedding/embedding": "head"}
  params = {k: rng.normal(size=(3, 4)).astype(np.float32) for k in names}
  grads = [{k: rng.normal(size=(3, 4)).astype(np.float32) for k in names} for _ in range(steps)]
  return names, params, grads


def _nest(flat):
  out = {}
  for key, value in flat.items():
    top, leaf = key.split("/")
    out.setdefault(top, {})[leaf] = jnp.asarray(value)
  return out


def _flat(nested):
  return {f"{top}/{leaf}": np.asarray(v) for top, sub in nested.items() for leaf, v in sub.items()}


def _run_optimizer(optimizer, params, grads_per_step):
  tree = _nest(params)
  opt_state = optimizer.init(tree)
  for grads in grads_per_step:
    updates, opt_state = optimizer.update(_nest(grads), opt_state, tree)
    tree = jax.tree.map(lambda p, u: p + u, tree, updates)
  return _flat(tree)


def test_adamw_encoder_lr_heads_10x_decay_and_clipping_match_numpy():
  config = ml_collections.ConfigDict(dict(lr=1e-3, head_lr_multiplier=10.0, weight_decay=0.01,
                                          warmup_steps=2, decay_power=0.9, grad_clip_norm=0.5))
  groups, params, grads = _toy_params_and_grads(4)
  optimizer, schedules = optimizer_lib.make_optimizer(config, total_steps=10)
  got = _run_optimizer(optimizer, params, grads)
  lr = lambda group, t: _numpy_poly(t, 1e-3 * (10.0 if group == "head" else 1.0), 10, 2, 0.9)
  want = _adamw_numpy(params, grads, lr, groups, wd=0.01, clip=0.5)
  for key in params:
    np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=2e-6, err_msg=key)
  assert float(schedules["head"](3)) == pytest.approx(10 * float(schedules["encoder"](3)))


def test_gradient_accumulation_is_one_adamw_step_on_the_mean_gradient():
  config = ml_collections.ConfigDict(dict(lr=1e-2, head_lr_multiplier=10.0, weight_decay=0.0,
                                          grad_clip_norm=0.0, accumulate_steps=2))
  groups, params, grads = _toy_params_and_grads(2)
  optimizer, _ = optimizer_lib.make_optimizer(config, total_steps=4)
  after_one = _run_optimizer(optimizer, params, grads[:1])
  for key in params:
    np.testing.assert_array_equal(after_one[key], params[key])
  got = _run_optimizer(optimizer, params, grads)
  mean = {k: (grads[0][k] + grads[1][k]) / 2 for k in params}
  lr = lambda group, t: _numpy_poly(t, 1e-2 * (10.0 if group == "head" else 1.0), 2, 0, 0.9)
  want = _adamw_numpy(params, [mean], lr, groups, wd=0.0, clip=0.0)
  for key in params:
    np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=2e-6, err_msg=key)


def test_anchor_draw_is_a_function_of_the_example_alone():
  rng = jax.random.PRNGKey(3)
  index = np.arange(100, 164)
  draw = jax.jit(step_lib.sample_anchor_indices, static_argnums=3)
  batch = np.asarray(draw(rng, 7, index, 8))
  # The same example drawn alone, or elsewhere in a shuffled batch, gets the same anchor.
  alone = np.array([int(draw(rng, 7, index[i:i + 1], 8)[0]) for i in (0, 17, 63)])
  np.testing.assert_array_equal(alone, batch[[0, 17, 63]])
  perm = np.random.default_rng(0).permutation(len(index))
  np.testing.assert_array_equal(np.asarray(draw(rng, 7, index[perm], 8)), batch[perm])
  # The definition: fold the step, then the global index, into the run's key.
  reference = [int(jax.random.randint(jax.random.fold_in(jax.random.fold_in(rng, 7), int(i)), (), 0, 8))
               for i in index[:5]]
  np.testing.assert_array_equal(batch[:5], reference)
  assert not np.array_equal(np.asarray(draw(rng, 8, index, 8)), batch)  # a new draw each step
  many = np.asarray(draw(rng, 0, np.arange(8000), 8))
  counts = np.bincount(many, minlength=8)
  assert many.min() == 0 and many.max() == 7 and np.all(np.abs(counts - 1000) < 150), counts


def _batch_shapes():
  return dict(image=jax.ShapeDtypeStruct((2, 28, 28, 3), jnp.uint8),
              depth=jax.ShapeDtypeStruct((2, 28, 28), jnp.float32),
              valid=jax.ShapeDtypeStruct((2, 28, 28), jnp.bool_),
              index=jax.ShapeDtypeStruct((2,), jnp.int32))


_TRACED = {}  # model + loss config (JSON) -> output shapes: configs sharing a network trace it once


def _load_config(name):
  name, _, arg = name.partition(":")
  spec = importlib.util.spec_from_file_location(name, os.path.join(CONFIGS, f"{name}.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg) if arg else module.get_config()


@pytest.mark.parametrize("name", TRAIN_CONFIGS)
def test_training_configs_build_their_model_and_loss(name):
  config = _load_config(name)
  for key in ("seed", "total_steps", "batch_size", "checkpoint_every", "keep", "log_every", "eval_every",
              "max_consecutive_bad_steps", "model", "data", "optimizer"):
    assert key in config, f"configs/{name}.py has no {key!r}"
  assert config.data.sources and all("name" in s and "weight" in s for s in config.data.sources)
  model = models.build_model(config.model)
  loss_config = config.get("loss") or {}
  loss_fn = step_lib.make_loss_fn(model, config.model, loss_config)
  key = json.dumps([checkpoint.config_to_json(c) for c in (config.model, loss_config)], sort_keys=True)
  if key not in _TRACED:
    params = jax.eval_shape(lambda rng: state_lib.init_params(model, config.model, rng, (28, 28)),
                            jax.random.PRNGKey(0))
    _TRACED[key] = jax.eval_shape(loss_fn, params, _batch_shapes(), jax.random.PRNGKey(0), 0)
  loss, metrics = _TRACED[key]
  assert loss.shape == () and "loss" in metrics
  if config.model.name == "metric_solver":
    assert set(metrics) == {"loss", "loss_sn", "loss_tf", "loss_mask"}
  optimizer_lib.make_optimizer(config.optimizer, config.total_steps)


@pytest.mark.parametrize("anchor,hard", [(None, True), (120.0, True), (6.0, False)],
                         ids=["auto", "fixed_hard", "fixed_soft"])
def test_validation_fuses_as_the_predictor(anchor, hard):
  """Validation's number is the Predictor's (eval.py's) on the same params and images:
  the `auto` rule by default, hard fusion at a fixed anchor, soft when asked."""
  from msjax.data import pipeline
  from msjax.data.sources import get_source
  from msjax.evaluate.metrics import depth_metrics
  from msjax.inference import Predictor
  from msjax.train.validation import Validation, center_crop_sample

  model_config = models.tiny_config()
  model = models.build_model(model_config)
  shapes = jax.eval_shape(lambda key: state_lib.init_params(model, model_config, key, (28, 28)),
                          jax.random.PRNGKey(0))
  rng = np.random.default_rng(0)  # random values: faster than compiling the initializers
  params = jax.tree.map(lambda s: jnp.asarray(rng.normal(0.0, 0.2, s.shape), s.dtype), shapes)
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  shardings = jax.tree.map(lambda _: parallel.replicated(mesh), params)
  source = dict(name="synthetic", kwargs=dict(split="val", size=(42, 56), num_samples=3, scene="mixed"))
  eval_config = ml_collections.ConfigDict(dict(source=source, num_images=3, batch_size=2, crop_size=(28, 28),
                                               min_depth=1e-3, max_depth=80.0, anchor=anchor, hard_fusion=hard))
  got = Validation(eval_config, model, model_config, {}, mesh, shardings)(params)

  reader = get_source("synthetic", **source["kwargs"])
  samples = [center_crop_sample(pipeline.read_sample(reader, i, "synthetic"), (28, 28)) for i in range(3)]
  assert all(s["image"].shape == (28, 28, 3) for s in samples)
  predictor = Predictor(model, params, model_config, input_size=28, hard_fusion=hard)
  preds = predictor([s["image"] for s in samples], anchor=anchor)  # None: the Predictor's default, auto
  per_image = [depth_metrics(pred, s["depth"], s["valid"], max_depth=80.0) for pred, s in zip(preds, samples)]
  assert got["val/images"] == 3
  for name in ("abs_rel", "rmse", "d1"):
    np.testing.assert_allclose(got[f"val/{name}"], np.mean([m[name] for m in per_image]), rtol=1e-4)
  if anchor is not None:  # the anchor and the fusion rule matter here: another choice gives another number
    other = predictor([s["image"] for s in samples], anchor="auto")
    other_rel = np.mean([depth_metrics(p, s["depth"], s["valid"], max_depth=80.0)["abs_rel"]
                         for p, s in zip(other, samples)])
    assert not np.isclose(got["val/abs_rel"], other_rel, rtol=1e-3)


def test_eval_anchor_defaults_to_auto_and_checks_the_pool():
  config = models.tiny_config()
  assert step_lib.eval_anchor(config, {}) == "auto"
  assert step_lib.eval_anchor(config, {}, "auto") == "auto"
  assert step_lib.eval_anchor(config, {}, 10) == 10.0
  with pytest.raises(ValueError, match="eval anchor 7 m is not in the model's pool"):
    step_lib.eval_anchor(config, {}, 7.0)
  with pytest.raises(ValueError, match="eval anchor 'near'"):
    step_lib.eval_anchor(config, {}, "near")
  no_mask = dict(config.to_dict(), truncated=True)
  assert step_lib.eval_anchor(no_mask, {}) == max(config.anchors)
  with pytest.raises(ValueError, match="no_mask"):
    step_lib.eval_anchor(no_mask, {}, "auto")


def test_init_from_takes_the_named_subtrees_and_checks_shapes(tmp_path):
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  rng = np.random.default_rng(0)
  tree = lambda: {"pretrained": {"w": rng.normal(size=(4, 3)).astype(np.float32)},
                  "near_head": {"w": rng.normal(size=(3,)).astype(np.float32)}}
  current, saved = tree(), tree()
  zero = jnp.zeros((), jnp.int32)
  state = state_lib.TrainState(params=jax.tree.map(jnp.asarray, current), opt_state=(), step=zero,
                               rng=jax.random.PRNGKey(0), bad_steps=zero, consecutive_bad=zero)
  shardings = jax.tree.map(lambda _: parallel.replicated(mesh), state)
  checkpoint.save_model(tmp_path / "dav2", saved, {"name": "metric_solver"})

  encoder_only = state_lib.load_initial_params(state, shardings, tmp_path / "dav2", subtrees=("pretrained",))
  np.testing.assert_array_equal(encoder_only.params["pretrained"]["w"], saved["pretrained"]["w"])
  np.testing.assert_array_equal(encoder_only.params["near_head"]["w"], current["near_head"]["w"])
  everything = state_lib.load_initial_params(state, shardings, tmp_path / "dav2")
  np.testing.assert_array_equal(everything.params["near_head"]["w"], saved["near_head"]["w"])

  with pytest.raises(ValueError, match="has no \\['far_head'\\]"):
    state_lib.load_initial_params(state, shardings, tmp_path / "dav2", subtrees=("far_head",))
  saved["near_head"]["w"] = np.zeros((5,), np.float32)
  checkpoint.save_model(tmp_path / "other", saved, {"name": "metric_solver"})
  with pytest.raises(ValueError, match=r"\['near_head'\]\['w'\] has shape \(5,\), the model wants \(3,\)"):
    state_lib.load_initial_params(state, shardings, tmp_path / "other")


def test_a_fresh_state_traces_the_model_init_once_and_is_sharded_as_the_abstract_one():
  import flax.linen as nn

  traces = []

  class Traced(nn.Module):  # counts its traces: the init's Python runs once per trace
    @nn.compact
    def __call__(self, images, anchor_index):
      traces.append(images.shape)
      return nn.Dense(3)(images.mean(axis=(1, 2)))

  model, model_config = Traced(), {"name": "metric_solver"}
  optimizer, _ = optimizer_lib.make_optimizer(
      ml_collections.ConfigDict(dict(lr=1e-3, grad_clip_norm=1.0, weight_decay=0.01)), total_steps=10)
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  state, shardings = state_lib.create_train_state(model, model_config, optimizer, mesh, seed=0, image_size=(14, 14))
  assert traces == [(1, 14, 14, 3)]
  abstract, abstract_shardings = state_lib.abstract_train_state(model, model_config, optimizer, mesh, seed=0,
                                                                image_size=(14, 14))
  assert jax.tree.structure(state) == jax.tree.structure(abstract)
  for x, want, sharding in zip(jax.tree.leaves(state), jax.tree.leaves(abstract), jax.tree.leaves(shardings)):
    assert (x.shape, x.dtype, x.sharding) == (want.shape, want.dtype, want.sharding) and sharding == want.sharding
  assert state.params["Dense_0"]["kernel"].shape == (3, 3) and float(jnp.abs(state.params["Dense_0"]["kernel"]).sum()) > 0
