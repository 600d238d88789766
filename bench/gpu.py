"""GPU: ViT-L Metric-Solver train-step model-FLOPs utilization (bfloat16) and
inference images/s for vits, vitb and vitl.

  .venv/bin/python bench/gpu.py [--size 518] [--train-batch 8] [--infer-batch 8]
                                [--runs 10] [--peak-tflops auto]
                                [--attention cudnn|xla|blocked] [--remat-policy none|dots_saveable|full]
                                [--dtype bfloat16|float32] [--impl auto|reference]

Needs an accelerator: exits with status 2 and says so on a CPU-only machine.
The train step is `msjax.train.step` as train.py runs it (Metric-Solver loss,
AdamW, float32 params), jitted on a one-device mesh, with the model config
fields `dtype`, `attention`, `remat_policy` and `impl` from the flags
(defaults: bfloat16, "cudnn" on NVIDIA GPUs else "xla", "none", "auto", which
is the reference model on a GPU). Two utilizations per median step time and
the chip's dense bfloat16 peak (`--peak-tflops`; `auto` looks the device kind
up in PEAK_BF16_TFLOPS): `mfu` from the model's FLOPs (3x the forward's dots
and convolutions, counted from its jaxpr as bench/scale.py does) and
`xla_flops_utilization` from XLA's count of the compiled step, which leaves
out custom calls such as cuDNN's attention and includes recomputation.
Inference is the one-anchor forward with the same fields, batch
`--infer-batch`. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import sys
import time

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import scale  # noqa: E402  (bench/ is not a package: the model-FLOP count)

from msjax import models, parallel
from msjax.train import optimizer as optimizer_lib
from msjax.train import state as state_lib
from msjax.train import step as step_lib

# Dense bfloat16 peak (TFLOP/s) by jax device_kind, from the vendors' data sheets.
PEAK_BF16_TFLOPS = {"NVIDIA H100 80GB HBM3": 989.0, "NVIDIA H100": 989.0, "NVIDIA H200": 989.0,
                    "NVIDIA A100-SXM4-80GB": 312.0, "NVIDIA A100-SXM4-40GB": 312.0,
                    "TPU v4": 275.0, "TPU v5 lite": 197.0, "TPU v5": 459.0}


def _median_s(fn, runs: int) -> tuple[float, list]:
  fn()  # compile
  fn()
  times = []
  for _ in range(runs):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return statistics.median(times), times


def _flops(lower) -> float:
  """XLA's FLOP count of `lower()`'s program: on a GPU or TPU the model is
  the reference (`model.impl` "auto"), stock ops without loops, whose FLOPs
  XLA's cost analysis counts in full."""
  cost = lower().compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", float("nan")))


def train_step(size: int, batch: int, runs: int, fields: dict) -> dict:
  model_config = models.model_config("metric_solver", "vitl", **fields)
  model = models.build_model(model_config)
  optimizer, _ = optimizer_lib.make_optimizer(
      ml_collections.ConfigDict(dict(lr=5e-6, head_lr_multiplier=10.0, weight_decay=0.01)), total_steps=1000)
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  state, shardings = state_lib.create_train_state(model, model_config, optimizer, mesh, seed=0,
                                                  image_size=(size, size))
  make_step = lambda: step_lib.jit_train_step(
      step_lib.train_step_fn(step_lib.make_loss_fn(model, model_config, {}), optimizer), mesh, shardings)
  step = make_step()
  rng = np.random.default_rng(0)
  batch_data = parallel.global_batch(dict(
      image=rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
      depth=rng.uniform(0.5, 100.0, (batch, size, size)).astype(np.float32),
      valid=np.ones((batch, size, size), bool), index=np.arange(batch)), mesh)
  compiled = step.lower(state, batch_data).compile()
  holder = {"state": state}

  def run():
    holder["state"], metrics = compiled(holder["state"], batch_data)
    jax.block_until_ready(metrics["loss"])

  median, times = _median_s(run, runs)
  flops = _flops(lambda: make_step().lower(state, batch_data))
  images = jnp.zeros((batch, size, size, 3), jnp.float32)
  forward = lambda p, x, i: model.apply({"params": p}, models.normalize_images(x), i)
  model_flops = 3 * scale._model_forward_flops(forward, state.params, images, jnp.zeros((batch,), jnp.int32))
  return dict(model="metric_solver vitl", **fields, size=size, batch=batch, median_step_s=median,
              step_s=times, images_per_s=batch / median, tflop_per_step=flops / 1e12,
              model_tflop_per_step=model_flops / 1e12, achieved_tflop_s=flops / median / 1e12,
              achieved_model_tflop_s=model_flops / median / 1e12)


def inference(encoder: str, size: int, batch: int, runs: int, fields: dict) -> dict:
  config = models.model_config("metric_solver", encoder, **fields)
  model = models.build_model(config)
  params = models.init_params(config, jax.random.key(0))
  images = jnp.asarray(np.random.default_rng(0).normal(size=(batch, size, size, 3)), jnp.float32)
  anchor_idx = jnp.full((batch,), 3, jnp.int32)
  make_forward = lambda: jax.jit(lambda p, x, i: model.apply({"params": p}, x, i)["near"])
  compiled = make_forward().lower(params, images, anchor_idx).compile()
  median, times = _median_s(lambda: compiled(params, images, anchor_idx).block_until_ready(), runs)
  flops = _flops(lambda: make_forward().lower(params, images, anchor_idx))
  return dict(encoder=encoder, **fields, size=size, batch=batch, median_s=median, times_s=times,
              images_per_s=batch / median, achieved_tflop_s=flops / median / 1e12)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--train-batch", type=int, default=8)
  parser.add_argument("--infer-batch", type=int, default=8)
  parser.add_argument("--runs", type=int, default=10)
  parser.add_argument("--peak-tflops", default="auto", help="the chip's dense bf16 TFLOP/s, or 'auto'")
  parser.add_argument("--dtype", default="bfloat16", choices=tuple(models.DTYPES))
  parser.add_argument("--attention", default=None, choices=models.vit.ATTENTION_IMPLEMENTATIONS,
                      help="default: cudnn on NVIDIA GPUs, else xla")
  parser.add_argument("--remat-policy", default="none", choices=models.vit.REMAT_POLICIES)
  parser.add_argument("--impl", default="auto", choices=("auto", "reference"))
  args = parser.parse_args()

  device = jax.devices()[0]
  if device.platform == "cpu":
    print(json.dumps({"benchmark": "gpu", "measured": False,
                      "reason": "not measured (no GPU available): JAX sees only the CPU"}))
    return 2
  peak = PEAK_BF16_TFLOPS.get(device.device_kind) if args.peak_tflops == "auto" else float(args.peak_tflops)
  fields = dict(dtype=args.dtype, attention=args.attention or ("cudnn" if device.platform == "gpu" else "xla"),
                remat_policy=args.remat_policy, impl=args.impl)
  train = train_step(args.size, args.train_batch, args.runs, fields)
  train["mfu"] = train["achieved_model_tflop_s"] / peak if peak else None
  train["xla_flops_utilization"] = train["achieved_tflop_s"] / peak if peak else None
  result = dict(benchmark="gpu", measured=True, date=datetime.date.today().isoformat(),
                device=device.device_kind, peak_bf16_tflops=peak, jax=jax.__version__, train_step=train,
                inference=[inference(e, args.size, args.infer_batch, args.runs, fields)
                           for e in ("vits", "vitb", "vitl")])
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
