"""`msjax convert`: checkpoints between msjax, PyTorch and Depth Anything V2.

  msjax convert --to torch CKPT_DIR --out model.safetensors [--format pth] [--dtype bfloat16]
  msjax convert --from torch model.safetensors --out CKPT_DIR
  msjax convert --from dav2 depth_anything_v2_vits.pth --out CKPT_DIR
  msjax convert --from dav2 depth_anything_v2_metric_hypersim_vits.pth --variant metric --max-depth 20 --out DIR
  msjax convert --from dav2 depth_anything_v2_vitl.pth --into metric_solver --init-heads-from-dav2 --out DIR
  msjax convert --from hf Depth-Anything-V2-Small-hf/model.safetensors --out CKPT_DIR

--to torch writes the state_dict (safetensors, or a torch.save `.pth`) and a
JSON config beside it (model.json): load both in PyTorch with
`msjax.convert.torch_model.MetricSolverTorch.from_pretrained("model.safetensors")`.
Weights are float32 unless --dtype bfloat16. CKPT_DIR may be a training workdir
(its latest checkpoint). --from torch reads such a pair back, bit-exact.

--from dav2 / hf import Depth Anything V2 (official `.pth`, or Hugging Face
safetensors): by default as the same network (`one_head`); `--into
metric_solver` takes its encoder, with random heads unless
--init-heads-from-dav2 copies its head into both. Hugging Face checkpoints are
relative or metric as the config.json beside them says, unless --variant.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

SOURCES = ("torch", "dav2", "hf")


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.description = __doc__
  parser.formatter_class = argparse.RawDescriptionHelpFormatter
  parser.add_argument("source", metavar="IN", help="checkpoint directory (--to) or file (--from)")
  direction = parser.add_mutually_exclusive_group(required=True)
  direction.add_argument("--to", choices=("torch",), help="export an msjax checkpoint")
  direction.add_argument("--from", dest="from_", choices=SOURCES, help="import into an msjax checkpoint")
  parser.add_argument("--out", required=True,
                      help="the file to write (--to) or a new checkpoint directory (--from)")
  parser.add_argument("--format", choices=("safetensors", "pth"), default=None,
                      help="--to torch: file format (default: from the --out extension, else safetensors)")
  parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                      help="--to torch: weight dtype (default float32)")
  parser.add_argument("--variant", choices=("relative", "metric"), default=None,
                      help="--from dav2/hf: relative (ReLU) or metric (sigmoid * --max-depth) "
                           "(default: hf's config.json, else relative)")
  parser.add_argument("--max-depth", type=float, default=None, help="metric variant: depth range in metres")
  parser.add_argument("--encoder", default=None,
                      help="--from dav2/hf: vits|vitb|vitl|vitg, or a JSON dict (width, depth, heads, "
                           "mlp_ratio, taps) for another size (default: inferred from the widths)")
  parser.add_argument("--into", choices=("one_head", "metric_solver"), default="one_head",
                      help="--from dav2/hf: the model to build (default one_head, the same network)")
  parser.add_argument("--init-heads-from-dav2", action="store_true",
                      help="--into metric_solver: both heads start from the Depth Anything V2 head")
  parser.add_argument("--anchors", default=None,
                      help="--into metric_solver: comma-separated anchor pool in metres (default the paper's)")


def run(args) -> int:
  from msjax import cli

  try:
    _check(args)
    if args.to:
      from msjax.convert import torch_export
      written = torch_export.export_torch(args.source, args.out, fmt=args.format, dtype=args.dtype)
      print(f"wrote {' and '.join(written)}")
    elif args.from_ == "torch":
      from msjax.convert import torch_export
      print(f"wrote {torch_export.import_torch(args.source, args.out)}")
    else:
      print(f"wrote {_import_dav2(args)}")
  except ModuleNotFoundError as e:
    if e.name not in ("torch", "safetensors"):
      raise
    print(f"msjax convert: error: needs {e.name}: pip install torch==2.13.0 safetensors", file=sys.stderr)
    return 1
  except (ValueError, FileNotFoundError) as e:
    if cli.debug_requested(getattr(args, "verbose", False)):
      raise
    print(f"msjax convert: error: {cli.one_line(e)}", file=sys.stderr)
    return 1
  except Exception as e:  # safetensors, torch.load and zip errors of a damaged input file
    if cli.debug_requested(getattr(args, "verbose", False)):
      raise
    print(f"msjax convert: error: {args.source}: cannot be read ({type(e).__name__}: {cli.one_line(e)})",
          file=sys.stderr)
    return 1
  return 0


def _check(args) -> None:
  """Options that do not fit the direction, and outputs that would overwrite a checkpoint."""
  if args.to and not os.path.isdir(args.source):
    raise FileNotFoundError(f"{args.source}: no such checkpoint directory")
  if args.from_ and not os.path.isfile(args.source):
    raise FileNotFoundError(f"{args.source}: no such file")
  if args.from_ and os.path.isdir(args.out) and os.listdir(args.out):
    raise ValueError(f"--out {args.out} exists and is not empty: give a new directory")
  export_only = [o for o, given in (("--format", args.format), ("--dtype", args.dtype != "float32")) if given]
  if args.from_ and export_only:
    raise ValueError(f"{', '.join(export_only)} only apply to --to torch")
  dav2_only = [o for o, given in (("--variant", args.variant), ("--max-depth", args.max_depth),
                                  ("--encoder", args.encoder),
                                  ("--into", args.into != "one_head"),
                                  ("--init-heads-from-dav2", args.init_heads_from_dav2),
                                  ("--anchors", args.anchors)) if given]
  if args.from_ not in ("dav2", "hf") and dav2_only:
    raise ValueError(f"{', '.join(dav2_only)} only apply to --from dav2 or hf")
  if args.into == "one_head" and (args.init_heads_from_dav2 or args.anchors):
    raise ValueError("--init-heads-from-dav2 and --anchors need --into metric_solver")


def _variant(args) -> tuple[bool, float | None]:
  """(relative, max_depth) from the flags, else from a Hugging Face config.json beside the weights."""
  variant, max_depth = args.variant, args.max_depth
  hf_config = os.path.join(os.path.dirname(os.path.abspath(args.source)), "config.json")
  if args.from_ == "hf" and variant is None and os.path.isfile(hf_config):
    with open(hf_config) as f:
      saved = json.load(f)
    variant = "metric" if saved.get("depth_estimation_type") == "metric" else "relative"
    max_depth = max_depth or saved.get("max_depth")
  variant = variant or "relative"
  if variant == "metric" and not max_depth:
    raise ValueError("--variant metric needs --max-depth (e.g. 20 indoor, 80 outdoor)")
  return variant == "relative", max_depth


def _import_dav2(args) -> str:
  from msjax import checkpoint
  from msjax.convert import dav2, torch_model
  from msjax.models import ANCHORS

  relative, max_depth = _variant(args)
  state_dict = torch_model.read_state_dict(args.source)
  convert = dav2.params_from_hf if args.from_ == "hf" else dav2.params_from_dav2_official
  params, config = convert(state_dict, encoder=_encoder(args.encoder), relative=relative,
                           max_depth=max_depth, source=args.source)
  if args.into == "metric_solver":
    anchors = ANCHORS if args.anchors is None else _anchors(args.anchors)
    params, config = dav2.metric_solver_from_dav2(params, config, args.init_heads_from_dav2, anchors)
  return checkpoint.save_model(args.out, params, config)


def _encoder(text: str | None):
  if text is None or not text.lstrip().startswith("{"):
    return text
  try:
    return json.loads(text)
  except json.JSONDecodeError as e:
    raise ValueError(f"--encoder {text!r}: not a JSON dict ({e})") from None


def _anchors(text: str) -> tuple[float, ...]:
  try:
    anchors = tuple(float(a) for a in text.split(","))
  except ValueError:
    raise ValueError(f"--anchors {text!r}: expected comma-separated metres, e.g. 2,4,10") from None
  if not anchors or min(anchors) <= 0:
    raise ValueError(f"--anchors {text!r}: anchors must be positive metres")
  return anchors
