"""Trains Metric-Solver (or an ablation) from a config file.

  python train.py --config configs/demo.py --workdir runs/demo [--config.total_steps=100 ...]

A workdir that already holds a checkpoint is resumed (from its newest intact
step); a workdir in use by another job is refused. On a cluster each
process runs this same command: jax.distributed is started from the TPU /
SLURM environment, or from --coordinator, --num_processes and --process_id.

`--config.stop_at_step=N` ends this job at step N (the schedule still runs
over total_steps), whatever the config file declares. A bad config value,
checkpoint or workdir is one line on stderr and exit status 1; --verbose or
MSJAX_DEBUG=1 adds the traceback.
"""

import logging as std_logging
import os
import sys

from absl import app, flags, logging
from ml_collections import config_dict, config_flags
from ml_collections.config_flags import config_flags as config_flags_lib

from msjax import cli, parallel

# Keys the training loop reads that a config file need not declare.
RUN_CONTROL_DEFAULTS = dict(stop_at_step=config_dict.placeholder(int))


class _TrainConfigParser(config_flags_lib.ConfigFileFlagParser):
  """Loads a config file, declares RUN_CONTROL_DEFAULTS it lacks, then locks it,
  so that `--config.stop_at_step=3` works for every config."""

  def parse(self, path):
    config = super().parse(path)
    if isinstance(config, config_dict.ConfigDict):
      with config.unlocked():
        for key, default in RUN_CONTROL_DEFAULTS.items():
          if key not in config:
            config[key] = default
      config.lock()
    return config


_CONFIG = config_flags.DEFINE_config_file("config", None, "Training config file (get_config()).",
                                          lock_config=False)
flags.FLAGS["config"].parser = _TrainConfigParser(name="config", lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory: checkpoints, metrics.jsonl, TensorBoard.")
_COORDINATOR = flags.DEFINE_string("coordinator", None, "host:port of process 0 (manual multi-process run).")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "Number of processes (manual multi-process run).")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's index in a manual multi-process run.")
_VERBOSE = flags.DEFINE_bool("verbose", False, "Show the traceback of an error (also MSJAX_DEBUG=1).")
flags.mark_flags_as_required(["config", "workdir"])


def _drop_orbax_info(record) -> bool:
  # orbax logs a dozen INFO lines per checkpoint; its warnings still show.
  return record.levelno >= std_logging.WARNING or f"{os.sep}orbax{os.sep}" not in record.pathname


def main(argv) -> int:
  del argv
  logging.get_absl_handler().addFilter(_drop_orbax_info)
  parallel.initialize_distributed(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
  from msjax.train import faults, loop  # after jax.distributed: nothing may touch devices before it

  from msjax import checkpoint
  expected = (faults.TooManyBadSteps, faults.WorkdirBusy, checkpoint.CorruptCheckpoint, ValueError, KeyError,
              FileNotFoundError)
  try:
    result = loop.train(_CONFIG.value, _WORKDIR.value)
  except expected as error:
    if cli.debug_requested(_VERBOSE.value):
      raise
    logging.error("training aborted: %s", cli.one_line(error))
    return 1
  logging.info("stopped at step %d (%s)", result["step"], result["stopped_by"])
  return 0


if __name__ == "__main__":
  sys.exit(app.run(main))
