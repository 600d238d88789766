"""Exact resume: 6 steps straight == 3 steps, a new process resuming the workdir, 3 more."""

import json
import os

import numpy as np
import orbax.checkpoint as ocp

import training_run
from msjax import checkpoint


def _metrics(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f]


def _restore_item(workdir, step, item):
  # Same topology as the save (one device), so no restore target is needed.
  return ocp.StandardCheckpointer().restore(os.path.join(workdir, "checkpoints", str(step), item))


def _assert_bit_identical(a, b, what):
  leaves_a, leaves_b = [np.asarray(x) for x in _leaves(a)], [np.asarray(x) for x in _leaves(b)]
  assert len(leaves_a) == len(leaves_b), what
  for x, y in zip(leaves_a, leaves_b):
    assert x.dtype == y.dtype and x.shape == y.shape, what
    assert x.tobytes() == y.tobytes(), f"{what} differs"


def _leaves(tree):
  import jax
  return jax.tree.leaves(tree)


def test_resume_is_bit_exact_and_sees_the_same_data(tmp_path, cache_dir):
  config = training_run.write_tiny_config(tmp_path)
  straight, split = tmp_path / "straight", tmp_path / "split"

  # The straight run and the first half at once: XLA compiles on one core each.
  first = [training_run.start(config, straight, "--config.stop_at_step=6", cache_dir=cache_dir),
           training_run.start(config, split, "--config.stop_at_step=3", cache_dir=cache_dir)]
  for process, workdir in zip(first, (straight, split)):
    assert process.wait(timeout=900) == 0, training_run.output_tail(open(f"{workdir}.log").read())
  assert sorted(os.listdir(split / "checkpoints")) == ["3"]
  rc, out = training_run.run(config, split, "--config.stop_at_step=6", cache_dir=cache_dir)
  assert rc == 0, training_run.output_tail(out)
  assert "resumed" in out and "at step 3" in out

  for item in ("params", "opt_state", "progress"):
    _assert_bit_identical(_restore_item(straight, 6, item), _restore_item(split, 6, item), item)
  params_straight, _ = checkpoint.load_model(straight)
  params_split, _ = checkpoint.load_model(split)
  _assert_bit_identical(params_straight, params_split, "load_model params")

  # The same examples in the same order: per-step losses and the data position agree.
  straight_log, split_log = _metrics(straight), _metrics(split)
  assert [r["step"] for r in straight_log] == [r["step"] for r in split_log] == [1, 2, 3, 4, 5, 6]
  for a, b in zip(straight_log, split_log):
    assert a["last_example_index"] == b["last_example_index"] == a["step"] * 8 - 1
    if "loss" in a:
      assert a["loss"] == b["loss"], (a, b)

  # Another data stream cannot continue from this iterator position.
  rc, out = training_run.run(config, split, "--config.stop_at_step=7", "--config.batch_size=4",
                             cache_dir=cache_dir)
  assert rc != 0
  assert "config.batch_size differs from the checkpoint's (8 there, 4 now)" in out
