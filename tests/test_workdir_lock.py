"""One job per workdir, and metrics.jsonl with each step once after a resume:
the lock refuses a second holder and names the first, a dead holder's lock is
taken over, two train.py on one workdir leave the first run intact, and a
resume from an earlier (intact) step rewrites the steps after it once."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import training_run
from msjax import checkpoint
from msjax.train import faults
from msjax.train.metrics_log import MetricsWriter, read_metrics

HOLD = textwrap.dedent("""
    import sys, time
    from msjax.train import faults
    with faults.WorkdirLock(sys.argv[1]):
      print("held", flush=True)
      time.sleep(float(sys.argv[2]))
""")


def _holder(workdir, seconds):
  process = subprocess.Popen([sys.executable, "-c", HOLD, str(workdir), str(seconds)], stdout=subprocess.PIPE,
                             text=True)
  assert process.stdout.readline().strip() == "held"
  return process


def test_a_second_holder_is_refused_with_the_first_ones_host_and_pid(tmp_path):
  holder = _holder(tmp_path, 60)
  try:
    with pytest.raises(faults.WorkdirBusy, match=rf"{tmp_path} is in use by another training job "
                                                 rf"\(host \S+ pid {holder.pid} since "):
      with faults.WorkdirLock(tmp_path):
        pass
  finally:
    holder.kill()
    holder.wait()


def test_the_lock_of_a_killed_job_is_stale_and_taken_over(tmp_path, caplog):
  holder = _holder(tmp_path, 60)
  holder.send_signal(signal.SIGKILL)
  holder.wait()
  assert f"pid {holder.pid}" in (tmp_path / "train.lock").read_text()  # it never cleaned up
  with faults.WorkdirLock(tmp_path):
    assert f"pid {os.getpid()}" in (tmp_path / "train.lock").read_text()
    with pytest.raises(faults.WorkdirBusy, match="in this process"):
      with faults.WorkdirLock(tmp_path):
        pass
  assert any("stale lock" in r.getMessage() and f"pid {holder.pid}" in r.getMessage() for r in caplog.records)
  assert (tmp_path / "train.lock").read_text() == ""  # released cleanly
  with faults.WorkdirLock(tmp_path):  # and free again
    pass


def test_metrics_rows_past_the_resumed_step_are_dropped(tmp_path):
  writer = MetricsWriter(str(tmp_path))
  for step in (1, 2, 3, 4, 5):
    writer.write(step, {"loss": float(step)})
  writer.close()
  with open(tmp_path / "metrics.jsonl", "a") as f:
    f.write('{"step": 6, "lo')  # a job killed in the middle of a line
  writer = MetricsWriter(str(tmp_path), start_step=3)
  writer.write(4, {"loss": 40.0})
  writer.close()
  rows = read_metrics(str(tmp_path))
  assert [r["step"] for r in rows] == [1, 2, 3, 4]
  assert rows[-1]["loss"] == 40.0 and rows[2]["loss"] == 3.0


@pytest.mark.slow
def test_a_second_train_py_on_a_workdir_refuses_and_the_first_finishes(tmp_path, cache_dir):
  config = training_run.write_tiny_config(tmp_path)
  workdir = tmp_path / "run"
  first = training_run.start(config, workdir, "--config.stop_at_step=2", "--config.checkpoint_every=1",
                             cache_dir=cache_dir, log_path=tmp_path / "first.log")
  try:
    deadline = time.time() + 300
    while not (workdir / "train.lock").exists() or not (workdir / "train.lock").read_text():
      assert first.poll() is None and time.time() < deadline, open(tmp_path / "first.log").read()[-3000:]
      time.sleep(0.5)
    rc, out = training_run.run(config, workdir, "--config.stop_at_step=2", cache_dir=cache_dir, timeout=300)
    assert rc == 1, training_run.output_tail(out)
    assert "Traceback" not in out
    assert f"{workdir} is in use by another training job (host" in out and f"pid {first.pid}" in out
    assert first.wait(timeout=900) == 0, training_run.output_tail(open(tmp_path / "first.log").read())
  finally:
    if first.poll() is None:
      first.kill()
  assert sorted(os.listdir(workdir / "checkpoints")) == ["1", "2"]
  params, _ = checkpoint.load_model(workdir)  # checked against its checksums
  assert [r["step"] for r in read_metrics(str(workdir))] == [1, 2]


@pytest.mark.slow
def test_resume_past_a_corrupt_step_falls_back_and_logs_each_step_once(tmp_path, cache_dir):
  # A config that declares no stop_at_step: train.py declares it for every config.
  config = tmp_path / "undeclared_stop.py"
  config.write_text(training_run.TINY_CONFIG.replace("  config.stop_at_step = placeholder(int)\n", ""))
  assert "stop_at_step" not in config.read_text()
  workdir = tmp_path / "run"
  rc, out = training_run.run(config, workdir, "--config.stop_at_step=3", "--config.checkpoint_every=1",
                             "--config.keep=3", cache_dir=cache_dir)
  assert rc == 0, training_run.output_tail(out)
  # The latest step's parameters damaged on disk, as a failing disk or an interrupted copy leaves them.
  data = workdir / "checkpoints" / "3" / "params" / "ocdbt.process_0" / "d"
  largest = max(data.iterdir(), key=lambda p: p.stat().st_size)
  raw = bytearray(largest.read_bytes())
  raw[len(raw) // 2: len(raw) // 2 + 64] = bytes(b ^ 0xFF for b in raw[len(raw) // 2: len(raw) // 2 + 64])
  largest.write_bytes(bytes(raw))
  rc, out = training_run.run(config, workdir, "--config.stop_at_step=4", "--config.checkpoint_every=1",
                             "--config.keep=3", cache_dir=cache_dir)
  assert rc == 0, training_run.output_tail(out)
  assert "cannot resume from step 3" in out and "checkpoints/3/params: array" in out
  assert "resuming from step 2, the newest intact checkpoint" in out
  assert sorted(os.listdir(workdir / "checkpoints_corrupt")) == ["3"]  # set aside, not deleted
  assert sorted(int(s) for s in os.listdir(workdir / "checkpoints") if s.isdigit()) == [2, 3, 4]
  steps = [r["step"] for r in read_metrics(str(workdir)) if "loss" in r]
  assert steps == [1, 2, 3, 4]
  with open(workdir / "metrics.jsonl") as f:
    assert all(json.loads(line) for line in f)
