"""`msjax predict`: metric depth maps for images, folders or globs.

  msjax predict --checkpoint DIR --out OUT photo.jpg shots/ 'frames/*.png'
  msjax predict --checkpoint DIR --anchor auto --format npy,color,ply --fov 70 --out OUT a.jpg

Per input `<stem>` it writes into OUT (a folder input keeps its sub-folders):
  <stem>.npy           float32 metres at the image's size, inf = sky       (npy)
  <stem>_depth_mm.png  uint16 millimetres, 0 = sky or invalid, clipped at
                       65.535 m: use npy for far outdoor depth             (png16)
  <stem>_color.png     the colour-mapped depth with a bar in metres        (color)
  <stem>.ply           coloured point cloud, sky dropped, by back-projection
                       with --intrinsics, else a pinhole of --fov degrees
                       (horizontal, default 60) centred on the image       (ply)

A bad input (unreadable, truncated, not an image, smaller than one 14-pixel
patch, too large for --max-network-pixels, or out of memory) gets a one-line
error naming it; the others are still processed and the exit status is 1.
A checkpoint that cannot be loaded (missing, corrupt), a bad --anchor or
--input-size, or an --out that is not a folder exits with 2 before any work.
--verbose (or MSJAX_DEBUG=1) adds the traceback of an error.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import sys

import numpy as np
import tqdm

from msjax import cli
from msjax import imageio
from msjax import viz

FORMATS = ("npy", "png16", "color", "ply")
DEFAULT_FORMATS = "npy,color"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm",
                    ".pnm", ".jp2")


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.description = __doc__
  parser.formatter_class = argparse.RawDescriptionHelpFormatter
  parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders or globs")
  parser.add_argument("--checkpoint", required=True, help="model directory or training workdir")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--anchor", default=None,
                      help="a pool anchor in metres or 'auto' (default: the model's default anchor)")
  parser.add_argument("--format", default=DEFAULT_FORMATS,
                      help=f"comma-separated subset of {','.join(FORMATS)} (default {DEFAULT_FORMATS})")
  camera = parser.add_mutually_exclusive_group()
  camera.add_argument("--fov", type=float, default=viz.DEFAULT_FOV_DEG,
                      help="horizontal field of view in degrees for ply (default %(default)s)")
  camera.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY",
                      help="pinhole intrinsics in pixels of the input image, for ply")
  parser.add_argument("--flip-tta", action="store_true",
                      help="average with the prediction of the mirrored image")
  parser.add_argument("--input-size", type=int, default=None,
                      help="network input side (default: the checkpoint's, else 518)")
  parser.add_argument("--max-network-pixels", type=int, default=None,
                      help="refuse an image whose network input has more pixels (h * w) than this "
                           "(default 2048 * 2048): the network's memory grows with it")
  parser.add_argument("--matmul-dtype", choices=("float32", "bfloat16"), default=None,
                      help="the encoder's Dense layers on bfloat16 inputs with float32 accumulation: "
                           "faster on CPUs with AMX (default: the checkpoint's setting)")
  parser.add_argument("--impl", choices=("auto", "reference", "cpu"), default=None,
                      help="the model's implementation: 'reference' (what TPUs and GPUs run), 'cpu' "
                           "(msjax's CPU kernels), 'auto' (cpu on a CPU) (default: the checkpoint's, else auto)")


def expand_inputs(inputs: list[str]) -> tuple[list[tuple[str, str]], list[str]]:
  """([(path, output stem relative to OUT)], [errors]) for files, folders and globs."""
  found, errors = [], []
  for item in inputs:
    if os.path.isdir(item):
      paths = sorted(p for p in glob.glob(os.path.join(item, "**", "*"), recursive=True)
                     if os.path.isfile(p) and p.lower().endswith(IMAGE_EXTENSIONS))
      if not paths:
        errors.append(f"{item}: folder holds no image file ({', '.join(IMAGE_EXTENSIONS)})")
      found += [(p, os.path.splitext(os.path.relpath(p, item))[0]) for p in paths]
    elif glob.has_magic(item):
      paths = sorted(p for p in glob.glob(item, recursive=True) if os.path.isfile(p))
      if not paths:
        errors.append(f"{item}: no file matches")
      found += [(p, os.path.splitext(os.path.basename(p))[0]) for p in paths]
    else:
      found.append((item, os.path.splitext(os.path.basename(item))[0]))
  return found, errors


def _parse_formats(text: str) -> list[str]:
  formats = [f.strip() for f in text.split(",") if f.strip()]
  unknown = [f for f in formats if f not in FORMATS]
  if unknown or not formats:
    raise ValueError(f"--format {text!r}: expected a comma-separated subset of {','.join(FORMATS)}")
  return formats


def _parse_intrinsics(text: str | None) -> tuple[float, float, float, float] | None:
  if text is None:
    return None
  try:
    values = tuple(float(v) for v in text.split(","))
  except ValueError:
    values = ()
  if len(values) != 4 or values[0] <= 0 or values[1] <= 0:
    raise ValueError(f"--intrinsics {text!r}: expected fx,fy,cx,cy in pixels, fx and fy positive")
  return values


def write_outputs(depth: np.ndarray, image: np.ndarray, base: str, formats: list[str],
                  intrinsics: tuple[float, float, float, float] | None, fov: float) -> None:
  """Writes the requested formats of one prediction next to the path stem `base`."""
  os.makedirs(os.path.dirname(base) or ".", exist_ok=True)
  if "npy" in formats:
    np.save(base + ".npy", depth.astype(np.float32))
  if "png16" in formats:
    viz.write_png16(base + "_depth_mm.png", depth)
  if "color" in formats:
    viz.write_rgb_png(base + "_color.png", viz.render_depth(depth))
  if "ply" in formats:
    camera = intrinsics or viz.intrinsics_from_fov(*depth.shape, fov)
    viz.write_ply(base + ".ply", *viz.point_cloud(depth, image, camera))


def _check_out(out: str) -> None:
  """--out must be a folder (made now): a file there would fail every image after its network ran."""
  if os.path.exists(out) and not os.path.isdir(out):
    raise ValueError(f"--out {out}: exists and is not a folder")
  try:
    os.makedirs(out, exist_ok=True)
  except OSError as e:
    raise ValueError(f"--out {out}: cannot be created ({e.strerror or e})") from None


def _file_error(path: str, error: Exception) -> str:
  """One line for a failure on one input; the JAX runtime's errors by their status."""
  if isinstance(error, imageio.ImageError):
    return str(error)
  if "RESOURCE_EXHAUSTED" in str(error) or isinstance(error, MemoryError):
    return (f"{path}: out of memory ({cli.one_line(error)[:200]}); a smaller --input-size or a cropped "
            "image needs less")
  return f"{path}: {type(error).__name__}: {cli.one_line(error)}"


