"""The demo end to end at a tiny size (the training loop on configs/demo.py, then
msjax.demo's evaluation and pictures), its numbers against NumPy, and the
ablation variants of configs/demo.py against the full model's config."""

import json
import os

import cv2
import numpy as np
import pytest

from msjax import demo, demo_figures, models
from msjax.data.sources.synthetic import SyntheticSource
from msjax.inference import Predictor
from msjax.train import loop

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "demo.py")
SIZE = (42, 56)  # rendered scenes; training crops and the network input are 28
STEPS = 3


def tiny_demo_config():
  config = demo.load_config(CONFIG)
  tiny = models.tiny_config(config.model.name)
  config.total_steps, config.batch_size, config.log_every = STEPS, 2, 1
  config.checkpoint_every, config.eval_every, config.async_checkpoints = STEPS, 0, False  # no validation
  config.optimizer.warmup_steps = 1
  config.model.encoder = dict(tiny.encoder)
  config.model.head_features, config.model.head_out_channels = tiny.head_features, tiny.head_out_channels
  config.model.input_size = 28
  config.data.crop_size = (28, 28)
  config.data.sources = [dict(source, kwargs=dict(source["kwargs"], size=SIZE, num_samples=8))
                         for source in config.data.sources]
  config.demo.test_size, config.demo.test_scenes, config.demo.pictures = SIZE, 2, 1
  return config


@pytest.fixture(scope="module")
def run(tmp_path_factory):
  workdir = str(tmp_path_factory.mktemp("demo"))
  config = tiny_demo_config()
  trained = loop.train(config, workdir)
  return config, workdir, trained, demo.run_demo(config, workdir)


def _numpy_abs_rel(pred, gt, cap):
  keep = np.isfinite(gt) & (gt >= 1e-3) & (gt <= cap)
  p = np.clip(pred[keep].astype(np.float64), 1e-3, cap)
  return np.mean(np.abs(gt[keep] - p) / gt[keep])


def test_writes_checkpoint_results_and_pictures(run):
  config, workdir, trained, results = run
  assert trained["step"] == STEPS
  assert str(STEPS) in os.listdir(os.path.join(workdir, "checkpoints"))
  with open(os.path.join(workdir, "results.json")) as f:
    assert json.load(f) == json.loads(json.dumps(results))
  assert set(results["scenes"]) == {"indoor", "outdoor"}
  assert len(results["pictures"]) == 2
  factor = demo_figures.enlarge_factor(SIZE[0])
  for path in results["pictures"]:
    picture = cv2.imread(path)
    assert picture is not None, path
    assert picture.shape[0] == demo_figures.TITLE_HEIGHT + factor * SIZE[0]
    assert picture.shape[1] > 5 * factor * SIZE[1]  # five panels and the metres bars


def test_median_baseline_and_model_metrics_match_numpy(run):
  config, workdir, _, results = run
  predictor = Predictor.from_checkpoint(workdir)
  for scene, cap, anchor in (("indoor", 10.0, 10.0), ("outdoor", 80.0, 80.0)):
    source = SyntheticSource(split="test", scene=scene, size=SIZE, num_samples=2, seed=0, fov=config.demo.fov)
    baseline, model = [], []
    for i in range(2):
      gt = source[i]["depth"]
      keep = np.isfinite(gt) & (gt >= 1e-3) & (gt <= cap)
      baseline.append(_numpy_abs_rel(np.full(gt.shape, np.median(gt[keep])), gt, cap))
      model.append(_numpy_abs_rel(predictor(source[i]["image"], anchor=anchor, flip_tta=True), gt, cap))
    entry = results["scenes"][scene]
    assert entry["images"] == 2 and entry["anchor"] == f"{anchor:g}"
    assert results["test"]["fov"] == list(config.demo.fov)
    np.testing.assert_allclose(entry["median_baseline"]["abs_rel"], np.mean(baseline), rtol=1e-6)
    np.testing.assert_allclose(entry["model"]["abs_rel"], np.mean(model), rtol=1e-5)
  learned = all(s["model"]["abs_rel"] <= 0.8 * s["median_baseline"]["abs_rel"] for s in results["scenes"].values())
  assert results["learned"] == learned


def test_sky_count_is_sky_pixels_predicted_beyond_500m():
  gt = np.array([[np.inf, np.inf, np.inf, 5.0]], np.float32)
  pred = np.array([[np.inf, 600.0, 499.0, np.inf]], np.float32)
  assert demo.sky_beyond(pred, gt, 500.0) == (2, 3)


