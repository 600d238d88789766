"""Every user mistake and damaged file is one line on stderr naming what is
wrong, never a traceback (unless --verbose / MSJAX_DEBUG=1), and a failure on
one input of `msjax predict` does not stop the others."""

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from msjax import cli, inference
from inference_fixtures import INPUT_SIZE, save_tiny_checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
  directory = tmp_path_factory.mktemp("ckpt") / "model"
  save_tiny_checkpoint(directory, seed=7)
  return str(directory)


def _picture(path, height=40, width=52, seed=0):
  image = np.random.default_rng(seed).integers(0, 256, (height, width, 3)).astype(np.uint8)
  cv2.imwrite(str(path), image)
  return str(path)


def _predict(capsys, *args):
  status = cli.main(["predict", "--input-size", str(INPUT_SIZE), *args])
  return status, capsys.readouterr().err


def _assert_one_line(err, *names):
  assert "Traceback" not in err, err
  for name in names:
    assert name in err, (name, err)


def test_an_anchor_outside_the_pool_blames_the_flag_not_the_checkpoint(tmp_path, model_dir, capsys):
  image = _picture(tmp_path / "a.png")
  status, err = _predict(capsys, "--checkpoint", model_dir, "--anchor", "-5", "--out", str(tmp_path / "o"), image)
  assert status == 2
  _assert_one_line(err, "--anchor -5: anchor -5 m is not in this model's pool (2, 10, 80)")
  assert "cannot use checkpoint" not in err


def test_anchor_auto_in_capitals_is_auto(tmp_path, model_dir, capsys):
  image = _picture(tmp_path / "a.png")
  status, err = _predict(capsys, "--checkpoint", model_dir, "--anchor", "AUTO", "--out", str(tmp_path / "o"), image)
  assert status == 0, err
  assert os.path.exists(tmp_path / "o" / "a.npy")


