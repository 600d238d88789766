"""Metric-Solver and the one_head baseline in plain PyTorch, for deployment.

Loads what `msjax convert --to torch` writes (`model.safetensors` and
`model.json` beside it) and gives msjax's depth:

  model = MetricSolverTorch.from_pretrained("model.safetensors")
  depth = model.predict(image_rgb_uint8, anchor="auto")   # float32 [H, W] metres, inf = sky

`predict` is msjax.inference.Predictor in PyTorch: the same preprocessing,
resizing, fusion (hard by default), `auto` rule and flip TTA. The decoding and
fusion are msjax/representation.py's functions run on tensors (docs/METHOD.md).

Needs torch, numpy, opencv and safetensors, never jax. Parameter names are
Depth Anything V2's (`pretrained.*` DINOv2 with fused qkv, `depth_head.*`), so
`OneHeadTorch` also loads an official Depth Anything V2 `.pth`. Metric-Solver adds
`anchor_embedding.weight` [A, anchor_dim], `{near,far}_head.anchor_proj.{0..3}`
(and with `anchor_conditioning="film"` `{near,far}_head.anchor_scale.{0..3}`, the
per-channel scale of the tokens)
(Linear anchor_dim -> width, added to every patch token of a tapped feature)
and `near_head.mask_conv` (1x1 conv giving the near-mask logit).

The JSON config (`torch_config` in msjax/convert/torch_export.py writes it):
  name             'metric_solver' | 'one_head'
  encoder          dict(width, depth, heads, mlp_ratio, taps, ffn 'mlp'|'swiglu',
                        patch_size, grid): DINOv2, pos_embed learned on grid x grid
  encoder_name     'vits' | 'vitb' | 'vitl' | 'vitg' | 'custom' (for messages)
  interpolate_offset   DINOv2's position-embedding offset (0.1)
  head_features, head_out_channels   the DPT head widths
  head_hidden_features               the last hidden layer's width (default 32, DAv2's)
  anchors, anchor_dim, k, eps, truncated (the no_mask ablation), default_anchor
                                                                Metric-Solver
  relative, max_depth                                           one_head
  input_size       the network input's lower bound side (518)
"""

from __future__ import annotations

import json
import math
import os

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from msjax import representation
from msjax.convert.torch_layers import DINOv2, DPTHead

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# The sliding-anchor decoding and fusion are msjax/representation.py's own
# functions, run on tensors (`xp=torch`): one definition for both frameworks.

def fuse_auto(near, mask_logit, far, anchors, k: float, eps: float):
  """`representation.fuse_auto` on the layout of `auto_heads`: `near`, `mask_logit`
  [B, A, H, W] for `anchors`; `far` [B, H, W], the largest anchor's -> [B, H, W] metres."""
  return representation.fuse_auto(near.movedim(1, 0), torch.sigmoid(mask_logit).movedim(1, 0), far,
                                  anchors, k, eps, xp=torch)


# Preprocessing, as msjax.inference (Depth Anything V2's `image2tensor` in float32).

def network_size(height: int, width: int, input_size: int = 518, multiple: int = 14):
  """(h, w): scaled so both sides are >= `input_size`, each rounded to a multiple of 14
  (up when rounding would go below `input_size`)."""
  scale = max(input_size / height, input_size / width)
  def side(x):
    y = int(np.round(x / multiple) * multiple)
    return y if y >= input_size else int(np.ceil(x / multiple) * multiple)
  return side(scale * height), side(scale * width)


def preprocess(image, input_size: int = 518):
  """uint8 RGB [H, W, 3] -> float32 [1, 3, h, w], resized (INTER_CUBIC) and ImageNet-normalized."""
  image = np.asarray(image)
  if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
    raise ValueError(f"image must be uint8 RGB [H, W, 3], got {image.dtype} {list(image.shape)}")
  h, w = network_size(*image.shape[:2], input_size)
  x = cv2.resize(image.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_CUBIC)
  x = torch.from_numpy(x).permute(2, 0, 1)[None]
  return (x - torch.tensor(IMAGENET_MEAN)[:, None, None]) / torch.tensor(IMAGENET_STD)[:, None, None]


