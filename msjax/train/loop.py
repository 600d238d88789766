"""The training loop: resume, step, log, validate, checkpoint, stop cleanly.

`train(config, workdir)` runs `config.total_steps` steps (counting those of a
checkpoint it resumes from). A workdir that holds a checkpoint is resumed
exactly: params, optimizer state, step, RNG and the data iterator's position.
If the latest step fails its integrity check (msjax/checkpoint.py), the run
warns and resumes from the newest intact one; the failed steps are moved to
WORKDIR/checkpoints_corrupt, not deleted. metrics.jsonl keeps each step once:
rows of steps that run again after a resume are dropped. One job per workdir
(faults.WorkdirLock, taken by process 0). The step's metrics are read one
step late, so the host never waits for the device except at log, validation
and checkpoint steps.
"""

from __future__ import annotations

import contextlib
import time

import jax
import numpy as np
from absl import logging

from msjax import checkpoint, parallel
from msjax.data import pipeline, transforms
from msjax.models import build_model
from msjax.train import faults
from msjax.train.metrics_log import MetricsWriter, ProgressBar
from msjax.train.optimizer import make_optimizer
from msjax.train.state import abstract_train_state, create_train_state, load_initial_params
from msjax.train.step import BATCH_KEYS, jit_train_step, make_loss_fn, train_step_fn
from msjax.train.validation import Validation

# Config entries a resumed run must share with the checkpoint: the data
# iterator's saved position means nothing for another stream.
RESUME_INVARIANTS = ("seed", "batch_size", "data")


class _LogWindow:
  """Sums of the per-step metrics between two log lines."""

  SUMMED = ("loss", "loss_sn", "loss_tf", "loss_mask", "grad_norm")

  def __init__(self):
    self.sums, self.good, self.steps, self.bad_samples = {}, 0, 0, 0
    self.started = None  # when the timed steps began
    self.timed_steps = 0
    self.last_index = -1  # the largest global example index this process has read

  def add(self, metrics: dict) -> None:
    self.steps += 1
    if metrics["finite"]:
      self.good += 1
      for key in self.SUMMED:
        if key in metrics:
          self.sums[key] = self.sums.get(key, 0.0) + float(metrics[key])

  def means(self) -> dict:
    return {k: v / self.good for k, v in self.sums.items()} if self.good else {}


def _check_resume_config(config, saved: dict, workdir: str) -> None:
  current = checkpoint.config_to_json(config)
  for key in RESUME_INVARIANTS:
    if current.get(key) != saved.get(key):
      raise ValueError(f"{workdir}: config.{key} differs from the checkpoint's ({saved.get(key)!r} there, "
                       f"{current.get(key)!r} now); resume with the same {key} or use a new workdir")


def _initial_state(config, workdir, checkpoints, data_iterator, model, optimizer, mesh, init_args):
  """(state, shardings, start step): the workdir's latest checkpoint, else a fresh (or init_from) state.

  Resuming restores straight into the abstract sharded state (nothing is
  initialized first) and moves the data iterator to the saved position.
  """
  model_config = config.model
  corrupt = []
  steps = sorted(checkpoints.all_steps(), reverse=True)
  if steps:
    abstract, shardings = abstract_train_state(model, model_config, optimizer, mesh, **init_args)
  for start in steps:
    try:
      saved = checkpoints.saved_config(start)
      _check_resume_config(config, saved, workdir)
      restored = checkpoints.restore(start, params=abstract.params, opt_state=abstract.opt_state,
                                     progress=abstract.progress(), data_iterator=data_iterator)
    except checkpoint.CorruptCheckpoint as error:
      logging.warning("cannot resume from step %d: %s", start, error)
      corrupt.append(start)
      continue
    if corrupt:
      moved_to = checkpoints.set_aside(corrupt)
      logging.warning("resuming from step %d, the newest intact checkpoint; corrupt steps %s moved to %s",
                      start, corrupt, moved_to)
    state = abstract.replace(params=restored["params"], opt_state=restored["opt_state"])
    logging.info("resumed %s at step %d", workdir, start)
    return state.replace_progress(restored["progress"]), shardings, start
  if corrupt:
    raise checkpoint.CorruptCheckpoint(
        f"{checkpoints.directory}: no intact checkpoint to resume from (steps {corrupt} failed their check, "
        "see the warnings above); move that directory away to start the run afresh")
  state, shardings = create_train_state(model, model_config, optimizer, mesh, **init_args)
  if config.get("init_from"):
    subtrees = config.get("init_params")
    subtrees = None if subtrees is None else tuple(subtrees)
    state = load_initial_params(state, shardings, config.init_from, subtrees)
  return state, shardings, 0


