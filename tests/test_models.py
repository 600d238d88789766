"""MetricSolver and OneHead: shapes, ranges, anchor conditioning, multi-anchor,
configs, and parameter counts against transformers."""

import json

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

from msjax.cli import main as msjax_main
from msjax.models import (ANCHORS, build_model, count_params, initializer_module, model_config, param_shapes,
                          tiny_config)

from random_weights import random_params

B, H, W = 2, 42, 56


@pytest.fixture(scope="module")
def images():
  return jax.random.normal(jax.random.key(1), (B, H, W, 3))


def leaves_like(config, params, seed=0):
  """A parameter tree for `config` taking every leaf of the same path and shape
  from `params` and the others random."""
  shapes = flax.traverse_util.flatten_dict(param_shapes(config))
  given = flax.traverse_util.flatten_dict(flax.core.unfreeze(params))
  rng = np.random.default_rng(seed)
  out = {}
  for path, s in shapes.items():
    same = path in given and given[path].shape == s.shape
    out[path] = given[path] if same else jnp.asarray(rng.normal(scale=0.5, size=s.shape), s.dtype)
  return flax.traverse_util.unflatten_dict(out)


def initial_leaves(config, prefix, seed=0):
  """{path: value} of the leaves of a real Flax `model.init` whose module name
  starts with `prefix`. The jit returns only those, so XLA drops every other
  initializer: compiling a whole init is what made these tests slow."""
  model = initializer_module(build_model(config))
  args = (jnp.zeros((1, 14, 14, 3)), jnp.zeros((1,), jnp.int32))

  def init(rng):
    flat = flax.traverse_util.flatten_dict(model.init(rng, *args)["params"])
    return {path: v for path, v in flat.items() if any(name.startswith(prefix) for name in path)}

  return jax.jit(init)(jax.random.key(seed, impl="rbg"))


def with_leaves(params, leaves):
  flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(params))
  assert set(leaves) <= set(flat)
  return flax.traverse_util.unflatten_dict({**flat, **leaves})


@pytest.fixture(scope="module")
def solver():
  # Random weights, every leaf non-zero (the anchor projections too, so anchors matter).
  config = tiny_config("metric_solver")
  model = build_model(config)
  return model, random_params(config), jax.jit(model.apply)


@pytest.fixture(scope="module")
def reference(solver, images):
  _, params, apply = solver
  return apply({"params": params}, images, jnp.array([1, 2]))


@pytest.mark.parametrize("overrides,atol", [
    (dict(), 0), (dict(dtype="bfloat16"), 0.1), (dict(matmul_dtype="bfloat16"), 0.02),
    (dict(remat_policy="full"), 1e-6), (dict(remat_policy="dots_saveable", impl="reference"), 1e-5),
    (dict(dtype="bfloat16", impl="reference"), 0.1), (dict(impl="reference"), 1e-5),
    (dict(anchor_dim=8, anchors=(3.0, 30.0, 60.0)), None)],
    ids=["float32", "bfloat16", "bfloat16_matmuls", "remat", "remat_dots_reference", "bfloat16_reference",
         "reference", "anchor_dim"])
def test_metric_solver_shapes_and_ranges(solver, reference, images, overrides, atol):
  config = tiny_config("metric_solver", **overrides)
  params = leaves_like(config, solver[1])
  out = jax.jit(build_model(config).apply)({"params": params}, images, jnp.array([1, 2]))
  assert sorted(out) == ["far", "mask_logit", "near"]
  for key, value in out.items():
    assert value.shape == (B, H, W) and value.dtype == jnp.float32, key
    assert np.isfinite(np.asarray(value)).all(), key
  for key in ("near", "far"):
    assert 0 < float(out[key].min()) and float(out[key].max()) < 1
  if atol is not None:  # the same parameters: float32 up to rounding
    for key in ("near", "far"):
      np.testing.assert_allclose(np.asarray(out[key]), np.asarray(reference[key]), atol=atol)


def test_parameter_tree_names():
  params = param_shapes(tiny_config("metric_solver"))  # the tree model.init returns, traced
  assert sorted(params) == ["anchor_embedding", "far_head", "near_head", "pretrained"]
  assert params["anchor_embedding"]["embedding"].shape == (len(ANCHORS), 32)
  assert "mask_conv" in params["near_head"] and "mask_conv" not in params["far_head"]
  for head in ("near_head", "far_head"):
    assert {f"anchor_proj_{i}" for i in range(4)} <= set(params[head])
    assert {"projects_0", "resize_layers_0", "resize_layers_1", "resize_layers_3",
            "scratch"} <= set(params[head])
  assert {"patch_embed", "cls_token", "pos_embed", "blocks_0", "norm"} <= set(params["pretrained"])


