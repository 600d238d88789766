"""Benchmark protocols: which pixels count and how a prediction is made, per benchmark.

The conventions are those of the peers the paper compares with (ZoeDepth's
`compute_metrics` / `DATASETS_CONFIG`, BTS's `eval_with_pngs.py`, Depth
Anything V2's `metric_depth` validation) and the paper's supplement:

  depth range   ground truth in [1e-3, cap]: cap 10 m indoors, 80 m outdoors;
                the prediction is clipped to the same range (`depth_metrics`)
  crops         NYU-v2: Eigen crop, rows 45:471 and columns 41:601 of the
                480x640 frame; KITTI: Garg crop, rows int(0.40810811 H) :
                int(0.99189189 H) and columns int(0.03594771 W) :
                int(0.96405229 W) of the ground truth, after the KB crop (the
                bottom 352 rows and the centre 1216 columns, which holds the
                whole Garg region); no crop elsewhere (ZoeDepth also crops iBims,
                DIODE and vKITTI2; the paper says nothing of it, so we do not)
  resolution    metrics at the ground truth's resolution: the Predictor resizes
                its output to the image's size (bilinear, align_corners=True)
                and every source's image has its ground truth's size
  flip TTA      the mean of the prediction and the un-flipped prediction of
                the horizontally flipped image (the paper's supplement)
  anchor        the benchmark's fixed pool anchor, used by eval.py's
                `--anchors protocol` only (its default rule, `auto`, chooses no
                anchor per benchmark; docs/METHOD.md): the cap by default (the
                paper's Table 5: an anchor is best on depths up to itself)
  images        metrics are per image, then averaged; an image with fewer than
                MIN_VALID_PIXELS evaluated pixels is skipped and counted (as
                Depth Anything V2's validation does)

`truncations` are the columns of the anchor sweep (the paper's Table 5): the
metrics again with the cap replaced by each truncation depth.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from msjax.evaluate.metrics import depth_metrics, evaluation_mask

MIN_DEPTH = 1e-3
INDOOR_CAP = 10.0
OUTDOOR_CAP = 80.0
INDOOR_TRUNCATIONS = (2.0, 4.0, 10.0)
OUTDOOR_TRUNCATIONS = (20.0, 80.0, 120.0)
MIN_VALID_PIXELS = 10

# NYU-v2's Eigen crop, in pixels of the 480x640 frame.
EIGEN_FRAME = (480, 640)
EIGEN_ROWS = (45, 471)
EIGEN_COLS = (41, 601)
# KITTI's Garg crop, as fractions of the ground truth's height and width.
GARG_ROWS = (0.40810811, 0.99189189)
GARG_COLS = (0.03594771, 0.96405229)
# KITTI's benchmark (KB) crop: the image size of the official depth benchmark.
KB_SIZE = (352, 1216)


@dataclasses.dataclass(frozen=True)
class Protocol:
  """How one benchmark is evaluated (see the module docstring)."""
  name: str
  scene: str                      # 'indoor' | 'outdoor'
  max_depth: float                # the evaluation cap, metres
  min_depth: float = MIN_DEPTH
  crop: str | None = None         # 'eigen' | 'garg' | None
  kb_crop: bool = False           # KITTI: predict and evaluate on the KB crop
  flip_tta: bool = True
  anchor: float | str | None = None  # metres, 'auto'; None = the cap (`--anchors protocol`)
  truncations: tuple[float, ...] = ()

  @property
  def default_anchor(self) -> float | str:
    return self.max_depth if self.anchor is None else self.anchor


def _indoor(name: str, **kw) -> Protocol:
  return Protocol(name=name, scene="indoor", max_depth=INDOOR_CAP,
                  truncations=INDOOR_TRUNCATIONS, **kw)


def _outdoor(name: str, **kw) -> Protocol:
  return Protocol(name=name, scene="outdoor", max_depth=OUTDOOR_CAP,
                  truncations=OUTDOOR_TRUNCATIONS, **kw)


PROTOCOLS = {p.name: p for p in (
    _indoor("nyu", crop="eigen"),
    _outdoor("kitti", crop="garg", kb_crop=True),
    _indoor("ibims"),
    _indoor("diode_indoor"),
    _outdoor("diode_outdoor"),
    _outdoor("synthia"),
    _indoor("hypersim"),
    _outdoor("vkitti2"),
    _indoor("synthetic_indoor"),
    _outdoor("synthetic_outdoor"),
    _indoor("middlebury"),
)}


def get_protocol(name: str, **overrides: Any) -> Protocol:
  """The protocol of a benchmark by name, with fields replaced by `overrides`."""
  if name not in PROTOCOLS:
    raise KeyError(f"unknown benchmark protocol {name!r}; known: {sorted(PROTOCOLS)}")
  fields = {f.name for f in dataclasses.fields(Protocol)}
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise KeyError(f"protocol {name!r}: unknown fields {unknown}; known: {sorted(fields)}")
  if "truncations" in overrides:
    overrides["truncations"] = tuple(float(t) for t in overrides["truncations"])
  return dataclasses.replace(PROTOCOLS[name], **overrides)


def eigen_crop_mask(shape: tuple[int, int]) -> np.ndarray:
  """The Eigen crop of a 480x640 NYU frame: bool [480, 640]."""
  if tuple(shape) != EIGEN_FRAME:
    raise ValueError(f"the Eigen crop is defined on {EIGEN_FRAME[0]}x{EIGEN_FRAME[1]} NYU frames, "
                     f"got ground truth of shape {tuple(shape)}")
  mask = np.zeros(shape, bool)
  mask[EIGEN_ROWS[0]:EIGEN_ROWS[1], EIGEN_COLS[0]:EIGEN_COLS[1]] = True
  return mask


def garg_crop_mask(shape: tuple[int, int]) -> np.ndarray:
  """The Garg crop of a KITTI ground truth of any size: bool [H, W]."""
  height, width = shape
  mask = np.zeros(shape, bool)
  mask[int(GARG_ROWS[0] * height):int(GARG_ROWS[1] * height),
       int(GARG_COLS[0] * width):int(GARG_COLS[1] * width)] = True
  return mask


def crop_mask(crop: str | None, shape: tuple[int, int]) -> np.ndarray:
  """bool [H, W]: the pixels a benchmark's crop keeps (all of them for None)."""
  if crop is None:
    return np.ones(shape, bool)
  if crop == "eigen":
    return eigen_crop_mask(shape)
  if crop == "garg":
    return garg_crop_mask(shape)
  raise ValueError(f"unknown evaluation crop {crop!r}; known: 'eigen', 'garg', None")


