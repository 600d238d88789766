"""`msjax predict` end to end on a tiny random checkpoint: the four formats,
folders and globs, and every kind of bad input."""

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from inference_fixtures import INPUT_SIZE, read_ply, save_tiny_checkpoint

from msjax import checkpoint, cli
from msjax.inference import Predictor

H, W = 40, 52


def picture(seed):
  rng = np.random.default_rng(seed)
  small = rng.integers(0, 256, (5, 6, 3)).astype(np.uint8)
  return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
  directory = tmp_path_factory.mktemp("ckpt") / "model"
  save_tiny_checkpoint(directory, seed=7)
  return str(directory)


def predict(capsys, *args):
  status = cli.main(["predict", "--input-size", str(INPUT_SIZE), *args])
  return status, capsys.readouterr().err


def test_all_four_formats_are_written_and_readable(tmp_path, model_dir, capsys):
  image = picture(0)
  Image.fromarray(image).save(tmp_path / "room.png")
  out = tmp_path / "out"
  status, err = predict(capsys, "--checkpoint", model_dir, "--anchor", "10", "--fov", "60",
                        "--format", "npy,png16,color,ply", "--out", str(out), str(tmp_path / "room.png"))
  assert status == 0, err

  depth = np.load(out / "room.npy")
  assert depth.dtype == np.float32 and depth.shape == (H, W)
  expected = Predictor.from_checkpoint(model_dir, input_size=INPUT_SIZE)(image, anchor=10.0)
  np.testing.assert_array_equal(depth, expected)
  finite = np.isfinite(depth)
  assert finite.any()

  millimetres = cv2.imread(str(out / "room_depth_mm.png"), cv2.IMREAD_UNCHANGED)
  assert millimetres.dtype == np.uint16 and millimetres.shape == (H, W)
  # In float64, as the writer: in float32, 36.2125 m * 1000 is a tie (36212.5) that rounds down.
  metres = depth.astype(np.float64)
  want = np.where(finite, np.clip(np.round(np.where(finite, metres, 0) * 1000.0), 0, 65535), 0)
  np.testing.assert_array_equal(millimetres, want.astype(np.uint16))

  color = Image.open(out / "room_color.png")
  assert color.mode == "RGB" and color.size[1] == H and color.size[0] > W
  rgb = np.asarray(color).astype(int)
  nearest = np.unravel_index(np.argmin(np.where(finite, depth, np.inf)), depth.shape)
  farthest = np.unravel_index(np.argmax(np.where(finite, depth, -np.inf)), depth.shape)
  assert rgb[nearest][0] > rgb[nearest][2] and rgb[farthest][2] > rgb[farthest][0]  # red near, blue far

  vertices = read_ply(out / "room.ply")
  assert len(vertices) == finite.sum()
  focal = 0.5 * W / math.tan(math.radians(30.0))
  v, u = np.nonzero(finite)
  np.testing.assert_allclose(vertices["z"], depth[finite], rtol=1e-6)
  np.testing.assert_allclose(vertices["x"], (u - (W - 1) / 2) * depth[finite] / focal, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(vertices["red"], image[finite][:, 0])


def test_intrinsics_set_the_point_cloud_camera(tmp_path, model_dir, capsys):
  Image.fromarray(picture(1)).save(tmp_path / "a.png")
  status, err = predict(capsys, "--checkpoint", model_dir, "--format", "npy,ply",
                        "--intrinsics", "30,40,10,12", "--out", str(tmp_path), str(tmp_path / "a.png"))
  assert status == 0, err
  depth = np.load(tmp_path / "a.npy")
  finite = np.isfinite(depth)
  v, u = np.nonzero(finite)
  vertices = read_ply(tmp_path / "a.ply")
  np.testing.assert_allclose(vertices["y"], (v - 12) * depth[finite] / 40, rtol=1e-5, atol=1e-5)


def test_folders_globs_and_odd_images_work_and_bad_inputs_fail_one_by_one(tmp_path, model_dir, capsys):
  inputs = tmp_path / "in"
  (inputs / "sub").mkdir(parents=True)
  Image.fromarray(picture(2)).save(inputs / "plain.jpg")
  Image.fromarray(picture(3)[..., 0], "L").save(inputs / "sub" / "gray.png")
  cv2.imwrite(str(inputs / "sub" / "deep.png"), picture(4).astype(np.uint16) * 257)
  Image.fromarray(np.dstack([picture(5), np.full((H, W), 9, np.uint8)]), "RGBA").save(inputs / "alpha.png")
  shots = tmp_path / "shots"
  shots.mkdir()
  Image.fromarray(picture(6)).save(shots / "s1.png")
  Image.fromarray(picture(7)).save(shots / "s2.png")
  bad = tmp_path / "bad"
  bad.mkdir()
  ok, data = cv2.imencode(".png", picture(8))
  (bad / "cut.png").write_bytes(data.tobytes()[:len(data) // 2])
  (bad / "notes.png").write_text("hello")
  Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(bad / "tiny.png")

  out = tmp_path / "out"
  status, err = predict(capsys, "--checkpoint", model_dir, "--format", "npy", "--out", str(out),
                        str(inputs), str(shots / "*.png"), str(bad / "cut.png"), str(bad / "notes.png"),
                        str(bad / "tiny.png"), str(bad / "missing.jpg"), str(tmp_path / "none*.png"))
  assert status == 1
  for name in ("plain", "alpha", "sub/gray", "sub/deep", "s1", "s2"):
    assert np.load(out / f"{name}.npy").shape == (H, W), name
  errors = [line for line in err.splitlines() if line.startswith("error: ")]
  assert len(errors) == 5, err
  for name in ("cut.png", "notes.png", "tiny.png", "missing.jpg", "none*.png"):
    assert sum(name in line for line in errors) == 1, name
  assert "6 of 10 images written" in err and "5 failed" in err


def test_a_clashing_output_name_is_an_error(tmp_path, model_dir, capsys):
  Image.fromarray(picture(9)).save(tmp_path / "x.png")
  Image.fromarray(picture(9)).save(tmp_path / "x.jpg")
  status, err = predict(capsys, "--checkpoint", model_dir, "--out", str(tmp_path / "o"),
                        str(tmp_path / "x.png"), str(tmp_path / "x.jpg"))
  assert status == 1 and "x.jpg: its output name 'x' is already used by" in err


def test_a_missing_or_foreign_checkpoint_is_a_clear_error(tmp_path, model_dir, capsys):
  Image.fromarray(picture(10)).save(tmp_path / "a.png")
  status, err = predict(capsys, "--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path),
                        str(tmp_path / "a.png"))
  assert status == 2 and f"cannot use checkpoint {tmp_path / 'nowhere'}" in err
  assert "no such checkpoint directory" in err and len(err.strip().splitlines()) == 1

  foreign = tmp_path / "foreign"
  checkpoint.save_model(str(foreign), {"w": np.zeros(3, np.float32)}, {"name": "unet"})
  status, err = predict(capsys, "--checkpoint", str(foreign), "--out", str(tmp_path), str(tmp_path / "a.png"))
  assert status == 2 and "model config name 'unet' is not a depth model" in err

  status, err = predict(capsys, "--checkpoint", model_dir, "--anchor", "7", "--out", str(tmp_path),
                        str(tmp_path / "a.png"))
  assert status == 2 and "anchor 7 m is not in this model's pool" in err
  status, err = predict(capsys, "--checkpoint", model_dir, "--format", "jpg", "--out", str(tmp_path),
                        str(tmp_path / "a.png"))
  assert status == 2 and "--format 'jpg'" in err


def test_matmul_dtype_flag_reaches_the_predictor(tmp_path, model_dir, capsys):
  image = picture(3)
  Image.fromarray(image).save(tmp_path / "room.png")
  status, err = predict(capsys, "--checkpoint", model_dir, "--anchor", "10", "--matmul-dtype", "bfloat16",
                        "--out", str(tmp_path / "out"), str(tmp_path / "room.png"))
  assert status == 0, err
  expected = Predictor.from_checkpoint(model_dir, input_size=INPUT_SIZE, matmul_dtype="bfloat16")(
      image, anchor=10.0)
  np.testing.assert_array_equal(np.load(tmp_path / "out" / "room.npy"), expected)
  with pytest.raises(SystemExit) as exit_info:
    predict(capsys, "--checkpoint", model_dir, "--matmul-dtype", "int8", "--out", str(tmp_path / "out"),
            str(tmp_path / "room.png"))
  assert exit_info.value.code == 2 and "--matmul-dtype: invalid choice: 'int8'" in capsys.readouterr().err
