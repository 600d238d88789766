"""msjax one_head == transformers' Depth Anything V2-S (random weights), and the
same weights in the official checkpoint format give the same result, for both
implementations of the model (`impl="reference"` and `"cpu"`).

Transformers interpolates DINOv2's position embeddings to an exact size (no
offset), the official code with `scale_factor=(g + 0.1) / 37`. At 518x518 no
interpolation happens; at 364x518 msjax is compared with transformers run with
`interpolate_offset=0.0`, and with transformers patched to the official
interpolation (msjax's default).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

from msjax.convert import dav2
from msjax.models import build_model

MAX_DEPTH = 20
SIZES = [(518, 518), (364, 518)]
IMPLS = ("reference", "cpu")  # the model TPUs and GPUs run, and its CPU form


def official_interpolate_pos_encoding(embeddings, height, width):
  """DINOv2's `interpolate_pos_encoding` (facebookresearch/dinov2), for HF's module."""
  def interpolate(self, x, h, w):
    pos = self.position_embeddings.float()
    n = pos.shape[1] - 1
    if x.shape[1] - 1 == n and h == w:
      return pos
    g, dim = int(math.sqrt(n)), x.shape[-1]
    h0, w0 = h // 14 + 0.1, w // 14 + 0.1
    patch = F.interpolate(pos[:, 1:].reshape(1, g, g, dim).permute(0, 3, 1, 2),
                          scale_factor=(h0 / math.sqrt(n), w0 / math.sqrt(n)), mode="bicubic")
    assert patch.shape[-2:] == (int(h0), int(w0))
    return torch.cat([pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, -1, dim)], 1)
  return interpolate.__get__(embeddings)


@pytest.fixture(scope="module")
def hf_model():
  torch.manual_seed(0)
  backbone = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
                          image_size=518, patch_size=14, out_indices=[3, 6, 9, 12],
                          apply_layernorm=True, reshape_hidden_states=False)
  config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=384,
                               neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
                               depth_estimation_type="metric", max_depth=MAX_DEPTH)
  model = DepthAnythingForDepthEstimation(config).eval()
  with torch.no_grad():
    # Random weights give sigmoid(~0): a flat map that proves little.
    model.head.conv3.weight.mul_(3000)
  return model


@pytest.fixture(scope="module")
def hf_reference(hf_model):
  """hf_forward(hf_model, images_of(size)), with transformers' or (official=True)
  the official position interpolation: once each, for both implementations."""
  @functools.cache
  def reference(size, official=False):
    with pytest.MonkeyPatch.context() as patch:
      if official:
        embeddings = hf_model.backbone.embeddings
        patch.setattr(embeddings, "interpolate_pos_encoding", official_interpolate_pos_encoding(embeddings, 0, 0))
      return hf_forward(hf_model, images_of(size))
  return reference


def hf_forward(model, images):
  """(four normed patch-token features [B, N, D], depth [B, H, W]) in numpy."""
  with torch.no_grad():
    out = model(torch.from_numpy(images.transpose(0, 3, 1, 2)), output_hidden_states=True)
    feats = [model.backbone.layernorm(out.hidden_states[i])[:, 1:].numpy() for i in (3, 6, 9, 12)]
  return feats, out.predicted_depth.numpy()


def msjax_forward(params, config, images, impl):
  model = build_model(config, impl=impl)

  @jax.jit
  def run(params, x):  # params an argument: closed over, they would be ~90 MB of constants in the program
    feats = model.apply({"params": params}, x, method=lambda m, x: m.pretrained(x))
    return feats, model.apply({"params": params}, x)["depth"]

  feats, depth = run(params, jnp.asarray(images))
  return [np.asarray(f).reshape(f.shape[0], -1, f.shape[-1]) for f in feats], np.asarray(depth)


def images_of(size):
  return np.random.default_rng(sum(size)).normal(size=(1, *size, 3)).astype(np.float32)


def assert_same(ours, ref):
  (feats, depth), (ref_feats, ref_depth) = ours, ref
  for f, r in zip(feats, ref_feats):
    assert np.abs(r).std() > 0.3  # features of order 1
    assert np.abs(f - r).max() <= 1e-4
  assert ref_depth.max() - ref_depth.min() > 2.0  # varies by metres
  assert np.max(np.abs(depth - ref_depth) / ref_depth) <= 1e-4


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_hf_parity(hf_model, hf_reference, size, impl):
  params, config = dav2.params_from_hf(hf_model.state_dict(), relative=False, max_depth=MAX_DEPTH)
  assert config.encoder == "vits"
  config.interpolate_offset = 0.0  # what transformers computes
  assert_same(msjax_forward(params, config, images_of(size), impl), hf_reference(size))


def official_state_dict(hf_model):
  """The HF weights under the official DAv2 names, qkv fused (written out here)."""
  sd = {k: v.detach().clone() for k, v in hf_model.state_dict().items()}
  out = {"pretrained.cls_token": sd.pop("backbone.embeddings.cls_token"),
         "pretrained.mask_token": sd.pop("backbone.embeddings.mask_token"),
         "pretrained.pos_embed": sd.pop("backbone.embeddings.position_embeddings"),
         "pretrained.norm.weight": sd.pop("backbone.layernorm.weight"),
         "pretrained.norm.bias": sd.pop("backbone.layernorm.bias")}
  for p in ("weight", "bias"):
    out[f"pretrained.patch_embed.proj.{p}"] = sd.pop(f"backbone.embeddings.patch_embeddings.projection.{p}")
  for i in range(12):
    hf, of = f"backbone.encoder.layer.{i}.", f"pretrained.blocks.{i}."
    for p in ("weight", "bias"):
      out[of + f"attn.qkv.{p}"] = torch.cat([sd.pop(hf + f"attention.{q}_proj.{p}") for q in "qkv"])
      out[of + f"attn.proj.{p}"] = sd.pop(hf + f"attention.o_proj.{p}")
      for name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
        out[of + f"{name}.{p}"] = sd.pop(hf + f"{name}.{p}")
    out[of + "ls1.gamma"] = sd.pop(hf + "layer_scale1.lambda1")
    out[of + "ls2.gamma"] = sd.pop(hf + "layer_scale2.lambda1")
  head = "depth_head."
  for p in ("weight", "bias"):
    for i in range(4):
      out[head + f"projects.{i}.{p}"] = sd.pop(f"neck.reassemble_stage.layers.{i}.projection.{p}")
      if i != 2:
        out[head + f"resize_layers.{i}.{p}"] = sd.pop(f"neck.reassemble_stage.layers.{i}.resize.{p}")
      fusion, refinenet = f"neck.fusion_stage.layers.{i}.", f"{head}scratch.refinenet{4 - i}."
      out[refinenet + f"out_conv.{p}"] = sd.pop(fusion + f"projection.{p}")
      for u in (1, 2):
        for c in (1, 2):
          out[refinenet + f"resConfUnit{u}.conv{c}.{p}"] = sd.pop(
              fusion + f"residual_layer{u}.convolution{c}.{p}")
    out[head + f"scratch.output_conv1.{p}"] = sd.pop(f"head.conv1.{p}")
    out[head + f"scratch.output_conv2.0.{p}"] = sd.pop(f"head.conv2.{p}")
    out[head + f"scratch.output_conv2.2.{p}"] = sd.pop(f"head.conv3.{p}")
  for i in range(4):
    out[head + f"scratch.layer{i + 1}_rn.weight"] = sd.pop(f"neck.convs.{i}.weight")
  assert not sd, sorted(sd)
  return out


@pytest.mark.parametrize("impl", IMPLS)
def test_official_format_parity(hf_model, hf_reference, impl):
  state_dict = official_state_dict(hf_model)
  params, config = dav2.params_from_dav2_official(state_dict, relative=False, max_depth=MAX_DEPTH)
  assert config.interpolate_offset == 0.1
  size = (364, 518)
  assert_same(msjax_forward(params, config, images_of(size), impl), hf_reference(size, official=True))
  # And back: the exported state_dict is the official one.
  exported = dav2.to_official_state_dict(params)
  assert sorted(exported) == sorted(state_dict)
  for key, value in state_dict.items():
    np.testing.assert_array_equal(exported[key], value.numpy(), err_msg=key)
