"""bench/hlo_analysis.py on small CPU programs whose costs are known by hand
and by XLA's own `compiled.cost_analysis()` / `memory_analysis()`.

The programs run in a subprocess with 8 host CPU devices and an XLA dump;
the test reads the dump back as bench/scale.py does for TPU programs.
"""

import glob
import json
import os
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))
import hlo_analysis  # noqa: E402

PROGRAMS = textwrap.dedent("""
  import json, sys
  import jax, jax.numpy as jnp, numpy as np
  from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

  mesh = Mesh(np.array(jax.devices()).reshape(2, 4), ("data", "fsdp"))
  results = {}

  def record(name, fn, *args):
    compiled = jax.jit(fn).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    memory = compiled.memory_analysis()
    results[name] = dict(flops=cost["flops"], bytes=cost["bytes accessed"],
                         argument=memory.argument_size_in_bytes, output=memory.output_size_in_bytes,
                         temp=memory.temp_size_in_bytes)

  # x [16, 64] over all 8 devices, w [64, 32] rows over fsdp=4: one all-gather of w.
  def sharded_matmul(x, w):
    return jnp.tanh(x @ w).sum()
  record("sharded_matmul", sharded_matmul,
         jax.ShapeDtypeStruct((16, 64), jnp.float32, sharding=NamedSharding(mesh, P(("data", "fsdp")))),
         jax.ShapeDtypeStruct((64, 32), jnp.float32, sharding=NamedSharding(mesh, P("fsdp"))))

  def loop(x):
    return jax.lax.fori_loop(0, 7, lambda i, x: jnp.sin(x) @ x, x)
  record("loop", loop, jax.ShapeDtypeStruct((8, 8), jnp.float32))

  # A strided, padded 3x3 conv (NHWC) and a transposed one.
  def convs(x, k, kt):
    dn = ("NHWC", "HWIO", "NHWC")
    y = jax.lax.conv_general_dilated(x, k, (2, 2), ((1, 1), (1, 1)), dimension_numbers=dn)
    return jax.lax.conv_transpose(y, kt, (2, 2), "SAME", dimension_numbers=dn)
  record("convs", convs, jax.ShapeDtypeStruct((2, 9, 9, 3), jnp.float32),
         jax.ShapeDtypeStruct((3, 3, 3, 5), jnp.float32), jax.ShapeDtypeStruct((2, 2, 5, 4), jnp.float32))

  def mlp(x, w1, w2):
    return jax.nn.gelu(x @ w1) @ w2 + 1.0
  record("mlp", mlp, jax.ShapeDtypeStruct((4, 16), jnp.float32), jax.ShapeDtypeStruct((16, 32), jnp.float32),
         jax.ShapeDtypeStruct((32, 8), jnp.float32))
  print(json.dumps(results))
""")


@pytest.fixture(scope="module")
def dumped(tmp_path_factory):
  """{program: (XLA's numbers, optimized HLO text, buffer-assignment text)}."""
  dump = tmp_path_factory.mktemp("dump")
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             XLA_FLAGS=f"--xla_force_host_platform_device_count=8 --xla_dump_to={dump} --xla_dump_hlo_as_text")
  run = subprocess.run([sys.executable, "-c", PROGRAMS], env=env, capture_output=True, text=True, timeout=300)
  assert run.returncode == 0, run.stderr[-2000:]
  xla = json.loads(run.stdout.strip().splitlines()[-1])
  out = {}
  for name, numbers in xla.items():
    hlo_path, buffers_path = hlo_analysis.find_dump(str(dump), f"jit_{name}")
    assert hlo_path and buffers_path, sorted(glob.glob(f"{dump}/*{name}*"))
    out[name] = (numbers, open(hlo_path).read(), open(buffers_path).read())
  return out


def test_sharded_matmul_flops_and_all_gather_bytes(dumped):
  xla, hlo, _ = dumped["sharded_matmul"]
  result = hlo_analysis.analyse_module(hlo)
  # Per device: x [2, 64] @ w [64, 32] is 2*2*64*32 flops; w is gathered to f32[64, 32].
  assert result["flops"] >= 2 * 2 * 64 * 32
  assert result["flops"] == xla["flops"]
  assert result["collectives"]["all-gather"] == dict(count=1, bytes=64 * 32 * 4)
  assert result["collectives"]["all-reduce"]["count"] == 1  # the sum over the batch
  assert result["dot_dtypes"] == {"f32xf32->f32": 1}
  assert result["bytes_accessed"] == xla["bytes"]


