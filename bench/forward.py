"""Forward pass: msjax against transformers' Depth Anything V2, same weights
(random, converted), same process, runs alternating.

  .venv/bin/python bench/forward.py [--encoder vits] [--size 518] [--batch 1]
                                    [--runs 7] [--warmup 2] [--no-torch]

Sides: `torch` (DAv2, transformers, eager), `one_head` (msjax's DAv2),
`metric_solver` (one anchor: encoder + near and far heads), `multi_anchor`
(all 8 anchors, the encoder once) and `auto` (what the `auto` rule reads: the
near head for all 8 anchors, the far head for the largest); `metric_solver_bf16` and
`auto_bf16` are those two with `matmul_dtype="bfloat16"` (the encoder's Dense
layers on bfloat16 inputs, float32 accumulation: AMX on CPUs that have it).
The sides without a suffix run `impl="auto"` (msjax's CPU form on a CPU);
`*_reference` are the same programs with `impl="reference"`, the stock-Flax
model TPUs and GPUs run, timed on the CPU for comparison.
float32 on the default JAX device and on PyTorch's CPU. Each timed run is one forward of a fixed batch (msjax: jitted,
compiled during warm-up, timed to `block_until_ready`; torch: `no_grad`, eval
mode; msjax's programs are compiled with msjax's CPU options,
`msjax.xla_options`, as its predictors are). Prints one JSON object with the medians and all times, each side over
torch, the largest one_head-vs-torch difference, XLA's FLOP count of each
msjax program with the GFLOP/s it achieved, a float32 matmul's GFLOP/s
measured in the same run (the peak to compare with), the versions and the
machine (`load_average` says how busy it was).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import platform
import statistics
import time

import flax
import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

from msjax import xla_options
from msjax.convert import dav2
from msjax.kernels.options import KernelOptions
from msjax.models import ANCHORS, ENCODERS, HEADS, build_model

MATMUL_SIDE = 2048


def transformers_model(encoder: str):
  spec, head = ENCODERS[encoder], HEADS[encoder]
  backbone = Dinov2Config(hidden_size=spec["width"], num_hidden_layers=spec["depth"],
                          num_attention_heads=spec["heads"], image_size=518, patch_size=14,
                          out_indices=[t + 1 for t in spec["taps"]], apply_layernorm=True,
                          reshape_hidden_states=False, use_swiglu_ffn=spec["ffn"] == "swiglu")
  config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=spec["width"],
                               neck_hidden_sizes=list(head["head_out_channels"]),
                               fusion_hidden_size=head["head_features"],
                               depth_estimation_type="metric", max_depth=20)
  torch.manual_seed(0)
  model = DepthAnythingForDepthEstimation(config).eval()
  with torch.no_grad():  # random weights give a flat map; make it vary by metres
    model.head.conv3.weight.mul_(3000)
  return model


def cpu_name() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return names[0] if names else platform.processor()
  except OSError:
    return platform.processor()


def matmul_gflops(runs: int) -> float:
  """Median GFLOP/s of a jitted float32 2048^3 matmul: the machine's practical peak."""
  a = jnp.asarray(np.random.default_rng(1).normal(size=(MATMUL_SIDE, MATMUL_SIDE)), jnp.float32)
  matmul = jax.jit(jnp.matmul)
  matmul(a, a).block_until_ready()
  times = []
  for _ in range(runs):
    t0 = time.perf_counter()
    matmul(a, a).block_until_ready()
    times.append(time.perf_counter() - t0)
  return 2 * MATMUL_SIDE ** 3 / statistics.median(times) / 1e9


def flops(fn, params, x) -> float:
  """XLA's FLOP count of one call of the jitted `fn`, a program built with
  `KernelOptions.for_cost_analysis()`: the attention batched over heads, the
  heads' output layers unrolled (XLA counts a loop's body once) and XLA's
  ops (it counts no custom call's work); the same arithmetic as the timed one."""
  cost = fn.lower(params, x).compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", float("nan")))


def reference_programs(config, params):
  """The `*_reference` sides: msjax_programs' float32 ones with impl="reference"."""
  return {f"{name}_reference": program for name, program in
          msjax_programs(config, params, impl="reference").items() if not name.endswith("_bf16")}