def _optimizer_config(config, total: int):
  """config.optimizer, with a warmup longer than the run clamped to a tenth of it
  (a short smoke run of a long config should just run; the log says so)."""
  optimizer_config = config.optimizer
  warmup = int(optimizer_config.get("warmup_steps", 0))
  if warmup < total:
    return optimizer_config
  clamped = total // 10
  logging.warning("optimizer.warmup_steps=%d is not shorter than total_steps=%d: warmup clamped to %d steps "
                  "for this run (set --config.optimizer.warmup_steps to choose)", warmup, total, clamped)
  optimizer_config = optimizer_config.copy_and_resolve_references()
  with optimizer_config.unlocked():
    optimizer_config.warmup_steps = clamped
  return optimizer_config


def train(config, workdir: str) -> dict:
  """Trains; returns dict(step=last step, stopped_by='total_steps' | 'stop_at_step' | signal name).

  Raises faults.WorkdirBusy at once when another job holds the workdir.
  """
  with _workdir_lock(workdir):
    return _train(config, workdir)


@contextlib.contextmanager
def _workdir_lock(workdir: str):
  """The workdir's lock, taken by process 0 only; every process learns whether it got it."""
  lock = faults.WorkdirLock(workdir) if parallel.is_main_process() else contextlib.nullcontext()
  error = None
  try:
    lock.__enter__()
  except faults.WorkdirBusy as e:
    error = e
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    if np.any(multihost_utils.process_allgather(np.int32(error is not None))) and error is None:
      error = faults.WorkdirBusy(f"{workdir} is in use by another training job (see process 0's log)")
  if error is not None:
    raise error
  try:
    yield
  finally:
    lock.__exit__(None, None, None)


