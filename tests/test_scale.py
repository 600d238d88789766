"""bench/scale.py's arguments, config overrides, model-FLOP count and roofline (no libtpu needed)."""

import argparse
import importlib.util
import json
import os
import sys
import textwrap

import jax
import jax.numpy as jnp
import ml_collections
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))
import scale  # noqa: E402


def test_mesh_and_topology():
  assert scale.parse_mesh("data=16,fsdp=4") == dict(data=16, fsdp=4)
  assert scale.parse_mesh("fsdp=8") == dict(data=1, fsdp=8)
  assert scale.topology_chips("v5e:16x16") == ("v5e", 256)
  assert scale.topology_chips("v5p:4x4x4") == ("v5p", 64)
  with pytest.raises(scale.UsageError, match="--mesh 'data=4,model=2'"):
    scale.parse_mesh("data=4,model=2")
  with pytest.raises(scale.UsageError, match="--topology 'v9:2x2'"):
    scale.topology_chips("v9:2x2")


def _config():
  return ml_collections.ConfigDict(dict(batch_size=8, model=dict(dtype="float32", anchors=(2.0, 4.0)),
                                        data=dict(crop_size=(518, 518))))


def test_overrides_set_nested_keys_as_literals():
  config = _config()
  scale.apply_overrides(config, ["model.dtype=bfloat16", "data.crop_size=(28, 42)", "batch_size=16"])
  assert config.model.dtype == "bfloat16"
  assert tuple(config.data.crop_size) == (28, 42)
  assert config.batch_size == 16


@pytest.mark.parametrize("item, message", [
    ("model.dtyp=bfloat16", "the config has no key 'model.dtyp'"),
    ("modle.dtype=bfloat16", "the config has no key 'modle'"),
    ("model.dtype", "expected key=value"),
    ("batch_size=big", "--set batch_size=big:"),
])
def test_bad_overrides_fail_in_one_line(item, message):
  with pytest.raises(scale.UsageError, match=message) as error:
    scale.apply_overrides(_config(), [item])
  assert "\n" not in str(error.value)


def test_missing_libtpu_is_one_clear_line(capsys, monkeypatch):
  # Runs whether or not this Python has libtpu: the check sees it missing.
  find_spec = importlib.util.find_spec
  monkeypatch.setattr(scale.importlib.util, "find_spec",
                      lambda name, *args: None if name == "libtpu" else find_spec(name, *args))
  status = scale.main(["--topology", "v5e:2x2", "--mesh", "data=4", "--batch", "8",
                       "--config", os.path.join(ROOT, "configs/demo.py")])
  err = capsys.readouterr().err.strip()
  assert status == 2
  assert err.startswith("bench/scale.py: libtpu is not installed") and "\n" not in err


def test_mesh_must_cover_the_topology(capsys):
  assert scale.main(["--topology", "v5e:2x2", "--mesh", "data=2", "--batch", "8"]) == 2
  assert "data x fsdp = 2, but v5e:2x2 has 4 chips" in capsys.readouterr().err


def test_model_flops_count_dots_convs_and_scans():
  def fn(x, w, k, v):
    y = x @ w                                                            # 2 * 4*8 * 16
    z = jax.lax.conv_general_dilated(y.reshape(1, 4, 8, 1), k, (1, 1), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))  # 2 * 32 * 9 * 1 * 3
    def body(c, _):
      return jnp.tanh(c @ v), None                                       # 3 x 2 * 4*8 * 8
    c, _ = jax.lax.scan(body, y, None, length=3)
    return z.sum() + c.sum()
  args = (jax.ShapeDtypeStruct((4, 16), jnp.float32), jax.ShapeDtypeStruct((16, 8), jnp.float32),
          jax.ShapeDtypeStruct((3, 3, 1, 3), jnp.float32), jax.ShapeDtypeStruct((8, 8), jnp.float32))
  assert scale._model_forward_flops(fn, *args) == 2 * 4 * 8 * 16 + 2 * 32 * 9 * 3 + 3 * 2 * 4 * 8 * 8


