"""What msjax's own programs cost per chip on a TPU pod, judged on a CPU host.

  .venv-tpu/bin/python bench/scale.py --topology v5e:16x16 --mesh data=64,fsdp=4 \\
      --config configs/pretrain_vitl.py --batch 1024 --program train [--set model.dtype=bfloat16 ...] \\
      [--dump DIR] [--timeout 600] [--codegen-wait 30]
  .venv-tpu/bin/python bench/scale.py --suite [--timeout 600]   # docs/SCALING.md's rows, a JSON list

Programs, each the function msjax itself jits, lowered from ShapeDtypeStructs
with the shardings of msjax/parallel.py (parameters and optimizer state by the
fsdp rule, examples over every chip):
  train         msjax.train.step's train step (jit_train_step(train_step_fn(make_loss_fn(...)))),
                exactly as train.py builds it
  predict       the Predictor's network program on the mesh (msjax.inference.depth_function(...).network,
                the jit a Predictor(mesh=...) calls), one anchor
  predict_auto  the same for anchor='auto' (MetricSolver.auto_heads: every anchor's heads)
  predict_multi MetricSolver.multi_anchor (every anchor's near, mask and far maps), jitted here
                with the same shardings and, as the Predictor's network, run per device
                under a shard_map over the batch axes (the Predictor does not call it)

The compile runs in a child process with `--xla_dump_to`. XLA's optimized,
partitioned HLO and its buffer assignment (one chip's program) appear in the
dump long before TPU code generation ends, which on a small host may not end
within the timeout: memory, FLOPs, bytes, collectives and loops are read from
the dump (bench/hlo_analysis.py) as soon as it is complete; when the compile
does finish, `compiled.memory_analysis()` / `cost_analysis()` are reported too
(`compile_finished`).

Needs libtpu (`pip install 'msjax[tpu]'`, best into its own venv), no TPU.
`--topology cpu:N` compiles for N host CPU devices instead (for testing this tool).

The roofline: roofline_s = max(flops / peak, bytes / bandwidth) per chip, with
XLA's FLOPs (loop bodies times their trip counts) and the bf16 dense peak;
mfu_ceiling = model FLOPs / (peak x roofline_s). Model FLOPs are the dot and
convolution FLOPs of the model's forward at the global batch, counted from its
jaxpr (a train step: 3x forward), per chip. A ceiling, not a measured MFU.
"""

from __future__ import annotations

import argparse
import ast
import functools
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(1, ROOT)  # config files import their neighbours as `configs.*`
import hlo_analysis  # noqa: E402  (bench/ is not a package)

PROGRAMS = ("train", "predict", "predict_auto", "predict_multi")

# Per chip, from Google Cloud's TPU pages (cloud.google.com/tpu/docs/v4, /v5e, /v5p, /v6e,
# "System architecture" tables): dense bf16 peak FLOP/s, HBM bandwidth (bytes/s), HBM capacity (bytes).
CHIPS = {
    "v4": dict(device_kind="TPU v4", peak_flops=275e12, hbm_bandwidth=1200e9, hbm_bytes=32 * 2 ** 30),
    "v5e": dict(device_kind="TPU v5 lite", peak_flops=197e12, hbm_bandwidth=819e9, hbm_bytes=16 * 2 ** 30),
    "v5p": dict(device_kind="TPU v5", peak_flops=459e12, hbm_bandwidth=2765e9, hbm_bytes=95 * 2 ** 30),
    "v6e": dict(device_kind="TPU v6 lite", peak_flops=918e12, hbm_bandwidth=1640e9, hbm_bytes=32 * 2 ** 30),
}

