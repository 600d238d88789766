"""What a compiled XLA program costs per device, read from its text dumps.

Pure functions over two files that `XLA_FLAGS=--xla_dump_to=DIR
--xla_dump_hlo_as_text` writes for every module:

  *after_optimizations.txt                    the partitioned, optimized HLO (one device's program)
  *after_optimizations-buffer-assignment.txt  where every buffer of it lives

They appear long before the final code generation ends, so a TPU program can
be judged on a CPU host whose compile never finishes (bench/scale.py).

FLOPs follow XLA's HloCostAnalysis: a dot is 2 x output elements x contracted
size, a convolution 2 x the multiply-adds of its valid window positions, an
elementwise op one per output element (transcendentals counted apart), a
reduce (input - output elements) x its reducer's ops. Bytes accessed are the
operand and result bytes of every top-level op (a fusion by its parameters and
result). `loop_weighted=False` counts a while loop's body once, as
`compiled.cost_analysis()` does; the default multiplies it by the loop's
known trip count, which is what the device really executes.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import re
from collections import Counter, defaultdict

DTYPE_BYTES = {
    "pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4,
    "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16, "s4": 0.5, "u4": 0.5, "s2": 0.25,
    "u2": 0.25, "f8e4m3fn": 1, "f8e5m2": 1, "f8e4m3": 1, "f8e4m3fnuz": 1, "f8e5m2fnuz": 1,
    "f8e4m3b11fnuz": 1, "f8e3m4": 1, "f4e2m1fn": 0.5, "f8e8m0fnu": 1, "token": 0,
}
_ARRAY = re.compile(r"\b(" + "|".join(sorted(DTYPE_BYTES, key=len, reverse=True)) + r")\[([\d,]*)\]")
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*\(.*\)\s*->\s*.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_CALLED = re.compile(r"\b(calls|body|condition|branch_computations|true_computation|false_computation|"
                     r"async_execution_thread_computation)=(\{[^}]*\}|%?[\w.\-]+)")
_TO_APPLY = re.compile(r"\bto_apply=%?([\w.\-]+)")

# XLA's HloCostAnalysis: one flop per output element, or one transcendental.
ELEMENTWISE = frozenset("""
abs add and atan2 ceil clamp compare complex convert divide floor imag is-finite maximum minimum multiply
negate not or popcnt real remainder round-nearest-afz round-nearest-even select shift-left
shift-right-arithmetic shift-right-logical sign subtract xor clz stochastic-convert
""".split())
TRANSCENDENTAL = frozenset("""
cbrt cosine erf exponential exponential-minus-one log log-plus-one logistic power rsqrt sine sqrt tan tanh
""".split())
COLLECTIVES = ("all-gather", "all-reduce", "reduce-scatter", "all-to-all", "collective-permute",
               "ragged-all-to-all", "collective-broadcast")
# Ops that move no data of their own (views, plumbing, control).
_FREE = frozenset("""
parameter constant get-tuple-element bitcast while conditional call after-all partition-id replica-id
add-dependency opt-barrier domain
""".split())


@dataclasses.dataclass
class Instruction:
  name: str
  shape: str           # the result shape as printed, e.g. 'f32[8,16]{1,0}' or a tuple
  opcode: str
  operands: list[str]  # operand instruction names
  attrs: str           # everything after the operand list
  computation: str


@dataclasses.dataclass
class Module:
  computations: dict[str, list[Instruction]]
  entry: str
  shapes: dict[str, str]  # instruction name -> result shape (names are unique in a module)


def _balanced(text: str, start: int) -> int:
  """Index just past the bracket group opening at text[start] ('(' or '{')."""
  open_char = text[start]
  close_char = {"(": ")", "{": "}", "[": "]"}[open_char]
  depth = 0
  for i in range(start, len(text)):
    if text[i] == open_char:
      depth += 1
    elif text[i] == close_char:
      depth -= 1
      if depth == 0:
        return i + 1
  raise ValueError(f"HLO text: unbalanced {open_char!r} in {text[:120]!r}")


def _parse_instruction(line: str, computation: str) -> Instruction | None:
  match = _INSTRUCTION.match(line)
  if not match:
    return None
  name, rest = match.group(2), match.group(3)
  if rest.startswith("("):
    end = _balanced(rest, 0)
  else:
    end = rest.find(" ")
    if end < 0:
      return None
  shape, rest = rest[:end], rest[end:].lstrip()
  opcode_match = re.match(r"([\w\-]+)\(", rest)
  if not opcode_match:
    return None
  opcode = opcode_match.group(1)
  args_end = _balanced(rest, len(opcode))
  args = rest[len(opcode) + 1:args_end - 1]
  operands = re.findall(r"%([\w.\-]+)", args) if "%" in args else []
  if not operands and opcode not in ("parameter", "constant", "iota", "partition-id", "replica-id", "after-all"):
    # Dumps printed without '%' sigils: names are the tokens that are not shapes.
    operands = [tok for tok in re.findall(r"[\w.\-]+", _ARRAY.sub("", args)) if not tok.isdigit()]
  return Instruction(name, shape, opcode, operands, rest[args_end:], computation)


def parse_module(text: str) -> Module:
  """The computations of one module's HLO text (as `--xla_dump_hlo_as_text` writes it)."""
  computations: dict[str, list[Instruction]] = {}
  shapes: dict[str, str] = {}
  entry, current = None, None
  for line in text.splitlines():
    header = _HEADER.match(line)
    if header and not line.startswith(" "):
      current = header.group(2)
      computations[current] = []
      if header.group(1):
        entry = current
      continue
    if line.startswith("}"):
      current = None
      continue
    if current is None:
      continue
    instruction = _parse_instruction(line, current)
    if instruction is not None:
      computations[current].append(instruction)
      shapes[instruction.name] = instruction.shape
  if entry is None:
    raise ValueError("HLO text: no ENTRY computation (is this an *after_optimizations.txt file?)")
  return Module(computations, entry, shapes)


