"""eval.py end to end on tiny fixtures in two benchmark formats (iBims-1 and
DIODE), checked against metrics computed here on the same predictions, under
each anchor rule (`auto`, the default; `protocol`; `sweep`); resuming, and the
shipped evaluation configs."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from inference_fixtures import ANCHORS, INPUT_SIZE, save_tiny_checkpoint

from msjax.data.sources import SampleError, get_source, source_names
from msjax.evaluate import runner
from msjax.evaluate.metrics import METRIC_NAMES, depth_metrics
from msjax.inference import Predictor

REPO = Path(__file__).resolve().parents[1]
H, W = 40, 52


def scene_image(rng):
  return cv2.resize(rng.integers(0, 256, (5, 6, 3)).astype(np.uint8), (W, H))


def write_ibims(root, rng):
  """iBims-1's layout: metres = I * 50 / 65535; valid = mask_invalid * mask_transp != 0."""
  names = ["corridor_01", "kitchen_02", "sparse_03"]
  for name in names:
    for folder in ("rgb", "depth", "mask_invalid", "mask_transp"):
      (root / folder).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "rgb" / f"{name}.png"), scene_image(rng)[..., ::-1])
    metres = rng.uniform(0.5, 14.0, (H, W))
    cv2.imwrite(str(root / "depth" / f"{name}.png"), np.round(metres * 65535 / 50).astype(np.uint16))
    invalid = np.full((H, W), 255, np.uint8)
    if name == "sparse_03":
      invalid[:] = 0
      invalid[0, :9] = 255                       # 9 valid pixels: skipped
    cv2.imwrite(str(root / "mask_invalid" / f"{name}.png"), invalid)
    cv2.imwrite(str(root / "mask_transp" / f"{name}.png"), (rng.random((H, W)) > 0.2).astype(np.uint8) * 255)
  (root / "imagelist.txt").write_text("\n".join(names) + "\n")


def write_diode(root, rng):
  """DIODE's layout: <id>.png, <id>_depth.npy [H, W, 1] metres, <id>_depth_mask.npy."""
  for i in range(3):
    scan = root / "val" / "outdoor" / "scene_00022" / f"scan_0019{i}"
    scan.mkdir(parents=True)
    name = f"00022_0019{i}_outdoor_000_000"
    cv2.imwrite(str(scan / f"{name}.png"), scene_image(rng)[..., ::-1])
    np.save(scan / f"{name}_depth.npy", rng.uniform(2.0, 120.0, (H, W, 1)).astype(np.float32))
    if i == 1:
      (scan / f"{name}_depth_mask.npy").write_bytes(b"broken")  # a corrupt file: counted as failed
    else:
      np.save(scan / f"{name}_depth_mask.npy", (rng.random((H, W)) > 0.3).astype(np.float32))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  root = tmp_path_factory.mktemp("eval")
  rng = np.random.default_rng(0)
  write_ibims(root / "ibims", rng)
  write_diode(root / "diode", rng)
  save_tiny_checkpoint(root / "model", seed=3)
  config = root / "eval_two.py"
  config.write_text(f'''
import ml_collections

def get_config():
  return ml_collections.ConfigDict(dict(benchmarks=[
      dict(protocol="ibims", source="ibims", root="{root / 'ibims'}"),
      dict(protocol="diode_outdoor", source="diode", root="{root / 'diode'}", split="val",
           source_kwargs=dict(scene="outdoor")),
  ]))
''')
  predictor = Predictor.from_checkpoint(str(root / "model"), input_size=INPUT_SIZE)
  return dict(root=root, config=config, checkpoint=str(root / "model"), predictor=predictor)


def hand_metrics(pred, gt, valid, cap):
  """Per-image metrics written from the paper's definitions: GT within [1e-3, cap], prediction clipped."""
  mask = valid & np.isfinite(gt) & (gt >= 1e-3) & (gt <= cap)
  g, p = gt[mask].astype(np.float64), np.clip(pred[mask].astype(np.float64), 1e-3, cap)
  ratio = np.maximum(g / p, p / g)
  return dict(abs_rel=np.mean(np.abs(g - p) / g), rmse=np.sqrt(np.mean((g - p) ** 2)),
              d1=np.mean(ratio < 1.25), count=int(mask.sum()))


