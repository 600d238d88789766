"""Two settings of one msjax module attribute, the train step under each, in one process.

  .venv/bin/python bench/ab_setting.py msjax.models.conv.MIN_CHUNKS 4 1
                                       [--rounds 12] [--size 518] [--batch 2]

Sets the attribute to the first value and compiles bench/train_step.py's msjax
step, then does the same with the second value. Between the builds it calls
`jax.clear_caches()`: jax caches the traces of custom_vjp rules, and without
the call the second build compiled the first's program. It then warms up
both and times them alternately, step by step: A, B, A, B, ...

Paired steps see the same machine state. On the noisy 2-core VM of
2026-12-18 one program's step ranged over 7.6-9.6 s within minutes. The
median paired difference of two identical programs was 0.7 ms there, where
fresh processes timed one after another differed by several percent.

Only attributes read when the step is traced can change anything: module
constants read inside functions, not default arguments. `same_program` in
the output says whether the two compiled programs were the same text. If
they were, the setting did nothing.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("attribute", help="module.path.NAME, e.g. msjax.models.conv.MIN_CHUNKS")
  parser.add_argument("a", help="the first value (a Python literal)")
  parser.add_argument("b", help="the second value")
  parser.add_argument("--rounds", type=int, default=12, help="timed pairs of steps")
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=2)
  args = parser.parse_args()

  module_name, _, name = args.attribute.rpartition(".")
  try:
    module = importlib.import_module(module_name)
  except ImportError as error:
    raise SystemExit(f"bench/ab_setting.py: {args.attribute}: cannot import {module_name!r} ({error})")
  if not hasattr(module, name):
    raise SystemExit(f"bench/ab_setting.py: {args.attribute}: {module_name} has no attribute {name!r}")
  values = {}
  for label, text in (("a", args.a), ("b", args.b)):
    try:
      values[label] = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      raise SystemExit(f"bench/ab_setting.py: value {text!r} of {label}: not a Python literal")

  import jax

  import train_step  # bench/train_step.py: the step it times against PyTorch

  original = getattr(module, name)
  runs, programs = {}, {}
  try:
    for label, value in values.items():
      setattr(module, name, value)
      jax.clear_caches()
      step, state, batch = train_step.msjax_program(args.size, args.batch)
      compiled = step.lower(state, batch).compile()
      programs[label] = hashlib.sha256(compiled.as_text().encode()).hexdigest()[:16]
      holder = {"state": state}

      def run(compiled=compiled, holder=holder, batch=batch):
        holder["state"], metrics = compiled(holder["state"], batch)
        jax.block_until_ready(metrics["loss"])

      runs[label] = run
  finally:
    setattr(module, name, original)
  for run in runs.values():
    run()
    run()
  times = {label: [] for label in runs}
  for _ in range(args.rounds):
    for label, run in runs.items():
      started = time.perf_counter()
      run()
      times[label].append(time.perf_counter() - started)
  median = {label: statistics.median(samples) for label, samples in times.items()}
  print(json.dumps(dict(
      benchmark="ab_setting", attribute=args.attribute, values=values, size=args.size, batch=args.batch,
      rounds=args.rounds, median_step_s=median, b_over_a=median["b"] / median["a"],
      median_paired_a_minus_b_s=statistics.median(a - b for a, b in zip(times["a"], times["b"])),
      same_program=programs["a"] == programs["b"], programs=programs, step_s=times,
      jax=jax.__version__, load_average=os.getloadavg()[0],
  ), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
