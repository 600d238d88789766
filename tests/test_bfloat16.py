"""`model.dtype="bfloat16"`: the demo model trained 50 steps in bfloat16 compute
(float32 parameters, optimizer state and losses) ends within 5% of the same
run in float32, and predicts finite depth.

The reference implementation (what TPUs and GPUs run), the demo config's
model, optimizer and synthetic scenes, fewer scenes so the rendering is quick;
the same seed and data order for both runs, so only the compute dtype differs.
"""

import importlib.util
import json
import os

import jax
import numpy as np
import pytest

from msjax.inference import Predictor
from msjax.train import loop

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 50


def demo_config():
  spec = importlib.util.spec_from_file_location("demo_config", os.path.join(REPO, "configs", "demo.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def train(dtype, workdir):
  config = demo_config()
  config.total_steps = STEPS
  config.log_every = 1
  config.eval_every = 0
  config.checkpoint_every = STEPS
  config.async_checkpoints = False
  config.optimizer.warmup_steps = 10
  scenes = dict(split="train", size=(84, 84), num_samples=32, scene="mixed", fov=(60.0, 60.0))
  config.data.sources = [dict(name="synthetic", weight=1.0, kwargs=scenes)]
  config.model.dtype = dtype
  config.model.impl = "reference"
  loop.train(config, str(workdir))
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  losses = {row["step"]: row["loss"] for row in rows if "loss" in row}
  assert sorted(losses) == list(range(1, STEPS + 1))
  return np.array([losses[s] for s in range(1, STEPS + 1)])


@pytest.mark.slow
def test_bfloat16_training_tracks_float32(tmp_path):
  float32 = train("float32", tmp_path / "float32")
  bfloat16 = train("bfloat16", tmp_path / "bfloat16")
  assert float32[-10:].mean() < 0.9 * float32[:5].mean()  # it learned something to compare
  end32, end16 = float32[-10:].mean(), bfloat16[-10:].mean()
  assert abs(end16 - end32) <= 0.05 * end32, (end32, end16)

  predictor = Predictor.from_checkpoint(str(tmp_path / "bfloat16"))
  assert predictor.model.dtype == jax.numpy.bfloat16
  image = (np.random.default_rng(0).uniform(size=(60, 80, 3)) * 255).astype(np.uint8)
  for anchor in (4.0, "auto"):
    depth = predictor(image, anchor=anchor)
    assert depth.shape == (60, 80)
    assert np.isfinite(depth).mean() > 0.5 and (depth >= 0).all()
