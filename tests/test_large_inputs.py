"""Large inputs: the Predictor's resize and fusion by bands of output rows give
the same depth as resizing everything at once, hold far less than one
full-resolution map per anchor, and an oversized network input is refused."""

import numpy as np
import pytest

from msjax import inference, models
from msjax.inference import Predictor
from inference_fixtures import INPUT_SIZE, random_params, tiny_model_config


def _image(height, width, seed=0):
  return np.random.default_rng(seed).integers(0, 256, (height, width, 3)).astype(np.uint8)


@pytest.fixture(scope="module")
def tiny():
  config = tiny_model_config()
  return dict(config=config, model=models.build_model(config), params=random_params(config, seed=3))


def _predictor(tiny, **kwargs):
  return Predictor(tiny["model"], tiny["params"], tiny["config"], input_size=INPUT_SIZE, **kwargs)


@pytest.mark.parametrize("anchor, flip", [("auto", False), (10.0, True)])
def test_row_bands_give_the_depth_of_one_resize(tiny, anchor, flip):
  image = _image(101, 67, seed=1)
  whole = _predictor(tiny)(image, anchor=anchor, flip_tta=flip)
  # 7 maps (auto) or 3 (one anchor) x 2 (flip) x 67 columns x 4 bytes per row: bands of a few rows,
  # the last one partly past the image.
  banded = _predictor(tiny, resize_band_bytes=6 * 7 * 67 * 4)(image, anchor=anchor, flip_tta=flip)
  assert banded.shape == whole.shape == (101, 67)
  np.testing.assert_array_equal(np.isinf(banded), np.isinf(whole))
  finite = np.isfinite(whole)
  np.testing.assert_allclose(banded[finite], whole[finite], rtol=1e-6, atol=1e-6)


def test_row_bands_of_a_one_head_model(tmp_path):
  config = tiny_model_config("one_head")
  model, params = models.build_model(config), random_params(config, seed=2)
  image = _image(45, 90, seed=4)
  whole = Predictor(model, params, config, input_size=INPUT_SIZE)(image)
  banded = Predictor(model, params, config, input_size=INPUT_SIZE, resize_band_bytes=90 * 4 * 4)(image)
  np.testing.assert_allclose(banded, whole, rtol=1e-6, atol=1e-6)


def _temp_bytes(predictor, out_size, band_bytes):
  """Scratch memory XLA plans for the resize and fusion of `auto` on one image."""
  fn = predictor._predict
  net = inference.network_size(*out_size, predictor.input_size)
  x = np.zeros((1, *net, 3), np.float32)
  idx = np.zeros((1,), np.int32)
  out = fn.network.eval_shape(predictor.params, x, idx, mode="auto", flip=False)
  channels = 2 * len(predictor.anchors) + 1
  band_rows = min(max(1, band_bytes // (channels * out_size[1] * 4)), out_size[0])
  lowered = fn.depth.lower(out, idx, out_size=out_size, mode="auto", flip=False, band_rows=band_rows)
  return lowered.compile().memory_analysis().temp_size_in_bytes


def test_auto_on_a_large_image_holds_less_than_one_map_per_anchor():
  # The paper's pool of 8: 17 maps (near and mask per anchor, the far map) to resize.
  config = models.tiny_config("metric_solver", anchors=(2.0, 4.0, 6.0, 10.0, 20.0, 40.0, 80.0, 120.0))
  predictor = Predictor(models.build_model(config), random_params(config, seed=0), config, input_size=INPUT_SIZE)
  out_size = (1200, 1600)
  one_map = out_size[0] * out_size[1] * 4
  whole = _temp_bytes(predictor, out_size, band_bytes=1 << 40)
  banded = _temp_bytes(predictor, out_size, band_bytes=1 << 20)
  # At once, the resized maps of every anchor exist together; by bands only the
  # depth's stitching buffer is whole, beside bands of 1 MiB.
  assert whole >= 8 * one_map, whole / one_map
  assert banded <= 1.5 * one_map, (banded / one_map, whole / one_map)


def test_an_oversized_network_input_is_refused_naming_the_sizes(tiny):
  predictor = _predictor(tiny, max_network_pixels=56 * 200)
  with pytest.raises(ValueError, match=r"image 1: 14x300 needs a 56x1204 network input at input size 56"):
    predictor([_image(56, 56), _image(14, 300)], anchor=10.0)
  assert predictor(_image(56, 150), anchor=10.0).shape == (56, 150)
  with pytest.raises(ValueError, match=r"input_size 112: a 112x112 network input .* more than max_network_pixels"):
    Predictor(tiny["model"], tiny["params"], tiny["config"], input_size=112, max_network_pixels=100 * 100)


def test_anchor_auto_is_case_insensitive(tiny):
  predictor = _predictor(tiny)
  assert predictor.anchor_mode("AUTO") == ("auto", -1)
  assert predictor.anchor_mode(" Auto ") == ("auto", -1)
