"""Train-step speed: msjax's Metric-Solver ViT-S step against the same network in PyTorch.

msjax: `msjax.train.step` as train.py runs it (uint8 images normalized inside
the step, one anchor per example, Metric-Solver loss, AdamW with 10x heads,
non-finite check), jitted on a one-device mesh, float32.
PyTorch: transformers' Depth Anything V2-S (DINOv2 ViT-S + DPT head) plus a
second DPT neck and head for the far branch, sigmoid outputs, MSE losses,
AdamW; float32, eager.

Both are timed in one process, alternating step by step so both see the same
machine load; the medians are reported. Peak memory (RSS) is measured in a
separate process per framework, so neither counts the other's buffers.

  python bench/train_step.py [--size 518] [--batch 2] [--rounds 6] [--remat]
                             [--matmul-dtype bfloat16] [--with-reference] [--out bench/train_step.json]

`msjax` runs the model config's default `impl="auto"` (msjax's CPU form on a
CPU); `--with-reference` adds `msjax_reference`, the stock-Flax model TPUs and
GPUs run, timed on the CPU beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np


def _batch(size: int, batch: int) -> dict:
  rng = np.random.default_rng(0)
  return dict(image=rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
              depth=rng.uniform(0.5, 100.0, (batch, size, size)).astype(np.float32),
              valid=np.ones((batch, size, size), bool), index=np.arange(batch))


def msjax_step(size: int, batch: int, remat: bool = False, matmul_dtype: str = "float32", **model_overrides):
  """A zero-argument function that runs one msjax train step to completion."""
  import jax

  train_step, state, global_batch = msjax_program(size, batch, remat, matmul_dtype, **model_overrides)
  holder = {"state": state}

  def run():
    holder["state"], metrics = train_step(holder["state"], global_batch)
    jax.block_until_ready(metrics["loss"])

  return run


def msjax_program(size: int, batch: int, remat: bool = False, matmul_dtype: str = "float32", **model_overrides):
  """(the jitted train step, a train state, a global batch) of msjax's step;
  `model_overrides`: model config keys (bench/ab_setting.py's settings)."""
  import jax
  import ml_collections

  from msjax import models, parallel
  from msjax.train import optimizer as optimizer_lib
  from msjax.train import state as state_lib
  from msjax.train import step as step_lib

  model_config = models.model_config("metric_solver", "vits", remat_policy="full" if remat else "none",
                                     matmul_dtype=matmul_dtype, **model_overrides)
  model = models.build_model(model_config)
  optimizer, _ = optimizer_lib.make_optimizer(
      ml_collections.ConfigDict(dict(lr=5e-6, head_lr_multiplier=10.0, weight_decay=0.01)), total_steps=1000)
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  state, shardings = state_lib.create_train_state(model, model_config, optimizer, mesh, seed=0,
                                                  image_size=(size, size))
  train_step = step_lib.jit_train_step(
      step_lib.train_step_fn(step_lib.make_loss_fn(model, model_config, {}), optimizer), mesh, shardings)
  return train_step, state, parallel.global_batch(_batch(size, batch), mesh)


def torch_step(size: int, batch: int, remat: bool = False):
  """A zero-argument function that runs one PyTorch train step of the same network."""
  import copy

  import torch
  from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

  del remat  # msjax only: the PyTorch side always keeps its activations
  torch.set_num_threads(os.cpu_count())
  torch.manual_seed(0)
  backbone = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, image_size=518,
                          patch_size=14, out_indices=[3, 6, 9, 12], apply_layernorm=True,
                          reshape_hidden_states=False)
  config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=384,
                               neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
                               depth_estimation_type="metric", max_depth=1)
  near = DepthAnythingForDepthEstimation(config)
  far_neck, far_head = copy.deepcopy(near.neck), copy.deepcopy(near.head)
  modules = torch.nn.ModuleList([near, far_neck, far_head]).train()
  heads = [p for n, p in modules.named_parameters() if not n.startswith("0.backbone")]
  optimizer = torch.optim.AdamW([{"params": list(near.backbone.parameters()), "lr": 5e-6},
                                 {"params": heads, "lr": 5e-5}], weight_decay=0.01)
  host = _batch(size, batch)
  mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
  std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
  images = (torch.from_numpy(host["image"]).permute(0, 3, 1, 2).float() / 255 - mean) / std
  target = torch.from_numpy(host["depth"]) / 100.0
  patches = (size // 14, size // 14)

  def run():
    optimizer.zero_grad(set_to_none=True)
    features = near.backbone.forward_with_filtered_kwargs(images).feature_maps
    near_depth = near.head(near.neck(features, *patches), *patches)  # sigmoid * max_depth(1)
    far_depth = far_head(far_neck(features, *patches), *patches)
    loss = torch.nn.functional.mse_loss(near_depth, target) + torch.nn.functional.mse_loss(far_depth, target)
    loss.backward()
    optimizer.step()

  return run


def msjax_reference_step(size: int, batch: int, remat: bool = False, matmul_dtype: str = "float32"):
  """msjax_step with impl="reference": the stock-Flax model TPUs and GPUs run, on the CPU."""
  return msjax_step(size, batch, remat, matmul_dtype, impl="reference")


BUILDERS = {"msjax": msjax_step, "torch": torch_step, "msjax_reference": msjax_reference_step}


def peak_rss_mb() -> float:
  """This process's peak resident memory, MiB.

  VmHWM, not getrusage's ru_maxrss: a child started by fork + exec inherits the
  parent's ru_maxrss, while VmHWM belongs to its own address space.
  """
  with open("/proc/self/status") as f:
    for line in f:
      if line.startswith("VmHWM:"):
        return int(line.split()[1]) / 1024  # kB
  raise RuntimeError("/proc/self/status has no VmHWM (peak memory is measured on Linux only)")


def msjax_only(framework: str, args) -> dict:
  return dict(matmul_dtype=args.matmul_dtype) if framework.startswith("msjax") else {}


def _memory_process(framework: str, size: int, batch: int, remat: bool, **kwargs) -> subprocess.Popen:
  """A fresh process that builds the framework's step, runs it twice and
  prints its peak RSS (MiB)."""
  here = os.path.dirname(os.path.abspath(__file__))
  code = (f"import sys; sys.path.insert(0, {here!r}); import train_step as b; "
          f"run = b.BUILDERS[{framework!r}]({size}, {batch}, {remat}, **{kwargs!r}); run(); run(); "
          f"print(b.peak_rss_mb())")
  return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def measure_memory(frameworks, size: int, batch: int, remat: bool, kwargs_of) -> dict[str, float]:
  """Peak RSS (MiB) of each framework's step, each in a fresh process. The
  processes run side by side (a process's peak RSS does not depend on what
  else runs): ~1 minute less of `make bench` than one after another."""
  processes = {name: _memory_process(name, size, batch, remat, **kwargs_of(name)) for name in frameworks}
  peaks = {}
  for name, process in processes.items():
    out, err = process.communicate()
    if process.returncode != 0:
      raise RuntimeError(f"the {name} memory process failed (exit {process.returncode}): {err[-2000:]}")
    peaks[name] = float(out.strip().splitlines()[-1])
  return peaks


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--rounds", type=int, default=6, help="timed steps per framework")
  parser.add_argument("--remat", action="store_true", help="msjax: rematerialize each ViT block")
  parser.add_argument("--matmul-dtype", default="float32", choices=("float32", "bfloat16"),
                      help="msjax: the encoder's Dense layers on bfloat16 inputs (msjax/kernels/model/matmul.py)")
  parser.add_argument("--with-reference", action="store_true",
                      help="also time msjax with impl='reference' (the model TPUs and GPUs run)")
  parser.add_argument("--out", default=None, help="also write the JSON here")
  args = parser.parse_args()

  import jax
  import torch

  started = time.perf_counter()
  runs, first_step_s = {}, {}
  for name, build in BUILDERS.items():
    if name == "msjax_reference" and not args.with_reference:
      continue
    runs[name] = build(args.size, args.batch, args.remat, **msjax_only(name, args))
    tic = time.perf_counter()
    runs[name]()  # msjax: compilation; torch: allocator warm-up
    first_step_s[name] = time.perf_counter() - tic
    runs[name]()
  times = {name: [] for name in runs}
  for _ in range(args.rounds):
    for name, run in runs.items():
      tic = time.perf_counter()
      run()
      times[name].append(time.perf_counter() - tic)
  result = dict(
      benchmark="train_step", model="metric_solver vits (two DPT heads)", size=args.size, batch=args.batch,
      rounds=args.rounds, dtype="float32", msjax_remat=args.remat, msjax_matmul_dtype=args.matmul_dtype,
      machine=dict(cpu_count=os.cpu_count(), platform=platform.platform(), jax_backend=jax.default_backend()),
      versions=dict(jax=jax.__version__, torch=torch.__version__),
  )
  peaks = measure_memory(times, args.size, args.batch, args.remat, lambda name: msjax_only(name, args))
  for name, samples in times.items():
    median = statistics.median(samples)
    result[name] = dict(median_step_s=median, steps_per_s=1 / median, images_per_s=args.batch / median,
                        step_s=samples, first_step_s=first_step_s[name], peak_rss_mb=peaks[name])
  result["msjax_speedup"] = result["torch"]["median_step_s"] / result["msjax"]["median_step_s"]
  result["wall_s"] = time.perf_counter() - started
  text = json.dumps(result, indent=2)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
