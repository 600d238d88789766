"""Shared test set-up: the `slow` marker and the fixtures several files use.

`make test` runs every test (CI's command); `make test-fast` runs
`-m "not slow"`. A test is slow when it starts processes (train.py, eval.py
or CLI runs, multi-process training, SIGTERM and kill), compares whole models
with PyTorch or transformers, checks gradients through whole models, compiles
the CPU kernels' C++, or repeats a whole-model check that the fast tier
already makes once: at more grids, dtypes, remat policies or implementations,
other corruptions of a checkpoint, other configs of a family (the longest
calls of `pytest --durations`). So the fast tier still compiles the tiny
model's forward (both implementations, float32 and bfloat16), one train step,
a predictor and an export, and Flax's init of the leaves whose initial values
it checks.
A file may mark its own tests with `@pytest.mark.slow`;
files that do not are marked here, by file and test name, in `SLOW`.

Every test process, and every train.py / eval.py process a test starts, shares
one persistent XLA compilation cache, JAX_CACHE: a program that several
processes compile (the tiny train step of each train.py run) is compiled by
the first, and a rerun compiles only the programs that changed (reading a
program back is several times faster than compiling it; the measured times
are in docs/BENCHMARKS.md). A clean clone starts empty; a folder
grown past CACHE_MAX_BYTES is emptied when a run starts. MSJAX_TEST_JAX_CACHE
names another folder; an empty value turns the cache off (each run's train.py
processes then share a temporary one). The cache keys leave out the Python
object id that jax's custom_partitioning puts in each sharded program
(`jax_remove_custom_partitioning_ptr_from_cache_key`; in the processes tests
start too: training_run.cache_environment), so a multi-device program with
the CPU kernels is read back like any other; msjax/kernels/batched.py names
each kernel in its custom call instead. It is set for tests only: the flag
is global to a process, and a user's own custom_partitioning ops may have
nothing else that tells them apart.

Every test process compiles with training_run.FAST_COMPILE (LLVM's
optimizations off; the HLO is the same) unless XLA_FLAGS already sets the
optimization level. It goes into os.environ before jax starts its backend, so
the processes a test starts inherit it; those that set XLA_FLAGS of their own
take the same level from training_run.xla_flags.
"""

import os
import shutil

import jax
import pytest

import training_run

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {training_run.FAST_COMPILE}".strip()

# A jitted function that closes over arrays bakes them into its program as
# constants: closed-over model parameters make a program of tens or hundreds
# of MB to lower, compile, hash and write to the cache. Tests (and msjax) pass
# them as arguments; a program capturing more than this fails its test
# (pytest_configure turns jax's warning into an error). The reference form's
# resizes are NumPy interpolation matrices by design, a few MB at 518 pixels.
CAPTURED_CONSTANTS_MAX_BYTES = 16 << 20
jax.config.update("jax_captured_constants_warn_bytes", CAPTURED_CONSTANTS_MAX_BYTES)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JAX_CACHE = os.environ.get("MSJAX_TEST_JAX_CACHE", os.path.join(REPO, ".cache", "jax"))
# jax's own eviction (jax_compilation_cache_max_size) rescans the folder at each
# write, which costs more than it saves at thousands of small programs.
CACHE_MAX_BYTES = 4 << 30

# File name -> test-name substrings that mark a test slow ("" marks the whole file).
SLOW = {
    "test_multiprocess.py": ("",),
    "test_faults.py": ("",),
    "test_resume.py": ("",),
    "test_demo.py": ("",),
    "test_convert_cli.py": ("",),
    "test_dav2_parity.py": ("",),
    "test_torch_model.py": ("matches_msjax", "auto_heads"),
    "test_convert_dav2.py": ("metric_solver_from_dav2",),
    "test_anchor_term.py": ("head_equals",),
    "test_cpu_kernels.py": ("build", "built_once", "compiler", "another_cpu", "reach_every_kernel"),
    "test_sharding.py": ("every_mesh", "device_count", "auto_axes"),
    "test_configs.py": ("runlocal",),
    "test_reference_without_kernels.py": ("",),
    "test_eval.py": ("eval_py", "protocol_rule", "sweep_scores"),
    "test_vit.py": ("remat",),
    "test_train_step.py": ("validation_fuses", "[ablation:variant=", "[finetune:datasets="),
    # The fast tier keeps the tiny model's parity at one grid (42x56), forward only.
    "test_impl_parity.py": ("outputs_agree[size0]", "outputs_agree[size2]", "film_agrees", "gradients_agree"),
    "test_models.py": ("film_starts_as_add", "[bfloat16_matmuls]", "[remat]", "[remat_dots_reference]",
                       "[bfloat16_reference]", "[reference]", "[anchor_dim]"),
    "test_inference.py": ("flip_tta", "batched_by_size", "round_the_encoder_matmuls"),
    "test_losses.py": ("one_head_loss_kind",),
    "test_integrity.py": ("[metadata]", "[truncated]"),
    "test_output_layers.py": ("[shape1-", "[shape2-", "[shape3-", "[shape4-", "bfloat16_follows"),
    "test_attention_reference.py": ("a_model_with_blocked",),
    "test_layer_norm.py": ("rounded_matmuls",),
    "test_large_inputs.py": ("row_bands_of_a_one_head", "[auto-False]"),
    "test_predict_cli.py": ("matmul_dtype_flag", "intrinsics"),
    "test_one_line_errors.py": ("anchor_auto_in_capitals",),
    "test_conv.py": ("transpose[4]",),
    "test_torch_export.py": ("[one_head-pth]",),
}


def pytest_configure(config):
  config.addinivalue_line("markers", "slow: left out by `make test-fast` (see tests/conftest.py)")
  config.addinivalue_line("filterwarnings", "error:A large amount of constants were captured:UserWarning")
  if not JAX_CACHE:
    return
  if not hasattr(config, "workerinput") and _folder_bytes(JAX_CACHE) > CACHE_MAX_BYTES:
    shutil.rmtree(JAX_CACHE)  # before any xdist worker starts
  jax.config.update("jax_compilation_cache_dir", JAX_CACHE)
  for name, value in training_run.CACHE_OPTIONS.items():
    jax.config.update(name, value)


def _folder_bytes(path: str) -> int:
  if not os.path.isdir(path):
    return 0
  with os.scandir(path) as entries:
    return sum(entry.stat().st_size for entry in entries if entry.is_file())


def is_slow(file_name: str, test_name: str) -> bool:
  return any(part in test_name for part in SLOW.get(file_name, ()))


def pytest_collection_modifyitems(config, items):
  for item in items:
    if is_slow(item.path.name, item.name):
      item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
  """The persistent JAX compilation cache of the train.py / eval.py processes tests start."""
  return JAX_CACHE or tmp_path_factory.getbasetemp() / "jax_compilation_cache"
