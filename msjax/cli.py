"""The `msjax` command. Each subcommand lives in `msjax/commands/<name>.py` and
defines `add_arguments(parser)` and `run(args) -> int` (the exit status).

  msjax predict   depth maps for images
  msjax convert   Depth Anything V2 / PyTorch <-> msjax checkpoints
  msjax models    the model variants with their parameter counts
  msjax data      dataset checks

An error is one line naming what is wrong; `--verbose` (anywhere on the line)
or MSJAX_DEBUG=1 shows the traceback as well. train.py and eval.py follow the
same rule (`debug_requested`, `one_line`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

DEBUG_ENV = "MSJAX_DEBUG"


def debug_requested(verbose: bool = False) -> bool:
  """Whether errors should show their traceback: --verbose or MSJAX_DEBUG set (not 0)."""
  return bool(verbose) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def one_line(error: BaseException) -> str:
  """An exception as one line: its message's first line, else its type's name."""
  text = str(error).strip()
  if isinstance(error, KeyError) and text.startswith(("'", '"')):
    text = text[1:-1]  # KeyError quotes its message
  return text.splitlines()[0] if text else type(error).__name__

SUBCOMMANDS = {
    "predict": "depth maps for images, folders or globs",
    "convert": "convert checkpoints (Depth Anything V2, PyTorch) to and from msjax",
    "models": "list the model variants with their parameter counts",
    "data": "check a dataset copy before a long job",
}


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  verbose = "--verbose" in argv
  argv = [a for a in argv if a != "--verbose"]
  parser = argparse.ArgumentParser(prog="msjax", description=__doc__.splitlines()[0])
  parser.add_argument("--verbose", action="store_true", help="show the traceback of an error (also MSJAX_DEBUG=1)")
  sub = parser.add_subparsers(dest="command", required=True)
  if argv and argv[0] in SUBCOMMANDS:
    # Import only the subcommand asked for: most pull in jax or torch.
    name = argv[0]
    module = importlib.import_module(f"msjax.commands.{name}")
    module.add_arguments(sub.add_parser(name, help=SUBCOMMANDS[name]))
  else:
    for name, text in SUBCOMMANDS.items():
      sub.add_parser(name, help=text)
  args = parser.parse_args(argv)
  args.verbose = verbose
  module = importlib.import_module(f"msjax.commands.{args.command}")
  try:
    return int(module.run(args) or 0)
  except Exception as error:  # what a subcommand did not expect: still one line
    if debug_requested(verbose):
      raise
    print(f"msjax {args.command}: error: {type(error).__name__}: {one_line(error)} "
          f"(--verbose or {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
    return 1


if __name__ == "__main__":
  sys.exit(main())
