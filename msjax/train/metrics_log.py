"""Where training numbers go: WORKDIR/metrics.jsonl, TensorBoard, a progress bar.

Only the main process writes; the others get no-op writers. TensorBoard event
files are written only when tensorboardX is installed (it is optional).
"""

from __future__ import annotations

import json
import os
from typing import Mapping

import tqdm

METRICS_FILE = "metrics.jsonl"


class MetricsWriter:
  """Appends one JSON object per call to metrics.jsonl (and TensorBoard scalars).

  `start_step`: the step the run starts from (a resumed checkpoint's, 0 for a
  fresh run). Rows past it were written by a job that stopped before its next
  checkpoint; those steps run again, so their old rows are dropped first and
  each step appears once.
  """

  def __init__(self, workdir: str, enabled: bool = True, start_step: int | None = None):
    self.enabled = enabled
    self.path = os.path.join(workdir, METRICS_FILE)
    self._file = None
    self._tensorboard = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    if start_step is not None and os.path.exists(self.path):
      drop_rows_after(self.path, int(start_step))
    self._file = open(self.path, "a", encoding="utf-8")
    try:
      import tensorboardX
    except ImportError:
      return
    self._tensorboard = tensorboardX.SummaryWriter(os.path.join(workdir, "tensorboard"))

  def write(self, step: int, values: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    record = {"step": int(step), **{k: _plain(v) for k, v in values.items()}}
    self._file.write(json.dumps(record) + "\n")
    self._file.flush()
    if self._tensorboard is not None:
      for key, value in record.items():
        if key != "step" and isinstance(value, (int, float)):
          self._tensorboard.add_scalar(key, value, int(step))
      self._tensorboard.flush()

  def close(self) -> None:
    if self._file is not None:
      self._file.close()
    if self._tensorboard is not None:
      self._tensorboard.close()


def _plain(value):
  if isinstance(value, (bool, int, str)) or value is None:
    return value
  return float(value)


def drop_rows_after(path: str, step: int) -> int:
  """Rewrites a metrics.jsonl without its rows past `step` (and any half-written
  line of a killed job), atomically; returns how many rows were dropped."""
  with open(path, encoding="utf-8") as f:
    lines = [line for line in f if line.strip()]
  kept = []
  for line in lines:
    try:
      record = json.loads(line)
    except json.JSONDecodeError:
      continue
    if isinstance(record, dict) and int(record.get("step", 0)) <= step:
      kept.append(line if line.endswith("\n") else line + "\n")
  if len(kept) != len(lines):
    with open(path + ".tmp", "w", encoding="utf-8") as f:
      f.writelines(kept)
    os.replace(path + ".tmp", path)
  return len(lines) - len(kept)


def read_metrics(workdir: str) -> list[dict]:
  """All records of a run's metrics.jsonl."""
  with open(os.path.join(workdir, METRICS_FILE), encoding="utf-8") as f:
    return [json.loads(line) for line in f if line.strip()]


class ProgressBar:
  """A tqdm bar over steps (main process only): step, ETA, loss terms, images/s."""

  KEYS = ("loss", "loss_sn", "loss_tf", "loss_mask", "images_per_s")

  def __init__(self, start: int, total: int, enabled: bool = True):
    self._bar = tqdm.tqdm(total=total, initial=start, unit="step", dynamic_ncols=True,
                          disable=not enabled)

  def update(self, steps: int = 1) -> None:
    self._bar.update(steps)

  def show(self, values: Mapping[str, float]) -> None:
    self._bar.set_postfix({k: f"{values[k]:.4g}" for k in self.KEYS if k in values}, refresh=False)

  def close(self) -> None:
    self._bar.close()