def kb_crop_window(shape: tuple[int, int]) -> tuple[slice, slice]:
  """Rows and columns of the KITTI benchmark crop: the bottom 352 rows, the centre 1216 columns."""
  height, width = shape
  if height < KB_SIZE[0] or width < KB_SIZE[1]:
    raise ValueError(f"the KB crop needs an image of at least {KB_SIZE[0]}x{KB_SIZE[1]}, got {height}x{width}")
  top = height - KB_SIZE[0]
  left = (width - KB_SIZE[1]) // 2
  return slice(top, top + KB_SIZE[0]), slice(left, left + KB_SIZE[1])


def prepare_sample(sample: dict, protocol: Protocol) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(image [h, w, 3], depth [h, w], eval_valid [h, w]) as the protocol evaluates them.

  `eval_valid` is the sample's valid mask within the crop; the depth range is
  applied later, per cap. With the KB crop all three are cut to its window.
  """
  image, depth, valid = sample["image"], sample["depth"], sample["valid"]
  valid = np.asarray(valid, bool) & crop_mask(protocol.crop, depth.shape)
  if protocol.kb_crop:
    rows, cols = kb_crop_window(depth.shape)
    image, depth, valid = image[rows, cols], depth[rows, cols], valid[rows, cols]
  return image, depth, valid


def image_metrics(pred: np.ndarray, depth: np.ndarray, valid: np.ndarray, protocol: Protocol,
                  max_depth: float | None = None) -> dict[str, float] | None:
  """Metrics of one prediction under the protocol, or None when fewer than
  MIN_VALID_PIXELS pixels are evaluated; `max_depth` replaces the cap (sweeps)."""
  cap = protocol.max_depth if max_depth is None else max_depth
  if pred.shape != depth.shape:
    raise ValueError(f"{protocol.name}: prediction {pred.shape} and ground truth {depth.shape} sizes differ")
  count = int(evaluation_mask(depth, valid, protocol.min_depth, cap).sum())
  if count < MIN_VALID_PIXELS:
    return None
  return depth_metrics(pred, depth, valid, min_depth=protocol.min_depth, max_depth=cap)