def arrays(shape: str) -> list[tuple[str, tuple[int, ...]]]:
  """(dtype, dims) of every array in a shape string, a tuple's in order."""
  return [(dtype, tuple(int(d) for d in dims.split(",") if d)) for dtype, dims in _ARRAY.findall(shape)]


def shape_bytes(shape: str) -> int:
  """Bytes of a shape (a tuple's arrays summed; layouts and tiling ignored)."""
  return int(sum(DTYPE_BYTES[dtype] * math.prod(dims) for dtype, dims in arrays(shape)))


_LAID_OUT = re.compile(r"\b(" + "|".join(sorted(DTYPE_BYTES, key=len, reverse=True)) + r")\[([\d,]*)\](\{[^}]*\})?")
_MEMORY_SPACE = re.compile(r"S\((\d+)\)")


def hbm_bytes(shape: str) -> int:
  """Bytes of a shape's arrays that live in device memory (HBM): arrays whose layout
  names another memory space (`{...S(1)}`: TPU's on-chip memory, placed there by
  XLA's memory-space assignment) are not HBM traffic."""
  total = 0
  for dtype, dims, layout in _LAID_OUT.findall(shape):
    space = _MEMORY_SPACE.search(layout or "")
    if space is None or space.group(1) == "0":
      total += DTYPE_BYTES[dtype] * math.prod(int(d) for d in dims.split(",") if d)
  return int(total)


def _elements(shape: str) -> int:
  found = arrays(shape)
  return math.prod(found[0][1]) if found else 0


def _dims(attrs: str, key: str) -> list[int]:
  match = re.search(rf"\b{key}=\{{([\d,]*)\}}", attrs)
  return [int(d) for d in match.group(1).split(",") if d] if match else []


def trip_count(instruction: Instruction) -> int | None:
  """A while loop's trip count from XLA's backend config (`known_trip_count`), if known."""
  match = re.search(r'"known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"(\d+)"', instruction.attrs)
  return int(match.group(1)) if match else None


def _called(instruction: Instruction) -> list[tuple[str, str]]:
  out = []
  for key, value in _CALLED.findall(instruction.attrs):
    for name in re.findall(r"[\w.\-]+", value.strip("{}")):
      out.append((key, name.lstrip("%")))
  return out


