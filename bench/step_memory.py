"""What XLA plans to allocate for msjax's ViT-S train step: a compile-only diagnostic.

Compiles `bench/train_step.msjax_program` (the step exactly as train.py runs
it) and prints `compiled.memory_analysis()` as JSON: temporary buffers,
arguments (the train state and the batch) and outputs, in GB, with the
XLA_FLAGS in effect. Nothing runs, so the numbers do not depend on the
machine's load. It has no PyTorch side: peak RSS of both frameworks is
measured by bench/train_step.py. With `--rss` it also runs the step twice
and adds the process's peak RSS (VmHWM) after building the state, after
compiling and after the steps: what the process holds besides the step's
buffers. Run it without LD_PRELOAD: glibc gives memory back, so VmHWM is
the step's own peak.

  python bench/step_memory.py [--size 518] [--batch 2] [--remat] [--rss]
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
  parser.add_argument("--rss", action="store_true", help="also run the step and report peak RSS by stage")
  args = parser.parse_args(argv)

  import jax

  import train_step

  step, state, batch = train_step.msjax_program(args.size, args.batch, args.remat)
  rss = {"built": _peak_rss_mb()}
  compiled = step.lower(state, batch).compile()
  rss["compiled"] = _peak_rss_mb()
  analysis = compiled.memory_analysis()
  gb = lambda n: round(n / 1e9, 3)
  result = dict(
      benchmark="step_memory", model="metric_solver vits (two DPT heads)", size=args.size, batch=args.batch,
      remat=args.remat, xla_flags=os.environ.get("XLA_FLAGS", ""), jax=jax.__version__,
      temp_gb=gb(analysis.temp_size_in_bytes), argument_gb=gb(analysis.argument_size_in_bytes),
      output_gb=gb(analysis.output_size_in_bytes))
  if args.rss:
    for _ in range(2):
      state, metrics = compiled(state, batch)
      jax.block_until_ready(metrics["loss"])
    rss["stepped"] = _peak_rss_mb()
    result.update(peak_rss_mb=rss, ld_preload=os.environ.get("LD_PRELOAD", ""))
  print(json.dumps(result))
  return 0


def _peak_rss_mb() -> float:
  """This process's VmHWM so far, in MiB (as bench/train_step.py's peak_rss_mb; Linux)."""
  with open("/proc/self/status") as status:
    for line in status:
      if line.startswith("VmHWM:"):
        return round(int(line.split()[1]) / 1024, 1)
  raise RuntimeError("/proc/self/status has no VmHWM line")


if __name__ == "__main__":
  sys.exit(main())
