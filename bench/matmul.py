"""Matmul throughput by dtype, XLA against PyTorch: what `matmul_dtype` is for.

A square matmul (2048^3 by default) in float32, in bfloat16 returning
bfloat16, and in bfloat16 accumulating into float32
(`preferred_element_type=float32`, what msjax/models/matmul.py emits), jitted
in JAX; PyTorch's float32 and bfloat16 matmuls beside them. All sides
alternate, medians of `--runs`; prints one JSON object with GFLOP/s.

A side whose warm-up call takes over `--slow-s` seconds is timed by that
call alone: on a CPU without bfloat16 instructions (AVX2 only, as the AMD
EPYC 7002 this ran on on 2026-12-18) PyTorch's bfloat16 matmul ran at
0.3-0.7 GFLOP/s, up to a minute a call at 2048, and eight calls of it took
most of `make bench`'s 15 minutes. `runs_per_side` says how many calls
each side's median is over.

  python bench/matmul.py [--side 2048] [--runs 7] [--slow-s 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--side", type=int, default=2048)
  parser.add_argument("--runs", type=int, default=7)
  parser.add_argument("--slow-s", type=float, default=2.0,
                      help="a side whose warm-up call takes longer is timed once")
  args = parser.parse_args()
  n = args.side
  a = np.random.default_rng(0).normal(size=(n, n)).astype(np.float32)
  a32, a16 = jnp.asarray(a), jnp.asarray(a, jnp.bfloat16)
  t32, t16 = torch.from_numpy(a), torch.from_numpy(a).to(torch.bfloat16)
  sides = {
      "xla_float32": (jax.jit(jnp.matmul), a32),
      "xla_bfloat16_out_bfloat16": (jax.jit(jnp.matmul), a16),
      "xla_bfloat16_accumulate_float32": (
          jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32)), a16),
  }
  calls = {name: (lambda f=f, x=x: jax.block_until_ready(f(x, x))) for name, (f, x) in sides.items()}
  calls["torch_float32"] = lambda: torch.mm(t32, t32)
  calls["torch_bfloat16"] = lambda: torch.mm(t16, t16)
  with torch.no_grad():
    warm_up = {}
    for name, call in calls.items():
      tic = time.perf_counter()
      call()
      warm_up[name] = time.perf_counter() - tic
    slow = {name for name, seconds in warm_up.items() if seconds > args.slow_s}
    times = {name: [warm_up[name]] if name in slow else [] for name in calls}
    for _ in range(args.runs):
      for name, call in calls.items():
        if name not in slow:
          tic = time.perf_counter()
          call()
          times[name].append(time.perf_counter() - tic)
    runs = {name: len(samples) for name, samples in times.items()}
  gflops = {name: 2 * n ** 3 / statistics.median(t) / 1e9 for name, t in times.items()}
  # How far each rounds: the largest difference from a float64 product, over its largest entry.
  exact = a.astype(np.float64) @ a.astype(np.float64)
  outputs = {"xla_float32": sides["xla_float32"][0](a32, a32),
             "xla_bfloat16_out_bfloat16": sides["xla_bfloat16_out_bfloat16"][0](a16, a16),
             "xla_bfloat16_accumulate_float32": sides["xla_bfloat16_accumulate_float32"][0](a16, a16)}
  error = {name: float(np.abs(np.asarray(out, np.float64) - exact).max() / np.abs(exact).max())
           for name, out in outputs.items()}
  print(json.dumps({
      "benchmark": "matmul", "side": n, "runs": args.runs, "runs_per_side": runs, "gflop_s": gflops,
      "times_s": times, "max_error_over_max_entry": error,
      "versions": {"jax": jax.__version__, "torch": torch.__version__},
      "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                  "platform": platform.platform(), "load_average": os.getloadavg()},
  }, indent=1))


if __name__ == "__main__":
  main()
