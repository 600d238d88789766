"""Where PyTorch's time goes: `torch.profiler` over one step of the PyTorch side
of bench/train_step.py, per aten op and input shapes: the other half of
bench/xla_profile.py's `--program train`.

  .venv/bin/python bench/torch_profile.py [--size 518] [--batch 2] [--top 40]

Two warm-up steps, then one profiled step. Prints one JSON object: the
self time per op (summed over its calls), the same per op and input shapes
for the matmuls and convolutions (which layer is which shows in the shapes:
`[2740, 384] x [384, 1536]` is fc1 at 518x518, batch 2), the traced total
and the step's wall time. Self times exclude the ops an op calls, so they
add up to the traced total.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

# The ops whose time is worth splitting by shape: the matmuls and convolutions.
BY_SHAPE = ("aten::mm", "aten::addmm", "aten::bmm", "aten::mkldnn_convolution", "aten::convolution_backward")


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--top", type=int, default=40)
  args = parser.parse_args()

  import torch
  from torch.profiler import ProfilerActivity, profile

  import train_step  # bench/train_step.py: the same PyTorch step it times against msjax

  run = train_step.torch_step(args.size, args.batch)
  run()
  run()
  with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as trace:
    started = time.perf_counter()
    run()
    wall = time.perf_counter() - started
  per_op, per_shape = collections.Counter(), collections.Counter()
  for event in trace.key_averages(group_by_input_shape=True):
    seconds = event.self_cpu_time_total / 1e6
    per_op[event.key] += seconds
    if event.key in BY_SHAPE:
      per_shape[f"{event.key} {[list(s) for s in event.input_shapes if s]}"] += seconds
  total = sum(per_op.values())
  rows = lambda counter: [dict(op=op, s=round(s, 4), share=round(s / total, 3))
                          for op, s in counter.most_common(args.top)]
  print(json.dumps(dict(
      benchmark="torch_profile", program="train", input=[args.batch, args.size, args.size, 3],
      wall_s=round(wall, 4), traced_self_s=round(total, 4),
      note="the wall time is that of the profiled step, which the profiler slows a little",
      by_op=rows(per_op), by_op_and_shape=rows(per_shape),
      torch=torch.__version__, threads=torch.get_num_threads(), load_average=os.getloadavg()[0],
  ), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
