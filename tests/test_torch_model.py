"""The PyTorch models of msjax/convert/torch_model.py against msjax and transformers.

- The torch model's decoding and fusion are msjax.representation's functions
  run on tensors (`xp=torch`); they equal the jnp ones and need no jax.
- An msjax Metric-Solver exported with `export_torch` gives the same near,
  mask logit and far outputs and the same fused depth for every anchor of the
  pool, at 518x518 and at 364x518 (position-embedding interpolation), for vits
  and a tiny encoder. Every weight is random and non-zero (the anchor
  projections and the mask conv included), so each path of the heads counts.
- `MetricSolverTorch.predict` equals msjax's Predictor (fixed anchor, soft,
  auto, flip TTA).
- `OneHeadTorch` equals transformers' Depth Anything V2 after the Hugging Face
  import and the torch export.

Head outputs are compared as max |msjax - torch| / max |msjax| (near and far lie
in (0, 1), logits cross zero); depth in metres per pixel, |a - b| / a.
"""

import functools
import math

import jax
import numpy as np
import pytest
import torch

from msjax import checkpoint
from msjax import representation as rep
from msjax.convert import dav2, torch_export, torch_model
from msjax.inference import Predictor
from msjax.models import build_model, model_config, tiny_config

from random_weights import random_params

TOL = 1e-4
SIZES = [(518, 518), (364, 518)]
# A threshold decision (mask > 0.5) this close to the threshold may flip under float32 rounding.
AMBIGUOUS = 1e-5


def export(tmp_path, params, config):
  checkpoint.save_model(tmp_path / "ckpt", params, config)
  out = str(tmp_path / "torch" / "model.safetensors")
  torch_export.export_torch(str(tmp_path / "ckpt"), out)
  return out


def images(size, seed=0):
  return np.random.default_rng(seed).normal(size=(1, *size, 3)).astype(np.float32)


def to_torch(x):
  return torch.from_numpy(x.transpose(0, 3, 1, 2).copy())


def max_rel(a, b):
  return float(np.max(np.abs(a - b)) / np.max(np.abs(a)))


def decided(mask_prob):
  """Pixels whose mask decision is clear of the 0.5 threshold."""
  return np.abs(mask_prob - 0.5) > AMBIGUOUS


def assert_same_depth(a, b, keep=None):
  """Same inf pattern and per-pixel relative diff <= TOL, on the pixels `keep` (default all)."""
  keep = np.ones(a.shape, bool) if keep is None else keep
  assert keep.mean() > 0.999
  a, b = a[keep], b[keep]
  np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
  finite = np.isfinite(a)
  assert finite.mean() > 0.5  # far decodes below eps are inf; most pixels must be compared
  rel = np.abs(a[finite] - b[finite]) / np.abs(a[finite])
  assert rel.max() <= TOL, rel.max()


# Decoding and fusion.

def test_fusion_on_tensors_equals_jax():
  """The torch model runs representation's functions with xp=torch: they equal the jnp ones."""
  rng = np.random.default_rng(0)
  n = 4000
  d_sn = rng.uniform(0, 1, n).astype(np.float32)
  d_tf = rng.uniform(0, 1, n).astype(np.float32)
  d_tf[:200] = rng.uniform(0, 3e-6, 200)  # around eps: inf below it
  d_tf[200:210] = [0.0, 1e-6, 1.0, 0.5, 1e-7, 9.9e-7, 1.01e-6, 1e-3, 1e-5, 0.999]
  prob = rng.uniform(0, 1, n).astype(np.float32)
  prob[300:320] = [0.0, 1.0, 0.5] * 6 + [1.0, 1.0]
  anchor = rng.choice([2.0, 10.0, 80.0], n).astype(np.float32)
  k, eps = 0.025, 1e-6
  t = [torch.from_numpy(x) for x in (d_sn, d_tf, prob, anchor)]
  for hard in (False, True):
    want = np.asarray(rep.fuse(d_sn, d_tf, prob, anchor, k, eps, hard=hard))
    got = rep.fuse(*t, k, eps, hard=hard, xp=torch)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float32
    got = got.numpy()
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    # 1e-6 holds in most runs; twice, after test_demo's training in the same
    # process, a third of the elements differed by up to 8.6e-5 relative.
    np.testing.assert_allclose(got, want, rtol=2e-4)
  np.testing.assert_allclose(rep.decode_far(t[1], t[3], k, eps, xp=torch).numpy(),
                             np.asarray(rep.decode_far(d_tf, anchor, k, eps)), rtol=1e-6)
  np.testing.assert_allclose(rep.fuse_truncated(t[0], t[1], t[3], k, eps, xp=torch).numpy(),
                             np.asarray(rep.fuse_truncated(d_sn, d_tf, anchor, k, eps)), rtol=1e-6)