def test_param_shapes_follow_the_config_contents():
  """param_shapes traces once per config contents: a config changed in place
  gets the tree of its new contents, and a caller's edits to a returned tree
  stay in that caller's copy."""
  config = tiny_config("metric_solver")
  first = param_shapes(config)
  shape = first["anchor_embedding"]["embedding"].shape
  assert shape[0] == len(config.anchors) > 3
  first["anchor_embedding"] = None
  config.anchors = config.anchors[:3]
  assert param_shapes(config)["anchor_embedding"]["embedding"].shape == (3, shape[1])
  config.anchors = tiny_config("metric_solver").anchors
  assert param_shapes(config)["anchor_embedding"]["embedding"].shape == shape


def test_anchor_projection_starts_at_zero(solver, images):
  """With the anchor projections Flax's init gives, the outputs do not depend on
  the anchor, whatever the other weights."""
  _, params, apply = solver
  initial = initial_leaves(tiny_config("metric_solver"), "anchor_proj_")
  assert len(initial) == 16  # a kernel and a bias, 4 levels, 2 heads
  params = with_leaves(params, initial)
  a = apply({"params": params}, images, jnp.array([0, 0]))
  b = apply({"params": params}, images, jnp.array([5, 7]))
  for key in a:
    np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)


def test_different_anchors_give_different_outputs(solver, images):
  _, params, apply = solver
  a = apply({"params": params}, images, jnp.array([0, 0]))
  b = apply({"params": params}, images, jnp.array([5, 7]))
  for key in a:
    assert np.abs(np.asarray(a[key]) - np.asarray(b[key])).max() > 1e-3, key


def test_multi_anchor_equals_loop_over_anchors(solver, images):
  model, params, apply = solver
  multi = jax.jit(lambda p, x: model.apply({"params": p}, x, method="multi_anchor"))(params, images)
  for a in range(len(ANCHORS)):
    out = apply({"params": params}, images, jnp.full((B,), a, jnp.int32))
    for key, value in out.items():
      assert multi[key].shape == (B, len(ANCHORS), H, W)
      np.testing.assert_allclose(np.asarray(multi[key][:, a]), np.asarray(value),
                                 atol=1e-5, err_msg=f"{key} anchor {a}")


def test_auto_heads_are_every_near_head_and_the_largest_far_head(solver, images):
  model, params, apply = solver
  auto = jax.jit(lambda p, x: model.apply({"params": p}, x, method="auto_heads"))(params, images)
  assert set(auto) == {"near", "mask_logit", "far"} and auto["far"].shape == (B, H, W)
  for a in range(len(ANCHORS)):
    out = apply({"params": params}, images, jnp.full((B,), a, jnp.int32))
    for key in ("near", "mask_logit"):
      np.testing.assert_allclose(np.asarray(auto[key][:, a]), np.asarray(out[key]), atol=1e-5,
                                 err_msg=f"{key} anchor {a}")
  largest = apply({"params": params}, images, jnp.full((B,), int(np.argmax(ANCHORS)), jnp.int32))
  np.testing.assert_allclose(np.asarray(auto["far"]), np.asarray(largest["far"]), atol=1e-5)


@pytest.fixture(scope="module")
def one_head_params(solver):
  near = {k: v for k, v in solver[1]["near_head"].items()
          if not k.startswith("anchor_proj_") and k != "mask_conv"}
  return {"pretrained": solver[1]["pretrained"], "depth_head": near}


def test_one_head_relative_and_metric(one_head_params, images):
  relative = build_model(tiny_config("one_head"))
  depth = jax.jit(relative.apply)({"params": one_head_params}, images)["depth"]
  assert depth.shape == (B, H, W) and float(depth.min()) >= 0
  metric = build_model(tiny_config("one_head", relative=False, max_depth=20.0))
  depth_m = jax.jit(metric.apply)({"params": one_head_params}, images)["depth"]
  assert 0 < float(depth_m.min()) and float(depth_m.max()) < 20
  # Same logit under both activations: ReLU(x) > 0 exactly where sigmoid(x) > 1/2.
  np.testing.assert_array_equal(np.asarray(depth) > 0, np.asarray(depth_m) > 10)
  assert 0 < (np.asarray(depth) > 0).mean() < 1