# docs/SCALING.md's tables: (topology, mesh, config, batch, program, overrides). The pod
# configs compute in bfloat16 with attention="blocked"; each row names what it measures.
VITL = "configs/pretrain_vitl.py"
VITS = "configs/pretrain_vitl.py:encoder=vits"
VITG = "configs/pretrain_vitl.py:encoder=vitg"
F32 = ("model.dtype=float32", "model.attention=xla")
BF16_XLA = ("model.dtype=bfloat16", "model.attention=xla")
BF16 = ("model.dtype=bfloat16", "model.attention=blocked")
SUITE = [
    ("v5e:2x2", "data=4,fsdp=1", VITS, 16, "train", F32),
    ("v5e:2x2", "data=4,fsdp=1", VITS, 16, "train", BF16),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "train", BF16_XLA),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "train", BF16),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "train", BF16 + ("model.remat_policy=dots_saveable",)),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "train", BF16 + ("model.remat_policy=full",)),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "train", BF16 + ("model.remat_policy=dots_with_no_batch_dims_saveable",)),
    ("v5e:16x16", "data=16,fsdp=16", VITL, 1024, "train", BF16),
    ("v5p:4x4x4", "data=16,fsdp=4", VITL, 512, "train", F32),
    ("v5p:4x4x4", "data=16,fsdp=4", VITL, 512, "train", BF16_XLA),
    ("v5p:4x4x4", "data=16,fsdp=4", VITL, 512, "train", BF16),
    ("v5p:4x4x4", "data=1,fsdp=64", VITG, 512, "train", BF16),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 2048, "predict", BF16),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 2048, "predict_auto", BF16),
    ("v5e:16x16", "data=64,fsdp=4", VITL, 1024, "predict_multi", BF16),
]

LIBTPU_MISSING = ("bench/scale.py: libtpu is not installed in this Python ({python}); it is what compiles "
                  "for TPU topologies. Install it into a separate venv: python3 -m venv .venv-tpu && "
                  ".venv-tpu/bin/pip install -e '.[tpu]'")


class UsageError(ValueError):
  """A bad argument: reported as one line, exit status 2."""


def parse_mesh(text: str) -> dict:
  """'data=16,fsdp=16' -> {'data': 16, 'fsdp': 16}."""
  mesh = {}
  for item in filter(None, text.split(",")):
    key, sep, value = item.partition("=")
    if not sep or key not in ("data", "fsdp") or not value.isdigit() or int(value) < 1:
      raise UsageError(f"--mesh {text!r}: expected data=N,fsdp=M (positive integers)")
    mesh[key] = int(value)
  return dict(data=mesh.get("data", 1), fsdp=mesh.get("fsdp", 1))


def topology_chips(topology: str) -> tuple[str, int]:
  """'v5e:16x16' -> ('v5e', 256); 'cpu:8' -> ('cpu', 8)."""
  kind, sep, dims = topology.partition(":")
  try:
    chips = math.prod(int(d) for d in dims.split("x"))
  except ValueError:
    chips = 0
  if not sep or chips < 1 or (kind not in CHIPS and kind != "cpu"):
    raise UsageError(f"--topology {topology!r}: expected KIND:AxB[xC] with KIND one of "
                     f"{sorted(CHIPS)} (or cpu:N)")
  return kind, chips