def test_fuse_auto_on_tensors_equals_jax():
  rng = np.random.default_rng(2)
  anchors = (10.0, 2.0, 80.0, 40.0)
  near = rng.uniform(0, 1, (len(anchors), 3, 9, 11)).astype(np.float32)
  prob = rng.uniform(0, 1, near.shape).astype(np.float32)
  prob[:, 0, 0, :4] = [0.5, 0.2, 0.0, 0.49]  # no anchor says near (0.5 is not near)
  far = rng.uniform(0, 1, near.shape[1:]).astype(np.float32)
  far[0, 0, :2] = [0.0, 1e-7]  # infinitely far
  want = np.asarray(rep.fuse_auto(near, prob, far, anchors))
  got = rep.fuse_auto(*map(torch.from_numpy, (near, prob, far)), anchors, xp=torch).numpy()
  np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert np.isinf(got[0, 0, :2]).all() and (got[0, 0, :4] > 80.0).all()


def test_torch_model_fuses_without_jax():
  """The PyTorch side needs no jax: representation imports it only for its default namespace."""
  code = """
import sys
sys.modules["jax"] = None  # any import of jax now fails
import torch
from msjax.convert import torch_model
near = torch.rand(1, 3, 4, 5)
depth = torch_model.fuse_auto(near, torch.randn(1, 3, 4, 5), torch.rand(1, 4, 5), (2.0, 10.0, 80.0), 0.025, 1e-6)
assert depth.shape == (1, 4, 5), depth.shape
print("ok")
"""
  import subprocess
  import sys
  done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


def test_fuse_auto_is_the_per_pixel_rule():
  rng = np.random.default_rng(1)
  anchors = (10.0, 2.0, 40.0)  # unsorted on purpose: the rule is by depth, not by index
  b, a, h, w = 2, len(anchors), 5, 7
  near = rng.uniform(0, 1, (b, a, h, w)).astype(np.float32)
  logit = rng.normal(0, 2, (b, a, h, w)).astype(np.float32)
  logit[0, :, 0, 0] = -5.0  # no anchor says near
  far = rng.uniform(1e-7, 1, (b, h, w)).astype(np.float32)  # the 40 m anchor's
  got = torch_model.fuse_auto(*map(torch.from_numpy, (near, logit, far)), anchors, 0.025, 1e-6).numpy()
  want = np.empty((b, h, w), np.float32)
  by_depth = np.argsort(anchors)
  for i, y, x in np.ndindex(b, h, w):
    chosen = [j for j in by_depth if logit[i, j, y, x] > 0]
    if chosen:
      want[i, y, x] = anchors[chosen[0]] * near[i, chosen[0], y, x]
    else:
      want[i, y, x] = rep.decode_far(far[i, y, x], anchors[by_depth[-1]])
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert got[0, 0, 0] > 40.0


# msjax == exported torch model.

def _narrow_tail():
  config = tiny_config()
  config.head_hidden_features = 8  # configs/demo.py's heads: not DAv2's 32
  return config


CONFIGS = {
    "tiny": lambda: tiny_config(),
    "tiny_hidden8": _narrow_tail,
    "tiny_film": lambda: tiny_config(anchor_conditioning="film"),
    # Two anchors keep the 12-block run short; the tiny model covers the default pool of 8.
    "vits": lambda: model_config("metric_solver", encoder="vits", anchors=(2.0, 20.0)),
}


@pytest.fixture(scope="module", params=list(CONFIGS))
def exported(request, tmp_path_factory):
  """(config, params, the exported torch model, its outputs on `images(size)`)."""
  config = CONFIGS[request.param]()
  params = random_params(config, seed=0)
  path = export(tmp_path_factory.mktemp(request.param), params, config)
  torch_net = torch_model.MetricSolverTorch.from_pretrained(path)

  @functools.cache
  def torch_outputs(size):
    # Once per size: both msjax implementations are compared with the same torch run.
    with torch.no_grad():
      return {k: v.numpy() for k, v in torch_net.forward_all_anchors(to_torch(images(size))).items()}

  return config, params, torch_net, torch_outputs


@pytest.mark.parametrize("impl", ("reference", "cpu"))
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_metric_solver_matches_msjax(exported, size, impl):
  config, params, torch_net, torch_outputs = exported
  model = build_model(config, impl=impl)
  want = jax.tree.map(np.asarray, jax.jit(
      lambda p, x: model.apply({"params": p}, x, method="multi_anchor"))(params, images(size)))
  got = torch_outputs(size)
  for key in ("near", "mask_logit", "far"):
    assert got[key].shape == (1, len(config.anchors), *size)
    assert max_rel(want[key], got[key]) <= TOL, key
  # The outputs vary, and vary with the anchor: the comparison is not of constants.
  assert want["near"].std() > 0.05 and want["far"].std() > 0.05
  assert (want["mask_logit"] > 0).mean() > 0.02 and (want["mask_logit"] < 0).mean() > 0.02
  assert np.abs(want["near"][:, 0] - want["near"][:, 1]).mean() > 0.01

  k, eps = config.k, config.eps
  for i, anchor in enumerate(config.anchors):
    one = {key: v[:, i] for key, v in got.items()}
    prob = np.asarray(jax.nn.sigmoid(want["mask_logit"][:, i]))
    for hard in (False, True):
      depth = np.asarray(rep.fuse(want["near"][:, i], want["far"][:, i], prob, anchor, k, eps, hard=hard))
      torch_depth = torch_net.depth({key: torch.from_numpy(v) for key, v in one.items()}, anchor, hard).numpy()
      assert_same_depth(depth, torch_depth, decided(prob) if hard else None)


