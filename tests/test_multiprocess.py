"""Two processes x 4 CPU devices (gloo collectives) train exactly as one process x 8 devices.

Both runs are train.py on the same tiny config and a (data=4, fsdp=2) mesh;
in the two-process run each process reads its own half of every batch from
the data pipeline, and jax.distributed is started from --coordinator,
--num_processes and --process_id.
"""

import json
import os
import socket

import jax
import numpy as np
import pytest

import training_run
from msjax import checkpoint

MESH = ("--config.mesh.data=4", "--config.mesh.fsdp=2", "--config.stop_at_step=2")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _metrics(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, cache_dir):
  root = tmp_path_factory.mktemp("multiprocess")
  config = training_run.write_tiny_config(root)
  one, two = root / "one_process", root / "two_processes"
  coordinator = f"--coordinator=localhost:{_free_port()}"
  # All three processes at once: the two halves must meet at their collectives anyway.
  processes = [training_run.start(config, one, *MESH, devices=8, cache_dir=cache_dir)]
  # The two halves are given the cache and must turn it off themselves
  # (parallel.no_persistent_cache_across_cpu_processes): a rerun on a filled
  # cache timed out in gloo's rendezvous before they did.
  processes += [
      training_run.start(config, two, *MESH, coordinator, "--num_processes=2", f"--process_id={i}",
                         devices=4, cache_dir=cache_dir, log_path=f"{two}.{i}.log")
      for i in range(2)
  ]
  codes = [p.wait(timeout=900) for p in processes]
  logs = [open(path).read() for path in (f"{one}.log", f"{two}.0.log", f"{two}.1.log")]
  for code, log in zip(codes, logs):
    assert code == 0, training_run.output_tail(log)
  turned_off = [log.count("persistent compilation cache") for log in logs]
  assert turned_off == [0, 1, 1], turned_off
  return one, two


def test_two_processes_match_one_process(runs):
  one, two = runs
  params_one, _ = checkpoint.load_model(one)
  params_two, _ = checkpoint.load_model(two)
  def flat(tree):
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}

  # gloo sums in another order than one process does.
  training_run.assert_params_close(flat(params_two), flat(params_one))
  log_one, log_two = _metrics(one), _metrics(two)
  assert [r["step"] for r in log_one] == [r["step"] for r in log_two] == [1, 2]
  for a, b in zip(log_one, log_two):
    for key in ("loss", "loss_sn", "loss_tf", "loss_mask", "grad_norm"):
      np.testing.assert_allclose(b[key], a[key], rtol=1e-5, err_msg=key)


def test_each_process_saved_its_own_data_position(runs):
  _, two = runs
  data = two / "checkpoints" / "2" / "data"
  states = sorted(name for name in os.listdir(data) if name.endswith(".json"))
  assert states == ["process_0-of-2.json", "process_1-of-2.json"]
