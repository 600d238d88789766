"""Procedural scenes: determinism, the sample format, planar depth of the ray
caster against closed-form geometry, and the depth ranges the scenes promise."""

import numpy as np
import pytest

from msjax.data import synthetic
from msjax.data.sources import check_sample, get_source

SIZE = (48, 64)


def _scene(lo, hi, kind):
  n = len(lo)
  return synthetic.Scene(
      lo=np.array(lo, np.float32), hi=np.array(hi, np.float32), kind=np.array(kind),
      colour=np.full((n, 3), 0.5, np.float32), light=np.array([0, 1, 0], np.float32), ambient=0.5,
      fog_density=0.0, sky=np.array([[0.8, 0.8, 0.9], [0.2, 0.4, 0.8]], np.float32))


def _camera(position, yaw=0.0, pitch=0.0, focal=40.0, size=SIZE):
  return synthetic.Camera(position=np.array(position, np.float64), rotation=synthetic.look_rotation(yaw, pitch, 0.0),
                          focal=focal, height=size[0], width=size[1])


def test_wall_facing_the_camera_has_constant_planar_depth():
  # Planar depth of a fronto-parallel wall is its distance; Euclidean distance would grow off-centre.
  scene = _scene([[-50, -50, 5.0]], [[50, 50, 6.0]], [synthetic.BUILDING])
  camera = _camera([0.0, 0.0, 0.0])
  depth, box_id = synthetic.cast_rays(scene, camera, synthetic.camera_rays(camera))
  np.testing.assert_allclose(depth, 5.0, rtol=1e-5)
  assert (box_id == 0).all()


def test_ground_plane_depth_matches_pinhole_geometry():
  height_m, focal = 1.5, 40.0
  scene = _scene([[-1e4, -1, -1e4]], [[1e4, 0, 1e4]], [synthetic.GROUND])
  camera = _camera([0.0, height_m, 0.0], focal=focal)
  depth, _ = synthetic.cast_rays(scene, camera, synthetic.camera_rays(camera))
  rows = np.arange(SIZE[0]) + 0.5 - SIZE[0] / 2  # pixel centres below the principal point are > 0
  expected = np.where(rows > 0, height_m * focal / np.where(rows > 0, rows, 1), np.inf)
  np.testing.assert_allclose(depth, np.broadcast_to(expected[:, None], SIZE), rtol=1e-4)


