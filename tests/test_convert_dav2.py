"""msjax.convert.dav2: Hugging Face spellings, official round trip, strict key
checks, and a Metric-Solver initialized from Depth Anything V2."""

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

from msjax.convert import dav2
from msjax.models import build_model

ENCODER = dict(width=32, depth=4, heads=2, mlp_ratio=4.0, taps=(0, 1, 2, 3))
SIZE = (56, 70)


def images_of(seed=0):
  return np.random.default_rng(seed).normal(size=(2, *SIZE, 3)).astype(np.float32)


def hf_model(swiglu=False, metric=False):
  torch.manual_seed(2)
  backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=4,
                          use_swiglu_ffn=swiglu, image_size=518, patch_size=14,
                          out_indices=[1, 2, 3, 4], apply_layernorm=True, reshape_hidden_states=False)
  config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                               neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                               depth_estimation_type="metric" if metric else "relative",
                               max_depth=10 if metric else 1)
  model = DepthAnythingForDepthEstimation(config).eval()
  with torch.no_grad():
    for p in model.parameters():  # beyond the init's zero biases and unit norms
      p.add_(0.05 * torch.randn_like(p))
    model.head.conv3.weight.mul_(100)
    if not metric:  # centre the logits so that the final ReLU clips about half
      logits = model(torch.from_numpy(images_of().transpose(0, 3, 1, 2))).predicted_depth
      model.head.conv3.bias.sub_(logits.median())
  return model


def old_spelling(state_dict):
  """The older transformers keys: attention.attention.query, mlp.weights_in."""
  out = {}
  for key, value in state_dict.items():
    for new, old in (("attention.q_proj", "attention.attention.query"),
                     ("attention.k_proj", "attention.attention.key"),
                     ("attention.v_proj", "attention.attention.value"),
                     ("attention.o_proj", "attention.output.dense"),
                     ("mlp.down_proj", "mlp.weights_out")):
      key = key.replace(new, old)
    if "mlp.gate_proj" in key:
      out[key.replace("gate_proj", "weights_in")] = torch.cat(
          [value, state_dict[key.replace("gate_proj", "up_proj")]])
    elif "mlp.up_proj" not in key:
      out[key] = value
  return out


def assert_trees_equal(a, b):
  fa, fb = (flax.traverse_util.flatten_dict(flax.core.unfreeze(t)) for t in (a, b))
  assert sorted(fa) == sorted(fb)
  for path in fa:
    np.testing.assert_array_equal(np.asarray(fa[path]), np.asarray(fb[path]), err_msg=str(path))


def run_hf(model, images):
  with torch.no_grad():
    return model(torch.from_numpy(images.transpose(0, 3, 1, 2))).predicted_depth.numpy()


@pytest.fixture(scope="module")
def relative():
  model = hf_model()
  params, config = dav2.params_from_hf(model.state_dict(), encoder=ENCODER)
  return model, params, config


def test_relative_model_matches_transformers(relative):
  model, params, config = relative
  assert config.name == "one_head" and config.relative
  assert tuple(config.head_out_channels) == (8, 16, 32, 32) and config.head_features == 16
  images = images_of()
  ref = run_hf(model, images)
  assert 0.05 < (ref > 0).mean() < 0.95  # the ReLU is exercised
  # interpolate_offset 0: transformers' position-embedding interpolation.
  ours = jax.jit(build_model(dict(config, interpolate_offset=0.0)).apply)({"params": params}, jnp.asarray(images))["depth"]
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-4 * np.abs(ref).max())


@pytest.mark.parametrize("swiglu", [False, True], ids=["mlp", "swiglu"])
def test_old_and_new_hf_spellings_agree(swiglu):
  state_dict = hf_model(swiglu=swiglu).state_dict()
  old = old_spelling(state_dict)
  assert any("attention.attention.query" in k for k in old)
  assert swiglu == any("mlp.weights_in" in k for k in old)
  new_params, new_config = dav2.params_from_hf(state_dict, encoder=ENCODER)
  old_params, old_config = dav2.params_from_hf(old, encoder=ENCODER)
  assert new_config.to_dict() == old_config.to_dict()
  assert_trees_equal(new_params, old_params)
  if swiglu:
    assert "w12" in new_params["pretrained"]["blocks_0"]["mlp"]


