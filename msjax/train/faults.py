"""What stops a run early: preemption signals, runs of non-finite steps, and
another job that holds the workdir.

SIGTERM / SIGINT only set a flag; the loop checks it at the next step
boundary, saves a checkpoint and returns normally (exit status 0), so a
scheduler's preemption costs at most one step. On several processes the flag
is OR-ed over all of them, so every process stops at the same step (an orbax
save is collective). A second signal is not caught: it acts as usual.

One job per workdir: `WorkdirLock` takes an advisory POSIX lock (fcntl) on
WORKDIR/train.lock and writes its host and pid there. The kernel releases it
when the holder exits however it exits (kill -9 included), so a lock file
left with a dead job's name in it is stale and simply taken over.
"""

from __future__ import annotations

import datetime
import fcntl
import os
import signal
import socket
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


class WorkdirBusy(RuntimeError):
  """Another training job holds the workdir's lock; the message names it."""


class WorkdirLock:
  """Context manager: the advisory lock of one training job on its workdir.

  POSIX (fcntl) locks belong to the process: data-loader worker processes do
  not inherit them, and they work on NFS. Within one process a second
  acquisition of the same workdir is refused as well.
  """

  FILE = "train.lock"
  _held: set[str] = set()  # workdirs locked by this process (POSIX locks do not see those)

  def __init__(self, workdir: str):
    self.path = os.path.join(os.path.abspath(workdir), self.FILE)
    self._fd: int | None = None

  def __enter__(self) -> "WorkdirLock":
    os.makedirs(os.path.dirname(self.path), exist_ok=True)
    if self.path in WorkdirLock._held:
      raise WorkdirBusy(f"{os.path.dirname(self.path)} is in use by another training run in this process")
    fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
      holder = _read_all(fd) or "unknown holder"
      os.close(fd)
      raise WorkdirBusy(f"{os.path.dirname(self.path)} is in use by another training job ({holder}); "
                        "wait for it to finish or pass another --workdir") from None
    previous = _read_all(fd)
    if previous:
      from absl import logging
      logging.warning("%s: stale lock of a job that ended without releasing it (%s): taken over",
                      self.path, previous)
    started = datetime.datetime.now().isoformat(timespec="seconds")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"host {socket.gethostname()} pid {os.getpid()} since {started}".encode(), 0)
    os.fsync(fd)
    self._fd = fd
    WorkdirLock._held.add(self.path)
    return self

  def __exit__(self, *exc) -> None:
    if self._fd is None:
      return
    os.ftruncate(self._fd, 0)  # an empty file: released cleanly, nothing stale
    fcntl.lockf(self._fd, fcntl.LOCK_UN)
    os.close(self._fd)
    self._fd = None
    WorkdirLock._held.discard(self.path)


def _read_all(fd: int) -> str:
  return os.pread(fd, 4096, 0).decode(errors="replace").strip()