def expected_dataset(predictor, source, anchor, cap):
  """(mean hand metrics, mean depth_metrics, evaluated images, skipped images)."""
  hand, lib, skipped = [], [], 0
  for i in range(len(source)):
    try:
      sample = source[i]
    except SampleError:
      continue
    pred = predictor(sample["image"], anchor=anchor, flip_tta=True)
    m = hand_metrics(pred, sample["depth"], sample["valid"], cap)
    if m["count"] < 10:
      skipped += 1
      continue
    hand.append(m)
    lib.append(depth_metrics(pred, sample["depth"], sample["valid"], 1e-3, cap))
  mean = lambda ms, keys: {k: float(np.mean([m[k] for m in ms])) for k in keys}
  return mean(hand, ("abs_rel", "rmse", "d1")), mean(lib, METRIC_NAMES), len(hand), skipped


def test_eval_py_defaults_to_auto_and_writes_results_equal_to_metrics_computed_here(setup):
  workdir = setup["root"] / "out"
  env = dict(os.environ, HF_HUB_OFFLINE="1")
  done = subprocess.run(
      [sys.executable, "eval.py", f"--config={setup['config']}", f"--checkpoint={setup['checkpoint']}",
       f"--workdir={workdir}", f"--input_size={INPUT_SIZE}", "--noprogress"],
      cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  results = json.loads((workdir / "results.json").read_text())
  assert results["checkpoint"] == setup["checkpoint"]
  datasets = results["datasets"]
  assert list(datasets) == ["ibims", "diode_outdoor"]

  # The default rule is `auto`: the Predictor's per-pixel rule over every anchor, on every benchmark.
  ibims = get_source("ibims", root=setup["root"] / "ibims")
  hand, lib, images, skipped = expected_dataset(setup["predictor"], ibims, "auto", 10.0)
  got = datasets["ibims"]
  assert (got["images"], got["skipped"], got["failed"], got["anchor_rule"], got["anchor"]) == (
      2, 1, [], "auto", "auto")
  assert (images, skipped) == (2, 1)
  for key, value in hand.items():
    assert np.isclose(got["metrics"][key], value, rtol=1e-5), key
  for key, value in lib.items():
    assert np.isclose(got["metrics"][key], value, rtol=1e-5), key

  diode = get_source("diode", root=setup["root"] / "diode", split="val", scene="outdoor")
  hand, lib, images, skipped = expected_dataset(setup["predictor"], diode, "auto", 80.0)
  got = datasets["diode_outdoor"]
  assert (got["images"], got["skipped"], got["anchor_rule"], got["anchor"]) == (2, 0, "auto", "auto")
  assert len(got["failed"]) == 1 and "_depth_mask.npy" in got["failed"][0]
  for key, value in {**hand, **lib}.items():
    assert np.isclose(got["metrics"][key], value, rtol=1e-5), key

  table = (workdir / "results.md").read_text()
  assert "ibims δ1 ↑ | ibims REL ↓ | ibims RMSE ↓" in table
  row = next(line for line in table.splitlines() if line.startswith("| msjax |"))
  assert f"{datasets['diode_outdoor']['metrics']['rmse']:.3f}" in row
  assert "Anchor rule: `auto`" in table and "| ibims | auto | auto | 2 | 1 | 0 |" in table
  assert "Table 1" in done.stdout


def _eval_two_config(setup, count=None):
  spec = importlib.util.spec_from_file_location("eval_two", setup["config"])
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  cfg = module.get_config()
  if count is not None:
    cfg.benchmarks = cfg.benchmarks[:count]
  return cfg


def test_protocol_rule_uses_each_benchmark_s_fixed_anchor(setup):
  workdir = setup["root"] / "protocol"
  predictor = setup["predictor"]
  results = runner.run(_eval_two_config(setup), setup["checkpoint"], str(workdir), anchors="protocol",
                       predictor=predictor, progress=False)
  datasets = results["datasets"]
  for name, source, anchor in [
      ("ibims", get_source("ibims", root=setup["root"] / "ibims"), 10.0),
      ("diode_outdoor", get_source("diode", root=setup["root"] / "diode", split="val", scene="outdoor"), 80.0)]:
    got = datasets[name]
    assert (got["anchor_rule"], got["anchor"]) == ("protocol", f"{anchor:g}")
    hand, lib, _, _ = expected_dataset(predictor, source, anchor, anchor)
    for key, value in {**hand, **lib}.items():
      assert np.isclose(got["metrics"][key], value, rtol=1e-5), (name, key)
  table = (workdir / "results.md").read_text()
  assert "Anchor rule: `protocol`" in table and "| ibims | protocol | 10 |" in table
  # Another rule is another request: `auto` is evaluated, not read from the protocol entries.
  with pytest.raises(AssertionError, match="evaluated again"):
    runner.run(_eval_two_config(setup, 1), setup["checkpoint"], str(workdir), anchors="auto",
               predictor=_MustNotRun(), progress=False)


def test_an_unknown_anchor_rule_is_a_clear_error(setup):
  with pytest.raises(ValueError, match="--anchors 'cap': expected 'auto', 'protocol', 'sweep' or metres"):
    runner.run(_eval_two_config(setup), setup["checkpoint"], str(setup["root"] / "bad"), anchors="cap",
               predictor=_MustNotRun())


class _MustNotRun:
  anchors = ANCHORS
  truncated = False
  batch_size = 4

  def __call__(self, *args, **kwargs):
    raise AssertionError("a dataset already in results.json was evaluated again")


def test_sweep_scores_every_anchor_at_each_truncation_and_resumes(setup):
  workdir = setup["root"] / "sweep"
  cfg = _eval_two_config(setup, 1)
  assert [b.name for b in runner.benchmarks_from_config(cfg)] == ["ibims"]
  predictor = setup["predictor"]
  results = runner.run(cfg, setup["checkpoint"], str(workdir), anchors="sweep", predictor=predictor,
                       progress=False)
  entry = results["datasets"]["ibims"]
  assert (entry["anchor_rule"], entry["anchor"]) == ("sweep", "auto")  # Table 1 by `auto`
  assert entry["metrics"] == entry["sweep"]["auto"]["10"]  # the auto row at the cap is Table 1's number
  sweep = entry["sweep"]
  assert list(sweep) == ["2", "10", "80", "auto"]
  assert all(list(row) == ["2", "4", "10"] for row in sweep.values())
  source = get_source("ibims", root=setup["root"] / "ibims")
  for anchor, truncation in [(2.0, "4"), ("auto", "2"), (80.0, "10")]:
    hand, _, _, _ = expected_dataset(predictor, source, anchor, float(truncation))
    got = sweep[anchor if anchor == "auto" else f"{anchor:g}"][truncation]
    for key, value in hand.items():
      assert np.isclose(got[key], value, rtol=1e-5), (anchor, truncation, key)
  table = (workdir / "results.md").read_text()
  assert "Anchors on ibims (Table 5)" in table and "| 2 m |" in table and "| auto |" in table

  # Resuming: the same request again evaluates nothing and keeps every number.
  again = runner.run(cfg, setup["checkpoint"], str(workdir), anchors="sweep", predictor=_MustNotRun(),
                     progress=False)
  assert again == json.loads((workdir / "results.json").read_text()) == results
  # A sweep's Table 1 is `auto`: an `auto` request is answered by it too.
  assert runner.run(cfg, setup["checkpoint"], str(workdir), predictor=_MustNotRun(), progress=False) == results
  with pytest.raises(ValueError, match="holds results of checkpoint"):
    runner.run(cfg, str(setup["root"] / "other"), str(workdir), predictor=_MustNotRun())


@pytest.mark.parametrize("name", ["nyu", "kitti", "ibims", "diode_indoor", "diode_outdoor", "hypersim",
                                  "synthia", "vkitti2", "synthetic"])
def test_shipped_eval_configs_name_known_protocols_and_sources(name):
  spec = importlib.util.spec_from_file_location("eval_config", REPO / "configs" / "eval.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  for benchmark in runner.benchmarks_from_config(module.get_config(f"benchmark={name}")):
    assert benchmark.source in source_names(), benchmark