def test_fori_loop_trip_count_and_weighted_flops(dumped):
  xla, hlo, _ = dumped["loop"]
  weighted = hlo_analysis.analyse_module(hlo)
  once = hlo_analysis.analyse_module(hlo, loop_weighted=False)
  assert [loop["trip_count"] for loop in weighted["sequential_loops"]] == [7]
  assert once["flops"] == xla["flops"]  # XLA counts a loop body once
  matmul = 2 * 8 * 8 * 8
  assert weighted["flops"] - once["flops"] >= 6 * matmul  # six more iterations of the body's matmul
  assert weighted["transcendentals"] == 7 * 64  # sin of [8, 8] each iteration
  assert once["bytes_accessed"] == xla["bytes"]


def test_convolution_flops_match_xla(dumped):
  xla, hlo, _ = dumped["convs"]
  result = hlo_analysis.analyse_module(hlo)
  assert result["flops"] == xla["flops"]
  assert sum(result["dot_dtypes"].values()) == 2


def test_mlp_flops_match_xla(dumped):
  xla, hlo, _ = dumped["mlp"]
  result = hlo_analysis.analyse_module(hlo)
  assert result["flops"] >= 2 * 4 * 16 * 32 + 2 * 4 * 32 * 8
  assert result["flops"] == xla["flops"]


@pytest.mark.parametrize("name", ["sharded_matmul", "loop", "mlp"])
def test_buffer_assignment_matches_memory_analysis(dumped, name):
  xla, _, buffers = dumped[name]
  memory = hlo_analysis.analyse_buffer_assignment(buffers)
  assert (memory["argument"], memory["output"], memory["temp"]) == (xla["argument"], xla["output"], xla["temp"])


def test_buffer_assignment_known_sizes():
  text = textwrap.dedent("""\
    BufferAssignment:
    allocation 0: size 2048, parameter 1, shape |f32[16,32]| at ShapeIndex {}:
     value: <14 param.1 @0> (size=2048,offset=0): f32[16,32]{1,0}
    allocation 1: size 512, parameter 0, shape |bf16[16,16]| at ShapeIndex {}:
     value: <13 param @0> (size=512,offset=0): bf16[16,16]{1,0}
    allocation 2: size 4, output shape is |f32[]|, maybe-live-out:
     value: <18 all-reduce @0> (size=4,offset=0): f32[]
    allocation 6: size 8, constant:
     value: <3 constant.1 @0> (size=8,offset=0): s32[2]
    allocation 3: size 4, thread-local:
     value: <5 reduce_sum.10 @0> (size=4,offset=0): f32[]
    allocation 4: size 102400, color 1, preallocated-temp:
     value: <22 all-gather.6 @1> (size=65536,offset=4096): bf16[256,128]{1,0:T(8,128)(2,1)S(1)}
    allocation 5: size 8448, preallocated-temp:
     value: <15 all-gather @0> (size=8192,offset=0): f32[64,32]{1,0}
     value: <16 fusion @0> (size=256,offset=8192): f32[2,32]{1,0}
    """)
  memory = hlo_analysis.analyse_buffer_assignment(text, top=2)
  assert (memory["argument"], memory["output"], memory["temp"]) == (2560, 4, 8448)  # thread-local, color 1 left out
  assert memory["constant"] == 8
  assert memory["peak"] == 2560 + 4 + 8448 + 8
  assert [(b["name"], b["bytes"], b["shape"]) for b in memory["largest_buffers"]] == [
      ("all-gather", 8192, "f32[64,32]"), ("param.1", 2048, "f32[16,32]")]


def test_bad_input_is_named():
  with pytest.raises(ValueError, match="no ENTRY computation"):
    hlo_analysis.analyse_module("HloModule m\n")
  with pytest.raises(ValueError, match="buffer assignment: no allocations"):
    hlo_analysis.analyse_buffer_assignment("nothing here\n")


