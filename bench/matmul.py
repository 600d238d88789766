"""Matmul throughput by dtype, XLA against PyTorch: what `matmul_dtype` is for.

A square matmul (2048^3 by default) in float32, in bfloat16 returning
bfloat16, and in bfloat16 accumulating into float32
(`preferred_element_type=float32`, what msjax/kernels/model/matmul.py emits), jitted
in JAX; PyTorch's float32 and bfloat16 matmuls beside them. All sides
alternate, medians of `--runs`; prints one JSON object with GFLOP/s.

Each side is first called once at `--probe-side`. One whose probe says a
call at `--side` would take over `--slow-s` seconds is timed at the probe's
side instead (`side_per_side`), after the others: on a CPU without bfloat16 instructions
(AVX2 only, as the AMD EPYC 7002 this ran on on 2026-12-18) PyTorch's
bfloat16 matmul ran at 0.3-0.7 GFLOP/s, about a minute a call at 2048; one
such call was over a minute of `make bench`'s 15, and eight had been most
of them.

  python bench/matmul.py [--side 2048] [--runs 7] [--slow-s 2] [--probe-side 512]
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
                      help="a side whose call at --side would take longer is timed at --probe-side")
  parser.add_argument("--probe-side", type=int, default=512)
  args = parser.parse_args()
  n = args.side
  a = np.random.default_rng(0).normal(size=(n, n)).astype(np.float32)
  a32, a16 = jnp.asarray(a), jnp.asarray(a, jnp.bfloat16)
  sides = {
      "xla_float32": (jax.jit(jnp.matmul), a32),
      "xla_bfloat16_out_bfloat16": (jax.jit(jnp.matmul), a16),
      "xla_bfloat16_accumulate_float32": (
          jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32)), a16),
  }

  def call_at(name, side):
    """One side's call on the top-left `side x side` block of the operand."""
    if name.startswith("torch"):
      t = torch.from_numpy(np.ascontiguousarray(a[:side, :side]))
      t = t.to(torch.bfloat16) if name == "torch_bfloat16" else t
      return lambda: torch.mm(t, t)
    f, x = sides[name]
    x = x[:side, :side]
    return lambda: jax.block_until_ready(f(x, x))

  names = [*sides, "torch_float32", "torch_bfloat16"]
  with torch.no_grad():
    side_of = {}
    for name in names:  # the probe also compiles the probe's side; the warm-up below compiles n
      probe = call_at(name, args.probe_side)
      probe()
      tic = time.perf_counter()
      probe()
      estimate = (time.perf_counter() - tic) * (n / args.probe_side) ** 3
      side_of[name] = args.probe_side if estimate > args.slow_s else n
    calls = {name: call_at(name, side_of[name]) for name in names}
    times = {name: [] for name in calls}
    # The sides at --side alternate; those at the probe's side run after them:
    # interleaved, PyTorch's slow bfloat16 calls took the float32 sides from
    # 0.13-0.14 s to 0.17-0.28 s a call (its threads stay busy after a call).
    for group in ([name for name in names if side_of[name] == n], [name for name in names if side_of[name] != n]):
      for name in group:
        calls[name]()
      for _ in range(args.runs):
        for name in group:
          tic = time.perf_counter()
          calls[name]()
          times[name].append(time.perf_counter() - tic)
    runs = {name: len(samples) for name, samples in times.items()}
  gflops = {name: 2 * side_of[name] ** 3 / statistics.median(t) / 1e9 for name, t in times.items()}
  # How far each rounds: the largest difference from a float64 product, over its largest entry.
  exact = a.astype(np.float64) @ a.astype(np.float64)
  outputs = {"xla_float32": sides["xla_float32"][0](a32, a32),
             "xla_bfloat16_out_bfloat16": sides["xla_bfloat16_out_bfloat16"][0](a16, a16),
             "xla_bfloat16_accumulate_float32": sides["xla_bfloat16_accumulate_float32"][0](a16, a16)}
  error = {name: float(np.abs(np.asarray(out, np.float64) - exact).max() / np.abs(exact).max())
           for name, out in outputs.items()}
  print(json.dumps({
      "benchmark": "matmul", "side": n, "runs": args.runs, "runs_per_side": runs,
      "side_per_side": side_of, "gflop_s": gflops,
      "times_s": times, "max_error_over_max_entry": error,
      "versions": {"jax": jax.__version__, "torch": torch.__version__},
      "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                  "platform": platform.platform(), "load_average": os.getloadavg()},
  }, indent=1))


if __name__ == "__main__":
  main()
