"""Where the time goes: a `jax.profiler` trace of one msjax program, per XLA op,
grouped by the part of the model it belongs to and by the kind of op.

  .venv/bin/python bench/xla_profile.py [--program forward|auto|multi_anchor|train] [--encoder vits]
                                    [--size 518] [--batch 1] [--runs 3] [--top 12]

Programs (random weights, float32): `forward` is Metric-Solver with one anchor
(encoder, near and far heads), `auto` what the `auto` rule reads (8 near
heads, the largest anchor's far head), `multi_anchor` both heads for all 8
anchors, `train` the train step of
bench/train_step.py (loss, gradient, AdamW). The program is compiled, run
once, then traced for `--runs` runs with XLA:CPU's per-op trace events
(`--xla_cpu_enable_xprof_traceme`). Each op of the compiled HLO is named by
the Flax module path of its source (`compiled.as_text()` metadata), so the
time per op adds up by part: encoder attention, MLP, LayerNorm, ...; DPT
reassemble, fusion blocks, output convolutions, resizes. Prints one JSON
object: the traced op time per run, the wall time per run, and the shares.

XLA's own convolutions emit no trace event (jaxlib 0.10.2), only YNNPACK's
do; msjax's CPU options (`msjax.xla_options`) leave the heads' 3x3 convs to
XLA, so their time is in the wall time and in no part (`convolution` near 0).
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import json
import os
import re
import sys
import tempfile
import time

# Per-op trace events must be compiled in: set before jax is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from msjax import models, xla_options  # noqa: E402

# (part, regular expression on the op's source path), first match wins.
PARTS = (
    ("optimizer", r"optax|adamw|scale_by|clip|apply_updates|opt_state"),
    ("loss", r"loss|encode_targets|sigmoid_binary|bce"),
    ("encoder patch + position embedding", r"pretrained/(patch_embed|interpolate|pos_embed)|_position"),
    ("encoder attention", r"pretrained/.*attn"),
    ("encoder MLP", r"pretrained/.*(mlp|ffn|fc1|fc2|gelu)"),
    ("encoder LayerNorm", r"pretrained/.*norm"),
    ("encoder other", r"pretrained"),
    ("head resizes (bilinear)", r"head/.*(resize|_resample|gather)"),
    ("head reassemble (projects, resize layers)", r"head/(projects|resize_layers|anchor_proj)"),
    ("head layer*_rn", r"head/scratch/layer\d_rn"),
    ("head fusion blocks (refinenet)", r"head/scratch/refinenet"),
    # The banded output layers (msjax/kernels/model/output_layers.py) run in a loop
    # whose ops carry no module names: scratch/while.
    ("head output layers (banded)", r"head/(scratch/(output_conv|while)|mask_conv)"),
    ("head other", r"head"),
)
KINDS = (("convolution", r"conv"), ("dot / matmul", r"dot|ynn|xnn|gemm"), ("gather", r"gather"),
         ("scatter", r"scatter"), ("reduce", r"reduce"), ("transpose / copy", r"transpose|copy"),
         ("elementwise fusion", r"fusion"))


def program(name: str, encoder: str, size: int, batch: int):
  """(jitted function, its arguments) for one of the programs."""
  if name == "train":
    bench = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, bench)
    import train_step  # bench/train_step.py: the same step it times against PyTorch (vits)
    step, state, global_batch = train_step.msjax_program(size, batch)
    return step, (state, global_batch)
  config = models.model_config("metric_solver", encoder)
  model = models.build_model(config)
  params = models.init_params(config, jax.random.key(0))
  images = jnp.asarray(np.random.default_rng(0).normal(size=(batch, size, size, 3)), jnp.float32)
  jit = functools.partial(jax.jit, compiler_options=xla_options.compiler_options())  # as msjax's predictors
  if name == "forward":
    fn = jit(lambda p, x: model.apply({"params": p}, x, jnp.full((x.shape[0],), 3, jnp.int32)))
  elif name in ("auto", "multi_anchor"):
    method = "auto_heads" if name == "auto" else "multi_anchor"
    fn = jit(lambda p, x: model.apply({"params": p}, x, method=method))
  else:
    raise SystemExit(f"bench/xla_profile.py: --program {name!r}: expected forward, auto, multi_anchor or train")
  return fn, (params, images)


def op_sources(hlo_text: str) -> dict[str, str]:
  """HLO instruction name -> the source path of its metadata (a fusion without
  its own takes that of its called computation's root)."""
  sources, roots, calls = {}, {}, {}
  computation = None
  for line in hlo_text.splitlines():
    header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) ", line)
    if header and line.rstrip().endswith("{"):
      computation = header.group(1)
      continue
    instruction = re.match(r"^\s*(ROOT )?%([\w.\-]+) = ", line)
    if not instruction:
      continue
    name = instruction.group(2)
    source = re.search(r'op_name="([^"]*)"', line)
    if source:
      sources[name] = source.group(1)
    if instruction.group(1) and source:
      roots[computation] = source.group(1)
    called = re.search(r"calls=%?([\w.\-]+)", line)
    if called:
      calls[name] = called.group(1)
  for name, callee in calls.items():
    sources.setdefault(name, roots.get(callee, ""))
  return sources