def _train(config, workdir: str) -> dict:
  mesh_config = config.get("mesh") or {}
  mesh = parallel.make_mesh(mesh_config.get("data", -1), mesh_config.get("fsdp", 1))
  parallel.check_batch_size(config.batch_size, mesh)
  main = parallel.is_main_process()
  model_config = config.model
  model = build_model(model_config, devices=mesh.devices.flat)
  loss_config = config.get("loss") or {}
  total = int(config.total_steps)
  optimizer, schedules = make_optimizer(_optimizer_config(config, total), total)
  accumulate = max(int(config.optimizer.get("accumulate_steps", 1)), 1)
  init_args = dict(seed=int(config.seed), image_size=transforms.crop_shape(config.data.crop_size),
                   min_size_to_shard=int(mesh_config.get("min_size_to_shard", 0)))

  eval_config = config.get("eval") or {}
  best_metric = eval_config.get("best_metric") if config.get("eval_every") else None
  checkpoints = checkpoint.TrainCheckpoints(
      workdir, keep=int(config.get("keep", 3)), best_metric=best_metric and f"val/{best_metric}",
      best_mode=eval_config.get("best_mode", "min"), async_save=bool(config.get("async_checkpoints", True)))
  data_iterator = pipeline.make_train_iterator(config)

  state, shardings, start = _initial_state(config, workdir, checkpoints, data_iterator, model, optimizer, mesh,
                                           init_args)
  train_step = jit_train_step(train_step_fn(make_loss_fn(model, model_config, loss_config), optimizer),
                              mesh, shardings)
  eval_every = int(config.get("eval_every") or 0)
  validation = (Validation(eval_config, model, model_config, loss_config, mesh, shardings.params)
                if eval_every else None)
  log_every = max(int(config.get("log_every", 50)), 1)
  checkpoint_every = int(config.get("checkpoint_every", 1000))
  bad_limit = int(config.get("max_consecutive_bad_steps", 20))
  writer = MetricsWriter(workdir, enabled=main, start_step=start)
  bar = ProgressBar(start, total, enabled=main)
  window = _LogWindow()

  def save(step, metrics=None):
    checkpoints.save(step, params=state.params, opt_state=state.opt_state, progress=state.progress(),
                     data_iterator=data_iterator, config=config, model_config=model_config, metrics=metrics)

  def record(step, device_metrics):
    metrics = jax.device_get(device_metrics)
    window.add(metrics)
    if window.started is None:  # the run's first step includes compilation: time from its end
      window.started = time.perf_counter()
    else:
      window.timed_steps += 1
    try:
      faults.check_bad_steps(int(metrics["consecutive_bad"]), int(metrics["bad_steps"]), step, bad_limit)
    except faults.TooManyBadSteps:
      log(step, metrics)
      # Bad steps left params untouched: this is the last good state, saved
      # under the step it has reached (`step` may be one behind).
      save(int(jax.device_get(state.step)))
      checkpoints.close()
      writer.close()
      raise
    return metrics

  def log(step, metrics):
    nonlocal window
    elapsed = time.perf_counter() - (window.started or time.perf_counter())
    updates = max(step - 1 - int(metrics["bad_steps"]), 0) // accumulate  # of the last step logged
    values = dict(window.means(), lr=float(schedules["encoder"](updates)),
                  lr_head=float(schedules["head"](updates)), skipped_steps=int(metrics["bad_steps"]),
                  bad_samples=window.bad_samples, last_example_index=window.last_index)
    if window.timed_steps and elapsed > 0:
      values["images_per_s"] = window.timed_steps * int(config.batch_size) / elapsed
      values["steps_per_s"] = window.timed_steps / elapsed
    writer.write(step, values)
    bar.show(values)
    window = _LogWindow()
    window.started = time.perf_counter()

  # stop_at_step ends this job early (chained jobs under a time limit); the
  # schedule still runs over total_steps.
  stop_at = min(total, int(config.get("stop_at_step") or total))
  stopped_by = "total_steps" if stop_at == total else "stop_at_step"
  pending = None  # (step, metrics still on device)
  step = start
  with faults.PreemptionSignal() as preemption:
    while step < stop_at:
      local = next(data_iterator)
      window.bad_samples += int(np.sum(local["bad_samples"]))
      window.last_index = int(np.max(local["index"]))
      state, device_metrics = train_step(state, parallel.global_batch({k: local[k] for k in BATCH_KEYS}, mesh))
      step += 1
      if pending is not None:
        record(*pending)
      pending = (step, device_metrics)
      bar.update()
      last = step == stop_at
      eval_now = validation is not None and (step % eval_every == 0 or step == total)
      if step % log_every == 0 or last or eval_now:
        metrics = record(*pending)
        pending = None
        log(step, metrics)
      val_metrics = None
      if eval_now:
        val_metrics = validation(state.params)
        writer.write(step, val_metrics)
        logging.info("step %d validation: %s", step, val_metrics)
      stop = preemption.requested()
      if stop or eval_now or last or step % checkpoint_every == 0:
        save(step, val_metrics)
      if eval_now:
        window.started = time.perf_counter()  # validation is not training time
      if stop:
        stopped_by = preemption.signal_name or "signal"
        logging.warning("%s at step %d: checkpoint saved, stopping", stopped_by, step)
        break
  if pending is not None:
    record(*pending)
  bar.close()
  writer.close()
  checkpoints.close()
  return dict(step=step, stopped_by=stopped_by)
