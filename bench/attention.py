"""One ViT block's attention on CPU: msjax's kernels, XLA's per-head form,
PyTorch's `scaled_dot_product_attention`.

  .venv/bin/python bench/attention.py [--batch 1] [--tokens 1370] [--heads 6] [--head-dim 64] [--runs 20]
                                      [--backward]

The msjax sides (`msjax/kernels/attention_cpu.cc`, and the same
`token_attention` forward with `KernelOptions(attention_forward=False)`)
take the fused qkv projection `[B, N, 3 * heads * head_dim]` and return the
merged heads and the log-sum-exp, as the ViT blocks call them; they alternate
call by call. `--backward` times the forward and the backward together
(`jax.vjp`; `torch.autograd.grad`), msjax's with both kernels
(`attention_backward_cpu.cc`) against XLA's forward and backward. PyTorch runs q, k, v `[B, heads, N, head_dim]` in a loop of
its own afterwards: its OpenMP threads spin for a while after each call, and
whatever runs next on the 2 cores is slowed by it (5-10 ms a call when the
three sides alternated). Prints one JSON object: medians after 2 warm-ups,
GFLOP/s of the two products, the sides' largest difference.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import numpy as np
import torch

from msjax import xla_options
from msjax.kernels import library
from msjax.kernels.model import attention
from msjax.kernels.options import KernelOptions


def _cpu_name() -> str:
  with open("/proc/cpuinfo") as f:
    return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), platform.machine())


def _compiled(enabled: bool, qkv, d_out, heads: int, backward: bool):
  options = KernelOptions(attention_forward=enabled, attention_backward=enabled)
  if backward:
    def fn(qkv, d_out):
      out, vjp = jax.vjp(lambda x: attention.token_attention(x, heads, options), qkv)
      return out, vjp(d_out)[0]
  else:
    fn = lambda qkv, d_out: attention._token_forward(qkv, heads, options)
  compiled = jax.jit(fn, compiler_options=xla_options.compiler_options()).lower(qkv, d_out).compile()
  assert ("msjax_token_attention_forward" in compiled.as_text()) == enabled
  assert ("msjax_token_attention_backward" in compiled.as_text()) == (enabled and backward)
  return compiled


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=1)
  parser.add_argument("--tokens", type=int, default=1370)  # 518x518 at patch 14, and the class token
  parser.add_argument("--heads", type=int, default=6)
  parser.add_argument("--head-dim", type=int, default=64)
  parser.add_argument("--runs", type=int, default=20)
  parser.add_argument("--backward", action="store_true", help="time the forward and the backward")
  args = parser.parse_args()
  if not library.available():
    print(json.dumps({"benchmark": "attention", "reason": "msjax's CPU kernels are not available here"}))
    return 2

  b, n, h, d = args.batch, args.tokens, args.heads, args.head_dim
  rng = np.random.default_rng(0)
  qkv = rng.normal(size=(b, n, 3 * h * d)).astype(np.float32)
  d_out = rng.normal(size=(b, n, h * d)).astype(np.float32)
  programs = {"msjax_kernel": _compiled(True, qkv, d_out, h, args.backward),
              "msjax_xla": _compiled(False, qkv, d_out, h, args.backward)}
  calls = {name: (lambda c=c: jax.block_until_ready(c(qkv, d_out))) for name, c in programs.items()}
  times = {name: [] for name in calls}
  for i in range(args.runs + 2):
    for name, call in calls.items():
      tic = time.perf_counter()
      call()
      if i >= 2:
        times[name].append(time.perf_counter() - tic)

  torch.set_num_threads(os.cpu_count())
  q, k, v = (torch.from_numpy(np.ascontiguousarray(x)).requires_grad_(args.backward)
             for x in qkv.reshape(b, n, 3, h, d).transpose(2, 0, 3, 1, 4))
  torch_d_out = torch.from_numpy(np.ascontiguousarray(d_out.reshape(b, n, h, d).transpose(0, 2, 1, 3)))
  times["torch_sdpa"] = []
  for i in range(args.runs + 2):
    tic = time.perf_counter()
    torch_out = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    if args.backward:
      torch_grads = torch.autograd.grad(torch_out, (q, k, v), torch_d_out)
    if i >= 2:
      times["torch_sdpa"].append(time.perf_counter() - tic)

  # What the sides are compared by: the output, or qkv's gradient.
  merge = lambda x: x.detach().transpose(1, 2).reshape(b, n, -1).numpy()
  if args.backward:
    outs = {name: np.asarray(program(qkv, d_out)[1]) for name, program in programs.items()}
    outs["torch_sdpa"] = np.concatenate([merge(g) for g in torch_grads], axis=-1)
  else:
    outs = {name: np.asarray(program(qkv, d_out)[0]) for name, program in programs.items()}
    outs["torch_sdpa"] = merge(torch_out)
  # The forward's two products (q k^T, weights x v), and the backward's five.
  gflop = (4 + 10 * args.backward) * b * h * n * n * d / 1e9
  median = {name: statistics.median(t) for name, t in times.items()}
  print(json.dumps(dict(
      benchmark="attention", passes="forward and backward" if args.backward else "forward", batch=b, tokens=n, heads=h, head_dim=d, runs=args.runs,
      median_s=median, gflop_s={name: gflop / s for name, s in median.items()},
      ratio_over_torch={name: s / median["torch_sdpa"] for name, s in median.items() if name != "torch_sdpa"},
      max_abs_diff_from_torch={name: float(np.abs(out - outs["torch_sdpa"]).max())
                               for name, out in outs.items() if name != "torch_sdpa"},
      times_s=times,
      machine=dict(cpus=os.cpu_count(), processor=_cpu_name(),
                   platform=platform.platform(), load_average=os.getloadavg()),
      versions=dict(jax=jax.__version__, torch=torch.__version__)), indent=1))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
