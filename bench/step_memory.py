"""What XLA plans to allocate for msjax's ViT-S train step: a compile-only diagnostic.

Compiles `bench/train_step.msjax_program` (the step exactly as train.py runs
it) and prints `compiled.memory_analysis()` as JSON: temporary buffers,
arguments (the train state and the batch) and outputs, in GB, with the
XLA_FLAGS in effect. Nothing runs, so the numbers do not depend on the
machine's load. It has no PyTorch side: peak RSS of both frameworks is
measured by bench/train_step.py.

  python bench/step_memory.py [--size 518] [--batch 2] [--remat]
  XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false python bench/step_memory.py
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--remat", action="store_true", help="rematerialize each ViT block")
  args = parser.parse_args(argv)

  import jax

  import train_step

  step, state, batch = train_step.msjax_program(args.size, args.batch, args.remat)
  analysis = step.lower(state, batch).compile().memory_analysis()
  gb = lambda n: round(n / 1e9, 3)
  print(json.dumps(dict(
      benchmark="step_memory", model="metric_solver vits (two DPT heads)", size=args.size, batch=args.batch,
      remat=args.remat, xla_flags=os.environ.get("XLA_FLAGS", ""), jax=jax.__version__,
      temp_gb=gb(analysis.temp_size_in_bytes), argument_gb=gb(analysis.argument_size_in_bytes),
      output_gb=gb(analysis.output_size_in_bytes))))
  return 0


if __name__ == "__main__":
  sys.exit(main())