def test_room_seen_from_inside_and_a_box_in_front_of_its_wall():
  room = [[0, 0, 0], [4, 3, 6]]
  crate = [[1.8, 1.3, 4.0], [2.2, 1.7, 4.5]]  # straight ahead of the camera
  scene = _scene([room[0], crate[0]], [room[1], crate[1]], [synthetic.ROOM, synthetic.FURNITURE])
  camera = _camera([2.0, 1.5, 1.0], focal=40.0)
  depth, box_id = synthetic.cast_rays(scene, camera, synthetic.camera_rays(camera))
  centre = (SIZE[0] // 2, SIZE[1] // 2)
  assert box_id[centre] == 1 and depth[centre] == pytest.approx(3.0, rel=1e-5)  # the crate's front at z = 4
  assert box_id[0, 0] == 0 and np.isfinite(depth).all()
  # The far wall (z = 6) is 5 m ahead wherever it is seen: planar depth.
  far_wall = (box_id == 0) & (np.abs(depth - 5.0) < 1e-3)
  assert far_wall.sum() > 100


def test_look_rotation_is_a_rotation_with_yaw_right_and_pitch_up():
  r = synthetic.look_rotation(0.3, 0.2, 0.1)
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
  forward = synthetic.look_rotation(np.pi / 2, 0, 0) @ [0, 0, 1]
  np.testing.assert_allclose(forward, [1, 0, 0], atol=1e-12)
  np.testing.assert_allclose(synthetic.look_rotation(0, np.pi / 2, 0) @ [0, 0, 1], [0, 1, 0], atol=1e-12)
  np.testing.assert_allclose(synthetic.look_rotation(0, 0, 0) @ [0, 1, 0], [0, -1, 0], atol=1e-12)  # image down


@pytest.fixture(scope="module")
def indoor():
  return get_source("synthetic", split="train", size=SIZE, num_samples=100, scene="indoor")


@pytest.fixture(scope="module")
def outdoor():
  return get_source("synthetic", split="train", size=SIZE, num_samples=100, scene="outdoor")


def test_deterministic_per_seed_split_and_index(indoor):
  again = get_source("synthetic", split="train", size=SIZE, num_samples=100, scene="indoor")
  a, b = indoor[7], again[7]
  for key in ("image", "depth", "valid"):
    np.testing.assert_array_equal(a[key], b[key])
  assert a["meta"] == b["meta"]
  assert not np.array_equal(indoor[8]["depth"], a["depth"])
  val = get_source("synthetic", split="val", size=SIZE, num_samples=100, scene="indoor")
  assert not np.array_equal(val[7]["depth"], a["depth"])
  reseeded = get_source("synthetic", split="train", size=SIZE, num_samples=100, scene="indoor", seed=1)
  assert not np.array_equal(reseeded[7]["depth"], a["depth"])


def test_cache_returns_the_rendered_sample_and_copies(indoor):
  cached = get_source("synthetic", split="train", size=SIZE, num_samples=100, scene="indoor", cache=True)
  first = cached[3]
  for key in ("image", "depth", "valid"):
    np.testing.assert_array_equal(first[key], indoor[3][key])
  first["image"][:] = 0  # what a transform writing in place would do
  first["meta"]["id"] = "changed"
  second = cached[3]
  np.testing.assert_array_equal(second["image"], indoor[3]["image"])
  assert second["meta"] == indoor[3]["meta"]
  assert second["image"] is not cached[3]["image"]


def test_indoor_depths_are_inside_the_room(indoor):
  longest = np.sqrt(10.0**2 + 10.0**2 + 4.0**2)  # rooms are at most 10 x 10 x 4 m
  for index in range(6):
    sample = check_sample(indoor[index], "indoor")
    depth = sample["depth"]
    assert sample["meta"]["scene"] == "indoor" and sample["meta"]["focal"] > 0
    assert np.isfinite(depth).all() and sample["valid"].all()
    assert depth.min() > 0.05 and depth.max() <= longest


def test_outdoor_has_sky_and_far_depths(outdoor):
  for index in range(6):
    sample = check_sample(outdoor[index], "outdoor")
    depth = sample["depth"]
    assert sample["meta"]["scene"] == "outdoor"
    assert np.isinf(depth).any(), "sky"
    assert (np.isfinite(depth) & (depth > 100)).any(), "depths past 100 m"
    assert sample["valid"].all(), "sky is valid ground truth"
    assert not np.isnan(depth).any() and depth.min() > 0
    # Sky is above the ground: in the top row at least as often as in the bottom one.
    assert np.isinf(depth[0]).mean() >= np.isinf(depth[-1]).mean()


def test_field_of_view_and_image_content(outdoor):
  for index in range(4):
    sample = outdoor[index]
    fov = np.degrees(2 * np.arctan(min(SIZE) / 2 / sample["meta"]["focal"]))
    assert 45 <= fov <= 90
    assert sample["image"].std() > 10, "a textured image, not a flat colour"


def test_one_camera_fixes_the_focal_length_and_nothing_else():
  size = (15, 21)  # odd sides: the middle pixel's ray is the optical axis for any focal length
  narrow, wide = (get_source("synthetic", size=size, num_samples=5, scene="indoor", fov=(f, f)) for f in (50, 80))
  for index in range(3):
    a, b = narrow[index], wide[index]
    assert a["meta"]["focal"] == pytest.approx(7.5 / np.tan(np.radians(25)))
    assert b["meta"]["focal"] == pytest.approx(7.5 / np.tan(np.radians(40)))
    assert a["depth"][7, 10] == pytest.approx(b["depth"][7, 10], rel=1e-6), "the same room and camera pose"
    assert not np.array_equal(a["depth"], b["depth"])
  with pytest.raises(ValueError, match="fov"):
    get_source("synthetic", fov=(90, 45))


def test_mixed_scenes_and_argument_errors():
  mixed = get_source("synthetic", size=(14, 14), num_samples=40)
  scenes = {mixed[i]["meta"]["scene"] for i in range(12)}
  assert scenes == {"indoor", "outdoor"}
  with pytest.raises(ValueError, match="split"):
    get_source("synthetic", split="training")
  with pytest.raises(ValueError, match="scene"):
    get_source("synthetic", scene="forest")
  with pytest.raises(IndexError):
    mixed[40]
