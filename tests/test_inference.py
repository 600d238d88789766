"""The Predictor against independent references: Depth Anything V2's resize
rule and cv2 preprocessing, torch's bilinear align_corners=True resize, and the
hard fusion and `auto` rule of DESIGN.md written here in NumPy."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from msjax import models
from msjax.inference import Predictor, network_size
from inference_fixtures import ANCHORS, INPUT_SIZE, random_params, save_tiny_checkpoint
from inference_fixtures import tiny_model_config

K, EPS = 0.025, 1e-6
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def dav2_size(height, width, size):
  """Depth Anything V2's Resize.get_size, lower_bound, keep_aspect_ratio, multiple of 14."""
  scale_h, scale_w = size / height, size / width
  if scale_w > scale_h:
    scale_h = scale_w
  else:
    scale_w = scale_h

  def constrain(x):
    y = (np.round(x / 14) * 14).astype(int)
    if y < size:
      y = (np.ceil(x / 14) * 14).astype(int)
    return int(y)

  return constrain(scale_h * height), constrain(scale_w * width)


def image_of(height, width, seed):
  rng = np.random.default_rng(seed)
  base = cv2.resize(rng.integers(0, 256, (8, 8, 3)).astype(np.uint8), (width, height),
                    interpolation=cv2.INTER_LINEAR)
  return np.clip(base + rng.integers(-20, 21, base.shape), 0, 255).astype(np.uint8)


def torch_resize(maps, size):
  """[C, h, w] -> [C, H, W] with torch's bilinear align_corners=True."""
  x = torch.from_numpy(np.array(maps, np.float32))[None]
  return torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=True)[0].numpy()


def network_input(image, size=INPUT_SIZE):
  h, w = dav2_size(*image.shape[:2], size)
  x = cv2.resize(image.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_CUBIC)
  return ((x - MEAN) / STD)[None].astype(np.float32)


def far_metres(far, anchor):
  with np.errstate(divide="ignore"):
    depth = anchor - np.log(np.clip(far, EPS, 1.0)) / K
  return np.where(far < EPS, np.inf, depth)


@pytest.fixture(scope="module")
def solver():
  config = tiny_model_config()
  params = random_params(config, seed=4)
  model = models.build_model(config)
  apply = jax.jit(model.apply)
  image = image_of(333, 517, seed=2)
  x = network_input(image)
  raw = [apply({"params": params}, x, np.array([i], np.int32)) for i in range(len(ANCHORS))]
  # Centre the mask logits and push part of the far head below eps, so that the
  # test image has pixels near at each anchor, near at none, and sky.
  logits = np.stack([np.asarray(r["mask_logit"]) for r in raw])
  params["near_head"]["mask_conv"]["bias"] = params["near_head"]["mask_conv"]["bias"] - np.median(logits)
  far = np.asarray(raw[-1]["far"], np.float64)
  shift = np.median(np.log(far) - np.log1p(-far)) - np.log(EPS / 10)
  bias = params["far_head"]["scratch"]["output_conv2_2"]["bias"]
  params["far_head"]["scratch"]["output_conv2_2"]["bias"] = bias - shift
  raw = [apply({"params": params}, x, np.array([i], np.int32)) for i in range(len(ANCHORS))]
  maps = [torch_resize(np.stack([r["near"][0], r["mask_logit"][0], r["far"][0]]), image.shape[:2])
          for r in raw]
  predictor = Predictor(model, params, config, input_size=INPUT_SIZE)
  return dict(config=config, params=params, model=model, predictor=predictor, image=image,
              maps=maps)


def test_network_size_follows_dav2_resize():
  assert network_size(480, 640) == (518, 686)
  for height, width in [(333, 517), (375, 1242), (1080, 1920), (518, 518), (100, 37), (37, 100),
                        (700, 300), (14, 14)]:
    for size in (56, 518):
      assert network_size(height, width, size) == dav2_size(height, width, size), (height, width)


def test_output_has_the_image_size_for_odd_sizes(solver):
  depth = solver["predictor"](solver["image"], anchor=10.0)
  assert depth.shape == (333, 517) and depth.dtype == np.float32


def _reliable(maps, indices):
  """Pixels whose hard decisions are not within rounding of a threshold."""
  keep = np.ones(maps[0].shape[1:], bool)
  for i in indices:
    keep &= np.abs(maps[i][1]) > 1e-4
    keep &= np.abs(maps[i][2] / EPS - 1) > 1e-3
  assert keep.mean() > 0.99
  return keep


def test_fixed_anchor_is_hard_fusion_of_torch_resized_maps(solver):
  for i, anchor in enumerate(ANCHORS):
    near, logit, far = solver["maps"][i]
    expected = np.where(logit > 0, near * anchor, far_metres(far, anchor))
    got = solver["predictor"](solver["image"], anchor=anchor)
    keep = _reliable(solver["maps"], [i])
    np.testing.assert_allclose(got[keep], expected[keep], rtol=1e-4, atol=1e-4)