def test_shape_bytes():
  assert hlo_analysis.shape_bytes("bf16[4,256]{1,0:T(4,128)(2,1)}") == 2048
  assert hlo_analysis.shape_bytes("(s32[], f32[8,8]{1,0})") == 4 + 256
  assert hlo_analysis.shape_bytes("pred[3]") == 3


ASYNC_HLO = textwrap.dedent("""\
  HloModule jit_g

  %wrapped (p: f32[4,8]) -> f32[16,8] {
    %p = f32[4,8]{1,0} parameter(0)
    ROOT %ag = f32[16,8]{1,0} all-gather(%p), dimensions={0}
  }

  ENTRY %main (x: f32[4,8]) -> f32[16,8] {
    %x = f32[4,8]{1,0} parameter(0)
    %start = ((f32[4,8]{1,0}), f32[16,8]{1,0}) async-start(%x), calls=%wrapped
    ROOT %done = f32[16,8]{1,0} async-done(%start), calls=%wrapped
  }
  """)


def test_async_collective_counted_once():
  result = hlo_analysis.analyse_module(ASYNC_HLO)
  assert result["collectives"] == {"all-gather": dict(count=1, bytes=16 * 8 * 4)}
  # The async-start reads x and writes the result of its (operand, result) tuple;
  # the wrapped op adds nothing.
  assert result["bytes_accessed"] == 4 * 8 * 4 + 16 * 8 * 4


GATHERS_HLO = textwrap.dedent("""
  HloModule gathers

  ENTRY %main (w: f32[4,8], v: f32[2,8]) -> (f32[16,8], f32[16,8], f32[16,8], f32[8,8]) {
    %w = f32[4,8]{1,0} parameter(0)
    %v = f32[2,8]{1,0} parameter(1)
    %g1 = f32[16,8]{1,0} all-gather(%w), dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/attn/qkv/dot_general"}
    %g2 = f32[16,8]{1,0} all-gather(%w), dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/attn/qkv/dot_general"}
    %g3 = f32[16,8]{1,0} all-gather(%w), dimensions={0}, metadata={op_name="jit(step)/transpose(jvp(Model))/encoder/blocks_0/attn/qkv/dot_general"}
    %g4 = f32[8,8]{1,0} all-gather(%v), dimensions={0}, metadata={op_name="jit(step)/transpose(jvp(Model))/head/conv/conv_general_dilated"}
    ROOT %out = (f32[16,8]{1,0}, f32[16,8]{1,0}, f32[16,8]{1,0}, f32[8,8]{1,0}) tuple(%g1, %g2, %g3, %g4)
  }
  """)


def test_all_gathers_counted_per_layer_and_pass():
  result = hlo_analysis.analyse_module(GATHERS_HLO)
  assert result["all_gathers_by_layer"] == {
      "forward": {"Model/encoder/blocks_0/attn/qkv": 2},
      "backward": {"Model/encoder/blocks_0/attn/qkv": 1, "Model/head/conv": 1}}
  assert hlo_analysis.gather_layer(None) is None


# XLA:TPU's async collective fusion: one all-gather (channel 7) split into a start,
# a continuation fused into a compute fusion and a done, each holding a copy of
# the op; channel 8 is a second, separate gather of the same weight.
SPLIT_GATHER_HLO = textwrap.dedent("""
  HloModule split

  %start_body (p: f32[4,8]) -> f32[16,8] {
    %p = f32[4,8]{1,0} parameter(0)
    ROOT %ag.1 = f32[16,8]{1,0} all-gather(%p), channel_id=7, dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/mlp/fc1/dot_general"}
  }

  %continuation (p: f32[4,8], x: f32[16,8]) -> f32[16,8] {
    %p = f32[4,8]{1,0} parameter(0)
    %x = f32[16,8]{1,0} parameter(1)
    %ag.2 = f32[16,8]{1,0} all-gather(%p), channel_id=7, dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/mlp/fc1/dot_general"}
    ROOT %sum = f32[16,8]{1,0} add(%x, %x)
  }

  %done_body (p: f32[4,8]) -> f32[16,8] {
    %p = f32[4,8]{1,0} parameter(0)
    ROOT %ag.3 = f32[16,8]{1,0} all-gather(%p), channel_id=7, dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/mlp/fc1/dot_general"}
  }

  ENTRY %main (w: f32[4,8], x: f32[16,8]) -> (f32[16,8], f32[16,8], f32[16,8], f32[16,8]) {
    %w = f32[4,8]{1,0} parameter(0)
    %x = f32[16,8]{1,0} parameter(1)
    %s = f32[16,8]{1,0} fusion(%w), kind=kCustom, calls=%start_body
    %c = f32[16,8]{1,0} fusion(%w, %x), kind=kLoop, calls=%continuation
    %d = f32[16,8]{1,0} fusion(%w), kind=kCustom, calls=%done_body
    %again = f32[16,8]{1,0} all-gather(%w), channel_id=8, dimensions={0}, metadata={op_name="jit(step)/jvp(Model)/encoder/blocks_0/mlp/fc1/dot_general"}
    ROOT %out = (f32[16,8]{1,0}, f32[16,8]{1,0}, f32[16,8]{1,0}, f32[16,8]{1,0}) tuple(%s, %c, %d, %again)
  }
  """)


