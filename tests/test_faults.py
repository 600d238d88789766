"""Preemption (SIGTERM) and runs of non-finite steps, end to end through train.py."""

import importlib.util
import json
import os
import signal
import time

import jax
import numpy as np
import pytest

import training_run
from msjax import checkpoint, models, parallel
from msjax.data import pipeline
from msjax.train import faults
from msjax.train import optimizer as optimizer_lib
from msjax.train import state as state_lib


def _metrics(workdir):
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.endswith("\n")]


def test_sigterm_saves_a_checkpoint_and_exits_0(tmp_path, cache_dir):
  config = training_run.write_tiny_config(tmp_path)
  workdir = tmp_path / "run"
  process = training_run.start(config, workdir, cache_dir=cache_dir)
  deadline = time.monotonic() + 500
  while len(_metrics(workdir)) < 2 and process.poll() is None and time.monotonic() < deadline:
    time.sleep(0.2)
  assert process.poll() is None, open(f"{workdir}.log").read()[-3000:]
  process.send_signal(signal.SIGTERM)
  assert process.wait(timeout=300) == 0, open(f"{workdir}.log").read()[-3000:]
  log = open(f"{workdir}.log").read()
  assert "SIGTERM at step" in log

  steps = sorted(int(s) for s in os.listdir(workdir / "checkpoints"))
  assert len(steps) == 1 and steps[0] >= 2
  stopped_at = steps[0]
  params, model_config = checkpoint.load_model(workdir)
  assert model_config.to_dict() == models.tiny_config().to_dict()
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
  # It is a whole training state: optimizer, progress and the data position restore too.
  config_dict = _load_config(config)
  model = models.build_model(model_config)
  optimizer, _ = optimizer_lib.make_optimizer(config_dict.optimizer, config_dict.total_steps)
  abstract, _ = state_lib.abstract_train_state(model, model_config, optimizer, parallel.make_mesh(1, 1), seed=0,
                                               image_size=(28, 28))
  data_iterator = pipeline.make_train_iterator(config_dict)
  manager = checkpoint.TrainCheckpoints(workdir)
  restored = manager.restore(stopped_at, params=abstract.params, opt_state=abstract.opt_state,
                             progress=abstract.progress(), data_iterator=data_iterator)
  manager.close()
  assert int(restored["progress"]["step"]) == stopped_at
  assert int(np.max(next(data_iterator)["index"])) == (stopped_at + 1) * 8 - 1  # the next unseen batch
  assert _metrics(workdir)[-1]["step"] == stopped_at


def _load_config(path):
  spec = importlib.util.spec_from_file_location("tiny_train_config", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def test_consecutive_non_finite_steps_abort_with_the_last_good_state(tmp_path, cache_dir):
  # Parameters at float32's largest magnitude overflow the forward pass, so every
  # loss is NaN: each step is skipped, until more than max_consecutive_bad_steps
  # (3) in a row stop the run. (NaN parameters themselves are refused on load.)
  model_config = models.tiny_config()
  model = models.build_model(model_config)
  shapes = jax.eval_shape(lambda key: state_lib.init_params(model, model_config, key, (28, 28)),
                          jax.random.PRNGKey(0))
  nan_params = jax.tree.map(lambda s: np.full(s.shape, np.finfo(np.float32).max, s.dtype), shapes)
  checkpoint.save_model(tmp_path / "nan_model", nan_params, model_config)

  config = training_run.write_tiny_config(tmp_path)
  workdir = tmp_path / "run"
  rc, out = training_run.run(config, workdir, f"--config.init_from={tmp_path / 'nan_model'}",
                             cache_dir=cache_dir)
  assert rc == 1, training_run.output_tail(out)
  assert "4 consecutive steps had a non-finite loss or gradient (max_consecutive_bad_steps=3" in out
  log = _metrics(workdir)
  assert [r["skipped_steps"] for r in log] == [1, 2, 3, 4]
  assert all("loss" not in r for r in log)  # no finite step to average
  # The last good state was saved: the parameters as they were before the bad steps.
  assert sorted(os.listdir(workdir / "checkpoints")) == ["4"]
  saved, _ = checkpoint.load_model(workdir)
  for x, y in zip(jax.tree.leaves(saved), jax.tree.leaves(nan_params)):
    np.testing.assert_array_equal(np.asarray(x), y)


def _wait_for(condition, seconds=2.0):
  """A signal sent to this process may be handled by the main thread a moment
  after `os.kill` returns when other threads (jax's, grain's) exist."""
  deadline = time.monotonic() + seconds
  while not condition() and time.monotonic() < deadline:
    time.sleep(0.01)
  return condition()


def test_preemption_signal_is_caught_once_then_acts_as_usual():
  # SIGINT's handler as in an interactive shell: a background job (`cmd &` in a
  # script, as CI may run) inherits SIGINT ignored, and a restored SIG_IGN raises nothing.
  outer = signal.signal(signal.SIGINT, signal.default_int_handler)
  try:
    with faults.PreemptionSignal() as preemption:
      assert not preemption.requested()
      os.kill(os.getpid(), signal.SIGTERM)
      assert _wait_for(preemption.requested) and preemption.signal_name == "SIGTERM"
      with pytest.raises(KeyboardInterrupt):  # a second signal is not held back
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(2)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
  finally:
    signal.signal(signal.SIGINT, outer)


def test_bad_step_limit():
  faults.check_bad_steps(consecutive_bad=3, bad_steps=7, step=10, limit=3)
  with pytest.raises(faults.TooManyBadSteps, match="step 11: 4 consecutive steps"):
    faults.check_bad_steps(consecutive_bad=4, bad_steps=8, step=11, limit=3)
