"""The dataset configs: the pretraining mixture weights follow the paper's pair
counts, and every config names a registered reader (configs are read by path)."""

import importlib.util
from pathlib import Path

import pytest

from msjax.data.sources import source_names

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# The supplement's "Datasets for training" table.
PAPER_PAIRS = {"eth3d": 454, "dsec": 63931, "vkitti2": 20000, "mvs_synth": 12000, "hypersim": 142350,
               "diml": 70030, "cityscapes": 174998}


def load(name, *args):
  spec = importlib.util.spec_from_file_location(name, CONFIGS / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(*args)


def test_pretrain_mixture_weights_follow_pair_counts():
  config = load("pretrain_mixture", "/datasets")
  sources = {entry["name"]: entry for entry in config.data.sources}
  assert set(sources) == set(PAPER_PAIRS) and set(sources) <= set(source_names())
  total = sum(PAPER_PAIRS.values())
  for name, entry in sources.items():
    assert entry["weight"] == pytest.approx(PAPER_PAIRS[name] / total)
    assert entry["kwargs"]["root"].startswith("/datasets/")
  assert sum(entry["weight"] for entry in sources.values()) == pytest.approx(1.0)


@pytest.mark.parametrize("benchmark, source", [("nyu", "nyu"), ("kitti", "kitti"), ("ibims", "ibims"),
                                               ("diode_indoor", "diode"), ("diode_outdoor", "diode"),
                                               ("synthia", "synthia")])
def test_eval_configs_name_reader_and_protocol(benchmark, source):
  config = load("eval", f"benchmark={benchmark}")
  assert config.source == source and config.protocol == benchmark
  assert config.root and config.split