def msjax_programs(config, params, cpu_kernels=None, impl=None):
  """{side: (jitted fn, its params)} of msjax's sides for DAv2's `config` and
  `params`, the CPU form's options overridden by `cpu_kernels`, the model's
  implementation `impl` (None: the config's, "auto")."""
  # transformers resizes position embeddings without DINOv2's offset.
  model = build_model(dict(config, interpolate_offset=0.0, cpu_kernels=cpu_kernels), impl=impl)
  jit = functools.partial(jax.jit, compiler_options=xla_options.compiler_options())
  forward = jit(lambda p, x: model.apply({"params": p}, x)["depth"])
  params = jax.device_put(flax.core.freeze(params))
  solver_params, solver_config = dav2.metric_solver_from_dav2(params, config, anchors=ANCHORS)
  solver = build_model(dict(solver_config, cpu_kernels=cpu_kernels), impl=impl)
  solver_bf16 = build_model(dict(solver_config, matmul_dtype="bfloat16", cpu_kernels=cpu_kernels), impl=impl)
  solver_params = jax.device_put(flax.core.freeze(solver_params))
  near_far = lambda out: (out["near"], out["mask_logit"], out["far"])
  return {
      "one_head": (forward, params),
      "metric_solver": (jit(lambda p, x: near_far(solver.apply(
          {"params": p}, x, jnp.full((x.shape[0],), 3, jnp.int32)))), solver_params),
      "multi_anchor": (jit(lambda p, x: near_far(solver.apply(
          {"params": p}, x, method="multi_anchor"))), solver_params),
      "auto": (jit(lambda p, x: near_far(solver.apply(
          {"params": p}, x, method="auto_heads"))), solver_params),
      "metric_solver_bf16": (jit(lambda p, x: near_far(solver_bf16.apply(
          {"params": p}, x, jnp.full((x.shape[0],), 3, jnp.int32)))), solver_params),
      "auto_bf16": (jit(lambda p, x: near_far(solver_bf16.apply(
          {"params": p}, x, method="auto_heads"))), solver_params),
  }


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--encoder", choices=tuple(ENCODERS), default="vits")
  parser.add_argument("--size", type=int, default=518, help="square input side (multiple of 14)")
  parser.add_argument("--batch", type=int, default=1)
  parser.add_argument("--runs", type=int, default=7, help="timed runs of each (median reported)")
  parser.add_argument("--warmup", type=int, default=2)
  parser.add_argument("--no-torch", action="store_true",
                      help="msjax sides only (the resolution and batch sweeps)")
  parser.add_argument("--sides", default="one_head,metric_solver,multi_anchor,auto,"
                                         "metric_solver_bf16,auto_bf16,one_head_reference,"
                                         "metric_solver_reference,multi_anchor_reference,auto_reference",
                      help="comma-separated msjax sides to time")
  args = parser.parse_args()

  reference = transformers_model(args.encoder)
  params, config = dav2.params_from_hf(reference.state_dict(), relative=False, max_depth=20)
  programs = msjax_programs(config, params)
  programs.update(reference_programs(config, params))

  images = np.random.default_rng(0).normal(size=(args.batch, args.size, args.size, 3))
  images = images.astype(np.float32)
  x_jax = jax.device_put(jnp.asarray(images))
  x_torch = torch.from_numpy(images.transpose(0, 3, 1, 2).copy())

  compiled = {}

  def side(name):
    fn, p = programs[name]

    def run():
      if name not in compiled:  # the first call: compile, then run
        compiled[name] = fn.lower(p, x_jax).compile()
      return jax.block_until_ready(compiled[name](p, x_jax))
    return run

  def run_torch():
    with torch.no_grad():
      return reference(x_torch).predicted_depth

  sides = {name: side(name) for name in args.sides.split(",")}
  if not args.no_torch:
    sides["torch"] = run_torch
  first_call_s, outputs = {}, {}
  for name, fn in sides.items():
    t0 = time.perf_counter()
    outputs[name] = fn()
    first_call_s[name] = time.perf_counter() - t0
  for _ in range(args.warmup):
    for fn in sides.values():
      fn()

  times = {name: [] for name in sides}
  for _ in range(args.runs):
    for name, fn in sides.items():
      t0 = time.perf_counter()
      fn()
      times[name].append(time.perf_counter() - t0)
  peak = matmul_gflops(args.runs)

  median = {name: statistics.median(t) for name, t in times.items()}
  counted = msjax_programs(config, params, dict(KernelOptions.for_cost_analysis().overrides()))
  counted.update(reference_programs(config, params))
  flop_count = {name: flops(*counted[name], x_jax) for name in compiled}
  achieved = {name: flop_count[name] / median[name] / 1e9 for name in flop_count}
  result = {
      "benchmark": "forward",
      "date": datetime.date.today().isoformat(),
      "model": f"{args.encoder} (Depth Anything V2-{args.encoder[-1].upper()} encoder and heads, "
               "random weights); metric_solver: anchor 10 m; multi_anchor: all 8 anchors; "
               "auto: what the auto rule reads (8 near heads, the 120 m far head)",
      "input": [args.batch, args.size, args.size, 3], "dtype": "float32",
      "median_s": median,
      "times_s": times,
      "first_call_s": first_call_s,
      "gflop_per_call": {name: f / 1e9 for name, f in flop_count.items()},
      "gflop_per_image": {name: f / 1e9 / args.batch for name, f in flop_count.items()},
      "achieved_gflop_s": achieved,
      "matmul_peak_gflop_s": peak,
      "fraction_of_matmul_peak": {name: g / peak for name, g in achieved.items()},
      "versions": {"jax": jax.__version__, "flax": flax.__version__, "torch": torch.__version__,
                   "transformers": transformers.__version__},
      "machine": {"jax_device": str(jax.devices()[0].device_kind), "cpus": os.cpu_count(),
                  "torch_threads": torch.get_num_threads(), "processor": cpu_name(),
                  "platform": platform.platform(), "load_average": os.getloadavg()},
  }
  if "torch" in median:
    result["ratio_over_torch"] = {name: median[name] / median["torch"] for name in programs
                                  if name in median}
    if "one_head" in outputs:
      ref = outputs["torch"]
      result["max_abs_diff_depth_m"] = float(np.abs(np.asarray(outputs["one_head"]) - ref.numpy()).max())
      result["depth_range_m"] = [float(ref.min()), float(ref.max())]
  # How far bfloat16 matmuls move the outputs (near and far in (0, 1), the mask a logit).
  result["max_abs_diff_bf16_matmuls"] = {
      name: dict(zip(("near", "mask_logit", "far"), (
          float(np.abs(np.asarray(a) - np.asarray(b)).max())
          for a, b in zip(outputs[name], outputs[name[:-len("_bf16")]]))))
      for name in outputs if name.endswith("_bf16") and name[:-len("_bf16")] in outputs}
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