def classify(text: str, table) -> str:
  for label, pattern in table:
    if re.search(pattern, text, re.IGNORECASE):
      return label
  return "other"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--program", default="forward")
  parser.add_argument("--encoder", default="vits")
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=1)
  parser.add_argument("--runs", type=int, default=3)
  parser.add_argument("--top", type=int, default=12)
  args = parser.parse_args()

  fn, fn_args = program(args.program, args.encoder, args.size, args.batch)
  if args.program != "train":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from forward import flops as forward_flops  # bench/forward.py: the FLOP count it reports
  compiled = fn.lower(*fn_args).compile()
  sources = op_sources(compiled.as_text())
  holder = list(fn_args)

  def run():
    out = compiled(*holder)
    if args.program == "train":  # the step donates its state: carry the new one
      holder[0], out = out
    jax.block_until_ready(out)

  run()
  trace_dir = tempfile.mkdtemp(prefix="msjax_profile_")
  jax.profiler.start_trace(trace_dir)
  started = time.perf_counter()
  for _ in range(args.runs):
    run()
  wall = (time.perf_counter() - started) / args.runs
  jax.profiler.stop_trace()

  from jax.profiler import ProfileData
  path = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))[-1]
  per_op = collections.Counter()
  for plane in ProfileData.from_file(path).planes:
    for line in plane.lines:
      for event in line.events:
        stats = dict(event.stats)
        if "hlo_op" in stats and not event.name.startswith("end:"):
          per_op[stats["hlo_op"]] += event.duration_ns / 1e9 / args.runs
  total = sum(per_op.values())
  parts, kinds = collections.Counter(), collections.Counter()
  for op, seconds in per_op.items():
    parts[classify(sources.get(op, ""), PARTS)] += seconds
    kinds[classify(op, KINDS)] += seconds
  share = lambda counter: {k: dict(s=round(v, 4), share=round(v / total, 3)) for k, v in counter.most_common()}
  result = dict(
      benchmark="profile", program=args.program, encoder=args.encoder, input=[args.batch, args.size, args.size, 3],
      wall_s_per_run=round(wall, 4), traced_op_s_per_run=round(total, 4),
      note="op times are summed over threads; XLA runs independent ops concurrently, so they can exceed the "
           "wall time; XLA's own convolutions (msjax's heads' 3x3 convs on CPU) emit no trace event and are "
           "in no part",
      by_part=share(parts), by_op_kind=share(kinds),
      top_ops=[dict(op=op, s=round(s, 4), share=round(s / total, 3), source=sources.get(op, ""))
               for op, s in per_op.most_common(args.top)],
      flops=forward_flops(fn, *fn_args) if args.program != "train" else None,
      jax=jax.__version__, load_average=os.getloadavg()[0],
  )
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