def run(args: argparse.Namespace) -> int:
  verbose = getattr(args, "verbose", False)
  try:
    formats = _parse_formats(args.format)
    intrinsics = _parse_intrinsics(args.intrinsics)
    viz.intrinsics_from_fov(1, 1, args.fov)  # validates the field of view
    _check_out(args.out)
  except ValueError as e:
    print(f"msjax predict: {e}", file=sys.stderr)
    return 2
  # Imported here so that `--help` and argument errors do not wait for JAX.
  from msjax.inference import Predictor
  options = dict(input_size=args.input_size, matmul_dtype=args.matmul_dtype, impl=args.impl)
  if args.max_network_pixels is not None:
    options["max_network_pixels"] = args.max_network_pixels
  try:
    predictor = Predictor.from_checkpoint(args.checkpoint, **options)
  except Exception as e:  # orbax, JSON and config errors alike: report, do not trace back
    if cli.debug_requested(verbose):
      raise
    flag = "--input-size" if str(e).startswith("input_size") else None
    where = f"{flag} {args.input_size}" if flag else f"cannot use checkpoint {args.checkpoint}"
    print(f"msjax predict: {where}: {cli.one_line(e)}", file=sys.stderr)
    return 2
  anchor = args.anchor
  try:
    predictor.anchor_mode(anchor)
  except ValueError as e:
    print(f"msjax predict: --anchor {anchor}: {e}", file=sys.stderr)
    return 2

  items, errors = expand_inputs(args.inputs)
  for error in errors:
    print(f"error: {error}", file=sys.stderr)
  owners: dict[str, str] = {}
  failed, written = len(errors), 0
  for path, stem in tqdm.tqdm(items, desc="predict", unit="img", disable=len(items) < 2):
    base = os.path.join(args.out, stem)
    if base in owners:
      tqdm.tqdm.write(f"error: {path}: its output name {stem!r} is already used by {owners[base]}",
                      file=sys.stderr)
      failed += 1
      continue
    owners[base] = path
    try:
      image = imageio.read_image(path)
      try:
        depth = predictor(image, anchor=anchor, flip_tta=args.flip_tta)
      except ValueError as e:  # the Predictor names the image by its index: name the file
        raise imageio.ImageError(f"{path}: {re.sub(r'^image [0-9]+: ', '', str(e))}") from e
      write_outputs(depth, image, base, formats, intrinsics, args.fov)
      written += 1
    except Exception as e:  # any failure on one file (out of memory included): name it, go on
      if cli.debug_requested(verbose):
        raise
      # tqdm.write keeps each error on its own line above the progress bar.
      tqdm.tqdm.write(f"error: {_file_error(path, e)}", file=sys.stderr)
      failed += 1
  print(f"msjax predict: {written} of {len(items)} images written to {args.out}"
        + (f", {failed} failed" if failed else ""), file=sys.stderr)
  return 1 if failed else 0
