"""Two settings of one model config key or XLA option, the train step (or a forward) under each, in one process.

  .venv/bin/python bench/ab_setting.py model.cpu_kernels.winograd True False
                                       [--rounds 12] [--size 518] [--batch 2]
                                       [--program train|forward|auto|multi_anchor]
  .venv/bin/python bench/ab_setting.py model.impl cpu reference --program forward
  .venv/bin/python bench/ab_setting.py xla:xla_cpu_experimental_ynn_fusion_type \
                                       default LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT

Builds bench/train_step.py's msjax step (`--program forward`: the
one-anchor Metric-Solver forward, batch 1 by default; `auto`: its
`auto_heads`; `multi_anchor`: both heads for every anchor) with the first
value, then with the second, warms up both and times them alternately, step
by step: A, B, A, B, ...

A `model.KEY` setting is a model config key (msjax/models/variants.py:
`model.impl`, `model.matmul_dtype`, ...); `model.cpu_kernels.FIELD` is a
field of the CPU form's options (msjax/kernels/options.py's KernelOptions:
which kernels run, the band and chunk sizes, the Winograd thresholds). A
value is a Python literal where it parses as one, else the text.

Paired steps see the same machine state. On the noisy 2-core VM of
2026-12-18 one program's step ranged over 7.6-9.6 s within minutes. The
median paired difference of two identical programs was 0.7 ms there, where
fresh processes timed one after another differed by several percent.

An `xla:NAME` setting is an XLA debug option passed to the compiler, its
values the option's text (`XLA_FLAGS` is read once per process; compiler
options are per program). `default` passes none: the step keeps the options
msjax's jit gives it (`msjax.xla_options`), and a value replaces msjax's for
that option. XLA's own default of `xla_cpu_experimental_ynn_fusion_type` is
LIBRARY_FUSION_TYPE_REDUCE,LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION.

`same_program` in the output says whether the two compiled programs were
the same text. If they were, the setting did nothing.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _value(text: str):
  """A setting's value: a Python literal where the text is one, else the text."""
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def _model_overrides(setting: str, value) -> dict:
  """The model config overrides of `model.KEY` or `model.cpu_kernels.FIELD` = value."""
  from msjax import models

  path = setting.split(".")
  known = models.model_config("metric_solver", "vits")
  if len(path) == 2 and path[1] in known:
    return {path[1]: value}
  if len(path) == 3 and path[1] == "cpu_kernels":
    return {"cpu_kernels": {path[2]: value}}
  raise SystemExit(f"bench/ab_setting.py: {setting}: expected model.KEY (one of {sorted(known)}), "
                   f"model.cpu_kernels.FIELD or xla:OPTION")


def _option_value(text: str):
  """An XLA option's value: a bool or an integer where the text is one, else the text."""
  if text.lower() in ("true", "false"):
    return text.lower() == "true"
  return int(text) if text.lstrip("-").isdigit() else text


def _forward_program(size: int, batch: int, program: str, model_overrides: dict):
  """(jitted forward, its inputs): the Metric-Solver vits forward with random
  weights at anchor index 3 (10 m), its `auto_heads` (every anchor's near
  head and the largest anchor's far head) or its `multi_anchor` (both heads
  for every anchor), compiled with msjax's options; the model config with
  `model_overrides`."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  from msjax import models, xla_options

  model = models.build_model(models.model_config("metric_solver", "vits", **model_overrides))
  x = jnp.asarray(np.random.default_rng(0).normal(size=(batch, size, size, 3)), jnp.float32)
  anchor = jnp.full((batch,), 3, jnp.int32)
  params = jax.jit(model.init)(jax.random.key(0), x, anchor)["params"]
  if program == "forward":
    fn = lambda params, x: model.apply({"params": params}, x, anchor)
  else:
    method = "auto_heads" if program == "auto" else "multi_anchor"
    fn = lambda params, x: model.apply({"params": params}, x, method=method)
  return jax.jit(fn, compiler_options=xla_options.compiler_options()), (params, x)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("setting", help="model.KEY, model.cpu_kernels.FIELD (e.g. model.cpu_kernels.winograd) "
                                      "or xla:OPTION")
  parser.add_argument("a", help="the first value: a Python literal or text, or for xla: the option's text or default")
  parser.add_argument("b", help="the second value")
  parser.add_argument("--rounds", type=int, default=12, help="timed pairs of steps")
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=None, help="default 2 for the train step, 1 for a forward")
  parser.add_argument("--program", default="train", choices=("train", "forward", "auto", "multi_anchor"),
                      help="the train step, the one-anchor Metric-Solver forward, its `auto_heads` or `multi_anchor`")
  args = parser.parse_args()
  args.batch = args.batch or (2 if args.program == "train" else 1)

  import jax

  import train_step  # bench/train_step.py: the step it times against PyTorch

  if args.setting.startswith("xla:"):
    option = args.setting[len("xla:"):]
    values = {"a": _option_value(args.a), "b": _option_value(args.b)}
    builds = {label: ({} if value == "default" else {option: value}, {}) for label, value in values.items()}
  elif args.setting.startswith("model."):
    values = {"a": _value(args.a), "b": _value(args.b)}
    builds = {label: ({}, _model_overrides(args.setting, value)) for label, value in values.items()}
  else:
    raise SystemExit(f"bench/ab_setting.py: {args.setting}: expected model.KEY, model.cpu_kernels.FIELD "
                     f"or xla:OPTION")

  runs, programs = {}, {}
  for label, (compiler_options, model_overrides) in builds.items():
    try:
      if args.program == "train":
        step, state, batch = train_step.msjax_program(args.size, args.batch, **model_overrides)
        inputs = (state, batch)
      else:
        step, inputs = _forward_program(args.size, args.batch, args.program, model_overrides)
      compiled = step.lower(*inputs).compile(compiler_options=compiler_options)
    except Exception as error:  # XLA reports a bad option as a generic error; the config, a ValueError
      raise SystemExit(f"bench/ab_setting.py: {args.setting} = {values[label]!r}: "
                       f"{str(error).splitlines()[0]}")
    programs[label] = hashlib.sha256(compiled.as_text().encode()).hexdigest()[:16]
    holder = {"inputs": inputs}

    def run(compiled=compiled, holder=holder, program=args.program):
      if program == "train":  # the step donates its state: carry the new one
        state, batch = holder["inputs"]
        state, metrics = compiled(state, batch)
        holder["inputs"] = (state, batch)
        jax.block_until_ready(metrics["loss"])
      else:
        jax.block_until_ready(compiled(*holder["inputs"]))

    runs[label] = run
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
      benchmark="ab_setting", program=args.program, setting=args.setting, values=values,
      size=args.size, batch=args.batch,
      rounds=args.rounds, median_step_s=median, b_over_a=median["b"] / median["a"],
      median_paired_a_minus_b_s=statistics.median(a - b for a, b in zip(times["a"], times["b"])),
      same_program=programs["a"] == programs["b"], programs=programs, step_s=times,
      jax=jax.__version__, load_average=os.getloadavg()[0],
  ), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