def test_auto_is_the_per_pixel_rule_of_single_anchor_runs(solver):
  maps = solver["maps"]
  near_at = np.stack([m[1] > 0 for m in maps])                    # [A, H, W]
  first = np.argmax(near_at, axis=0)
  chosen = np.choose(first, [m[0] * a for m, a in zip(maps, ANCHORS)])
  expected = np.where(near_at.any(0), chosen, far_metres(maps[-1][2], ANCHORS[-1]))
  keep = _reliable(maps, range(len(ANCHORS)))
  # The fixture makes every case of the rule occur.
  for i in range(len(ANCHORS)):
    assert ((first == i) & near_at.any(0)).mean() > 0.01, f"no pixel is near first at anchor {i}"
  assert (~near_at.any(0)).mean() > 0.01 and np.isinf(expected).mean() > 0.01
  got = solver["predictor"](solver["image"], anchor="auto")
  assert got.shape == solver["image"].shape[:2]
  np.testing.assert_array_equal(np.isinf(got)[keep], np.isinf(expected)[keep])
  np.testing.assert_allclose(got[keep], expected[keep], rtol=1e-4, atol=1e-4)


def test_flip_tta_is_the_mean_with_the_unflipped_flip(solver):
  predictor, image = solver["predictor"], solver["image"]
  plain, mirrored = predictor([image, np.ascontiguousarray(image[:, ::-1])], anchor=2.0)
  expected = 0.5 * (plain + mirrored[:, ::-1])
  np.testing.assert_allclose(predictor(image, anchor=2.0, flip_tta=True), expected, rtol=1e-5)


def test_a_list_is_batched_by_size_and_equals_single_calls(solver):
  predictor = solver["predictor"]
  images = [solver["image"], image_of(45, 61, seed=3), image_of(333, 517, seed=4)]
  batch = predictor(images, anchor=10.0)
  assert [d.shape for d in batch] == [(333, 517), (45, 61), (333, 517)]
  for image, depth in zip(images, batch):
    np.testing.assert_allclose(depth, predictor(image, anchor=10.0), rtol=1e-5, atol=1e-5)


def test_default_anchor_is_auto(solver):
  predictor = solver["predictor"]
  assert predictor.default_anchor == "auto"
  np.testing.assert_array_equal(predictor(solver["image"]), predictor(solver["image"], anchor="auto"))


def test_default_anchor_of_a_no_mask_model_is_the_largest_of_the_pool(solver):
  config = dict(solver["config"].to_dict(), truncated=True)  # no mask to choose by: 'auto' is refused
  predictor = Predictor(solver["model"], solver["params"], config, input_size=INPUT_SIZE)
  assert predictor.default_anchor == max(ANCHORS)
  with pytest.raises(ValueError, match="no_mask"):
    predictor(solver["image"], anchor="auto")


def test_bad_anchor_or_image_is_a_clear_error(solver):
  predictor = solver["predictor"]
  with pytest.raises(ValueError, match=r"anchor 7 m is not in this model's pool \(2, 10, 80\)"):
    predictor(solver["image"], anchor=7.0)
  with pytest.raises(ValueError, match="pool anchor or 'auto'"):
    predictor(solver["image"], anchor="far")
  with pytest.raises(ValueError, match=r"image 0: expected RGB uint8 \[H, W, 3\]"):
    predictor(solver["image"].astype(np.float32))


def test_from_checkpoint_restores_the_same_predictor(solver, tmp_path):
  checkpoint_dir = tmp_path / "model"
  params, _ = save_tiny_checkpoint(checkpoint_dir, seed=1)
  loaded = Predictor.from_checkpoint(str(checkpoint_dir), input_size=INPUT_SIZE)
  assert loaded.anchors == ANCHORS
  in_memory = Predictor(solver["model"], params, solver["config"], input_size=INPUT_SIZE)
  np.testing.assert_array_equal(loaded(solver["image"], anchor=10.0),
                                in_memory(solver["image"], anchor=10.0))


def test_from_checkpoint_can_round_the_encoder_matmuls_to_bfloat16(solver, tmp_path):
  save_tiny_checkpoint(tmp_path / "model", seed=1)
  exact = Predictor.from_checkpoint(str(tmp_path / "model"), input_size=INPUT_SIZE)
  rounded = Predictor.from_checkpoint(str(tmp_path / "model"), input_size=INPUT_SIZE,
                                      matmul_dtype="bfloat16")
  assert rounded.model.matmul_dtype == jnp.bfloat16 and exact.model.matmul_dtype is None
  a, b = exact(solver["image"], anchor=10.0), rounded(solver["image"], anchor=10.0)
  relative = np.abs(b - a) / a
  assert 0 < np.median(relative) < 1e-2
  # Pixels whose mask probability sits at 0.5 may switch between the near and far depth.
  assert np.mean(relative > 0.05) < 0.01
  with pytest.raises(ValueError, match="matmul_dtype 'int8'"):
    Predictor.from_checkpoint(str(tmp_path / "model"), matmul_dtype="int8")


def test_one_head_returns_the_head_depth_at_the_image_size(tmp_path):
  params, config = save_tiny_checkpoint(tmp_path / "one_head", name="one_head", seed=5)
  predictor = Predictor.from_checkpoint(str(tmp_path / "one_head"), input_size=INPUT_SIZE)
  image = image_of(45, 61, seed=6)
  raw = jax.jit(models.build_model(config).apply)({"params": params}, network_input(image))["depth"]
  expected = torch_resize(np.asarray(raw), image.shape[:2])[0]
  np.testing.assert_allclose(predictor(image), expected, rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match="one_head model has no anchors"):
    predictor(image, anchor=10.0)