def resize_to(x, size):
  """[B, ..., h, w] -> [B, ..., H, W], bilinear with align_corners=True."""
  if tuple(x.shape[-2:]) == tuple(size):
    return x
  lead = x.shape[:-2]
  x = F.interpolate(x.reshape(-1, 1, *x.shape[-2:]), size=tuple(size), mode="bilinear", align_corners=True)
  return x.reshape(*lead, *size)


def _with_flip(x, flip_tta: bool):
  return torch.cat([x, x.flip(-1)]) if flip_tta else x


def _unflip_mean(depth, flip_tta: bool):
  """The mean, in metres, of a prediction and the un-flipped prediction of its mirror image."""
  if not flip_tta:
    return depth
  n = depth.shape[0] // 2
  return 0.5 * (depth[:n] + depth[n:].flip(-1))


# The models.

class _DepthModel(nn.Module):
  """What both models share: the DINOv2 encoder and loading from an exported checkpoint."""

  NAME = ""

  def __init__(self, config: dict):
    super().__init__()
    if config.get("name") != self.NAME:
      raise ValueError(f"config is for model {config.get('name')!r}, not {self.NAME!r}")
    self.config = dict(config)
    e = _require(config, "encoder")
    self.taps = tuple(int(t) for t in _require(e, "taps"))
    self.input_size = int(config.get("input_size", 518))
    self.pretrained = DINOv2(_require(e, "width"), _require(e, "depth"), _require(e, "heads"),
                             e.get("mlp_ratio", 4.0), e.get("ffn", "mlp"), e.get("patch_size", 14),
                             e.get("grid", 37), float(config.get("interpolate_offset", 0.1)))

  def _head(self, **kwargs):
    return DPTHead(self.config["encoder"]["width"], _require(self.config, "head_features"),
                   _require(self.config, "head_out_channels"),
                   hidden=int(self.config.get("head_hidden_features") or 32), **kwargs)

  def _grid(self, images):
    p = self.pretrained.patch_size
    if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % p or images.shape[3] % p:
      raise ValueError(f"images must be [B, 3, H, W] with H and W multiples of {p}, got {list(images.shape)}")
    return images.shape[2] // p, images.shape[3] // p

  def _check_size(self, state_dict, source):
    """A checkpoint of another model size fails here, before a key-by-key diff."""
    def size(keys):
      blocks = {k.split(".")[2] for k in keys if k.startswith("pretrained.blocks.")}
      return keys["pretrained.cls_token"].shape[-1], len(blocks)
    if "pretrained.cls_token" not in state_dict:
      return
    got, want = size(state_dict), size(self.state_dict())
    if got != want:
      name = self.config.get("encoder_name", "custom")
      raise ValueError(f"{source}: an encoder of width {got[0]} with {got[1]} blocks, but the config "
                       f"describes {name} (width {want[0]}, {want[1]} blocks): a checkpoint of another "
                       "model size?")

  @classmethod
  def from_pretrained(cls, path: str, dtype=torch.float32, device="cpu"):
    """The model saved at `path` (`.safetensors` or `.pth`, with its `.json` config beside it)."""
    config = read_config(path)
    if config.get("name") != cls.NAME:
      raise ValueError(f"{path}: a {config.get('name')!r} checkpoint, not {cls.NAME!r}")
    return from_pretrained(path, dtype, device)

  def load_checked(self, state_dict, source: str = "state_dict"):
    """Strict `load_state_dict` whose errors name the model size, keys and shapes at fault."""
    expected = self.state_dict()
    self._check_size(state_dict, source)
    missing = sorted(set(expected) - set(state_dict))
    extra = sorted(set(state_dict) - set(expected))
    if missing or extra:
      listed = [f"{what} keys [{_names(keys)}]" for what, keys in (("missing", missing), ("unexpected", extra))
                if keys]
      raise ValueError(f"{source}: does not match a {self.NAME} model: {'; '.join(listed)}")
    for name, value in state_dict.items():
      if tuple(value.shape) != tuple(expected[name].shape):
        raise ValueError(f"{source}: {name} has shape {list(value.shape)}, the model expects "
                         f"{list(expected[name].shape)}")
    self.load_state_dict({k: v if torch.is_tensor(v) else torch.tensor(v) for k, v in state_dict.items()},
                         strict=True)


