"""Helpers of the training tests: train.py in subprocesses on a tiny config, parameter comparison.

A subprocess per run: each sets its own fake CPU device count, and a real
process boundary is what resuming and preemption are about. The runs share
the tests' persistent compilation cache (tests/conftest.py), and compile at
the tests' optimization level (LLVM's off: FAST_COMPILE), so a tiny model
compiles in seconds.
"""

import os
import re
import signal
import subprocess
import sys
import textwrap

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = os.path.join(REPO, "train.py")
# LLVM's optimizations of XLA:CPU's programs, off: they multiply the compile
# time of programs that tests run once on tiny inputs. XLA's own (HLO) passes
# still run, so a test compiles the program a user runs, its machine code
# less optimized. tests/conftest.py sets it for every test process.
FAST_COMPILE = "--xla_backend_optimization_level=0"

TINY_CONFIG = textwrap.dedent("""
    import ml_collections
    from ml_collections.config_dict import placeholder

    from msjax.models import tiny_config


    def get_config():
      config = ml_collections.ConfigDict()
      config.seed = 0
      config.total_steps = 10_000
      config.stop_at_step = placeholder(int)
      config.batch_size = 8
      config.log_every = 1
      config.checkpoint_every = 1_000
      config.eval_every = 0
      config.keep = 2
      config.max_consecutive_bad_steps = 3
      config.async_checkpoints = True
      config.init_from = placeholder(str)
      config.init_params = placeholder(tuple)
      config.mesh = dict(data=-1, fsdp=1, min_size_to_shard=512)
      config.model = tiny_config()
      config.loss = dict()
      scenes = dict(split="train", size=(42, 56), num_samples=64, scene="mixed")
      config.data = dict(sources=[dict(name="synthetic", weight=1.0, kwargs=scenes)], crop_size=(28, 28),
                         worker_count=0, prefetch=2)
      config.optimizer = dict(lr=1e-3, head_lr_multiplier=10.0, weight_decay=0.01, grad_clip_norm=1.0)
      config.eval = dict()
      return config
""")


def write_tiny_config(directory) -> str:
  path = os.path.join(str(directory), "tiny_train_config.py")
  with open(path, "w") as f:
    f.write(TINY_CONFIG)
  return path


# The tests' persistent compilation cache (tests/conftest.py) keeps every
# program, keyed without custom_partitioning's Python object id: jax's names.
CACHE_OPTIONS = dict(jax_persistent_cache_min_compile_time_secs=0, jax_persistent_cache_min_entry_size_bytes=0,
                     jax_remove_custom_partitioning_ptr_from_cache_key=True)


def cache_environment(cache_dir) -> dict:
  """The variables that give a process the tests' persistent compilation cache
  in `cache_dir`, with CACHE_OPTIONS."""
  return dict({name.upper(): str(int(value)) for name, value in CACHE_OPTIONS.items()},
              JAX_COMPILATION_CACHE_DIR=str(cache_dir))


def xla_flags(devices: int) -> str:
  """XLA_FLAGS of a test's subprocess: `devices` fake CPU devices, at the
  optimization level of this process's XLA_FLAGS (FAST_COMPILE where they name none)."""
  level = re.search(r"--xla_backend_optimization_level=\S+", os.environ.get("XLA_FLAGS", ""))
  return f"--xla_force_host_platform_device_count={devices} {level.group(0) if level else FAST_COMPILE}"


def environment(devices: int, cache_dir) -> dict:
  """A test subprocess's environment: `devices` CPU devices, the tests'
  compilation cache in `cache_dir`."""
  return dict(os.environ, **cache_environment(cache_dir), JAX_PLATFORMS="cpu", HF_HUB_OFFLINE="1",
              XLA_FLAGS=xla_flags(devices))


def command(config_path, workdir, *overrides) -> list:
  return [sys.executable, TRAIN, f"--config={config_path}", f"--workdir={workdir}", *overrides]


def start(config_path, workdir, *overrides, devices=1, cache_dir, log_path=None) -> subprocess.Popen:
  """A train.py process; its output goes to `log_path` (default WORKDIR.log)."""
  log_path = log_path or f"{workdir}.log"
  log = open(log_path, "w")
  return subprocess.Popen(command(config_path, workdir, *overrides), cwd=REPO,
                          env=environment(devices, cache_dir), stdout=log, stderr=subprocess.STDOUT)


def run(config_path, workdir, *overrides, devices=1, cache_dir, timeout=600) -> tuple[int, str]:
  """Runs train.py to the end: (exit status, its output)."""
  log_path = f"{workdir}.log"
  process = start(config_path, workdir, *overrides, devices=devices, cache_dir=cache_dir, log_path=log_path)
  try:
    process.wait(timeout=timeout)
  except subprocess.TimeoutExpired:
    process.send_signal(signal.SIGKILL)
    process.wait()
  with open(log_path) as f:
    return process.returncode, f.read()


def output_tail(text: str, lines: int = 30) -> str:
  return "\n".join(text.splitlines()[-lines:])


def assert_params_close(got: dict, want: dict):
  """1e-5 relative over the whole parameter vector (2-norm), 1e-3 per tensor.

  Per tensor, float32 rounding of another reduction order is amplified by
  Adam, whose early updates are lr * m / sqrt(v): a zero-initialized leaf
  (the anchor projections) *is* two such updates, and where m nearly cancels
  its relative error reaches 1e-5. A sharding bug gives errors of order 1.
  """
  assert sorted(got) == sorted(want) and want
  diff = np.sqrt(sum(np.sum((got[k].astype(np.float64) - want[k]) ** 2) for k in want))
  norm = np.sqrt(sum(np.sum(want[k].astype(np.float64) ** 2) for k in want))
  assert diff <= 1e-5 * norm, (diff, norm)
  for key in want:
    assert np.linalg.norm(got[key] - want[key]) <= 1e-3 * np.linalg.norm(want[key]), key


def random_batch(seed: int, size: int = 8, side: int = 28, nan: bool = False) -> dict:
  """A global training batch: images, depths with a sky band, a valid mask and
  example indices `seed * size + [0, size)`. Images are float32 in [0, 255]
  (normalize_images takes them as it takes uint8), so `nan` puts one NaN pixel
  in example 2 without another compilation."""
  rng = np.random.default_rng(seed)
  depth = rng.uniform(0.3, 150.0, (size, side, side)).astype(np.float32)
  depth[:, :4] = np.inf  # sky
  valid = rng.uniform(size=(size, side, side)) > 0.1
  image = rng.integers(0, 256, (size, side, side, 3)).astype(np.float32)
  if nan:
    image[2, 3, 4, 1] = np.nan
  return dict(image=image, depth=depth, valid=valid, index=np.arange(seed * size, seed * size + size))
