"""Procedural metric-depth scenes: the embedded default data set.

A scene is a set of axis-aligned boxes (a room seen from inside, furniture,
buildings, cars, poles, a ground slab) rendered by vectorized NumPy ray casting
through a pinhole camera. Textures have fixed sizes in metres (0.5 m floor
tiles, 3 m storeys with windows, 3 m lane dashes every 9 m, a 0.9 x 2.05 m
door), so metric scale can be read from the image as in real photographs.
Everything is drawn from one `np.random.Generator`: a scene is deterministic
per seed.

World frame: x right, y up, z forward, metres, the ground at y = 0. Camera
frame: x right, y down, z forward (the image convention). Depth is planar (z)
depth; rays that hit nothing are sky, at depth `inf`.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

ROOM, FURNITURE, GROUND, BUILDING, CAR, POLE = range(6)
SCENE_TYPES = ("indoor", "outdoor")
_GROUND_EXTENT = 1e4  # metres: the ground slab ends near the horizon


@dataclasses.dataclass(frozen=True)
class Camera:
  position: np.ndarray  # [3] world
  rotation: np.ndarray  # [3, 3] camera-to-world
  focal: float  # pixels
  height: int
  width: int


@dataclasses.dataclass(frozen=True)
class Scene:
  lo: np.ndarray  # [N, 3] box minimum corners
  hi: np.ndarray  # [N, 3] box maximum corners
  kind: np.ndarray  # [N] ROOM | FURNITURE | ... ; only box 0 may be ROOM (seen from inside)
  colour: np.ndarray  # [N, 3] albedo in [0, 1]
  light: np.ndarray  # [3] lamp position (indoor) or direction towards the sun (outdoor)
  ambient: float
  fog_density: float  # 1 / metres
  sky: np.ndarray  # [2, 3] horizon and zenith colours; the horizon is also the fog colour
  room_colours: np.ndarray | None = None  # [3, 3] floor, walls, ceiling
  door: tuple[int, int, float] | None = None  # wall axis (0 | 2), side (0 lo | 1 hi), left edge
  road: tuple[float, float] | None = None  # road half width, sidewalk width


def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
  """Camera-to-world rotation [3, 3]; radians, yaw right, pitch up."""
  cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
  r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  r_pitch = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
  r_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
  return r_yaw @ r_pitch @ r_roll @ np.diag([1.0, -1.0, 1.0])


def camera_rays(camera: Camera) -> np.ndarray:
  """World ray directions [3, H, W] through pixel centres, scaled so that the
  camera-frame z component is 1: the ray parameter of a hit is its planar depth."""
  u = (np.arange(camera.width, dtype=np.float32) + 0.5 - camera.width / 2) / camera.focal  # [W]
  v = (np.arange(camera.height, dtype=np.float32) + 0.5 - camera.height / 2) / camera.focal  # [H]
  r = camera.rotation.astype(np.float32)
  return np.stack([r[a, 0] * u[None, :] + (r[a, 1] * v[:, None] + r[a, 2]) for a in range(3)])


def _screen_window(camera: Camera, lo: np.ndarray, hi: np.ndarray):
  """Pixel rows/columns (two slices) that can see the box, or None if none can."""
  corners = np.array(list(itertools.product(*zip(lo, hi))))  # [8, 3]
  in_camera = (corners - camera.position) @ camera.rotation  # [8, 3]
  z = in_camera[:, 2]
  if (z <= 0).all():
    return None
  if (z < 1e-3).any():  # straddles the camera plane: the projection is unbounded
    return slice(None), slice(None)
  cols = in_camera[:, 0] / z * camera.focal + camera.width / 2
  rows = in_camera[:, 1] / z * camera.focal + camera.height / 2
  c0, c1 = max(int(cols.min()) - 1, 0), min(int(np.ceil(cols.max())) + 1, camera.width)
  r0, r1 = max(int(rows.min()) - 1, 0), min(int(np.ceil(rows.max())) + 1, camera.height)
  if c0 >= c1 or r0 >= r1:
    return None
  return slice(r0, r1), slice(c0, c1)


def cast_rays(scene: Scene, camera: Camera, rays: np.ndarray):
  """Nearest hit per pixel: (depth [H, W] float32, inf for sky; box id [H, W], -1 for sky)."""
  origin = camera.position.astype(np.float32)
  with np.errstate(divide="ignore"):
    inv = 1.0 / rays  # [3, H, W]; inf along axis-parallel rays is what the slab test wants
  depth = np.full(rays.shape[1:], np.inf, np.float32)
  box_id = np.full(rays.shape[1:], -1, np.int32)
  lo, hi = scene.lo.astype(np.float32) - origin, scene.hi.astype(np.float32) - origin
  first = 0
  if scene.kind[0] == ROOM:  # seen from inside: every ray leaves it somewhere
    exits = [np.maximum(lo[0, a] * inv[a], hi[0, a] * inv[a]) for a in range(3)]
    depth[:] = np.minimum(np.minimum(exits[0], exits[1]), exits[2])
    box_id[:] = 0
    first = 1
  for k in range(first, len(lo)):
    window = _screen_window(camera, scene.lo[k], scene.hi[k])
    if window is None:
      continue
    with np.errstate(invalid="ignore"):
      slabs = [(lo[k, a] * inv[a][window], hi[k, a] * inv[a][window]) for a in range(3)]
    t_near = np.maximum(np.maximum(np.minimum(*slabs[0]), np.minimum(*slabs[1])), np.minimum(*slabs[2]))
    t_far = np.minimum(np.minimum(np.maximum(*slabs[0]), np.maximum(*slabs[1])), np.maximum(*slabs[2]))
    sub_depth = depth[window]  # a view: writes land in `depth`
    closer = (t_near <= t_far) & (t_near > 0) & (t_near < sub_depth)
    sub_depth[closer] = t_near[closer]
    box_id[window][closer] = k
  return depth, box_id


def _face_axes(lo, hi, points, inside):
  """Axis [P] (0, 1, 2) and sign [P] (+-1) of the outward (inward for a room)
  normal of the box face nearest each hit point; lo, hi, points are [3, P]."""
  to_lo, to_hi = np.abs(points - lo), np.abs(points - hi)
  nearest = np.minimum(to_lo, to_hi)
  axis = np.where(nearest[0] < nearest[1], np.where(nearest[0] < nearest[2], 0, 2),
                  np.where(nearest[1] < nearest[2], 1, 2))
  at_lo = _pick(axis, to_lo < to_hi)
  return axis, np.where(at_lo != inside, np.float32(-1), np.float32(1))


def _pick(axis, values):
  """values[axis[p], p] for [3, P] values: the component along each normal."""
  return np.where(axis == 0, values[0], np.where(axis == 1, values[1], values[2]))


def _cell_noise(u, v, size):
  """Pseudo-random [0, 1) per square cell of `size` metres at (u, v): an
  integer hash, cheaper than the usual sin-based shader hash."""
  i = np.floor(u * np.float32(1 / size)).astype(np.int32).view(np.uint32)
  j = np.floor(v * np.float32(1 / size)).astype(np.int32).view(np.uint32)
  h = (i * np.uint32(73856093)) ^ (j * np.uint32(19349663))
  h = (h ^ (h >> np.uint32(13))) * np.uint32(0x5BD1E995)
  return (h >> np.uint32(16)).astype(np.float32) * np.float32(1 / 65536)


def _fraction(u, period):
  """Position within the current period, in [0, 1)."""
  scaled = u * np.float32(1 / period)
  return scaled - np.floor(scaled)


def _lines(u, period, width):
  """True within `width` metres after each multiple of `period`."""
  return _fraction(u, period) < width / period


def _albedo(scene, kind, box, points, axis, sign):
  """Surface colour [3, P] from the fixed-scale texture of each kind of box."""
  x, y, z = points
  vertical = axis != 1
  u = np.where(axis == 0, z, x)  # along a vertical face, or x on a horizontal one
  v = np.where(vertical, y, z)  # height on a vertical face, or z on a horizontal one
  colour = scene.colour.T[:, box]  # [3, P]
  brightness = 0.96 + 0.08 * _cell_noise(u, v, 0.05)  # 5 cm grain
  if scene.kind[0] == ROOM:
    room = kind == ROOM
    floor, ceiling = room & ~vertical & (sign > 0), room & ~vertical & (sign < 0)
    walls = room & vertical
    for surface, rgb in zip((floor, walls, ceiling), scene.room_colours):
      colour[:, surface] = rgb[:, None]
    tile = 0.85 + 0.3 * _cell_noise(u, v, 0.5)
    brightness = np.where(floor, np.where(_lines(u, 0.5, 0.01) | _lines(v, 0.5, 0.01), 0.55, tile), brightness)
    brightness = np.where(ceiling & (_lines(u, 0.6, 0.015) | _lines(v, 0.6, 0.015)), 0.85, brightness)
    brightness = np.where(walls & (y < 0.1), 0.5, brightness)  # skirting board
    door_axis, side, left = scene.door
    on_wall = walls & (axis == door_axis) & ((sign < 0) == bool(side))
    door = on_wall & (u > left) & (u < left + 0.9) & (y < 2.05)
    colour[:, door] = np.array([[0.45], [0.3], [0.18]], np.float32)
    brightness = np.where(on_wall & (np.abs(u - left - 0.45) < 0.5) & (y < 2.1) & ~door, 0.6, brightness)  # frame
  grain = 0.88 + 0.12 * np.sin(np.float32(2 * np.pi / 0.04) * u)  # wood
  brightness = np.where(kind == FURNITURE, brightness * grain, brightness)
  if scene.road is not None:
    half, sidewalk = scene.road
    ground, side = kind == GROUND, np.abs(x)
    road, grass = ground & (side < half), ground & (side >= half + sidewalk)
    pavement = ground & ~road & ~grass
    paint = road & ((side < 0.075) & (_fraction(z, 9.0) < 1 / 3) | (np.abs(side - half + 0.25) < 0.075))
    for surface, rgb in ((road, (0.3, 0.3, 0.3)), (pavement, (0.62, 0.62, 0.62)),
                         (grass, (0.25, 0.38, 0.15)), (paint, (0.9, 0.9, 0.9))):
      colour[:, surface] = np.array(rgb, np.float32)[:, None]
    brightness = np.where(pavement & (_lines(x, 0.6, 0.02) | _lines(z, 0.6, 0.02)), 0.7, brightness)
    storey, bay = _fraction(y, 3.0), _fraction(u, 2.5)  # 3 m storeys, a window every 2.5 m
    glass = (kind == BUILDING) & vertical & (storey > 0.3) & (storey < 0.8) & (bay > 0.24) & (bay < 0.76) & (y > 3.0)
    for surface, rgb in ((glass, (0.14, 0.17, 0.22)), ((kind == BUILDING) & ~vertical, (0.35, 0.35, 0.35)),
                         ((kind == CAR) & vertical & (y > 0.95), (0.08, 0.08, 0.08))):
      colour[:, surface] = np.array(rgb, np.float32)[:, None]
  return colour * brightness


def shade(scene: Scene, camera: Camera, rays: np.ndarray, depth: np.ndarray, box_id: np.ndarray) -> np.ndarray:
  """Linear RGB image [H, W, 3] in [0, 1]: albedo, diffuse light, fog, sky."""
  height, width = depth.shape
  rays = rays.reshape(3, -1)  # [3, P = H * W]
  lengths = np.sqrt((rays * rays).sum(0))
  horizon, zenith = scene.sky[:, :, None]
  sky = box_id.reshape(-1) < 0
  # Every pixel is shaded as a hit (sky at the camera centre, on box 0): cheaper than gathering the hits.
  box, t = np.where(sky, 0, box_id.reshape(-1)), np.where(sky, np.float32(0), depth.reshape(-1))
  points = camera.position.astype(np.float32)[:, None] + t * rays  # [3, P]
  kind = scene.kind[box]
  axis, sign = _face_axes(scene.lo.T[:, box], scene.hi.T[:, box], points, kind == ROOM)
  albedo = _albedo(scene, kind, box, points, axis, sign)
  if scene.kind[0] == ROOM:  # a ceiling lamp, inverse-square falloff
    to_light = scene.light[:, None] - points
    distance = np.sqrt((to_light * to_light).sum(0))
    diffuse = np.maximum(sign * _pick(axis, to_light) / distance, 0) * 6.0 / (4.0 + distance**2)
  else:
    diffuse = np.maximum(sign * scene.light[axis], 0)
  lit = albedo * (scene.ambient + (1 - scene.ambient) * np.minimum(diffuse, 1.2))
  transmittance = np.exp(-scene.fog_density * t * lengths)
  fogged = lit * transmittance + horizon * (1 - transmittance)
  image = np.where(sky, horizon + (zenith - horizon) * np.sqrt(np.clip(rays[1] / lengths, 0.0, 1.0)), fogged)
  return image.reshape(3, height, width).transpose(1, 2, 0)


def _box(lo, hi):
  return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def _scene(boxes, kinds, colours, **fields) -> Scene:
  """A Scene with float32 arrays, the precision the renderer works in."""
  as_f32 = {k: np.asarray(v, np.float32) if isinstance(v, np.ndarray) else v for k, v in fields.items()}
  return Scene(lo=np.array([b[0] for b in boxes], np.float32), hi=np.array([b[1] for b in boxes], np.float32),
               kind=np.array(kinds), colour=np.array(colours, np.float32), **as_f32)


def _pastel(rng, low, high):
  return rng.uniform(low, high) * (1 + rng.uniform(-0.12, 0.12, 3))


def _indoor_scene(rng):
  """A room 2-10 m wide and long with furniture; a camera inside, not in a box."""
  room = np.array([rng.uniform(2, 10), rng.uniform(2.4, 4.0), rng.uniform(2, 10)])
  boxes, kinds = [_box((0, 0, 0), room)], [ROOM]
  for _ in range(rng.integers(2, 9)):
    w, d = rng.uniform(0.4, min(2.2, 0.45 * room[0])), rng.uniform(0.4, min(2.2, 0.45 * room[2]))
    x0, z0 = rng.uniform(0, room[0] - w), rng.uniform(0, room[2] - d)
    if rng.uniform() < 0.5:  # against a wall
      x0 = 0.0 if rng.uniform() < 0.5 else room[0] - w
    if rng.uniform() < 0.35:  # a table: a top on four legs
      top = rng.uniform(0.7, 0.8)
      boxes.append(_box((x0, top - 0.04, z0), (x0 + w, top, z0 + d)))
      for lx, lz in itertools.product((x0, x0 + w - 0.05), (z0, z0 + d - 0.05)):
        boxes.append(_box((lx, 0, lz), (lx + 0.05, top - 0.04, lz + 0.05)))
    else:
      boxes.append(_box((x0, 0, z0), (x0 + w, rng.uniform(0.4, min(2.0, room[1] - 0.3)), z0 + d)))
  kinds += [FURNITURE] * (len(boxes) - 1)
  for _ in range(30):
    position = np.array([rng.uniform(0.3, room[0] - 0.3), rng.uniform(0.8, min(1.9, room[1] - 0.3)),
                         rng.uniform(0.3, room[2] - 0.3)])
    if not any(((lo - 0.2 < position) & (position < hi + 0.2)).all() for lo, hi in boxes[1:]):
      break
  keep = [0] + [i for i, (lo, hi) in enumerate(boxes) if i and not ((lo - 0.2 < position) & (position < hi + 0.2)).all()]
  boxes, kinds = [boxes[i] for i in keep], [kinds[i] for i in keep]
  colours = [np.zeros(3)] + [rng.uniform(0.15, 0.85, 3) for _ in boxes[1:]]
  door_axis = int(rng.choice([0, 2]))
  wall_length = room[2 - door_axis]
  scene = _scene(
      boxes, kinds, colours, light=np.array([room[0] / 2, room[1] - 0.05, room[2] / 2]),
      ambient=rng.uniform(0.3, 0.5), fog_density=rng.uniform(0.0, 0.02),
      sky=np.array([[0.6, 0.6, 0.6], [0.6, 0.6, 0.6]]),
      room_colours=np.array([_pastel(rng, 0.3, 0.7), _pastel(rng, 0.6, 0.9), _pastel(rng, 0.8, 0.95)]),
      door=(door_axis, int(rng.integers(2)), rng.uniform(0.1, max(0.1, wall_length - 1.0))))
  # Face the middle of the room, as a photographer would, give or take 50 degrees.
  yaw = np.arctan2(room[0] / 2 - position[0], room[2] / 2 - position[2]) + np.radians(rng.uniform(-50, 50))
  pose = (position, yaw, np.radians(rng.uniform(-25, 10)), np.radians(rng.uniform(-3, 3)))
  return scene, pose


def _street_side(rng, side, front, z_end):
  """Buildings along one side of the road (side = +1 right, -1 left), from
  behind the camera to past `z_end`."""
  boxes, z = [], rng.uniform(-40, -20)
  while z < z_end:
    length = rng.uniform(8, 30)
    if rng.uniform() < 0.15:  # a gap between buildings
      z += rng.uniform(3, 10)
      continue
    near_x, far_x = front + rng.uniform(0, 2), front + rng.uniform(10, 22)
    height = rng.uniform(5, 45)
    x0, x1 = (near_x, far_x) if side > 0 else (-far_x, -near_x)
    boxes.append(_box((x0, 0, z), (x1, height, z + length)))
    z += length
  return boxes


def _outdoor_scene(rng):
  """A street: a road along z, buildings past 200 m on both sides, poles, cars,
  sky. The camera stands on the road facing along it (|yaw| <= 10 deg), so
  the view straight down the road, just above the horizon, is always sky."""
  half, sidewalk = rng.uniform(3, 10), rng.uniform(1.5, 4)
  z_end = rng.uniform(220, 400)
  boxes = [_box((-_GROUND_EXTENT, -1, -_GROUND_EXTENT), (_GROUND_EXTENT, 0, _GROUND_EXTENT))]
  kinds = [GROUND]
  for side in (-1, 1):
    buildings = _street_side(rng, side, half + sidewalk, z_end)
    boxes += buildings
    kinds += [BUILDING] * len(buildings)
    for z in np.arange(rng.uniform(0, 25), 200, rng.uniform(20, 30)):
      x = side * (half + 0.4)
      boxes.append(_box((x - 0.08, 0, z - 0.08), (x + 0.08, rng.uniform(5, 8), z + 0.08)))
      kinds.append(POLE)
  for _ in range(rng.integers(0, 7)):
    x, z = rng.choice([-1, 1]) * half / 2, rng.uniform(6, 120)  # cars stay ahead of the camera
    boxes.append(_box((x - 0.9, 0, z), (x + 0.9, 1.45, z + 4.4)))
    kinds.append(CAR)
  colours = [np.zeros(3)] + [rng.uniform(0.2, 0.8, 3) for _ in boxes[1:]]
  sun_elevation, sun_azimuth = np.radians(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi)
  sun = np.array([np.cos(sun_elevation) * np.sin(sun_azimuth), np.sin(sun_elevation),
                  np.cos(sun_elevation) * np.cos(sun_azimuth)])
  horizon = np.clip(np.array([0.78, 0.83, 0.9]) + rng.uniform(-0.06, 0.06, 3), 0, 1)
  zenith = np.clip(np.array([0.25, 0.45, 0.85]) + rng.uniform(-0.08, 0.08, 3), 0, 1)
  scene = _scene(
      boxes, kinds, colours, light=sun, ambient=rng.uniform(0.4, 0.6),
      fog_density=rng.uniform(0.0005, 0.006), sky=np.stack([horizon, zenith]), road=(half, sidewalk))
  # The camera is higher than any car (1.45 m), so rays above the horizon miss them.
  position = np.array([rng.uniform(-half + 1, half - 1), rng.uniform(1.6, 6.0), 0.0])
  pose = (position, np.radians(rng.uniform(-10, 10)), np.radians(rng.uniform(-5, 8)), np.radians(rng.uniform(-2, 2)))
  return scene, pose


FOV_DEGREES = (45.0, 90.0)


def render_scene(rng: np.random.Generator, size: tuple[int, int], scene_type: str,
                 fov_degrees: tuple[float, float] = FOV_DEGREES):
  """Draws and renders one scene.

  The field of view, uniform in `fov_degrees` (low, high; equal for one
  camera), spans the shorter image side. The draws do not depend on the range:
  a scene differs between two ranges only in its field of view.
  Returns (image uint8 [H, W, 3], depth float32 [H, W] planar metres with inf
  for sky, focal length in pixels).
  """
  if scene_type not in SCENE_TYPES:
    raise ValueError(f"scene type must be one of {SCENE_TYPES}, got {scene_type!r}")
  height, width = size
  scene, (position, yaw, pitch, roll) = (_indoor_scene if scene_type == "indoor" else _outdoor_scene)(rng)
  fov = np.radians(rng.uniform(*fov_degrees))
  camera = Camera(position=position, rotation=look_rotation(yaw, pitch, roll),
                  focal=float(min(height, width) / 2 / np.tan(fov / 2)), height=height, width=width)
  rays = camera_rays(camera)
  depth, box_id = cast_rays(scene, camera, rays)
  linear = shade(scene, camera, rays, depth, box_id)
  noise = rng.standard_normal((height, width, 1), dtype=np.float32) * np.float32(1.5 / 255)  # sensor noise
  image = np.clip((linear + noise) * 255 + 0.5, 0, 255).astype(np.uint8)
  return image, depth, camera.focal