def test_split_collective_counted_once_per_channel():
  result = hlo_analysis.analyse_module(SPLIT_GATHER_HLO)
  assert result["collectives"] == {"all-gather": dict(count=2, bytes=2 * 16 * 8 * 4)}
  assert result["all_gathers_by_layer"] == {"forward": {"Model/encoder/blocks_0/mlp/fc1": 2}, "backward": {}}


MEMORY_SPACES_HLO = textwrap.dedent("""
  HloModule spaces

  %sliced (p: f32[64,8]) -> f32[4,8] {
    %p = f32[64,8]{1,0} parameter(0)
    ROOT %s = f32[4,8]{1,0} slice(%p), slice={[0:4], [0:8]}
  }

  ENTRY %main (x: f32[64,8]) -> f32[4,8] {
    %x = f32[64,8]{1,0} parameter(0)
    %on_chip = f32[64,8]{1,0:S(1)} copy(%x)
    %twice = f32[64,8]{1,0} add(%on_chip, %on_chip)
    %start = ((f32[64,8]{1,0}), f32[4,8]{1,0:S(1)}, s32[]{:S(2)}) async-start(%twice), calls=%sliced
    %done = f32[4,8]{1,0:S(1)} async-done(%start), calls=%sliced
    ROOT %top = f32[4,8]{1,0} slice(%x), slice={[8:12], [0:8]}
  }
  """)


def test_on_chip_memory_and_slices_count_only_hbm_traffic():
  result = hlo_analysis.analyse_module(MEMORY_SPACES_HLO)
  full, part = 64 * 8 * 4, 4 * 8 * 4
  copy = full  # reads x from HBM; its result lives in S(1), on chip
  add = full  # reads the S(1) copy twice (on chip), writes [64, 8] to HBM
  async_slice = part  # reads only the rows it keeps; its result is on chip
  top_slice = part + part
  assert result["bytes_accessed"] == copy + add + async_slice + top_slice
  assert hlo_analysis.hbm_bytes("(f32[2,2]{1,0}, bf16[4]{0:S(1)}, s32[]{:S(2)})") == 16


ROW_BROADCAST_HLO = textwrap.dedent("""
  HloModule rows

  %max (a: f32[], b: f32[]) -> f32[] {
    %a = f32[] parameter(0)
    %b = f32[] parameter(1)
    ROOT %m = f32[] maximum(%a, %b)
  }

  ENTRY %main (x: f32[4,100]) -> (f32[4,100], f32[4,50]) {
    %x = f32[4,100]{1,0} parameter(0)
    %init = f32[] constant(-inf)
    %row_max = f32[4,100]{1,0} reduce-window(%x, %init), window={size=1x199 pad=0_0x99_99}, to_apply=%max
    %pairs = f32[4,50]{1,0} reduce-window(%x, %init), window={size=1x2 stride=1x2}, to_apply=%max
    ROOT %out = (f32[4,100]{1,0}, f32[4,50]{1,0}) tuple(%row_max, %pairs)
  }
  """)


def test_reduce_window_that_broadcasts_a_row_reduction_costs_one_pass():
  result = hlo_analysis.analyse_module(ROW_BROADCAST_HLO)
  # The whole-row window: 400 inputs reduced once (XLA's own rule would say 400 * 199);
  # pairs: 200 outputs of a 2-wide window, by XLA's rule.
  assert result["flops"] == 4 * 100 + 4 * 50 * 2