def multiplicities(module: Module, loop_weighted: bool = True) -> dict[str, float]:
  """How many times each computation reachable by control flow or fusion runs per call
  of the entry (reducers and other `to_apply` bodies are not in it: their op counts
  belong to the instruction that applies them)."""
  counts: dict[str, float] = defaultdict(float)

  def visit(name: str, times: float) -> None:
    if name not in module.computations:
      return
    counts[name] += times
    for instruction in module.computations[name]:
      if instruction.opcode in ("async-update", "async-done"):
        continue  # the same computation as its async-start: runs once
      for key, callee in _called(instruction):
        factor = 1.0
        if instruction.opcode == "while" and loop_weighted:
          trips = trip_count(instruction)
          factor = float(trips if trips is not None else 1)
          if key == "condition":
            factor += 1.0
        visit(callee, times * factor)

  visit(module.entry, 1.0)
  return dict(counts)


def _reducer_flops(module: Module, instruction: Instruction) -> int:
  match = _TO_APPLY.search(instruction.attrs)
  if not match or match.group(1) not in module.computations:
    return 1
  return sum(1 for i in module.computations[match.group(1)] if i.opcode in ELEMENTWISE) or 1


def _window(attrs: str) -> dict[str, list]:
  match = re.search(r"window=\{([^}]*)\}", attrs)
  fields = {}
  if match:
    for item in match.group(1).split():
      key, _, value = item.partition("=")
      fields[key] = value.split("x")
  return fields