def test_error_picture_marks_unevaluated_pixels_grey():
  gt = np.array([[1.0, 2.0, np.inf]], np.float32)
  pred = np.array([[1.0, 3.0, 7.0]], np.float32)  # errors 0 and 0.5 (= full scale)
  picture = demo_figures.error_picture(pred, gt)
  inferno = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_INFERNO)[0, :, ::-1]
  np.testing.assert_array_equal(picture[0, :2], inferno)
  np.testing.assert_array_equal(picture[0, 2], [128, 128, 128])


ABLATED = {"fixed_anchor": {"model.anchors"}, "no_mask": {"model.truncated", "loss.weights", "loss.truncated"},
           "one_head": {"model", "loss"}, "one_head_l2": {"model", "loss"},
           "full_film": {"model.anchor_conditioning"}}


def _flatten(tree, prefix=""):
  out = {}
  for key, value in tree.items():
    if isinstance(value, dict) and value:
      out.update(_flatten(value, f"{prefix}{key}."))
    else:
      out[f"{prefix}{key}"] = value
  return out


@pytest.mark.parametrize("variant", sorted(ABLATED))
def test_ablations_differ_from_the_full_model_only_where_ablated(variant):
  full, ablation = demo.load_config(CONFIG).to_dict(), demo.load_config(f"{CONFIG}:{variant}").to_dict()
  differ = {k for k in set(_flatten(full)) | set(_flatten(ablation))
            if _flatten(full).get(k, "missing") != _flatten(ablation).get(k, "missing")}
  covered = {k for k in differ if any(k == a or k.startswith(a + ".") for a in ABLATED[variant])}
  assert differ == covered, f"{variant} also changes {sorted(differ - covered)}"
  assert differ, f"{variant} changes nothing"
  if variant.startswith("one_head"):
    assert ablation["model"]["name"] == "one_head" and ablation["model"]["max_depth"] == 80.0
    assert ablation["loss"] == {"kind": "l2" if variant == "one_head_l2" else "silog"}
    assert ablation["model"]["encoder"] == full["model"]["encoder"]
    assert ablation["model"]["input_size"] == full["model"]["input_size"]
  models.build_model(ablation["model"])


@pytest.mark.parametrize("variant", ["full", "full_film", "fixed_anchor", "no_mask", "one_head", "one_head_l2"])
def test_finetune_from_a_pretrained_one_head_changes_only_init_steps_seed_and_optimizer(variant):
  scratch = demo.load_config(f"{CONFIG}:{variant}").to_dict()
  tuned = demo.load_config(f"{CONFIG}:variant={variant},init=runs/pretrained,seed=2,steps=300").to_dict()
  assert tuned["init_from"] == "runs/pretrained" and tuned["seed"] == 2 and tuned["total_steps"] == 300
  # The paper's protocol: Metric-Solver takes the pretrained encoder with fresh heads; a one head all of it.
  assert tuned["init_params"] == (None if variant.startswith("one_head") else ("pretrained",))
  assert tuned["checkpoint_every"] == tuned["eval_every"] == 300
  for key in ("model", "loss", "data", "eval", "batch_size"):
    assert tuned[key] == scratch[key], key
  assert tuned["optimizer"]["lr"] < scratch["optimizer"]["lr"]


def test_unknown_variant_is_refused():
  with pytest.raises(ValueError, match="variant 'two_heads'"):
    demo.load_config(f"{CONFIG}:two_heads")


def test_summary_states_whether_the_model_cleared_the_bar():
  def results(indoor_rel):
    scene = lambda rel: dict(model=dict(abs_rel=rel), auto=dict(abs_rel=rel), median_baseline=dict(abs_rel=0.5),
                             anchor="10")
    scenes = dict(indoor=scene(indoor_rel), outdoor=scene(0.25))
    learned = all(s["model"]["abs_rel"] <= 0.8 * 0.5 for s in scenes.values())
    return dict(test=dict(seed=0, scenes_per_type=2), scenes=scenes, learned=learned)
  cleared = demo.summary(results(0.35), "runs/x")
  assert "has clearly learned" in cleared and "indoor 30%, outdoor 50%" in cleared
  assert "has NOT clearly learned" in demo.summary(results(0.45), "runs/x")  # 10% below only
