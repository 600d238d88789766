"""Trains Metric-Solver (or an ablation) from a config file.

  python train.py --config configs/demo.py --workdir runs/demo [--config.total_steps=100 ...]

A workdir that already holds a checkpoint is resumed. On a cluster each
process runs this same command: jax.distributed is started from the TPU /
SLURM environment, or from --coordinator, --num_processes and --process_id.
"""

import logging as std_logging
import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from msjax import parallel

_CONFIG = config_flags.DEFINE_config_file("config", None, "Training config file (get_config()).",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory: checkpoints, metrics.jsonl, TensorBoard.")
_COORDINATOR = flags.DEFINE_string("coordinator", None, "host:port of process 0 (manual multi-process run).")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "Number of processes (manual multi-process run).")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's index in a manual multi-process run.")
flags.mark_flags_as_required(["config", "workdir"])


def _drop_orbax_info(record) -> bool:
  # orbax logs a dozen INFO lines per checkpoint; its warnings still show.
  return record.levelno >= std_logging.WARNING or f"{os.sep}orbax{os.sep}" not in record.pathname


def main(argv) -> int:
  del argv
  logging.get_absl_handler().addFilter(_drop_orbax_info)
  parallel.initialize_distributed(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
  from msjax.train import faults, loop  # after jax.distributed: nothing may touch devices before it

  try:
    result = loop.train(_CONFIG.value, _WORKDIR.value)
  except faults.TooManyBadSteps as error:
    logging.error("training aborted: %s", error)
    return 1
  logging.info("stopped at step %d (%s)", result["step"], result["stopped_by"])
  return 0


if __name__ == "__main__":
  sys.exit(app.run(main))
