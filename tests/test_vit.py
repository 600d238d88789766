"""The DINOv2 encoder against transformers' Dinov2Backbone (tiny, random weights):
MLP and SwiGLU blocks, position-embedding interpolation both ways, remat."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from transformers import Dinov2Backbone, Dinov2Config

from msjax.convert import dav2
from msjax.kernels.model import vit as cpu_vit
from msjax.models import vit

# Both forms of the encoder: the reference (TPU, GPU) and the CPU one.
ENCODERS = {"reference": vit.DINOv2, "cpu": cpu_vit.DINOv2}
DINOv2 = vit.DINOv2

WIDTH, DEPTH, HEADS = 32, 4, 2
TAPS = (0, 2, 3)


def hf_backbone(swiglu):
  torch.manual_seed(1)
  config = Dinov2Config(hidden_size=WIDTH, num_hidden_layers=DEPTH, num_attention_heads=HEADS,
                        mlp_ratio=4, use_swiglu_ffn=swiglu, image_size=518, patch_size=14,
                        out_indices=[t + 1 for t in TAPS], apply_layernorm=True,
                        reshape_hidden_states=False)
  model = Dinov2Backbone(config).eval()
  with torch.no_grad():  # non-trivial LayerScale, norms and biases
    for name, p in model.named_parameters():
      if "lambda1" in name or "norm" in name or name.endswith("bias"):
        p.add_(0.3 * torch.randn_like(p))
  return model


def encoder_params(model, swiglu):
  official = dav2.official_from_hf({f"backbone.{k}": v for k, v in model.state_dict().items()})
  encoder = DINOv2(WIDTH, DEPTH, HEADS, TAPS, ffn="swiglu" if swiglu else "mlp")
  shapes = jax.eval_shape(encoder.init, jax.random.key(0), jnp.zeros((1, 14, 14, 3)))["params"]
  pretrained = {k[len("pretrained."):]: v for k, v in official.items()}
  return dav2.tree_from_state_dict(pretrained, shapes)


def official_interpolation(embeddings):
  """DINOv2's own `interpolate_pos_encoding`: scale_factor (g + 0.1) / 37."""
  def interpolate(self, x, h, w):
    pos = self.position_embeddings
    n = pos.shape[1] - 1
    if x.shape[1] - 1 == n and h == w:
      return pos
    g, dim = int(math.sqrt(n)), x.shape[-1]
    h0, w0 = h // 14 + 0.1, w // 14 + 0.1
    patch = F.interpolate(pos[:, 1:].reshape(1, g, g, dim).permute(0, 3, 1, 2),
                          scale_factor=(h0 / math.sqrt(n), w0 / math.sqrt(n)), mode="bicubic")
    return torch.cat([pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, -1, dim)], 1)
  return interpolate.__get__(embeddings)


def compare(model, params, images, offset, ffn, impl):
  with torch.no_grad():
    ref = [f[:, 1:].numpy() for f in
           model(torch.from_numpy(images.transpose(0, 3, 1, 2))).feature_maps]
  encoder = ENCODERS[impl](WIDTH, DEPTH, HEADS, TAPS, ffn=ffn, interpolate_offset=offset)
  ours = jax.jit(encoder.apply)({"params": params}, jnp.asarray(images))
  assert len(ours) == len(TAPS)
  b, h, w = images.shape[0], images.shape[1] // 14, images.shape[2] // 14
  for f, r in zip(ours, ref):
    assert f.shape == (b, h, w, WIDTH)
    assert r.std() > 0.3
    np.testing.assert_allclose(np.asarray(f).reshape(r.shape), r, atol=1e-4)


@pytest.mark.parametrize("impl", ENCODERS)
@pytest.mark.parametrize("swiglu", [False, True], ids=["mlp", "swiglu"])
def test_encoder_matches_transformers(swiglu, impl):
  model = hf_backbone(swiglu)
  params = encoder_params(model, swiglu)
  images = np.random.default_rng(0).normal(size=(2, 70, 42, 3)).astype(np.float32)
  # transformers interpolates to the exact grid: the offset-free mapping.
  compare(model, params, images, 0.0, "swiglu" if swiglu else "mlp", impl)


@pytest.mark.parametrize("impl", ENCODERS)
def test_encoder_matches_official_interpolation(monkeypatch, impl):
  model = hf_backbone(False)
  params = encoder_params(model, False)
  monkeypatch.setattr(model.embeddings, "interpolate_pos_encoding",
                      official_interpolation(model.embeddings))
  images = np.random.default_rng(1).normal(size=(1, 56, 98, 3)).astype(np.float32)
  compare(model, params, images, 0.1, "mlp", impl)


@pytest.mark.parametrize("impl,policy", [("reference", "full"), ("reference", "dots_saveable"),
                                         ("cpu", "full")])
def test_remat_gives_the_same_gradients(impl, policy):
  params = encoder_params(hf_backbone(False), False)
  images = jnp.asarray(np.random.default_rng(2).normal(size=(1, 28, 42, 3)), jnp.float32)

  def grads(remat_policy):
    encoder = ENCODERS[impl](WIDTH, DEPTH, HEADS, TAPS, remat_policy=remat_policy)
    loss = lambda p: sum(jnp.sum(f ** 2) for f in encoder.apply({"params": p}, images))
    return jax.jit(jax.grad(loss))(params)

  plain, remat = grads("none"), grads(policy)
  for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(remat)):
    # float32 sums in another order (XLA fuses the recomputed blocks differently)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
  assert max(float(jnp.abs(g).max()) for g in jax.tree_util.tree_leaves(plain)) > 0