# torch predict == msjax Predictor.

@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory):
  config = tiny_config()
  config.input_size = 168  # both sides read it; a small network input keeps the test quick
  params = random_params(config, seed=1)
  path = export(tmp_path_factory.mktemp("predict"), params, config)
  return config, params, torch_model.MetricSolverTorch.from_pretrained(path)


@pytest.mark.parametrize("anchor, hard, flip", [(6.0, True, False), (6.0, False, True), ("auto", True, False)])
def test_predict_matches_msjax_predictor(tiny_pair, anchor, hard, flip):
  config, params, torch_net = tiny_pair
  image = np.random.default_rng(5).integers(0, 256, (50, 75, 3), dtype=np.uint8)
  want = Predictor(build_model(config), params, config, hard_fusion=hard)(image, anchor, flip_tta=flip)
  got = torch_net.predict(image, anchor, hard_fusion=hard, flip_tta=flip)
  assert got.shape == want.shape == image.shape[:2] and got.dtype == np.float32
  keep = None
  if hard:
    # A pixel whose mask sits on the threshold for some anchor (in the image or its mirror) may differ.
    with torch.no_grad():
      x = torch_model.preprocess(image)
      x = torch.cat([x, x.flip(-1)]) if flip else x
      logit = torch_model.resize_to(torch_net.forward_all_anchors(x)["mask_logit"], image.shape[:2])
    clear = decided(torch.sigmoid(logit).numpy()).all(axis=1)  # [B, H, W]
    keep = clear[0] & clear[1][:, ::-1] if flip else clear[0]
  assert_same_depth(want, got, keep)


def test_auto_heads_are_the_all_anchor_outputs_auto_reads(tiny_pair):
  torch_net = tiny_pair[2]
  x = torch_model.preprocess(np.random.default_rng(6).integers(0, 256, (30, 44, 3), dtype=np.uint8))
  with torch.no_grad():
    every, auto = torch_net.forward_all_anchors(x), torch_net.auto_heads(x)
  largest = int(np.argmax(torch_net.anchors))
  for key in ("near", "mask_logit"):
    torch.testing.assert_close(auto[key], every[key], rtol=1e-5, atol=1e-6)
  torch.testing.assert_close(auto["far"], every["far"][:, largest], rtol=1e-5, atol=1e-6)


def test_predict_rejects_an_anchor_outside_the_pool(tiny_pair):
  image = np.zeros((20, 30, 3), np.uint8)
  with pytest.raises(ValueError, match=r"anchor 7 m is not in the pool"):
    tiny_pair[2].predict(image, anchor=7.0)
  with pytest.raises(ValueError, match=r"uint8 RGB"):
    tiny_pair[2].predict(image[..., 0], anchor=6.0)


# OneHeadTorch == transformers' Depth Anything V2.

def test_one_head_matches_transformers(tmp_path):
  from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
  torch.manual_seed(0)
  backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2,
                          image_size=518, patch_size=14, out_indices=[1, 2, 3, 4],
                          apply_layernorm=True, reshape_hidden_states=False)
  hf = DepthAnythingForDepthEstimation(DepthAnythingConfig(
      backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
      fusion_hidden_size=16, depth_estimation_type="metric", max_depth=20)).eval()
  with torch.no_grad():
    # transformers' init (std 0.02) gives a flat map: draw every weight as random_params does.
    for name, p in hf.named_parameters():
      if p.ndim > 1 and "embeddings" not in name:
        p.normal_(0.0, 1.0 / math.sqrt(p[0].numel()))
      elif name.endswith(("norm1.weight", "norm2.weight", "layernorm.weight", "lambda1")):
        p.uniform_(0.5, 1.5)
      else:
        p.normal_(0.0, 0.1 if name.endswith("bias") else 1.0)
  encoder = dict(width=32, depth=4, heads=2, mlp_ratio=2.0, taps=(0, 1, 2, 3))
  params, config = dav2.params_from_hf(hf.state_dict(), encoder=encoder, relative=False, max_depth=20)
  net = torch_model.OneHeadTorch.from_pretrained(export(tmp_path, params, config))
  x = torch.randn(1, 3, 518, 518)  # square: transformers' position interpolation is DINOv2's here
  with torch.no_grad():
    want, got = hf(pixel_values=x).predicted_depth.numpy(), net(x)["depth"].numpy()
  assert want.std() > 0.1
  assert_same_depth(want, got)
