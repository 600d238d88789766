"""The Predictor: metric depth in metres for RGB images of any size.

  predictor = Predictor.from_checkpoint("runs/demo")     # or a model directory
  depth = predictor(image)                  # uint8 [H, W, 3] -> float32 [H, W], inf = sky (anchor 'auto')
  depth = predictor(image, anchor=10.0)     # one pool anchor, metres
  depth = predictor(image, anchor="auto")   # every anchor, per-pixel choice
  depths = predictor([img1, img2], flip_tta=True)

Preprocessing is Depth Anything V2's (`DepthAnythingV2.image2tensor`): RGB / 255,
cv2 INTER_CUBIC resize keeping the aspect ratio so that both sides are at
least `input_size` and multiples of 14 (DAv2's `Resize(keep_aspect_ratio=True,
ensure_multiple_of=14, resize_method='lower_bound')`), ImageNet mean/std. The
network's outputs are resized back to the image's size (bilinear,
align_corners=True, as DAv2 resizes its depth) and only then turned into
metres, so sky stays a crisp `inf` and never blurs into its neighbours.

Large images: the resize and the fusion run band by band of output rows
(`resize_band_bytes` of resized maps at a time, `auto`'s 2A+1 maps
included), so the one full-resolution array is the depth itself; a
10000x10000 image costs its depth map, not one map per anchor and output.
Fusing first at the network's resolution and resizing the depth once would
also bound memory, but would blur the near/far switch and the sky edge
across the resize; bands keep the result exactly the same as resizing
everything at once. The network input is capped at `max_network_pixels`
(an extreme aspect ratio at `input_size` 518 can ask for a 518x111000
input): a larger one is a ValueError naming the image and the sizes.

Fusion (docs/METHOD.md): the paper calls the near mask m_sn a binary
mask, so both the fixed-anchor and the `auto` paths fuse hard by default
(near where sigmoid(mask_logit) > 0.5, else far); `hard_fusion=False` gives the
soft `m * near + (1 - m) * far` for a fixed anchor. `auto` is
`representation.fuse_auto`: each pixel takes the near depth of the smallest
anchor whose mask says near; pixels that no anchor calls near take the far
depth of the largest anchor. A checkpoint of the `no_mask`
ablation (model config `truncated=True`) fuses by `fuse_truncated`.

Flip TTA: the mean, in metres, of the prediction and the un-flipped prediction
of the horizontally flipped image (`inf` where either is `inf`).

Compilation: the network is jitted once per (batch, network input size,
anchor mode, flip) and the resize and fusion once per image size; a fixed
anchor is a traced index, so all anchors of the pool share one compilation,
and predictors of the same model config and mesh share the cache.

Devices: a Predictor runs on a mesh (msjax.parallel.make_mesh; default every
local device, `('data', 'fsdp') = (n, 1)`). Each forward pass splits its images
over every device of the mesh (a batch is padded with blank images up to a
multiple of the mesh's size, and their depths dropped); the parameters are
placed by training's rule (msjax.parallel.tree_shardings: replicated when
fsdp is 1, else split over 'fsdp'), so a pod job predicts or evaluates with
the mesh it trained on. On a multi-host mesh every process passes the same
images and gets every depth back.
"""

from __future__ import annotations

import functools
import json
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from msjax import checkpoint
from msjax import models
from msjax import parallel
from msjax import representation
from msjax import xla_options
from msjax.models import layers

PATCH = 14
DEFAULT_INPUT_SIZE = 518
DEFAULT_BATCH_SIZE = 8
# About 21k patch tokens: four times the pixels of a 1036x1036 input.
DEFAULT_MAX_NETWORK_PIXELS = 2048 * 2048
DEFAULT_RESIZE_BAND_BYTES = 64 << 20
AUTO = "auto"


def _multiple_of(x: float, multiple: int, min_val: int) -> int:
  """DAv2's `Resize.constrain_to_multiple_of` (no max_val): round, then ceil below min_val."""
  y = int(np.round(x / multiple) * multiple)
  if y < min_val:
    y = int(np.ceil(x / multiple) * multiple)
  return y