def test_official_round_trip(relative):
  _, params, config = relative
  state_dict = dav2.to_official_state_dict(params)
  assert "pretrained.blocks.3.attn.qkv.weight" in state_dict
  assert state_dict["pretrained.blocks.0.attn.qkv.weight"].shape == (96, 32)  # torch [out, in]
  assert state_dict["depth_head.resize_layers.0.weight"].shape == (8, 8, 4, 4)
  assert "depth_head.scratch.refinenet4.resConfUnit1.conv1.weight" in state_dict
  back, back_config = dav2.params_from_dav2_official(state_dict, encoder=ENCODER)
  assert back_config.to_dict() == config.to_dict()
  assert_trees_equal(back, params)


def test_strict_keys_and_shapes(relative):
  _, params, _ = relative
  state_dict = dav2.to_official_state_dict(params)
  missing = {k: v for k, v in state_dict.items() if k != "depth_head.projects.1.bias"}
  with pytest.raises(ValueError, match=r"missing keys \[depth_head.projects.1.bias\]"):
    dav2.params_from_dav2_official(missing, encoder=ENCODER, source="x.pth")
  extra = dict(state_dict, **{"depth_head.extra.weight": np.zeros(3)})
  with pytest.raises(ValueError, match=r"unknown keys \[depth_head.extra.weight\]"):
    dav2.params_from_dav2_official(extra, encoder=ENCODER)
  bad = dict(state_dict, **{"pretrained.blocks.1.mlp.fc1.weight": np.zeros((128, 31))})
  with pytest.raises(ValueError, match=r"pretrained.blocks.1.mlp.fc1.weight: shape \(128, 31\)"):
    dav2.params_from_dav2_official(bad, encoder=ENCODER)
  with pytest.raises(ValueError, match="pass encoder="):
    dav2.params_from_dav2_official(state_dict)
  with pytest.raises(ValueError, match="max_depth"):
    dav2.params_from_dav2_official(state_dict, encoder=ENCODER, relative=False)
  with pytest.raises(ValueError, match=r"unknown Hugging Face keys \[neck.extra\]"):
    dav2.official_from_hf({"neck.extra": np.zeros(1)})


@pytest.mark.parametrize("conditioning", ["add", "film"])
def test_metric_solver_from_dav2(conditioning):
  model = hf_model(metric=True)
  one_head, config = dav2.params_from_hf(model.state_dict(), encoder=ENCODER,
                                         relative=False, max_depth=10.0)
  key = jax.random.key(3, impl="rbg")  # compiles its init faster than threefry
  params, solver_config = dav2.metric_solver_from_dav2(
      one_head, config, init_heads_from_dav2=True, anchors=(2.0, 20.0), seed=key,
      anchor_conditioning=conditioning)
  assert solver_config.name == "metric_solver" and tuple(solver_config.anchors) == (2.0, 20.0)
  assert_trees_equal(params["pretrained"], one_head["pretrained"])
  for head in ("near_head", "far_head"):
    for i in range(4):
      assert not np.any(np.asarray(params[head][f"anchor_proj_{i}"]["kernel"]))
      if conditioning == "film":  # a unit scale: FiLM starts as the identity
        assert not np.any(np.asarray(params[head][f"anchor_scale_{i}"]["kernel"]))
        np.testing.assert_array_equal(np.asarray(params[head][f"anchor_scale_{i}"]["bias"]), 1.0)
      else:
        assert f"anchor_scale_{i}" not in params[head]
  images = jnp.asarray(images_of(1))
  solver = build_model(solver_config)
  out = jax.jit(solver.apply)({"params": params}, images, jnp.array([0, 1]))
  depth = jax.jit(build_model(config).apply)({"params": one_head}, images)["depth"]
  # Unconditioned heads equal to the DAv2 head: sigmoid(logit) = depth / max_depth.
  for key_ in ("near", "far"):
    np.testing.assert_allclose(np.asarray(out[key_]), np.asarray(depth) / 10.0, atol=1e-5)
  exported = dav2.to_official_state_dict(params)
  assert exported["anchor_embedding.weight"].shape == (2, 32)
  assert exported["near_head.anchor_proj.0.weight"].shape == (32, 32)
  assert ("near_head.anchor_scale.0.weight" in exported) == (conditioning == "film")
  assert exported["near_head.mask_conv.weight"].shape == (1, 32, 1, 1)
  assert "far_head.mask_conv.weight" not in exported
  assert "far_head.scratch.output_conv2.2.weight" in exported
