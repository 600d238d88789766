"""Convs of the DPT heads' shapes, forward and gradients: XLA's, msjax's
(msjax.kernels.model.conv) and PyTorch's, alternating in one process.

  .venv/bin/python bench/conv_grad.py [--runs 5] [--batch 2]

Each side computes, for x `[B, H, W, C_in]` and a 3x3 kernel (padding 1) or a
1x1 kernel, the forward and both gradients (input and kernel) of
`conv(relu(x))`, the ViT-S DPT heads' pattern at their resolutions for a
518x518 input; `kernel_only` rows time the kernel gradient alone, and
`forward` rows the forward alone (PyTorch under `no_grad`). msjax's
side is `msjax.kernels.model.conv.convolve`, what the heads run, compiled with msjax's CPU
options (`msjax.xla_options`: convolutions XLA's own, not YNNPACK's) as the
train step is; the `xla` side is `lax.conv_general_dilated` under XLA's defaults. PyTorch is
eager, `torch.ops.aten.convolution_backward` for the kernel gradient alone.
Prints one JSON object: medians of `--runs` runs after one warm-up, each
side's time over PyTorch's, and the largest kernel-gradient difference
between msjax and XLA (relative to the largest entry).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
from jax import lax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from msjax import xla_options  # noqa: E402
from msjax.kernels.model import conv  # noqa: E402

# (H = W, C_in, C_out, kernel side): 3x3 output_conv2_0 at 518, output_conv1 at
# 296, refinenet1's units at 148, refinenet2's at 74; 1x1 output_conv2_2 at 518
# and refinenet1's out_conv at 296.
SHAPES = ((518, 32, 32, 3), (296, 64, 32, 3), (148, 64, 64, 3), (74, 64, 64, 3), (518, 32, 1, 1), (296, 64, 64, 1))


def xla_conv(x, kernel):
  pad = kernel.shape[0] // 2
  return lax.conv_general_dilated(x, kernel, (1, 1), ((pad, pad), (pad, pad)),
                                  dimension_numbers=("NHWC", "HWIO", "NHWC"))


def msjax_conv(x, kernel):
  pad = kernel.shape[0] // 2
  return conv.convolve(x, kernel, ((pad, pad), (pad, pad)))


def jax_sides(conv_fn, compiler_options=None):
  jit = functools.partial(jax.jit, compiler_options=compiler_options)
  both = jit(lambda x, k, dy: jax.vjp(lambda x_, k_: conv_fn(jax.nn.relu(x_), k_), x, k)[1](dy))
  kernel_only = jit(lambda x, k, dy: jax.vjp(lambda k_: conv_fn(x, k_), k)[1](dy)[0])
  forward = jit(lambda x, k, dy: conv_fn(x, k))
  return both, kernel_only, forward


def seconds(fn) -> float:
  start = time.perf_counter()
  fn()
  return time.perf_counter() - start


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--runs", type=int, default=5)
  parser.add_argument("--batch", type=int, default=2)
  args = parser.parse_args()
  torch.set_num_threads(os.cpu_count())
  xla_both, xla_kernel, xla_forward = jax_sides(xla_conv)
  ours_both, ours_kernel, ours_forward = jax_sides(msjax_conv, xla_options.compiler_options())
  rows = []
  for size, c_in, c_out, side in SHAPES:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(args.batch, size, size, c_in)).astype(np.float32)
    kernel = (rng.normal(size=(side, side, c_in, c_out)) * 0.05).astype(np.float32)
    dy = rng.normal(size=(args.batch, size, size, c_out)).astype(np.float32)
    jx, jk, jdy = map(jnp.asarray, (x, kernel, dy))
    tx = torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).requires_grad_()
    tk = torch.from_numpy(kernel.transpose(3, 2, 0, 1).copy()).requires_grad_()
    tdy = torch.from_numpy(dy.transpose(0, 3, 1, 2).copy())

    def torch_both():
      tx.grad = tk.grad = None
      torch.nn.functional.conv2d(torch.relu(tx), tk, padding=side // 2).backward(tdy)

    def torch_kernel():
      torch.ops.aten.convolution_backward(tdy, tx.detach(), tk.detach(), None, (1, 1), (side // 2,) * 2, (1, 1),
                                          False, (0, 0), 1, (False, True, False))

    def torch_forward():
      with torch.no_grad():
        torch.nn.functional.conv2d(tx, tk, padding=side // 2)

    sides = {
        "both": {"xla": lambda: jax.block_until_ready(xla_both(jx, jk, jdy)),
                 "msjax": lambda: jax.block_until_ready(ours_both(jx, jk, jdy)),
                 "torch": torch_both},
        "kernel_only": {"xla": lambda: jax.block_until_ready(xla_kernel(jx, jk, jdy)),
                        "msjax": lambda: jax.block_until_ready(ours_kernel(jx, jk, jdy)),
                        "torch": torch_kernel},
        "forward": {"xla": lambda: jax.block_until_ready(xla_forward(jx, jk, jdy)),
                    "msjax": lambda: jax.block_until_ready(ours_forward(jx, jk, jdy)),
                    "torch": torch_forward},
    }
    reference = xla_kernel(jx, jk, jdy)
    difference = float(jnp.max(jnp.abs(ours_kernel(jx, jk, jdy) - reference)) / jnp.max(jnp.abs(reference)))
    for what, fns in sides.items():
      for fn in fns.values():
        fn()  # warm-up: compile
      times = {name: [] for name in fns}
      for _ in range(args.runs):  # alternate the sides run by run
        for name, fn in fns.items():
          times[name].append(seconds(fn))
      medians = {name: statistics.median(t) for name, t in times.items()}
      rows.append(dict(
          what=what, input=[args.batch, size, size, c_in], kernel=[side, side, c_in, c_out],
          median_s={k: round(v, 4) for k, v in medians.items()},
          over_torch={k: round(v / medians["torch"], 2) for k, v in medians.items()},
          runs_s={k: [round(t, 4) for t in v] for k, v in times.items()},
          kernel_gradient_max_relative_difference=round(difference, 8)))
  print(json.dumps(dict(
      benchmark="conv_grad", rows=rows, runs=args.runs,
      date=datetime.date.today().isoformat(), jax=jax.__version__, torch=torch.__version__,
      machine=platform.processor() or platform.machine(), cpus=os.cpu_count(),
      load_average=round(os.getloadavg()[0], 2)), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
