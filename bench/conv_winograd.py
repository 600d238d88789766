"""The DPT heads' 3x3 convs, forward: msjax's direct kernel, its Winograd
kernel with 2x2 and 4x4 output tiles, and PyTorch's conv2d, alternating in one process.

  .venv/bin/python bench/conv_winograd.py [--runs 15] [--batches 1 8]

Each row is one conv of a ViT-S DPT head at a 518x518 input (padding 1), at
each batch of `--batches`: 8 is the `auto` program's 8 near heads run as
one batch. msjax's sides are `msjax.kernels.conv.forward` with `tile=0`
(direct), 2 and 4, and `default`, the form `winograd_tile` picks. Each side's
`max_relative_error` is its largest difference from a float64 NumPy conv of
the first image, over that conv's largest value. Prints one JSON object:
medians of `--runs` runs after one warm-up and each side's time over
PyTorch's.
"""

from __future__ import annotations

import argparse
import datetime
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

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from msjax.kernels import conv as cpu_conv  # noqa: E402

# (name, H = W, C_in, C_out): output_conv1 at 296 (before conv-first's
# columns: its 3x3 form), then the refinenets' residual units from 148 down
# to 19, and the layer_rn convs that run once per image.
SHAPES = (("output_conv1", 296, 64, 32), ("refinenet1", 148, 64, 64), ("refinenet2", 74, 64, 64),
          ("refinenet3", 37, 64, 64), ("refinenet4", 19, 64, 64), ("layer1_rn", 148, 48, 64),
          ("layer4_rn", 19, 384, 64))
PADDING = ((1, 1), (1, 1))


def numpy_conv(x, kernel):
  """The padded 3x3 conv of x `[H, W, C]` in float64."""
  x = np.pad(np.asarray(x, np.float64), ((1, 1), (1, 1), (0, 0)))
  h, w = x.shape[0] - 2, x.shape[1] - 2
  return sum(x[i:i + h, j:j + w] @ np.asarray(kernel[i, j], np.float64) for i in range(3) for j in range(3))


def seconds(fn) -> float:
  start = time.perf_counter()
  fn()
  return time.perf_counter() - start


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--runs", type=int, default=15)
  parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
  args = parser.parse_args()
  torch.set_num_threads(os.cpu_count())
  rows = []
  for batch in args.batches:
    for name, size, c_in, c_out in SHAPES:
      rng = np.random.default_rng(0)
      # Post-ReLU activations, as the heads' convs see them, and a kernel of lecun_normal's scale.
      x = np.maximum(rng.normal(size=(batch, size, size, c_in)), 0).astype(np.float32)
      kernel = (rng.normal(size=(3, 3, c_in, c_out)) / np.sqrt(9 * c_in)).astype(np.float32)
      jx, jk = jnp.asarray(x), jnp.asarray(kernel)
      tx = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
      tk = torch.from_numpy(kernel.transpose(3, 2, 0, 1).copy())
      forms = {"direct": 0, "winograd_2": 2, "winograd_4": 4, "default": None}
      compiled = {side: jax.jit(lambda x, k, t=tile: cpu_conv.forward(x, k, PADDING, t)).lower(jx, jk).compile()
                  for side, tile in forms.items()}
      want = numpy_conv(x[0], kernel)
      error = {side: float(np.abs(np.asarray(fn(jx, jk)[0]) - want).max() / np.abs(want).max())
               for side, fn in compiled.items()}

      def torch_forward():
        with torch.no_grad():
          torch.nn.functional.conv2d(tx, tk, padding=1)

      sides = {side: (lambda fn=fn: jax.block_until_ready(fn(jx, jk))) for side, fn in compiled.items()}
      sides["torch"] = torch_forward
      for fn in sides.values():
        fn()  # warm-up
      times = {side: [] for side in sides}
      for _ in range(args.runs):  # alternate the sides run by run
        for side, fn in sides.items():
          times[side].append(seconds(fn))
      medians = {side: statistics.median(t) for side, t in times.items()}
      gflop = 2 * batch * size * size * 9 * c_in * c_out / 1e9
      rows.append(dict(
          conv=name, input=[batch, size, size, c_in], kernel=[3, 3, c_in, c_out],
          default_tile=cpu_conv.winograd_tile(jx, jk, PADDING), direct_gflop=round(gflop, 3),
          median_s={k: round(v, 5) for k, v in medians.items()},
          over_torch={k: round(v / medians["torch"], 2) for k, v in medians.items()},
          over_direct={k: round(v / medians["direct"], 2) for k, v in medians.items()},
          max_relative_error={k: float(f"{v:.2e}") for k, v in error.items()}))
      print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
  print(json.dumps(dict(
      benchmark="conv_winograd", rows=rows, runs=args.runs,
      date=datetime.date.today().isoformat(), jax=jax.__version__, torch=torch.__version__,
      machine=platform.processor() or platform.machine(), cpus=os.cpu_count(),
      load_average=round(os.getloadavg()[0], 2)), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
