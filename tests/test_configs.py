"""The shipped configs: the shared argument parser, the fine-tuning mixtures, the
ablation variants, the benchmark table, and each pod config's `runlocal` mode
trained for 2 steps and evaluated."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from msjax.data import pipeline
from msjax.data.sources import source_names
from msjax.evaluate import runner
from msjax.models import model_config

import training_run
from dataset_fixtures import rgb, write_image, write_raw

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def load(name, arg=None):
  spec = importlib.util.spec_from_file_location(f"config_{name}", CONFIGS / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg) if arg is not None else module.get_config()


# --- configs/common.py --------------------------------------------------------

def test_parse_arg_types_values_by_their_defaults_and_names_bad_keys():
  from configs import common

  arg = common.parse_arg("data=/d,steps=7,runlocal", data="data", steps=1, runlocal=False, flip=True)
  assert (arg.data, arg.steps, arg.runlocal, arg.flip) == ("/d", 7, True, True)
  assert common.parse_arg("flip=false", flip=True).flip is False
  assert common.parse_arg(None, data="x").data == "x"
  with pytest.raises(ValueError, match="config argument 'init': expected one of"):
    common.parse_arg("init=x", data="data")
  with pytest.raises(ValueError, match="steps='many': expected an integer"):
    common.parse_arg("steps=many", steps=1)
  with pytest.raises(ValueError, match="runlocal='maybe': expected true or false"):
    common.parse_arg("runlocal=maybe", runlocal=False)
  with pytest.raises(ValueError, match="expected data=VALUE"):
    common.parse_arg("data", data="data")


# --- configs/finetune.py ------------------------------------------------------

# configs/finetune_nyu.py's get_config() as it was before configs/finetune.py
# replaced it (its model: model_config("metric_solver", "vitl")).
FINETUNE_NYU = {
    "async_checkpoints": True, "batch_size": 32, "checkpoint_every": 2000, "eval_every": 2000,
    "init_from": "runs/pretrain_vitl", "init_params": None, "keep": 3, "log_every": 50,
    "max_consecutive_bad_steps": 20, "seed": 0, "total_steps": 53005,
    "data": {"crop_size": [518, 518], "prefetch": 2, "worker_count": 8,
             "sources": [{"kwargs": {"layout": "sync", "root": "data/nyu", "split": "train"},
                          "name": "nyu", "weight": 1.0}]},
    "eval": {"anchor": 10.0, "batch_size": 8, "best_metric": "abs_rel", "best_mode": "min",
             "crop_size": [476, 630], "max_depth": 10.0, "min_depth": 0.001, "num_images": 64,
             "source": {"kwargs": {"layout": "mat", "root": "data/nyu", "split": "test"}, "name": "nyu"}},
    "loss": {"truncated": False, "weights": [1.0, 1.0, 0.05]},
    "mesh": {"data": -1, "fsdp": 1, "min_size_to_shard": 262144},
    "optimizer": {"accumulate_steps": 1, "b1": 0.9, "b2": 0.999, "decay_power": 0.9, "end_lr_fraction": 0.0,
                  "grad_clip_norm": 0.0, "head_lr_multiplier": 10.0, "lr": 5e-06, "warmup_steps": 0,
                  "weight_decay": 0.01},
}


def _plain(config) -> dict:
  """A ConfigDict as JSON types (tuples become lists), to compare key by key."""
  return json.loads(json.dumps(config.to_dict() if hasattr(config, "to_dict") else config))


def test_finetune_nyu_alone_equals_the_former_finetune_nyu_config_key_by_key():
  got = _plain(load("finetune", "datasets=nyu"))
  # The model as then, with the pod settings docs/SCALING.md chose since.
  assert got.pop("model") == _plain(model_config("metric_solver", "vitl", dtype="bfloat16", attention="blocked",
                                                 remat_policy="none"))
  assert sorted(got) == sorted(FINETUNE_NYU)
  for key, want in FINETUNE_NYU.items():
    assert got[key] == want, key


def test_finetune_kitti_alone_trains_on_eigen_train_and_validates_at_80m():
  config = load("finetune", "datasets=kitti,data=/d")
  [source] = config.data.sources
  assert source["name"] == "kitti" and source["kwargs"]["split"] == "eigen_train" and source["weight"] == 1.0
  assert source["kwargs"]["depth_root"] == "/d/kitti/data_depth_annotated"
  assert config.eval.source.kwargs.split == "eigen_test" and config.eval.anchor == config.eval.max_depth == 80.0
  assert config.total_steps == 70 * 23_158 // 32


def _nyu_sync_fixture(root: Path, count: int):
  lines = []
  for i in range(count):
    write_image(root / "sync" / "kitchen_0001" / f"rgb_{i:05d}.jpg", rgb((12, 16), i))
    write_raw(root / "sync" / "kitchen_0001" / f"sync_depth_{i:05d}.png",
              np.full((12, 16), 1000 + 100 * i, np.uint16))
    lines.append(f"/sync/kitchen_0001/rgb_{i:05d}.jpg /sync/kitchen_0001/sync_depth_{i:05d}.png 518.8579")
  (root / "nyudepthv2_train_files_with_gt.txt").write_text("\n".join(lines) + "\n")


def _kitti_fixture(root: Path, count: int):
  lines = []
  for i in range(count):
    image = f"2011_09_26/2011_09_26_drive_0001_sync/image_02/data/{i:010d}.png"
    depth = f"2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/{i:010d}.png"
    write_image(root / image, rgb((12, 40), 10 + i))
    write_raw(root / "data_depth_annotated" / "train" / depth, np.full((12, 40), 256 * (20 + i), np.uint16))
    lines.append(f"{image} {depth} 721.5377")
  (root / "eigen_train_files_with_gt.txt").write_text("\n".join(lines) + "\n")


def test_joint_finetune_mixes_both_training_splits_by_size(tmp_path):
  _nyu_sync_fixture(tmp_path / "nyu", 3)
  _kitti_fixture(tmp_path / "kitti", 2)
  config = load("finetune", f"data={tmp_path}")  # the default: datasets=nyu+kitti
  assert load("finetune", f"datasets=nyu+kitti,data={tmp_path}").to_dict() == config.to_dict()
  built = pipeline.sources_from_config(config.data.sources)
  assert [name for _, _, name in built] == ["nyu", "kitti"]
  weights = {name: weight for _, weight, name in built}
  assert weights["nyu"] == pytest.approx(24_231 / (24_231 + 23_158))
  assert weights["kitti"] == pytest.approx(23_158 / (24_231 + 23_158))
  readers = {name: source for source, _, name in built}
  assert len(readers["nyu"]) == 3 and len(readers["kitti"]) == 2
  np.testing.assert_allclose(readers["nyu"][2]["depth"], 1.2)
  np.testing.assert_allclose(readers["kitti"][1]["depth"], 21.0)
  assert config.total_steps == 70 * (24_231 + 23_158) // 32
  assert config.eval.source.name == "nyu" and config.eval.anchor == 10.0


def test_finetune_rejects_an_unknown_dataset():
  with pytest.raises(ValueError, match="datasets='nyu\\+diode', expected one of"):
    load("finetune", "datasets=nyu+diode")


# --- configs/ablation.py and configs/pretrain_vitl.py -------------------------

def test_ablation_variants_differ_only_in_model_and_loss():
  configs = {v: load("ablation", f"variant={v},data=/d") for v in ("full", "fixed_anchor", "no_mask", "one_head")}
  assert tuple(configs["fixed_anchor"].model.anchors) == (20.0,)
  assert configs["no_mask"].model.truncated is True and configs["no_mask"].loss.weights[2] == 0.0
  assert configs["one_head"].model.name == "one_head" and configs["one_head"].model.max_depth == 80.0
  assert "truncated" not in configs["full"].model and len(configs["full"].model.anchors) == 8
  rest = [{k: v for k, v in c.to_dict().items() if k not in ("model", "loss")} for c in configs.values()]
  assert all(r == rest[0] for r in rest)
  assert "Scene20" not in rest[0]["data"]["sources"][0]["kwargs"]["scenes"]
  with pytest.raises(ValueError, match="variant='two_heads', expected one of"):
    load("ablation", "variant=two_heads")


def test_pretrain_vitl_reads_the_mixture_of_pretrain_mixture():
  config = load("pretrain_vitl", "data=/datasets")
  assert config.data.sources == load("pretrain_mixture", "/datasets").data.sources
  assert config.total_steps == 205_000 and config.init_params == ("pretrained",)


# --- configs/eval.py ----------------------------------------------------------

def test_eval_table_names_known_protocols_and_readers():
  from configs import eval as eval_config

  for name in eval_config.BENCHMARKS:
    for benchmark in runner.benchmarks_from_config(load("eval", f"benchmark={name},data=/d")):
      assert benchmark.source in source_names(), (name, benchmark)
  one = load("eval", "benchmark=kitti,data=/d")
  assert (one.protocol, one.root, one.split) == ("kitti", "/d/kitti", "eigen_test")
  assert one.source_kwargs.depth_root == "/d/kitti/data_depth_annotated"
  both = runner.benchmarks_from_config(load("eval", "benchmark=nyu+kitti"))
  assert [b.name for b in both] == ["nyu", "kitti"]
  assert [b.name for b in runner.benchmarks_from_config(load("eval"))] == [
      "synthetic_indoor", "synthetic_outdoor", "middlebury"]
  with pytest.raises(ValueError, match="benchmark 'nyu2', expected one of"):
    load("eval", "benchmark=nyu2")


# --- runlocal: every pod config trains 2 steps and is evaluated ---------------

@pytest.mark.parametrize("name, arg, eval_py", [("pretrain_vitl", "runlocal", True), ("finetune", "runlocal", False),
                                                ("ablation", "variant=no_mask,runlocal", True),
                                                ("ablation", "variant=one_head,runlocal", True)],
                         ids=["pretrain_vitl", "finetune", "ablation_no_mask", "ablation_one_head"])
def test_runlocal_trains_two_steps_and_evaluates(tmp_path, cache_dir, name, arg, eval_py):
  """train.py as a user runs it, on the config argument `runlocal`: 2 steps and
  the in-training validation. eval.py then scores the checkpoint of each kind of
  model (a Metric-Solver, a truncated no_mask one, a one_head); finetune's model
  is pretrain_vitl's, so its eval.py run would repeat that one."""
  from msjax.train.metrics_log import read_metrics

  config = load(name, arg)
  full = load(name, arg.replace("runlocal", "runlocal=false"))
  assert config.model.name == full.model.name and config.loss.to_dict() == full.loss.to_dict()
  assert config.total_steps == 2 and config.data.sources[0]["name"] == "synthetic"
  workdir = tmp_path / "run"
  status, output = training_run.run(f"{CONFIGS / name}.py:{arg}", workdir, cache_dir=cache_dir)
  assert status == 0, training_run.output_tail(output)
  records = read_metrics(str(workdir))
  assert [r["step"] for r in records if "loss" in r] == [1, 2]
  [val] = [r for r in records if "val/abs_rel" in r]
  assert val["step"] == 2 and np.isfinite(val["val/abs_rel"]) and val["val/images"] == 2
  if not eval_py:
    return

  evaluate = [sys.executable, str(REPO / "eval.py"), f"--config={CONFIGS / 'eval.py'}:benchmark=synthetic",
              f"--checkpoint={workdir}", f"--workdir={tmp_path / 'eval'}", "--limit=1", "--input_size=28",
              "--noprogress"]
  done = subprocess.run(evaluate, cwd=REPO, env=training_run.environment(1, cache_dir),
                        capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, training_run.output_tail(done.stdout + done.stderr)
  results = json.loads((tmp_path / "eval" / "results.json").read_text())
  assert sorted(results["datasets"]) == ["middlebury", "synthetic_indoor", "synthetic_outdoor"]
  for metrics in results["datasets"].values():
    assert metrics["images"] == 1 and np.isfinite(metrics["metrics"]["abs_rel"])