class OneHeadTorch(_DepthModel):
  """Depth Anything V2: relative (ReLU) or metric (`sigmoid * max_depth`)."""

  NAME = "one_head"

  def __init__(self, config: dict):
    super().__init__(config)
    self.relative = bool(config.get("relative", True))
    self.max_depth = None if self.relative else float(_require(config, "max_depth"))
    self.depth_head = self._head()

  def forward(self, images):
    """images [B, 3, H, W] ImageNet-normalized -> dict(depth=[B, H, W])."""
    grid = self._grid(images)
    depth, _ = self.depth_head(self.pretrained(images, self.taps), grid)
    return dict(depth=F.relu(depth) if self.relative else torch.sigmoid(depth) * self.max_depth)

  @torch.no_grad()
  def predict(self, image, flip_tta: bool = False):
    """uint8 RGB [H, W, 3] -> float32 [H, W]: metres (metric) or relative disparity."""
    x = _with_flip(preprocess(image, self.input_size).to(self.pretrained.cls_token), flip_tta)
    depth = resize_to(self.forward(x)["depth"].float(), image.shape[:2])
    return _unflip_mean(depth, flip_tta)[0].cpu().numpy()


class MetricSolverTorch(_DepthModel):
  """Encoder, anchor embedding table, near head (depth + mask logit) and far head."""

  NAME = "metric_solver"

  def __init__(self, config: dict):
    super().__init__(config)
    self.anchors = tuple(float(a) for a in _require(config, "anchors"))
    self.k = float(_require(config, "k"))
    self.eps = float(_require(config, "eps"))
    self.truncated = bool(config.get("truncated", False))
    # As msjax.inference.Predictor: "auto" unless the model has no mask (no_mask).
    self.default_anchor = config.get("default_anchor") or (max(self.anchors) if self.truncated else "auto")
    anchor_dim = int(config.get("anchor_dim") or config["encoder"]["width"])
    self.anchor_embedding = nn.Embedding(len(self.anchors), anchor_dim)
    film = (config.get("anchor_conditioning") or "add") == "film"
    self.near_head = self._head(anchor_dim=anchor_dim, mask=True, film=film)
    self.far_head = self._head(anchor_dim=anchor_dim, film=film)

  def _heads(self, features, grid, anchor_idx):
    anchor = self.anchor_embedding(anchor_idx)
    near, mask_logit = self.near_head(features, grid, anchor)
    far, _ = self.far_head(features, grid, anchor)
    return dict(near=torch.sigmoid(near), mask_logit=mask_logit, far=torch.sigmoid(far))

  def forward(self, images, anchor_idx):
    """images [B, 3, H, W], anchor_idx int [B] -> dict(near, mask_logit, far), each [B, H, W]."""
    grid = self._grid(images)
    return self._heads(self.pretrained(images, self.taps), grid, anchor_idx)

  def forward_all_anchors(self, images):
    """The encoder once, both heads for every anchor: dict of [B, A, H, W]."""
    grid = self._grid(images)
    features = self.pretrained(images, self.taps)
    idx = torch.zeros(images.shape[0], dtype=torch.long, device=images.device)
    outs = [self._heads(features, grid, idx + a) for a in range(len(self.anchors))]
    return {key: torch.stack([o[key] for o in outs], dim=1) for key in outs[0]}

  def auto_heads(self, images):
    """What the `auto` rule reads, as msjax's `MetricSolver.auto_heads`: the near
    head for every anchor (near, mask_logit [B, A, H, W]) and the far head for the
    largest anchor only (far [B, H, W]): A + 1 head runs instead of 2A."""
    grid = self._grid(images)
    features = self.pretrained(images, self.taps)
    idx = torch.zeros(images.shape[0], dtype=torch.long, device=images.device)
    near = []
    for a in range(len(self.anchors)):
      depth, mask_logit = self.near_head(features, grid, self.anchor_embedding(idx + a))
      near.append((torch.sigmoid(depth), mask_logit))
    largest = max(range(len(self.anchors)), key=lambda i: self.anchors[i])
    far, _ = self.far_head(features, grid, self.anchor_embedding(idx + largest))
    return dict(near=torch.stack([n for n, _ in near], 1), mask_logit=torch.stack([m for _, m in near], 1),
                far=torch.sigmoid(far))

  def depth(self, outputs, anchor: float, hard_fusion: bool = True):
    """Metres from one anchor's outputs (dict of [B, H, W]); inf where infinitely far."""
    if self.truncated:
      return representation.fuse_truncated(outputs["near"], outputs["far"], anchor, self.k, self.eps, xp=torch)
    return representation.fuse(outputs["near"], outputs["far"], torch.sigmoid(outputs["mask_logit"]), anchor,
                               self.k, self.eps, hard=hard_fusion, xp=torch)

  @torch.no_grad()
  def predict(self, image, anchor=None, hard_fusion: bool = True, flip_tta: bool = False):
    """uint8 RGB [H, W, 3] -> float32 [H, W] metres (inf = sky), as msjax's Predictor.

    `anchor`: metres of a pool entry, 'auto', or None (the config's default
    anchor, else 'auto'; the largest for a no_mask model). The mask is thresholded at 0.5 (`hard_fusion`)
    as in msjax. The head outputs are resized to the image (bilinear,
    align_corners=True) and decoded there, so sky stays inf.
    """
    anchor = self.default_anchor if anchor is None else anchor
    x = _with_flip(preprocess(image, self.input_size).to(self.pretrained.cls_token), flip_tta)
    size = image.shape[:2]
    if anchor == "auto":
      if self.truncated:
        raise ValueError("anchor 'auto' needs the near mask; this no_mask (truncated) model has none")
      outs = {key: resize_to(v.float(), size) for key, v in self.auto_heads(x).items()}
      depth = fuse_auto(outs["near"], outs["mask_logit"], outs["far"], self.anchors, self.k, self.eps)
    else:
      idx = self.anchor_index(anchor)
      outs = self.forward(x, torch.full((x.shape[0],), idx, device=x.device))
      outs = {key: resize_to(v.float(), size) for key, v in outs.items()}
      depth = self.depth(outs, self.anchors[idx], hard_fusion)
    return _unflip_mean(depth, flip_tta)[0].cpu().numpy()

  def anchor_index(self, anchor) -> int:
    """The pool index of an anchor given in metres."""
    try:
      metres = float(anchor)
    except (TypeError, ValueError):
      raise ValueError(f"anchor {anchor!r}: expected metres of a pool anchor or 'auto'") from None
    matches = [i for i, a in enumerate(self.anchors) if math.isclose(a, metres, rel_tol=1e-6)]
    if not matches:
      raise ValueError(f"anchor {metres:g} m is not in the pool {list(self.anchors)}")
    return matches[0]


