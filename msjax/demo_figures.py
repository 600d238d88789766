"""Pictures of the demo and the ablations: labelled panels side by side.

  scene_strip: input | ground truth | prediction | near mask | error map
               (ground truth and prediction share one metres bar range)
  anchor_grid: one row per anchor: prediction and near mask (the paper's Fig. 6)
  comparison_row: input | ground truth | one prediction per model (the paper's Fig. 5)

Depth panels are `msjax.viz.render_depth` (turbo, near red, far blue, sky in
the far colour). The near mask is grey levels, white = near. The error map is
the absolute relative error |p - g| / g on cv2's inferno scale, black 0 to
yellow at ERROR_SCALE or more; pixels without finite ground truth (sky,
invalid) are mid grey. Small images are enlarged by an integer factor (nearest
neighbour) so that the labels stay legible.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from msjax import viz

ERROR_SCALE = 0.5  # abs rel error shown at full brightness
MIN_PANEL_HEIGHT = 240
TITLE_HEIGHT = 22
_NOT_EVALUATED = 128


def enlarge_factor(height: int, min_height: int = MIN_PANEL_HEIGHT) -> int:
  return max(1, -(-min_height // max(height, 1)))


def _enlarge(picture: np.ndarray, factor: int) -> np.ndarray:
  return picture if factor == 1 else np.repeat(np.repeat(picture, factor, 0), factor, 1)


def titled(picture: np.ndarray, title: str) -> np.ndarray:
  """RGB uint8 [H, W, 3] with a white band holding `title` above it."""
  band = np.full((TITLE_HEIGHT, picture.shape[1], 3), 255, np.uint8)
  cv2.putText(band, title, (4, TITLE_HEIGHT - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
  return np.concatenate([band, picture], 0)


def mask_picture(probability: np.ndarray) -> np.ndarray:
  """Near-mask probability [H, W] in [0, 1] -> grey RGB uint8 [H, W, 3], white = near."""
  levels = np.round(np.clip(probability, 0.0, 1.0) * 255).astype(np.uint8)
  return np.repeat(levels[..., None], 3, -1)


def error_picture(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
  """|pred - gt| / gt [H, W] -> RGB uint8 [H, W, 3] (inferno); grey where gt is not finite or invalid."""
  gt = np.asarray(gt, np.float64)
  known = np.isfinite(gt) & (gt > 0)
  if valid is not None:
    known &= np.asarray(valid, bool)
  with np.errstate(invalid="ignore", divide="ignore"):
    error = np.where(known, np.abs(np.asarray(pred, np.float64) - gt) / np.where(known, gt, 1.0), 0.0)
  error = np.nan_to_num(error, nan=ERROR_SCALE, posinf=ERROR_SCALE)  # an inf prediction on a finite pixel
  levels = np.round(np.clip(error / ERROR_SCALE, 0, 1) * 255).astype(np.uint8)
  rgb = cv2.applyColorMap(levels, cv2.COLORMAP_INFERNO)[..., ::-1].copy()
  rgb[~known] = _NOT_EVALUATED
  return rgb


def _row(panels: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
  height = max(p.shape[0] for p in panels)
  spacer = np.full((height, gap, 3), 255, np.uint8)
  padded = [np.pad(p, ((0, height - p.shape[0]), (0, 0), (0, 0)), constant_values=255) for p in panels]
  out = [padded[0]]
  for panel in padded[1:]:
    out += [spacer, panel]
  return np.concatenate(out, 1)


def _display_range(gt: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
  """The ground truth's robust range, or the prediction's when no ground truth is finite."""
  finite = np.isfinite(gt) & (gt > 0)
  return viz.depth_range(gt if finite.any() else pred)


def scene_strip(image: np.ndarray, gt: np.ndarray, pred: np.ndarray, near_probability: np.ndarray,
                valid: np.ndarray | None = None, anchor_label: str = "") -> np.ndarray:
  """One picture of a test scene: input, ground truth, prediction, near mask, error map.

  Args:
    image: RGB uint8 [H, W, 3]; gt, pred: metres [H, W] (inf = sky);
    near_probability: [H, W] sigmoid of the near mask logit at the anchor used;
    valid: optional bool [H, W] ground-truth validity; anchor_label: e.g. '10 m'.
  Returns:
    RGB uint8 [TITLE_HEIGHT + f H, ~5 f W, 3], f = enlarge_factor(H).
  """
  factor = enlarge_factor(image.shape[0])
  big = lambda x: _enlarge(np.asarray(x), factor)
  gt, pred = np.asarray(gt, np.float32), np.asarray(pred, np.float32)
  if valid is not None:
    gt = np.where(valid, gt, np.nan)  # unknown ground truth is drawn black
  vmin, vmax = _display_range(gt, pred)
  at = f" at {anchor_label}" if anchor_label else ""
  return _row([
      titled(big(image), "input"),
      titled(viz.render_depth(big(gt), vmin, vmax), "ground truth"),
      titled(viz.render_depth(big(pred), vmin, vmax), "prediction" + at),
      titled(big(mask_picture(near_probability)), "near mask" + at),
      titled(big(error_picture(pred, gt, valid)), f"abs rel error (0-{ERROR_SCALE:g})"),
  ])


def anchor_grid(image: np.ndarray, gt: np.ndarray, rows: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> np.ndarray:
  """The same scene under several anchors (the paper's Fig. 6).

  Args:
    image: RGB uint8 [H, W, 3]; gt: metres [H, W].
    rows: (anchor label, prediction [H, W] metres, near probability [H, W]) per anchor.
  Returns:
    RGB uint8: a first row with the input and the ground truth, then one row per anchor.
  """
  factor = enlarge_factor(image.shape[0])
  big = lambda x: _enlarge(np.asarray(x), factor)
  gt = np.asarray(gt, np.float32)
  vmin, vmax = _display_range(gt, rows[0][1])
  lines = [_row([titled(big(image), "input"), titled(viz.render_depth(big(gt), vmin, vmax), "ground truth")])]
  for label, pred, probability in rows:
    lines.append(_row([titled(viz.render_depth(big(pred), vmin, vmax), f"anchor {label}: prediction"),
                       titled(big(mask_picture(probability)), f"anchor {label}: near mask")]))
  width = max(line.shape[1] for line in lines)
  lines = [np.pad(line, ((0, 6), (0, width - line.shape[1]), (0, 0)), constant_values=255) for line in lines]
  return np.concatenate(lines, 0)


def comparison_row(image: np.ndarray, gt: np.ndarray, predictions: Sequence[tuple[str, np.ndarray]]) -> np.ndarray:
  """Input, ground truth and several models' predictions in one range (the paper's Fig. 5).

  predictions: (title, metres [H, W]) per model. Returns RGB uint8.
  """
  factor = enlarge_factor(image.shape[0])
  big = lambda x: _enlarge(np.asarray(x), factor)
  gt = np.asarray(gt, np.float32)
  vmin, vmax = _display_range(gt, predictions[0][1])
  panels = [titled(big(image), "input"), titled(viz.render_depth(big(gt), vmin, vmax), "ground truth")]
  panels += [titled(viz.render_depth(big(pred), vmin, vmax), title) for title, pred in predictions]
  return _row(panels)