def test_an_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
  (tmp_path / "taken").write_text("not a folder")
  image = _picture(tmp_path / "a.png")
  # The checkpoint does not even exist: --out is checked first.
  status, err = _predict(capsys, "--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path / "taken"), image)
  assert status == 2
  _assert_one_line(err, f"--out {tmp_path / 'taken'}: exists and is not a folder")
  assert err.count("\n") == 1


def test_too_large_an_input_size_is_one_line(tmp_path, model_dir, capsys):
  image = _picture(tmp_path / "a.png")
  status = cli.main(["predict", "--input-size", "5600", "--checkpoint", model_dir, "--out", str(tmp_path / "o"),
                     image])
  err = capsys.readouterr().err
  assert status == 2
  _assert_one_line(err, "--input-size 5600: input_size 5600: a 5600x5600 network input", "max_network_pixels")


def test_an_image_too_large_for_the_network_fails_alone(tmp_path, model_dir, capsys):
  wide = _picture(tmp_path / "wide.png", height=14, width=600)   # needs a 56x2394 network input (2400 px to a multiple of 14)
  good = _picture(tmp_path / "good.png")
  out = tmp_path / "out"
  status, err = _predict(capsys, "--checkpoint", model_dir, "--max-network-pixels", str(56 * 1000),
                         "--out", str(out), wide, good)
  assert status == 1
  _assert_one_line(err, f"{wide}: 14x600 needs a 56x2394 network input", "1 of 2 images written")
  assert os.path.exists(out / "good.npy") and not os.path.exists(out / "wide.npy")


def test_out_of_memory_on_one_file_is_named_and_the_next_is_written(tmp_path, model_dir, capsys, monkeypatch):
  big = _picture(tmp_path / "big.png", height=60, width=60)
  good = _picture(tmp_path / "good.png")
  call = inference.Predictor.__call__

  def exhausted_on_big(self, images, *args, **kwargs):
    if np.asarray(images).shape[:2] == (60, 60):
      raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 17200000016 bytes.")
    return call(self, images, *args, **kwargs)

  monkeypatch.setattr(inference.Predictor, "__call__", exhausted_on_big)
  out = tmp_path / "out"
  status, err = _predict(capsys, "--checkpoint", model_dir, "--out", str(out), big, good)
  assert status == 1
  _assert_one_line(err, f"{big}: out of memory (RESOURCE_EXHAUSTED", "--input-size")
  assert os.path.exists(out / "good.npy")


def test_a_truncated_png_prints_no_native_library_line(tmp_path, model_dir, capfd):
  ok, png = cv2.imencode(".png", np.random.default_rng(0).integers(0, 256, (64, 64, 3)).astype(np.uint8))
  path = tmp_path / "cut.png"
  path.write_bytes(png.tobytes()[: int(len(png) * 0.9)])
  status = cli.main(["predict", "--input-size", str(INPUT_SIZE), "--checkpoint", model_dir,
                     "--out", str(tmp_path / "o"), str(path)])
  err = capfd.readouterr().err
  assert status == 1
  assert "libpng" not in err and "WARN" not in err, err
  _assert_one_line(err, f"{path}: not a decodable image")


@pytest.fixture(scope="module")
def damaged_weights(tmp_path_factory):
  torch = pytest.importorskip("torch")
  from safetensors.torch import save_file
  root = tmp_path_factory.mktemp("weights")
  save_file({"w": torch.zeros(64, 64)}, str(root / "good.safetensors"))
  data = (root / "good.safetensors").read_bytes()
  (root / "truncated.safetensors").write_bytes(data[: len(data) // 2])
  (root / "bad_header.safetensors").write_bytes(data[:8] + b"{not json" + data[17:])
  torch.save({"pretrained.w": torch.zeros(64, 64)}, root / "good.pth")
  data = (root / "good.pth").read_bytes()
  (root / "truncated.pth").write_bytes(data[: len(data) // 2])
  return root


@pytest.mark.parametrize("source, name", [("torch", "truncated.safetensors"), ("torch", "bad_header.safetensors"),
                                          ("dav2", "truncated.pth"), ("dav2", "bad_header.safetensors")])
def test_convert_from_a_damaged_file_is_one_line(damaged_weights, tmp_path, capsys, source, name):
  path = damaged_weights / name
  if source == "torch":  # --from torch reads the JSON config beside the weights first
    (damaged_weights / (os.path.splitext(name)[0] + ".json")).write_text('{"name": "one_head", "msjax": {}}')
  status = cli.main(["convert", "--from", source, str(path), "--out", str(tmp_path / "out")])
  err = capsys.readouterr().err
  assert status == 1
  _assert_one_line(err, f"msjax convert: error: {path}")
  assert len(err.strip().splitlines()) == 1, err


def test_verbose_shows_the_traceback(damaged_weights, tmp_path):
  with pytest.raises(Exception):
    cli.main(["convert", "--verbose", "--from", "dav2", str(damaged_weights / "truncated.pth"),
              "--out", str(tmp_path / "out")])


def _eval(tmp_path, checkpoint_dir, *flags):
  config = os.path.join(REPO, "configs", "eval.py")
  return subprocess.run([sys.executable, os.path.join(REPO, "eval.py"), f"--config={config}:benchmark=synthetic",
                         f"--checkpoint={checkpoint_dir}", f"--workdir={tmp_path / 'eval'}", *flags],
                        capture_output=True, text=True, cwd=REPO, timeout=600,
                        env=dict(os.environ, JAX_PLATFORMS="cpu", HF_HUB_OFFLINE="1"))


@pytest.mark.slow
def test_eval_errors_are_one_line(tmp_path, model_dir):
  result = _eval(tmp_path, tmp_path / "nowhere")
  assert result.returncode == 1 and "Traceback" not in result.stderr
  assert f"{tmp_path / 'nowhere'}: no such checkpoint directory" in result.stderr, result.stderr[-2000:]
  result = _eval(tmp_path, model_dir, "--anchors=7")
  assert result.returncode == 1 and "Traceback" not in result.stderr
  assert "--anchors 7: anchor 7 m is not in this model's pool" in result.stderr, result.stderr[-2000:]
  one_head = tmp_path / "one_head"
  save_tiny_checkpoint(one_head, name="one_head", seed=1)
  result = _eval(tmp_path, one_head, "--anchors=10")
  assert result.returncode == 1 and "Traceback" not in result.stderr
  assert "--anchors 10: anchor 10" in result.stderr and "one_head model has no anchors" in result.stderr


@pytest.mark.slow
def test_train_init_from_a_one_head_into_metric_solver_is_one_line(tmp_path, cache_dir):
  import training_run
  one_head = tmp_path / "one_head"
  save_tiny_checkpoint(one_head, name="one_head", seed=1)
  config = training_run.write_tiny_config(tmp_path)
  rc, out = training_run.run(config, tmp_path / "w", f"--config.init_from={one_head}",
                             cache_dir=cache_dir)
  assert rc == 1, training_run.output_tail(out)
  assert "Traceback" not in out and f"init_from {one_head}" in out, training_run.output_tail(out)
