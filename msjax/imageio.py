"""Reading user images robustly: any file OpenCV decodes becomes RGB uint8.

Conversions (each keeps the picture the user sees):
  16-bit          scaled to 8 bits (value / 257, rounded)
  float (TIFF)    taken as [0, 1] intensities, clipped, scaled to 8 bits
  grayscale       repeated to three channels
  alpha (RGBA)    dropped, as `cv2.imread` (and so Depth Anything V2) does
  EXIF rotation   applied, as `cv2.imread` does

Everything else (a missing, empty, truncated or non-image file, an image
smaller than one ViT patch) raises `ImageError` with a one-line message that
starts with the file's path.
"""

from __future__ import annotations

import contextlib
import os
import sys

import cv2
import numpy as np

# One patch of the ViT encoder: a smaller image has no token to predict from.
MIN_SIDE = 14

# ANYCOLOR keeps grayscale as one channel and drops alpha; ANYDEPTH keeps 16-bit
# and float samples. Without IGNORE_ORIENTATION the EXIF rotation is applied.
_DECODE_FLAGS = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH


class ImageError(ValueError):
  """An input image that cannot be used; the message names the file."""


def read_image(path: str | os.PathLike, min_side: int = MIN_SIDE) -> np.ndarray:
  """Reads an image file as RGB uint8 [H, W, 3] or raises ImageError naming it."""
  path = os.fspath(path)
  if not os.path.exists(path):
    raise ImageError(f"{path}: no such file")
  if os.path.isdir(path):
    raise ImageError(f"{path}: is a directory, not an image")
  try:
    data = np.fromfile(path, dtype=np.uint8)
  except OSError as e:
    raise ImageError(f"{path}: cannot be read ({e.strerror or e})") from None
  if data.size == 0:
    raise ImageError(f"{path}: empty file")
  try:
    with _native_stderr_silenced():
      image = cv2.imdecode(data, _DECODE_FLAGS)
  except cv2.error:
    image = None
  if image is None:
    raise ImageError(f"{path}: not a decodable image (corrupt, truncated or not an image file)")
  return to_rgb_uint8(image, where=path, min_side=min_side, bgr=True)


@contextlib.contextmanager
def _native_stderr_silenced():
  """OpenCV and libpng print their own lines to file descriptor 2 ('libpng error:
  PNG input buffer is incomplete', '[ WARN:0] ... grfmt_png.cpp') for files that
  become one ImageError line here: silence them while decoding."""
  try:
    saved = os.dup(2)
  except OSError:  # no stderr to silence
    yield
    return
  try:
    with open(os.devnull, "w") as devnull:
      sys.stderr.flush()
      os.dup2(devnull.fileno(), 2)
      try:
        yield
      finally:
        os.dup2(saved, 2)
  finally:
    os.close(saved)


def to_rgb_uint8(image: np.ndarray, where: str = "image", min_side: int = MIN_SIDE,
                 bgr: bool = False) -> np.ndarray:
  """Any decoded image array -> RGB uint8 [H, W, 3]; `bgr` for OpenCV's order."""
  image = np.asarray(image)
  if image.ndim == 3 and image.shape[2] == 1:
    image = image[..., 0]
  if image.ndim == 2:
    image = np.repeat(image[..., None], 3, axis=2)
  elif image.ndim == 3 and image.shape[2] == 4:
    image = image[..., :3]
  if image.ndim != 3 or image.shape[2] != 3:
    raise ImageError(f"{where}: expected an image of 1, 3 or 4 channels, got shape {image.shape}")
  height, width = image.shape[:2]
  if min(height, width) < min_side:
    raise ImageError(f"{where}: image is {height}x{width}, smaller than one {min_side}-pixel patch")
  image = _to_uint8(image, where)
  if bgr:
    image = image[..., ::-1]
  return np.ascontiguousarray(image)


def _to_uint8(image: np.ndarray, where: str) -> np.ndarray:
  if image.dtype == np.uint8:
    return image
  if image.dtype == np.uint16:
    return np.round(image.astype(np.float32) / 257.0).astype(np.uint8)
  if np.issubdtype(image.dtype, np.floating):
    image = np.nan_to_num(image.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
  raise ImageError(f"{where}: unsupported pixel type {image.dtype}")