def convolution_flops(instruction: Instruction, shapes: dict[str, str]) -> int:
  """2 x multiply-adds over the valid (output, kernel) positions, as HloCostAnalysis counts."""
  lhs = arrays(shapes[instruction.operands[0]])[0][1]
  rhs = arrays(shapes[instruction.operands[1]])[0][1]
  out = arrays(instruction.shape)[0][1]
  labels = re.search(r"dim_labels=(\w+)_(\w+)->(\w+)", instruction.attrs)
  lhs_l, rhs_l, out_l = labels.groups()
  window = _window(instruction.attrs)
  spatial = [c for c in lhs_l if c not in "bf"]
  fma = 1
  for i, label in enumerate(spatial):
    in_size = lhs[lhs_l.index(label)]
    k_size = rhs[rhs_l.index(label)]
    o_size = out[out_l.index(label)]
    stride = int(window.get("stride", ["1"] * len(spatial))[i])
    pad_low = int(window.get("pad", ["0_0"] * len(spatial))[i].split("_")[0])
    lhs_dil = int(window.get("lhs_dilate", ["1"] * len(spatial))[i])
    rhs_dil = int(window.get("rhs_dilate", ["1"] * len(spatial))[i])
    valid = 0
    for k in range(k_size):
      for o in range(o_size):
        undilated = o * stride - pad_low + k * rhs_dil
        if undilated % lhs_dil == 0 and 0 <= undilated // lhs_dil < in_size:
          valid += 1
    fma *= valid
  groups = int((re.search(r"feature_group_count=(\d+)", instruction.attrs) or [0, 1])[1])
  batch_groups = int((re.search(r"batch_group_count=(\d+)", instruction.attrs) or [0, 1])[1])
  in_features = lhs[lhs_l.index("f")]
  out_features = rhs[rhs_l.index("o")]
  batch = lhs[lhs_l.index("b")]
  return 2 * fma * (in_features // groups) * out_features * (batch // batch_groups)


def dot_flops(instruction: Instruction, shapes: dict[str, str]) -> int:
  lhs = arrays(shapes[instruction.operands[0]])[0][1]
  contracted = math.prod(lhs[d] for d in _dims(instruction.attrs, "lhs_contracting_dims"))
  return 2 * _elements(instruction.shape) * contracted


def instruction_flops(module: Module, instruction: Instruction) -> tuple[int, int]:
  """(flops, transcendentals) of one instruction by XLA's rules (0 for what it does not count)."""
  op = instruction.opcode
  if op == "dot":
    return dot_flops(instruction, module.shapes), 0
  if op == "convolution":
    return convolution_flops(instruction, module.shapes), 0
  if op in ELEMENTWISE:
    return _elements(instruction.shape), 0
  if op in TRANSCENDENTAL:
    return 0, _elements(instruction.shape)
  if op == "reduce":
    n_in = _elements(module.shapes.get(instruction.operands[0], ""))
    n_out = sum(math.prod(d) for _, d in arrays(instruction.shape)) // max(len(instruction.operands) // 2, 1)
    return (n_in - n_out) * _reducer_flops(module, instruction), 0
  if op in ("all-reduce", "all-reduce-start", "reduce-scatter"):
    return _elements(instruction.shape) * _reducer_flops(module, instruction), 0
  if op == "reduce-window":
    return reduce_window_flops(module, instruction) * _reducer_flops(module, instruction), 0
  return 0, 0


def reduce_window_flops(module: Module, instruction: Instruction) -> int:
  """Reductions in a reduce-window: output elements times the window, by XLA's rule,
  except along a dim whose window spans the whole padded row (size 2n-1, n-1 padding
  each side, stride 1). That is how XLA on TPU writes `broadcast(reduce(x))` (the
  softmax's max and sum): each row is reduced once and broadcast, n per row, not
  the n^2 of XLA's own count, which would make such a program look compute-bound.
  """
  window = _window(instruction.attrs)
  sizes = [int(v) for v in window.get("size", [])]
  pads = window.get("pad", ["0_0"] * len(sizes))
  strides = [int(v) for v in window.get("stride", ["1"] * len(sizes))]
  found = arrays(module.shapes.get(instruction.operands[0], "")) if instruction.operands else []
  dims = found[0][1] if found else ()
  per_output = 1
  broadcast_rows = False
  for axis, size in enumerate(sizes):
    n = dims[axis] if axis < len(dims) else 0
    if n > 1 and size == 2 * n - 1 and pads[axis] == f"{n - 1}_{n - 1}" and strides[axis] == 1:
      broadcast_rows = True
    else:
      per_output *= size
  if broadcast_rows:
    return _elements(module.shapes.get(instruction.operands[0], "")) * per_output
  return _elements(instruction.shape) * per_output


def _inner_computations(module: Module) -> set[str]:
  """Fusion bodies and async-wrapped computations: their ops read and write no memory of
  their own (the fusion or async-start instruction that calls them does)."""
  return {callee for comp in module.computations.values() for i in comp
          if i.opcode == "fusion" or i.opcode.startswith("async-")
          for key, callee in _called(i) if key == "calls"}


_SLICES = ("slice", "dynamic-slice")


def _async_root(module: Module, instruction: Instruction) -> str | None:
  """The opcode an async-start wraps (the root of its called computation)."""
  for key, callee in _called(instruction):
    if key == "calls" and module.computations.get(callee):
      return module.computations[callee][-1].opcode
  return None


def instruction_bytes(module: Module, instruction: Instruction) -> int:
  """HBM bytes a top-level op reads and writes (`hbm_bytes` of its operands and result;
  a tuple: 8-byte pointers, as XLA counts it).

  An async-start's shape is (operands, result, context): only the result is
  written. A slice reads only what it keeps (XLA's cost analysis counts it so).
  """
  if instruction.opcode in _FREE:
    return 0
  if instruction.opcode == "tuple":
    return 8 * len(instruction.operands)
  if instruction.opcode.endswith("-done"):
    return 0  # its -start counted the transfer
  result = instruction.shape
  wrapped = instruction.opcode
  if instruction.opcode.endswith("-start") and result.startswith("("):
    inner = result[1:_balanced(result, 0) - 1]
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(inner):  # split the top-level tuple
      depth += ch in "({[" and 1 or (ch in ")}]" and -1 or 0)
      if ch == "," and depth == 0:
        parts.append(inner[start:i])
        start = i + 1
    parts.append(inner[start:])
    if len(parts) >= 2:
      result = parts[1]  # (operands, result, context...)
    if instruction.opcode == "async-start":
      wrapped = _async_root(module, instruction) or wrapped
  result_bytes = hbm_bytes(result)
  operand_bytes = sum(hbm_bytes(module.shapes.get(name, "")) for name in instruction.operands)
  if wrapped in _SLICES:
    operand_bytes = min(operand_bytes, shape_bytes(result))
  return operand_bytes + result_bytes


def collective_kind(opcode: str) -> str | None:
  base = opcode[:-len("-start")] if opcode.endswith("-start") else opcode
  return base if base in COLLECTIVES else None


def collective_bytes(module: Module, instruction: Instruction) -> int:
  """The data a collective moves per device: the larger of its input and output
  (an all-gather's gathered result, a reduce-scatter's full input)."""
  operand = sum(shape_bytes(module.shapes.get(name, "")) for name in instruction.operands)
  result = arrays(instruction.shape)
  if instruction.opcode.endswith("-start") and instruction.shape.startswith("(") and len(result) >= 2:
    # async start: (operands..., results...); the results are the second half
    half = len(result) // 2
    result_bytes = int(sum(DTYPE_BYTES[d] * math.prod(s) for d, s in result[half:]))
  else:
    result_bytes = shape_bytes(instruction.shape)
  return max(operand, result_bytes)


def analyse_module(text: str, loop_weighted: bool = True, top: int = 5) -> dict:
  """FLOPs, bytes, collectives, dot dtypes and loops of one device's optimized HLO text.

  Returns dict(flops, transcendentals, bytes_accessed, collectives {kind: {count, bytes}},
  dot_dtypes {'bf16xbf16->f32': count}, sequential_loops [{name, trip_count, runs, op_name}],
  most_bytes_accessed: the `top` ops that read and write the most, loops weighted,
  all_gathers_by_layer {'forward' | 'backward': {layer: count}}: see `gather_layer`).
  Collectives are counted once per channel_id (every piece of a split collective
  shares it); one without a channel id counts on its own.
  """
  module = parse_module(text)
  times = multiplicities(module, loop_weighted)
  inner = _inner_computations(module)
  heaviest = []
  flops = transcendentals = bytes_accessed = 0.0
  collectives: dict[str, dict] = {}
  dot_dtypes: Counter = Counter()
  loops = []
  gathers: dict[str, Counter] = {"forward": Counter(), "backward": Counter()}
  # One collective per channel: XLA:TPU's async collective fusion splits a
  # collective into a start, continuations fused into compute, and a done, each
  # holding a copy of the op under the collective's one channel_id.
  pieces: dict[tuple, tuple] = {}
  for name, count in times.items():
    top_level = name not in inner
    for instruction in module.computations[name]:
      f, t = instruction_flops(module, instruction)
      flops += f * count
      transcendentals += t * count
      if top_level:
        moved = instruction_bytes(module, instruction) * count
        bytes_accessed += moved
        heaviest.append((moved, instruction))
      kind = collective_kind(instruction.opcode)
      if kind is not None:
        key = (kind, _channel_id(instruction) or instruction.name)
        moved = collective_bytes(module, instruction)
        runs, size, op_name = pieces.get(key, (0, 0, _op_name(instruction)))
        pieces[key] = (max(runs, count), max(size, moved), op_name)
      if instruction.opcode in ("dot", "convolution"):
        lhs, rhs = (arrays(module.shapes.get(o, ""))[0][0] for o in instruction.operands[:2])
        dot_dtypes[f"{lhs}x{rhs}->{arrays(instruction.shape)[0][0]}"] += int(count)
      if instruction.opcode == "while":
        loops.append(dict(name=instruction.name, trip_count=trip_count(instruction), runs=int(count),
                          op_name=_op_name(instruction)))
  for (kind, _), (runs, size, op_name) in pieces.items():
    entry = collectives.setdefault(kind, dict(count=0, bytes=0))
    entry["count"] += int(runs)
    entry["bytes"] += int(size * runs)
    layer = gather_layer(op_name) if kind == "all-gather" else None
    if layer is not None:
      gathers[layer[0]][layer[1]] += int(runs)
  heaviest.sort(key=lambda item: -item[0])
  by_bytes = [dict(name=i.name, opcode=i.opcode, bytes=int(moved), shape=i.shape.split("{")[0],
                   op_name=_op_name(i)) for moved, i in heaviest[:top]]
  return dict(flops=int(flops), transcendentals=int(transcendentals), bytes_accessed=int(bytes_accessed),
              collectives=collectives, dot_dtypes=dict(dot_dtypes), sequential_loops=loops,
              most_bytes_accessed=by_bytes, all_gathers_by_layer={k: dict(v) for k, v in gathers.items()})


_WRAPPER = re.compile(r"(?:transpose|jvp|vmap|remat|checkpoint|rematted_computation|pjit|jit)\(([^()]*)\)")


def gather_layer(op_name: str | None) -> tuple[str, str] | None:
  """('forward' | 'backward', layer path) of an all-gather from its op_name metadata:
  the scope of the op that consumes the gathered array, e.g.
  'jit(train_step)/transpose(jvp(MetricSolver))/pretrained/blocks_9/mlp/fc2/dot_general'
  -> ('backward', 'MetricSolver/pretrained/blocks_9/mlp/fc2'). XLA names a gather
  after its first user, so a weight's gathers are counted per layer and pass."""
  if not op_name or "/" not in op_name:
    return None
  backward = "transpose(" in op_name
  path = op_name.split("/", 1)[1]
  while _WRAPPER.search(path):
    path = _WRAPPER.sub(r"\1", path)
  parts = [p for p in path.split("/") if p][:-1]  # the last part is the primitive
  return ("backward" if backward else "forward"), "/".join(parts)


def _channel_id(instruction: Instruction) -> str | None:
  match = re.search(r"\bchannel_id=(\d+)", instruction.attrs)
  return match.group(1) if match else None


def _op_name(instruction: Instruction) -> str | None:
  match = re.search(r'op_name="([^"]*)"', instruction.attrs)
  return match.group(1) if match else None


_ALLOCATION = re.compile(r"^allocation (\d+): size (\d+)(.*)$")
_VALUE = re.compile(r"^\s*value: <\d+ ([^ >]+)[^>]*> \(size=(\d+),offset=(\d+)\): (.*)$")


def analyse_buffer_assignment(text: str, top: int = 5) -> dict:
  """Per-device memory from a `*buffer-assignment.txt`: bytes by kind and the largest values.

  argument: entry parameters; output: the result (an output aliased to a donated
  parameter counts once, as an argument); constant: literals; temp: XLA's
  preallocated temporaries and any other non-thread-local allocation (as
  `memory_analysis()` counts them); peak = the sum, every allocation once (what
  the device must hold). Only memory space 0 (HBM; TPU's S(1) is on-chip).
  """
  argument = output = temp = constant = 0
  values = []
  current_kind = None
  for line in text.splitlines():
    match = _ALLOCATION.match(line)
    if match:
      size, desc = int(match.group(2)), match.group(3)
      color = re.search(r"color=(\d+)|color (\d+)", desc)
      if "thread-local" in desc or (color and (color.group(1) or color.group(2)) != "0"):
        current_kind = None
        continue
      if "constant" in desc:
        constant += size
        current_kind = "constant"
      elif "parameter" in desc:
        argument += size
        current_kind = "argument"
      elif "output shape" in desc or "maybe-live-out" in desc:
        output += size
        current_kind = "output"
      else:
        temp += size
        current_kind = "temp"
      continue
    value = _VALUE.match(line)
    if value and current_kind is not None:
      values.append(dict(name=value.group(1), bytes=int(value.group(2)), shape=value.group(4).split("{")[0],
                         kind=current_kind))
  if not argument and not output and not temp:
    raise ValueError("buffer assignment: no allocations found (is this a *buffer-assignment.txt file?)")
  values.sort(key=lambda v: -v["bytes"])
  largest, seen = [], set()
  for v in values:
    if v["name"] not in seen:
      seen.add(v["name"])
      largest.append(v)
    if len(largest) == top:
      break
  return dict(argument=argument, output=output, temp=temp, constant=constant,
              peak=argument + output + temp + constant, largest_buffers=largest)


def find_dump(directory: str, module_name: str) -> tuple[str | None, str | None]:
  """(optimized HLO file, buffer-assignment file) of the module called `module_name`
  (e.g. 'jit_train_step') in a dump folder; the largest match wins; None when absent."""
  def pick(pattern):
    files = [f for f in glob.glob(os.path.join(directory, pattern))
             if re.search(rf"\.{re.escape(module_name)}\.", os.path.basename(f))]
    return max(files, key=os.path.getsize) if files else None
  return pick("*after_optimizations.txt"), pick("*after_optimizations-buffer-assignment.txt")


if __name__ == "__main__":
  import sys
  hlo_text = open(sys.argv[1]).read()
  print(json.dumps(analyse_module(hlo_text), indent=1))
