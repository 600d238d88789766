"""What stops a run early: preemption signals and runs of non-finite steps.

SIGTERM / SIGINT only set a flag; the loop checks it at the next step
boundary, saves a checkpoint and returns normally (exit status 0), so a
scheduler's preemption costs at most one step. On several processes the flag
is OR-ed over all of them, so every process stops at the same step (an orbax
save is collective). A second signal is not caught: it acts as usual.
"""

from __future__ import annotations

import os
import signal
import threading

import jax
import numpy as np


class TooManyBadSteps(RuntimeError):
  """More consecutive non-finite steps than the config allows."""


class PreemptionSignal:
  """Context manager: catches SIGTERM and SIGINT for its duration."""

  SIGNALS = (signal.SIGTERM, signal.SIGINT)

  def __init__(self):
    self._caught: int | None = None
    self._previous = {}

  def __enter__(self) -> "PreemptionSignal":
    # Signal handlers can only be installed from the main thread; elsewhere (a
    # notebook worker thread) preemption is simply not caught.
    if threading.current_thread() is threading.main_thread():
      for sig in self.SIGNALS:
        self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)
    self._previous.clear()

  def _handle(self, signum, frame) -> None:
    del frame
    if self._caught is not None:
      # A second signal: the user does not want to wait for the step boundary.
      signal.signal(signum, self._previous.get(signum) or signal.SIG_DFL)
      os.kill(os.getpid(), signum)
      return
    self._caught = signum

  @property
  def signal_name(self) -> str | None:
    return None if self._caught is None else signal.Signals(self._caught).name

  def requested(self) -> bool:
    """Whether any process caught a signal; a collective call when there are several processes."""
    local = self._caught is not None
    if jax.process_count() == 1:
      return local
    from jax.experimental import multihost_utils
    return bool(np.any(multihost_utils.process_allgather(np.int32(local))))


def check_bad_steps(consecutive_bad: int, bad_steps: int, step: int, limit: int) -> None:
  """Raises TooManyBadSteps once more than `limit` steps in a row were skipped."""
  if consecutive_bad > limit:
    raise TooManyBadSteps(
        f"step {step}: {consecutive_bad} consecutive steps had a non-finite loss or gradient "
        f"(max_consecutive_bad_steps={limit}, {bad_steps} skipped in total); the last good state "
        "is saved in the workdir. Check the data (metrics.jsonl bad_samples) or lower the learning rate.")
