"""Evaluates a checkpoint on benchmark protocols.

  python eval.py --config configs/eval.py:benchmark=nyu,data=/my/data --checkpoint DIR --workdir OUT
  python eval.py --config configs/eval.py:benchmark=synthetic --checkpoint DIR --workdir OUT --anchors sweep

Writes OUT/results.json (per dataset: protocol, anchor rule, mean metrics,
image counts) and OUT/results.md (the paper's Table 1, and Table 5 with
--anchors sweep). `--anchors auto`, the default, uses no scene prior, as the
paper claims (docs/METHOD.md); `--anchors protocol` is each benchmark's fixed
anchor.
Datasets already in OUT/results.json are kept and skipped, so a stopped run
resumes where it left off. `--config.key=value` overrides config fields.

Devices: the images of each forward pass are split over a ('data', 'fsdp')
mesh of every device of the job (`--mesh_data`, `--mesh_fsdp`; parameters by
training's fsdp rule), `--batch_size` images at a time (default 8, or one per
device when there are more). A pod evaluates in one job: every process runs
eval.py with the same arguments (the process group joins as for train.py:
Cloud TPU, SLURM, or --coordinator/--num_processes/--process_id), reads the
same images and gets every depth back.
"""

from __future__ import annotations

import sys

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from msjax import cli
from msjax import parallel
from msjax.evaluate import runner
from msjax.inference import Predictor

_CONFIG = config_flags.DEFINE_config_file("config", None, "evaluation config file (configs/eval.py:benchmark=NAME)",
                                          lock_config=True)
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "model directory or training workdir")
_WORKDIR = flags.DEFINE_string("workdir", None, "output directory for results.json and results.md")
_ANCHORS = flags.DEFINE_string(
    "anchors", "auto",
    "'auto' (default): the per-pixel auto rule over every pool anchor, no scene prior; "
    "'protocol': each benchmark's fixed anchor (its cap, 10 m indoors, 80 m outdoors); "
    "'sweep': Table 1 by 'auto', plus every pool anchor and 'auto' at each truncation depth "
    "(Table 5); metres: that pool anchor for every benchmark")
_INPUT_SIZE = flags.DEFINE_integer("input_size", None,
                                   "network input side (default: the checkpoint's, else 518)")
_LIMIT = flags.DEFINE_integer("limit", None, "evaluate only the first N images of each benchmark")
_PROGRESS = flags.DEFINE_bool("progress", True, "show a progress bar per dataset")
_VERBOSE = flags.DEFINE_bool("verbose", False, "show the traceback of an error (also MSJAX_DEBUG=1)")
_MESH_DATA = flags.DEFINE_integer("mesh_data", -1, "mesh 'data' axis size (-1: the devices left by --mesh_fsdp)")
_MESH_FSDP = flags.DEFINE_integer("mesh_fsdp", 1, "mesh 'fsdp' axis size: parameters split over it")
_BATCH_SIZE = flags.DEFINE_integer("batch_size", None,
                                   "images per forward pass (default: 8, or the device count when larger)")
_COORDINATOR = flags.DEFINE_string("coordinator", None, "host:port of process 0 (manual multi-process run)")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "number of processes (manual multi-process run)")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "this process's index in a manual multi-process run")

flags.mark_flags_as_required(["config", "checkpoint", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  try:
    # Loaded first, so that a missing or corrupt checkpoint and an anchor the model
    # lacks stop the run before any dataset is read.
    parallel.initialize_distributed(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    mesh = parallel.make_mesh(_MESH_DATA.value, _MESH_FSDP.value)
    predictor = Predictor.from_checkpoint(_CHECKPOINT.value, input_size=_INPUT_SIZE.value, mesh=mesh,
                                          batch_size=_BATCH_SIZE.value)
    anchors = _checked_anchors(_ANCHORS.value, predictor)
    results = runner.run(_CONFIG.value, _CHECKPOINT.value, _WORKDIR.value, anchors=anchors,
                         limit=_LIMIT.value, input_size=_INPUT_SIZE.value, predictor=predictor,
                         progress=_PROGRESS.value)
  except Exception as error:  # orbax, JSON, config and data errors alike: one line
    if cli.debug_requested(_VERBOSE.value):
      raise
    print(f"eval.py: error: {cli.one_line(error)}", file=sys.stderr)
    return 1
  logging.info("wrote %s", _WORKDIR.value)
  print(runner.markdown_tables(results))
  return 0


def _checked_anchors(value, predictor: Predictor):
  """--anchors with its keywords in lower case; metres must be an anchor of this model's
  pool (a one_head model has none: it would silently be ignored)."""
  if value is None:
    return None
  try:
    metres = float(value)
  except ValueError:
    return value.strip().lower()
  try:
    predictor.anchor_mode(metres)
  except ValueError as error:
    raise ValueError(f"--anchors {value}: {error}") from None
  return value


if __name__ == "__main__":
  app.run(main)