def network_size(height: int, width: int, input_size: int = DEFAULT_INPUT_SIZE,
                 multiple: int = PATCH) -> tuple[int, int]:
  """(h, w) of the network input for an image, as DAv2's lower_bound Resize computes it."""
  scale = max(input_size / height, input_size / width)
  return (_multiple_of(scale * height, multiple, input_size),
          _multiple_of(scale * width, multiple, input_size))


def preprocess(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """RGB uint8 [H, W, 3] -> float32 [h, w, 3] in [0, 1], cubic (ImageNet normalization is jitted).

  DAv2 resizes in float64; float32 differs by < 4e-5 of the [0, 1] range, and
  msjax's PyTorch export (`convert/torch_model.py`) resizes the same way.
  """
  x = image.astype(np.float32)
  x /= 255.0  # in place: one float copy of a large image, not two
  return cv2.resize(x, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)


def _megapixels(pixels: int) -> str:
  return f"{pixels / 1e6:.1f} Mpx"


def _check_image(image: Any, index: int) -> np.ndarray:
  image = np.asarray(image)
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
    raise ValueError(f"image {index}: expected RGB uint8 [H, W, 3], got {image.dtype} {image.shape}")
  return image


def _resize_maps(maps, size):
  """[B, h, w, C] -> [B, *size, C], bilinear with align_corners=True (torch's F.interpolate)."""
  if tuple(maps.shape[1:3]) == tuple(size):
    return maps
  return layers.resize_bilinear(maps, size, align_corners=True)


def _linear_taps(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(i0, i1, t) [out] of torch's align_corners=True linear interpolation (float32 coordinates)."""
  scale = np.float32((in_size - 1) / (out_size - 1)) if out_size > 1 else np.float32(0)
  src = scale * np.arange(out_size, dtype=np.float32)
  i0 = np.minimum(np.floor(src).astype(np.int32), in_size - 1)
  return i0, np.minimum(i0 + 1, in_size - 1), (src - i0).astype(np.float32)


def _lerp(x, axis: int, i0, i1, t):
  shape = [1] * x.ndim
  shape[axis] = -1
  t = jnp.reshape(t, shape)
  return jnp.take(x, i0, axis=axis) * (1 - t) + jnp.take(x, i1, axis=axis) * t


def _by_row_bands(band_fn, in_size: tuple[int, int], out_size: tuple[int, int], band_rows: int):
  """`band_fn(resize)` over bands of `band_rows` output rows, stitched: [B, *out_size].

  `resize` maps [B, h, w, C] to those rows of the [B, *out_size, C] resize,
  rows then columns as `_resize_maps` computes them (the same values).
  """
  (in_h, in_w), (out_h, out_w) = in_size, out_size
  if band_rows >= out_h:
    return band_fn(lambda maps: _resize_maps(maps, out_size))
  bands = -(-out_h // band_rows)
  rows = [np.pad(a, (0, bands * band_rows - out_h), mode="edge") for a in _linear_taps(in_h, out_h)]
  rows = [jnp.asarray(a) for a in rows]
  cols = [jnp.asarray(a) for a in _linear_taps(in_w, out_w)]

  def band(b, depth):
    taps = [jax.lax.dynamic_slice_in_dim(a, b * band_rows, band_rows) for a in rows]
    part = band_fn(lambda maps: _lerp(_lerp(maps, 1, *taps), 2, *cols))
    return jax.lax.dynamic_update_slice_in_dim(depth, part.astype(depth.dtype), b * band_rows, axis=1)

  first = jax.eval_shape(lambda: band_fn(
      lambda maps: jnp.zeros((maps.shape[0], band_rows, out_w, maps.shape[3]), maps.dtype)))
  depth = jnp.zeros((first.shape[0], bands * band_rows, out_w), first.dtype)
  return jax.lax.fori_loop(0, bands, band, depth)[:, :out_h]


class _DepthFunction:
  """The jitted math from a batch of resized images to metres; holds no parameters,
  so predictors of the same model config share one compilation cache."""

  def __init__(self, model, kind: str, anchors: tuple[float, ...], k: float, eps: float,
               truncated: bool, hard_fusion: bool, mesh):
    self.model, self.kind, self.anchors, self.mesh = model, kind, anchors, mesh
    self.k, self.eps, self.truncated, self.hard_fusion = k, eps, truncated, hard_fusion
    # Two stages: the network compiles once per network input size (few: multiples
    # of 14), the cheap resize and fusion once per image size. Inputs arrive placed
    # (parameters by the fsdp rule, images over the batch axes); the outputs stay
    # split by image, so every map of the heads is local to its batch shard.
    options = xla_options.compiler_options(xla_options.mesh_platform(mesh))
    by_image = parallel.batch_sharding(mesh)
    self.network = jax.jit(self._network, static_argnames=("mode", "flip"), out_shardings=by_image,
                           compiler_options=options)
    self.depth = jax.jit(self._depth, static_argnames=("out_size", "mode", "flip", "band_rows"),
                         out_shardings=by_image, compiler_options=options)

  def __call__(self, params, x, anchor_idx, *, out_size: tuple[int, int], mode: str, flip: bool,
               band_bytes: int = DEFAULT_RESIZE_BAND_BYTES):
    """x float32 [B, h, w, 3] in [0, 1], anchor_idx int32 [B or 2B] -> depth float32 [B, *out_size]."""
    out = self.network(params, x, anchor_idx, mode=mode, flip=flip)
    channels = {"one_head": 1, AUTO: 2 * len(self.anchors) + 1}.get(mode, 3)
    row_bytes = x.shape[0] * (2 if flip else 1) * channels * out_size[1] * 4
    band_rows = max(1, int(band_bytes) // row_bytes)
    return self.depth(out, anchor_idx, out_size=out_size, mode=mode, flip=flip,
                      band_rows=min(band_rows, out_size[0]))

  def _network(self, params, x, anchor_idx, *, mode: str, flip: bool):
    """The model's outputs at the network's resolution, the mirrored images after the others.

    Each device runs the network on its own images (a shard_map over the mesh's
    batch axes), so no activation of an image leaves its device, the
    multi-anchor heads' neither; parameters stored split over 'fsdp' are
    gathered whole once per call.
    """
    x = (x - jnp.asarray(layers.IMAGENET_MEAN)) / jnp.asarray(layers.IMAGENET_STD)
    if flip:
      x = jnp.concatenate([x, x[:, :, ::-1]], axis=0)
    by_image = P(parallel.BATCH_AXES)
    local = jax.shard_map(functools.partial(self._apply, mode=mode), mesh=self.mesh,
                          in_specs=(P(), by_image, by_image), out_specs=by_image, check_vma=False)
    return local(params, x, anchor_idx)

  def _apply(self, params, x, anchor_idx, *, mode: str):
    """The model on normalized images x `[B, h, w, 3]`: its outputs for `mode`."""
    variables = {"params": params}
    if mode == "one_head":
      return self.model.apply(variables, x)
    if mode == AUTO:
      return self.model.apply(variables, x, method="auto_heads")
    return self.model.apply(variables, x, anchor_idx)

  def _depth(self, out, anchor_idx, *, out_size: tuple[int, int], mode: str, flip: bool, band_rows: int):
    def band_depth(resize):
      if mode == "one_head":
        depth = resize(out["depth"][..., None])[..., 0]
      elif mode == AUTO:
        depth = self._auto_depth(out, resize)
      else:
        depth = self._anchor_depth(out, anchor_idx, resize)
      if flip:
        n = depth.shape[0] // 2
        depth = 0.5 * (depth[:n] + depth[n:, :, ::-1])
      return depth

    in_size = (out["depth"] if mode == "one_head" else out["far"]).shape[-2:]
    return _by_row_bands(band_depth, in_size, out_size, band_rows)

  def _anchor_depth(self, out, anchor_idx, resize):
    """One anchor per example: maps [B, h, w] -> depth [B, rows, W] (`resize`: a band's resize)."""
    maps = resize(jnp.stack([out["near"], out["mask_logit"], out["far"]], -1))
    near, logit, far = maps[..., 0], maps[..., 1], maps[..., 2]
    anchor = jnp.asarray(self.anchors, jnp.float32)[anchor_idx][:, None, None]
    if self.truncated:
      return representation.fuse_truncated(near, far, anchor, self.k, self.eps)
    return representation.fuse(near, far, jax.nn.sigmoid(logit), anchor, self.k, self.eps,
                               hard=self.hard_fusion)

  def _auto_depth(self, out, resize):
    """Every anchor: near, mask_logit [B, A, h, w] and the largest anchor's far
    [B, h, w] -> depth [B, rows, W] by the per-pixel rule (`resize`: a band's resize)."""
    b, a, h, w = out["near"].shape
    stacked = jnp.stack([out["near"], out["mask_logit"]], -1)
    stacked = stacked.transpose(0, 2, 3, 1, 4).reshape(b, h, w, a * 2)
    maps = resize(jnp.concatenate([stacked, out["far"][..., None]], -1))
    per_anchor = jnp.moveaxis(maps[..., :-1].reshape(*maps.shape[:3], a, 2), 3, 0)  # [A, B, H, W, 2]
    return representation.fuse_auto(per_anchor[..., 0], jax.nn.sigmoid(per_anchor[..., 1]), maps[..., -1],
                                    self.anchors, self.k, self.eps)


# One _DepthFunction per (model config, fusion, mesh): a second Predictor of the
# same model (another checkpoint step, a test) reuses the compiled code.
_DEPTH_FUNCTIONS: dict[tuple, _DepthFunction] = {}


def depth_function(model, model_config, mesh, hard_fusion: bool = True) -> _DepthFunction:
  """The Predictor's jitted programs for a model config on `mesh`, shared by every
  Predictor of that config and mesh.

  `.network(params, x, anchor_idx, mode=..., flip=...)` is the network stage
  (x float32 `[B, h, w, 3]` in [0, 1], B a multiple of the mesh's size;
  mode "fixed" | "auto" | "one_head"), `.depth(...)` the resize and fusion;
  the arguments' shardings are the caller's (parameters by
  `parallel.tree_shardings`, images by `parallel.batch_sharding`).
  """
  config = dict(model_config)
  kind = config.get("name")
  anchors = tuple(float(a) for a in config["anchors"]) if kind == "metric_solver" else ()
  key = (json.dumps([checkpoint.config_to_json(model_config), bool(hard_fusion)], sort_keys=True), mesh)
  if key not in _DEPTH_FUNCTIONS:
    _DEPTH_FUNCTIONS[key] = _DepthFunction(
        model, kind, anchors, float(config.get("k", representation.DEFAULT_K)),
        float(config.get("eps", representation.DEFAULT_EPS)), bool(config.get("truncated", False)),
        bool(hard_fusion), mesh)
  return _DEPTH_FUNCTIONS[key]


def _place(array: np.ndarray, sharding) -> jax.Array:
  """A host array (the same on every process) as a global array split by `sharding`."""
  return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def _fetch(array: jax.Array) -> np.ndarray:
  """A global array's values on this host (gathered from the other processes of a multi-host mesh)."""
  if array.is_fully_addressable:
    return np.asarray(array)
  from jax.experimental import multihost_utils
  return np.asarray(multihost_utils.process_allgather(array, tiled=True))


class Predictor:
  """Metric depth from a Metric-Solver or one_head model (see the module docstring).

  Args:
    model: the Flax module (`msjax.models.build_model(model_config)`).
    params: its `params` collection.
    model_config: the model config (anchors, k, eps, truncated, input_size).
    input_size: the network's lower bound side; default the config's `input_size`, else 518.
    default_anchor: what `anchor=None` means: metres of a pool entry or 'auto';
      default the config's `default_anchor`, else 'auto' (docs/RESULTS.md: it
      beat every single anchor), or the largest pool anchor for a `no_mask`
      model, which has no mask to choose by.
    hard_fusion: threshold the near mask at 0.5 (the paper's binary mask).
    batch_size: most images per forward pass when given a list; default 8,
      or the mesh's device count when that is larger (rounded up to a
      multiple of it: every device gets whole images).
    max_network_pixels: the largest network input (h * w) accepted; more is a
      ValueError naming the image, before any work.
    resize_band_bytes: most bytes of resized maps held at once (see the
      module docstring); only the depth itself is whole at full resolution.
    mesh: the devices (a `jax.sharding.Mesh` with axes ('data', 'fsdp'),
      msjax.parallel.make_mesh); default every local device, data-parallel.
    min_size_to_shard: with fsdp > 1, arrays smaller than this stay
      replicated (training's `mesh.min_size_to_shard`).
  """

  def __init__(self, model, params, model_config, *, input_size: int | None = None,
               default_anchor: float | str | None = None, hard_fusion: bool = True,
               batch_size: int | None = None, max_network_pixels: int = DEFAULT_MAX_NETWORK_PIXELS,
               resize_band_bytes: int = DEFAULT_RESIZE_BAND_BYTES, mesh=None, min_size_to_shard: int = 0):
    config = dict(model_config)
    self.model = model
    self.mesh = parallel.make_mesh(devices=jax.local_devices()) if mesh is None else mesh
    if tuple(self.mesh.axis_names) != parallel.MESH_AXES:
      raise ValueError(f"mesh: axes {tuple(self.mesh.axis_names)}, expected {parallel.MESH_AXES} "
                       f"(msjax.parallel.make_mesh)")
    # Committed to the mesh whatever their origin (NumPy, a checkpoint), so that
    # every predictor of a model and mesh hits the same compiled code.
    self.params = jax.device_put(params, parallel.tree_shardings(params, self.mesh, min_size_to_shard))
    self.model_config = model_config
    self.kind = config.get("name")
    self.input_size = int(input_size or config.get("input_size") or DEFAULT_INPUT_SIZE)
    if self.input_size % PATCH:
      raise ValueError(f"input_size {self.input_size} is not a multiple of the {PATCH}-pixel patch")
    self.max_network_pixels = int(max_network_pixels)
    self.resize_band_bytes = int(resize_band_bytes)
    if self.input_size ** 2 > self.max_network_pixels:
      raise ValueError(f"input_size {self.input_size}: a {self.input_size}x{self.input_size} network input "
                       f"({_megapixels(self.input_size ** 2)}) is more than max_network_pixels "
                       f"({_megapixels(self.max_network_pixels)}); use a smaller input size")
    self.hard_fusion = bool(hard_fusion)
    devices = self.mesh.size
    self.batch_size = int(batch_size) if batch_size else -(-DEFAULT_BATCH_SIZE // devices) * devices
    if self.batch_size < 1:
      raise ValueError(f"batch_size {batch_size}: expected a positive number of images")
    self.k = float(config.get("k", representation.DEFAULT_K))
    self.eps = float(config.get("eps", representation.DEFAULT_EPS))
    self.truncated = bool(config.get("truncated", False))
    if self.kind == "metric_solver":
      self.anchors = tuple(float(a) for a in config["anchors"])
      if default_anchor is None:
        default_anchor = config.get("default_anchor") or (max(self.anchors) if self.truncated else AUTO)
      self.default_anchor = default_anchor
      self.anchor_mode(default_anchor)  # fail now, not at the first image
    elif self.kind == "one_head":
      self.anchors = ()
      self.default_anchor = None
    else:
      raise ValueError(f"model config name {self.kind!r}: expected 'metric_solver' or 'one_head'")
    self._predict = depth_function(model, model_config, self.mesh, self.hard_fusion)

  @classmethod
  def from_checkpoint(cls, directory: str, *, matmul_dtype: str | None = None, impl: str | None = None,
                      **kwargs) -> "Predictor":
    """A Predictor of a checkpoint directory or a training workdir (its latest checkpoint).

    `matmul_dtype` 'bfloat16' runs the encoder's Dense layers on bfloat16
    inputs (faster on CPUs with AMX), None the checkpoint's own setting.
    `impl` 'reference' | 'cpu' | 'auto' picks the model's implementation
    (msjax/models/impl.py), None the checkpoint's own (default 'auto').
    """
    params, model_config = checkpoint.load_model(directory)
    if matmul_dtype is not None or impl is not None:
      model_config = model_config.copy_and_resolve_references()
    if matmul_dtype is not None:
      model_config.matmul_dtype = matmul_dtype
    if impl is not None:
      model_config.impl = impl
    name = model_config.get("name")
    if name not in ("metric_solver", "one_head"):
      raise ValueError(f"{directory}: model config name {name!r} is not a depth model of msjax "
                       f"(expected 'metric_solver' or 'one_head')")
    mesh = kwargs.get("mesh")
    try:
      # The mesh's devices decide impl="auto" (a TPU mesh: the reference model).
      model = models.build_model(model_config, devices=None if mesh is None else mesh.devices.flat)
    except KeyError as e:
      raise ValueError(f"{directory}: the model config has no {e} entry") from None
    return cls(model, params, model_config, **kwargs)

  def anchor_mode(self, anchor: float | str | None) -> tuple[str, int]:
    """('auto', -1) or ('fixed', pool index) for an anchor argument; None = the default."""
    if self.kind == "one_head":
      if anchor is not None:
        raise ValueError(f"anchor {anchor!r}: a one_head model has no anchors (leave anchor=None)")
      return "one_head", -1
    if anchor is None:
      anchor = self.default_anchor
    if isinstance(anchor, str):
      anchor = anchor.strip().lower()
      if anchor != AUTO:
        try:
          anchor = float(anchor)
        except ValueError:
          raise ValueError(f"anchor {anchor!r}: expected metres of a pool anchor or 'auto'") from None
      else:
        if self.truncated:
          raise ValueError("anchor 'auto' needs the near mask; this no_mask (truncated) model has none")
        return AUTO, -1
    matches = [i for i, a in enumerate(self.anchors) if np.isclose(a, float(anchor))]
    if not matches:
      pool = ", ".join(f"{a:g}" for a in self.anchors)
      raise ValueError(f"anchor {float(anchor):g} m is not in this model's pool ({pool}); "
                       f"pass one of them or 'auto'")
    return "fixed", matches[0]

  def __call__(self, images, anchor: float | str | None = None, flip_tta: bool = False):
    """Depth in metres: float32 [H, W] per image (a list for a list), `inf` for sky."""
    single = isinstance(images, np.ndarray) and images.ndim == 3
    batch = [images] if single else list(images)
    batch = [_check_image(image, i) for i, image in enumerate(batch)]
    mode, index = self.anchor_mode(anchor)
    outputs: list[np.ndarray | None] = [None] * len(batch)
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, image in enumerate(batch):
      by_size.setdefault(image.shape[:2], []).append(i)
    net_sizes = {size: network_size(*size, self.input_size) for size in by_size}
    for size, members in by_size.items():
      pixels = net_sizes[size][0] * net_sizes[size][1]
      if pixels > self.max_network_pixels:
        raise ValueError(f"image {members[0]}: {size[0]}x{size[1]} needs a {net_sizes[size][0]}x"
                         f"{net_sizes[size][1]} network input at input size {self.input_size} "
                         f"({_megapixels(pixels)}), more than max_network_pixels "
                         f"({_megapixels(self.max_network_pixels)}): crop it or use a smaller input size")
    for size, members in by_size.items():
      net_size = net_sizes[size]
      for start in range(0, len(members), self.batch_size):
        chunk = members[start:start + self.batch_size]
        x = np.stack([preprocess(batch[i], net_size) for i in chunk])
        padded = -(-len(chunk) // self.mesh.size) * self.mesh.size  # whole images for every device
        x = np.concatenate([x, np.zeros((padded - len(chunk), *x.shape[1:]), x.dtype)])
        idx = np.full((padded * (2 if flip_tta else 1),), max(index, 0), np.int32)
        by_image = parallel.batch_sharding(self.mesh)
        depth = _fetch(self._predict(self.params, _place(x, by_image), _place(idx, by_image), out_size=size,
                                     mode=mode, flip=bool(flip_tta), band_bytes=self.resize_band_bytes))
        for j, i in enumerate(chunk):
          outputs[i] = depth[j]
    return outputs[0] if single else outputs