def read_state_dict(path: str) -> dict:
  """Tensors of a safetensors or `torch.save` state_dict file, whatever its extension."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: no such file")
  with open(path, "rb") as f:
    # safetensors: an 8-byte header length, then the JSON header.
    is_safetensors = f.read(9)[8:] == b"{"
  if is_safetensors:
    from safetensors.torch import load_file
    return load_file(path)
  state_dict = torch.load(path, map_location="cpu", weights_only=True)
  if not isinstance(state_dict, dict):
    raise ValueError(f"{path}: not a state_dict (a {type(state_dict).__name__})")
  return state_dict


def read_config(path: str) -> dict:
  """The JSON config beside a weights file (`model.json` for `model.safetensors`)."""
  config_path = os.path.splitext(path)[0] + ".json"
  if not os.path.isfile(config_path):
    raise FileNotFoundError(f"{path}: no config {config_path} beside it (msjax convert --to torch writes both)")
  with open(config_path) as f:
    return json.load(f)


def from_config(config: dict):
  """An untrained `MetricSolverTorch` or `OneHeadTorch`, whichever `config['name']` says."""
  classes = {c.NAME: c for c in (MetricSolverTorch, OneHeadTorch)}
  if config.get("name") not in classes:
    raise ValueError(f"model config name {config.get('name')!r}: expected one of {sorted(classes)}")
  return classes[config["name"]](config)


def from_pretrained(path: str, dtype=torch.float32, device="cpu"):
  """The model saved at `path`, of whichever class its config describes."""
  model = from_config(read_config(path))
  model.load_checked(read_state_dict(path), source=path)
  return model.to(device=device, dtype=dtype).eval()


def _names(keys, limit: int = 8) -> str:
  more = f" ... and {len(keys) - limit} more" if len(keys) > limit else ""
  return ", ".join(keys[:limit]) + more


def _require(config: dict, key: str):
  if key not in config:
    raise ValueError(f"model config has no {key!r} (keys: {sorted(config)})")
  return config[key]