def test_bad_configs_and_inputs(one_head_params):
  with pytest.raises(ValueError, match="model config name"):
    build_model(dict(tiny_config("one_head"), name="two_heads"))
  with pytest.raises(ValueError, match="dtype"):
    build_model(tiny_config("one_head", dtype="float16"))
  with pytest.raises(ValueError, match="max_depth"):
    build_model(tiny_config("one_head", relative=False))
  with pytest.raises(ValueError, match="unknown keys"):
    model_config("one_head", "vits", anchors=(1.0,))
  with pytest.raises(ValueError, match="encoder 'vitx'"):
    model_config("one_head", "vitx")
  model = build_model(tiny_config("one_head", encoder=dict(width=32, depth=4, heads=2, taps=(0, 1, 2))))
  with pytest.raises(ValueError, match="last tap"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 14, 14, 3)))
  model = build_model(tiny_config("one_head"))
  with pytest.raises(ValueError, match="multiples of 14"):
    jax.eval_shape(model.apply, {"params": one_head_params}, jnp.zeros((1, 40, 56, 3)))
  with pytest.raises(ValueError, match="impl 'tpu'"):
    build_model(tiny_config("one_head", impl="tpu"))
  with pytest.raises(ValueError, match="attention 'flash'"):
    build_model(tiny_config("one_head", attention="flash"))
  with pytest.raises(ValueError, match="remat_policy 'some'"):
    build_model(tiny_config("one_head", remat_policy="some"))
  # The CPU form runs msjax's attention whatever an accelerator config chose.
  x = jnp.zeros((1, 28, 28, 3)) + jnp.arange(3.0)
  want = build_model(tiny_config("one_head", impl="cpu")).apply({"params": one_head_params}, x)
  got = build_model(tiny_config("one_head", attention="cudnn", impl="cpu")).apply({"params": one_head_params}, x)
  np.testing.assert_array_equal(np.asarray(got["depth"]), np.asarray(want["depth"]))


@pytest.fixture(scope="module")
def film_initial_scales():
  # Both implementations share one parameter tree, so one init serves both.
  return initial_leaves(tiny_config(anchor_conditioning="film"), "anchor_scale_", seed=5)


@pytest.mark.parametrize("impl", ["reference", "cpu"])
def test_film_starts_as_add(solver, images, impl, film_initial_scales):
  """FiLM conditioning with its initial scale (a zero kernel, a unit bias) is
  the additive conditioning, whatever the shifts: the same outputs from the
  same other parameters (the solver's anchor projections are non-zero)."""
  _, params, _ = solver
  film = tiny_config(anchor_conditioning="film", impl=impl)
  assert len(film_initial_scales) == 16  # a kernel and a bias, 4 levels, 2 heads
  film_params = with_leaves(leaves_like(film, params), film_initial_scales)
  idx = jnp.array([1, 2])
  want = build_model(tiny_config(impl=impl)).apply({"params": params}, images, idx)
  got = build_model(film).apply({"params": film_params}, images, idx)
  for key in want:
    np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]), rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match="anchor_conditioning 'mul'"):
    build_model(tiny_config(anchor_conditioning="mul"))


def test_impl_and_the_older_config_keys():
  # "auto" is the CPU form on a CPU (these tests' devices), the reference elsewhere.
  cpu, = {d.platform for d in jax.devices()}
  assert cpu == "cpu"
  assert build_model(tiny_config()).impl == "cpu"
  assert build_model(tiny_config(impl="reference")).impl == "reference"
  assert build_model(tiny_config(impl="reference"), impl="cpu").impl == "cpu"

  class Accelerator:  # what build_model reads of a device: a TPU topology's have platform "tpu"
    platform = "tpu"
  assert build_model(tiny_config(), devices=[Accelerator()]).impl == "reference"
  older = dict(tiny_config())
  for key in ("impl", "attention", "remat_policy"):
    del older[key]  # a checkpoint written before the keys existed
  assert build_model(dict(older, remat=True)).remat_policy == "full"
  model = build_model(older)
  assert (model.remat_policy, model.attention, model.impl) == ("none", "xla", "cpu")


def count_transformers(width, heads, neck, fusion):
  backbone = Dinov2Config(hidden_size=width, num_hidden_layers=12, num_attention_heads=heads,
                          image_size=518, patch_size=14, out_indices=[3, 6, 9, 12],
                          apply_layernorm=True, reshape_hidden_states=False)
  config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=width,
                               neck_hidden_sizes=neck, fusion_hidden_size=fusion)
  with torch.device("meta"):
    model = DepthAnythingForDepthEstimation(config)
  return sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("encoder,hf", [
    ("vits", (384, 6, [48, 96, 192, 384], 64)),
    ("vitb", (768, 12, [96, 192, 384, 768], 128)),
])
def test_parameter_counts_match_transformers(encoder, hf):
  ours = count_params(model_config("one_head", encoder))
  assert ours == count_transformers(*hf)
  if encoder == "vits":
    assert ours == 24_785_089


def test_models_command_lists_counts(capsys):
  assert msjax_main(["models", "--name", "one_head", "--encoder", "vits", "--json"]) == 0
  row = json.loads(capsys.readouterr().out)
  assert row["name"] == "one_head" and row["encoder"] == "vits"
  assert row["params"] == 24_785_089 and row["width"] == 384