HLO = textwrap.dedent("""\
  HloModule jit_f

  ENTRY %main (p0: bf16[1024,1024], p1: bf16[1024,1024]) -> f32[1024,1024] {
    %p0 = bf16[1024,1024]{1,0} parameter(0)
    %p1 = bf16[1024,1024]{1,0} parameter(1)
    ROOT %dot = f32[1024,1024]{1,0} dot(%p0, %p1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  }
  """)
BUFFERS = textwrap.dedent("""\
  allocation 0: size 2097152, parameter 0, shape |bf16[1024,1024]| at ShapeIndex {}:
  allocation 1: size 2097152, parameter 1, shape |bf16[1024,1024]| at ShapeIndex {}:
  allocation 2: size 4194304, output shape is |f32[1024,1024]|, maybe-live-out:
  """)


def test_roofline_of_a_compute_bound_matmul(tmp_path):
  (tmp_path / "hlo.txt").write_text(HLO)
  (tmp_path / "buffers.txt").write_text(BUFFERS)
  args = argparse.Namespace(topology="v5e:2x2", config="c.py", set=[], batch=4, program="train")
  flops = 2 * 1024 ** 3
  lowered = dict(model_flops=4 * flops, lower_s=1.0, dtype="bfloat16")  # 4 chips
  result = scale.summarize(args, "v5e", 4, dict(data=4, fsdp=1), lowered, None,
                           (str(tmp_path / "hlo.txt"), str(tmp_path / "buffers.txt")), 1.0)
  chip = scale.CHIPS["v5e"]
  assert result["flops_per_chip"] == flops
  assert result["bytes_accessed_per_chip"] == 8 * 2 ** 20
  assert result["per_chip_bytes"] == dict(argument=4 * 2 ** 20, output=4 * 2 ** 20, temp=0, peak=8 * 2 ** 20)
  assert result["fits"] is True and result["images_per_chip"] == 1
  # 2.1 GFLOP at 197 TFLOP/s (10.9 us) outlasts 8 MiB at 819 GB/s (10.2 us): compute-bound, ceiling 1.
  assert result["roofline_s"] == pytest.approx(flops / chip["peak_flops"])
  assert result["mfu_ceiling"] == pytest.approx(1.0)
  assert result["dot_dtypes"] == {"bf16xbf16->f32": 1}


def test_encoder_weight_gathers_summarise_the_blocks_only():
  by_layer = {"forward": {"M/enc/blocks_0/attn/qkv": 2, "M/enc/blocks_1/mlp/fc1": 1, "M/head/conv": 5},
              "backward": {"M/enc/blocks_0/attn/qkv": 1}}
  assert scale.encoder_weight_gathers(by_layer) == {
      "forward": dict(max=2, layers=2, total=3), "backward": dict(max=1, layers=1, total=1)}


@pytest.mark.slow  # compiles in a child process
def test_predict_program_is_the_predictors_own_jit_on_cpu_devices(capsys):
  status = scale.main(["--topology", "cpu:4", "--mesh", "data=2,fsdp=2", "--batch", "4", "--program", "predict",
                       "--config", "configs/pretrain_vitl.py:runlocal", "--timeout", "300",
                       "--set", "model.impl=reference"])  # the CPU form's kernels are custom calls XLA does not count
  captured = capsys.readouterr()
  assert status == 0, captured.err
  result = json.loads(captured.out)
  assert result["impl"] == "reference" and result["chips"] == 4 and result["images_per_chip"] == 1
  assert result["compile_finished"]
  assert result["flops_per_chip"] == pytest.approx(result["xla_cost_analysis"]["flops"], rel=1e-3)
  # The analytic count (the jaxpr's dots and convs) and XLA's own (after its
  # simplifications, plus elementwise work) agree to tens of percent, not exactly.
  assert 0.5 < result["model_flops_per_chip"] / result["flops_per_chip"] < 1.5