def load_config(spec: str):
  """A config file's get_config(arg) for 'path[:arg]' (configs are data, read by path)."""
  path, _, arg = spec.partition(":")
  if not os.path.isfile(path):
    raise UsageError(f"--config {path}: no such file")
  module_spec = importlib.util.spec_from_file_location("scale_config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  return module.get_config(arg or None)


def apply_overrides(config, overrides) -> None:
  """`key.sub=value` settings (values as Python literals, else strings); an unknown key fails."""
  for item in overrides:
    key, sep, text = item.partition("=")
    if not sep:
      raise UsageError(f"--set {item!r}: expected key=value")
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      value = text
    *parents, leaf = key.split(".")
    node = config
    for i, part in enumerate(parents):
      if part not in node:
        raise UsageError(f"--set {item}: the config has no key {'.'.join(parents[:i + 1])!r}")
      node = node[part]
    if not hasattr(node, "keys") or leaf not in node:
      raise UsageError(f"--set {item}: the config has no key {key!r}")
    try:
      node[leaf] = value
    except (TypeError, ValueError) as error:
      raise UsageError(f"--set {item}: {str(error).splitlines()[0]}") from None


# --- the child: build, lower and compile one program ------------------------------------------


class Lowerable:
  """A jitted function with its static keyword arguments bound: `.lower(*args)`."""

  def __init__(self, jitted, static: dict):
    self.jitted, self.static = jitted, static

  def lower(self, *args):
    return self.jitted.lower(*args, **self.static)


def _model_forward_flops(fn, *args) -> float:
  """Dot and convolution FLOPs in the jaxpr of fn(*args) (scans times their length)."""
  import jax
  import jax.extend.core  # noqa: F401  (Jaxpr, ClosedJaxpr)
  import numpy as np

  def conv_flops(eqn):
    lhs, rhs = (v.aval for v in eqn.invars[:2])
    out = eqn.outvars[0].aval
    dn = eqn.params["dimension_numbers"]
    kernel_spatial = math.prod(rhs.shape[d] for d in dn.rhs_spec[2:])
    in_features = rhs.shape[dn.rhs_spec[1]]  # already divided by feature_group_count
    # A transposed conv (lhs dilation) multiplies the inserted zeros: count only the real taps.
    dilation = math.prod(eqn.params.get("lhs_dilation") or (1,))
    return 2.0 * np.prod(out.shape) * kernel_spatial * in_features / dilation

  def count(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
      name = eqn.primitive.name
      if name == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval
        total += 2.0 * np.prod(eqn.outvars[0].aval.shape) * math.prod(lhs.shape[d] for d in lc)
      elif name == "conv_general_dilated":
        total += conv_flops(eqn)
      else:
        subs = [v for v in eqn.params.values() if isinstance(v, (jax.extend.core.Jaxpr, jax.extend.core.ClosedJaxpr))]
        subs += [b for v in eqn.params.values() if isinstance(v, (tuple, list))
                 for b in v if isinstance(b, (jax.extend.core.Jaxpr, jax.extend.core.ClosedJaxpr))]
        inner = [count(s.jaxpr if isinstance(s, jax.extend.core.ClosedJaxpr) else s) for s in subs]
        if not inner:
          continue
        if name == "cond":  # platform_dependent and friends: the costlier branch
          total += max(inner)
        else:
          total += sum(inner) * (eqn.params.get("length", 1) if name == "scan" else 1)
    return total

  return count(jax.make_jaxpr(fn)(*args).jaxpr)


def _devices(topology: str):
  import jax
  if topology.startswith("cpu:"):
    return jax.devices("cpu")
  from jax.experimental import topologies
  return topologies.get_topology_desc(platform="tpu", topology_name=topology).devices


def build_program(args, config):
  """(jitted function, abstract arguments, forward FLOPs at the global batch, image size)."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  from msjax import models, parallel
  from msjax.data import transforms
  from msjax import inference
  from msjax.models.layers import normalize_images
  from msjax.train import optimizer as optimizer_lib
  from msjax.train import state as state_lib
  from msjax.train import step as step_lib

  mesh_sizes = parse_mesh(args.mesh)
  devices = _devices(args.topology)
  mesh = parallel.make_mesh(mesh_sizes["data"], mesh_sizes["fsdp"], devices=devices)
  height, width = transforms.crop_shape(config.data.crop_size)
  batch = args.batch
  model_config = config.model
  # The topology's devices, so model.impl="auto" resolves as it would on the pod
  # ("reference" on TPU), not for this host's CPU.
  model = models.build_model(model_config, devices=devices)
  min_size = int((config.get("mesh") or {}).get("min_size_to_shard", 0))
  batch_sharding = parallel.batch_sharding(mesh)
  sds = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype, sharding=batch_sharding)
  images = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
  anchor_idx = jax.ShapeDtypeStruct((batch,), jnp.int32)

  if args.program == "train":
    optimizer, _ = optimizer_lib.make_optimizer(config.optimizer, int(config.total_steps))
    abstract, shardings = state_lib.abstract_train_state(
        model, model_config, optimizer, mesh, seed=int(config.seed), image_size=(height, width),
        min_size_to_shard=min_size)
    loss_fn = step_lib.make_loss_fn(model, model_config, config.get("loss") or {})
    step = step_lib.jit_train_step(step_lib.train_step_fn(loss_fn, optimizer), mesh, shardings)
    batch_args = dict(image=sds((batch, height, width, 3), jnp.uint8), depth=sds((batch, height, width), jnp.float32),
                      valid=sds((batch, height, width), jnp.bool_), index=sds((batch,), jnp.int32))
    forward = lambda p, x, i: model.apply({"params": p}, normalize_images(x), i)
    flops = 3 * _model_forward_flops(forward, abstract.params, images, anchor_idx)
    return step, (abstract, batch_args), flops

  params = models.param_shapes(model_config)  # traced through the reference form, as a TPU runs
  param_shardings = parallel.tree_shardings(params, mesh, min_size)
  params = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), params, param_shardings)
  x = sds((batch, height, width, 3), jnp.float32)
  if args.program == "predict_multi":
    def network(params, x):
      return model.apply({"params": params}, normalize_images(x * 255.0), method="multi_anchor")

    # Per device, as the Predictor runs its network: a plain jit of multi_anchor over
    # batch-split images does not keep the split through the heads (docs/SCALING.md).
    by_image = jax.sharding.PartitionSpec(parallel.BATCH_AXES)
    local = jax.shard_map(network, mesh=mesh, in_specs=(jax.sharding.PartitionSpec(), by_image),
                          out_specs=by_image, check_vma=False)
    fn = jax.jit(local, in_shardings=(param_shardings, batch_sharding), out_shardings=batch_sharding)
    flops = _model_forward_flops(network, params, images)
    return fn, (params, x), flops
  # The Predictor's own jitted network: its inputs' shardings are the ones a
  # Predictor(mesh=mesh) gives them (parameters by the fsdp rule, images split).
  programs = inference.depth_function(model, model_config, mesh)
  mode = "auto" if args.program == "predict_auto" else "fixed"
  idx = sds((batch,), jnp.int32)
  # Counted on the model's apply at the global batch (the jitted program runs it per
  # device under a shard_map, whose jaxpr holds one device's share).
  normalized = jax.ShapeDtypeStruct(images.shape, images.dtype)
  flops = _model_forward_flops(functools.partial(programs._apply, mode=mode), params, normalized, anchor_idx)
  return Lowerable(programs.network, dict(mode=mode, flip=False)), (params, x, idx), flops


def child_main(args) -> None:
  """Lowers (writes lowered.json), then compiles (writes compiled.json) into args.out."""
  config = load_config(args.config)
  apply_overrides(config, args.set)
  started = time.time()
  fn, abstract_args, model_flops = build_program(args, config)
  lowered = fn.lower(*abstract_args)
  module_name = str(lowered.compiler_ir().operation.attributes["sym_name"]).strip('"')
  from msjax import models
  info = dict(module=module_name, model_flops=model_flops, lower_s=round(time.time() - started, 1),
              dtype=str(config.model.get("dtype", "float32")),
              attention=str(config.model.get("attention") or "xla"),
              remat_policy=str(config.model.get("remat_policy") or "none"),
              impl=models.resolve_impl(config.model, devices=_devices(args.topology)))
  _write_json(os.path.join(args.out, "lowered.json"), info)
  compiled = lowered.compile()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  memory = compiled.memory_analysis()
  result = dict(compile_s=round(time.time() - started, 1),
                cost={k: float(v) for k, v in (cost or {}).items() if k in ("flops", "bytes accessed")},
                memory=None if memory is None else {
                    k: int(getattr(memory, f"{k}_size_in_bytes")) for k in ("argument", "output", "alias", "temp")})
  _write_json(os.path.join(args.out, "compiled.json"), result)


def _write_json(path, value):
  with open(path + ".tmp", "w") as f:
    json.dump(value, f)
  os.replace(path + ".tmp", path)


# --- the parent: run the child, watch the dump, analyse -------------------------------------------


def _dump_complete(path: str | None, sizes: dict) -> bool:
  """A dump file is complete when its size held still across two polls."""
  if path is None:
    return False
  size = os.path.getsize(path)
  stable = sizes.get(path) == size and size > 0
  sizes[path] = size
  return stable


def measure(args) -> dict:
  """Runs the child and returns the one JSON object of the module docstring."""
  kind, chips = topology_chips(args.topology)
  mesh = parse_mesh(args.mesh)
  if mesh["data"] * mesh["fsdp"] != chips:
    raise UsageError(f"--mesh {args.mesh}: data x fsdp = {mesh['data'] * mesh['fsdp']}, "
                     f"but {args.topology} has {chips} chips")
  if args.batch % chips:
    raise UsageError(f"--batch {args.batch} is not divisible by the {chips} chips of {args.topology}")
  if args.program not in PROGRAMS:
    raise UsageError(f"--program {args.program!r}: expected one of {PROGRAMS}")
  if kind != "cpu" and importlib.util.find_spec("libtpu") is None:
    raise UsageError(LIBTPU_MISSING.format(python=sys.executable))
  config = load_config(args.config)
  apply_overrides(config, args.set)  # fail here, in one line, before the child starts

  dump = args.dump or tempfile.mkdtemp(prefix="scale_dump_")
  os.makedirs(dump, exist_ok=True)
  out = tempfile.mkdtemp(prefix="scale_out_")
  env = dict(os.environ)
  flags = [f"--xla_dump_to={dump}", "--xla_dump_hlo_as_text"]
  if kind == "cpu":
    flags.append(f"--xla_force_host_platform_device_count={chips}")
    env["JAX_PLATFORMS"] = "cpu"
  env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", "")] + flags).strip()
  env.setdefault("TPU_ACCELERATOR_TYPE", "")  # no TPU here: libtpu only compiles
  command = [sys.executable, os.path.abspath(__file__), "--_child", out, "--topology", args.topology,
             "--mesh", args.mesh, "--config", args.config, "--batch", str(args.batch),
             "--program", args.program] + [a for s in args.set for a in ("--set", s)]
  log_path = os.path.join(out, "child.log")
  started = time.time()
  with open(log_path, "w") as log:
    child = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
  sizes, dump_ready_at, files = {}, None, (None, None)
  try:
    while True:
      finished = child.poll() is not None
      lowered = _read_json(os.path.join(out, "lowered.json"))
      if lowered is not None and dump_ready_at is None:
        files = hlo_analysis.find_dump(dump, lowered["module"])
        if all(_dump_complete(f, sizes) for f in files):
          dump_ready_at = time.time()
      elapsed = time.time() - started
      if finished or elapsed > args.timeout or (
          dump_ready_at is not None and time.time() - dump_ready_at > args.codegen_wait):
        break
      time.sleep(2.0)
  finally:
    if child.poll() is None:
      child.kill()
      child.wait()
  compiled = _read_json(os.path.join(out, "compiled.json"))
  lowered = _read_json(os.path.join(out, "lowered.json"))
  if lowered is None or (compiled is None and child.returncode not in (None, -9, 0)):
    # The exception's own line: jax appends a note about its filtered frames after it.
    tail = [line for line in open(log_path).read().strip().splitlines()
            if line.strip() and not line.startswith(("For simplicity", "-----"))][-1:] or ["(no output)"]
    raise RuntimeError(f"bench/scale.py: the compile of {args.program} failed ({log_path}): {tail[0]}")
  if files == (None, None) or None in files:
    files = hlo_analysis.find_dump(dump, lowered["module"])
  if None in files:
    raise RuntimeError(f"bench/scale.py: no optimized HLO and buffer assignment of {lowered['module']} in {dump} "
                       f"after {time.time() - started:.0f} s (raise --timeout)")
  result = summarize(args, kind, chips, mesh, lowered, compiled, files, time.time() - started)
  if not args.dump:
    shutil.rmtree(dump, ignore_errors=True)
  shutil.rmtree(out, ignore_errors=True)
  return result


def _read_json(path):
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def summarize(args, kind, chips, mesh, lowered, compiled, files, wall_s) -> dict:
  hlo_path, buffers_path = files
  with open(hlo_path) as f:
    ops = hlo_analysis.analyse_module(f.read())
  with open(buffers_path) as f:
    memory = hlo_analysis.analyse_buffer_assignment(f.read())
  per_chip = {k: memory[k] for k in ("argument", "output", "temp", "peak")}
  if compiled and compiled.get("memory"):
    m = compiled["memory"]
    per_chip = dict(argument=m["argument"], output=m["output"], temp=m["temp"],
                    peak=m["argument"] + m["output"] - m["alias"] + m["temp"])
  chip = CHIPS.get(kind)
  model_flops = lowered["model_flops"] / chips
  result = dict(
      topology=args.topology, mesh=mesh, chips=chips, program=args.program, config=args.config,
      overrides=list(args.set), batch=args.batch, images_per_chip=args.batch // chips, dtype=lowered["dtype"],
      impl=lowered.get("impl"), attention=lowered.get("attention"), remat_policy=lowered.get("remat_policy"),
      compile_finished=compiled is not None, lower_s=lowered["lower_s"], wall_s=round(wall_s, 1),
      per_chip_bytes=per_chip, hbm_bytes=chip and chip["hbm_bytes"],
      fits=None if chip is None else per_chip["peak"] <= chip["hbm_bytes"],
      flops_per_chip=ops["flops"], model_flops_per_chip=model_flops,
      bytes_accessed_per_chip=ops["bytes_accessed"], transcendentals_per_chip=ops["transcendentals"],
      collectives=ops["collectives"], dot_dtypes=ops["dot_dtypes"],
      largest_buffers=memory["largest_buffers"], sequential_loops=ops["sequential_loops"],
      most_bytes_accessed=ops["most_bytes_accessed"],
      encoder_weight_gathers=encoder_weight_gathers(ops["all_gathers_by_layer"]))
  if compiled:
    result["xla_cost_analysis"] = compiled["cost"]
  if chip is not None:
    roofline = max(ops["flops"] / chip["peak_flops"], ops["bytes_accessed"] / chip["hbm_bandwidth"])
    result.update(peak_flops=chip["peak_flops"], hbm_bandwidth=chip["hbm_bandwidth"],
                  compute_s=ops["flops"] / chip["peak_flops"], memory_s=ops["bytes_accessed"] / chip["hbm_bandwidth"],
                  roofline_s=roofline, mfu_ceiling=model_flops / (chip["peak_flops"] * roofline) if roofline else None)
  return result


def encoder_weight_gathers(by_layer: dict) -> dict:
  """Per pass, how often the most-gathered encoder layer's weights are all-gathered
  (`max`, the target is 1) over how many layers (`layers`) and in all (`total`)."""
  summary = {}
  for phase, counts in by_layer.items():
    encoder = {layer: n for layer, n in counts.items() if "/blocks_" in layer}
    summary[phase] = dict(max=max(encoder.values(), default=0), layers=len(encoder),
                          total=sum(encoder.values()))
  return summary


def _row_args(row, index, args):
  topology, mesh, config, batch, program, overrides = row
  dump = os.path.join(args.dump, f"row{index:02d}") if args.dump else None
  return argparse.Namespace(topology=topology, mesh=mesh, config=config, batch=batch, program=program,
                            set=list(overrides), dump=dump, timeout=args.timeout, codegen_wait=args.codegen_wait)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--topology", default="v5e:16x16")
  parser.add_argument("--mesh", default="data=64,fsdp=4")
  parser.add_argument("--config", default=VITL, help="a config file, path[:arg]")
  parser.add_argument("--batch", type=int, default=1024, help="global batch (images)")
  parser.add_argument("--program", default="train", choices=PROGRAMS)
  parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="config override, e.g. model.dtype=bfloat16 (repeatable)")
  parser.add_argument("--dump", help="keep the XLA dump in this folder (--suite: one subfolder a row)")
  parser.add_argument("--timeout", type=float, default=600.0, help="seconds before the compile is given up")
  parser.add_argument("--codegen-wait", type=float, default=30.0,
                      help="seconds to wait for code generation once the dump is complete")
  parser.add_argument("--suite", action="store_true", help="run docs/SCALING.md's rows; print a JSON list")
  parser.add_argument("--_child", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  os.chdir(ROOT)
  if args._child:
    args.out = args._child
    child_main(args)
    return 0
  try:
    if args.suite:
      rows = []
      for index, row in enumerate(SUITE):
        try:
          rows.append(measure(_row_args(row, index, args)))
        except RuntimeError as error:
          rows.append(dict(row=list(row), error=str(error)))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
      print(json.dumps(rows, indent=1))
    else:
      print(json.dumps(measure(args), indent=1))
  except (UsageError, RuntimeError) as error:
    print(error, file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
