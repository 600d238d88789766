"""A smoke run of a long config just runs: a warmup longer than the run is
clamped (and logged), and the schedule it gives is valid."""

import ml_collections
import numpy as np

from msjax.train import loop
from msjax.train.optimizer import make_optimizer


def _config(warmup, total):
  config = ml_collections.ConfigDict(dict(
      total_steps=total,
      optimizer=dict(lr=1e-3, head_lr_multiplier=2.0, warmup_steps=warmup, decay_power=0.9)))
  config.lock()
  return config


def test_a_warmup_longer_than_the_run_is_clamped_and_logged(caplog):
  config = _config(warmup=50, total=2)
  optimizer_config = loop._optimizer_config(config, 2)
  assert optimizer_config.warmup_steps == 0
  assert config.optimizer.warmup_steps == 50  # the run's config (saved with checkpoints) is left as given
  assert any("warmup clamped to 0 steps" in r.getMessage() and "total_steps=2" in r.getMessage()
             for r in caplog.records)
  _, schedules = make_optimizer(optimizer_config, 2)
  assert np.isclose(float(schedules["encoder"](0)), 1e-3) and np.isclose(float(schedules["head"](0)), 2e-3)

  optimizer_config = loop._optimizer_config(_config(warmup=50, total=50), 50)
  assert optimizer_config.warmup_steps == 5
  make_optimizer(optimizer_config, 50)


def test_a_warmup_shorter_than_the_run_is_kept(caplog):
  config = _config(warmup=50, total=51)
  assert loop._optimizer_config(config, 51) is config.optimizer
  assert not caplog.records
