"""Every benchmark, one after another: `make bench`. Writes each one's JSON to
`--out` (bench/results/ by default) and prints a one-line summary per run.

  .venv/bin/python bench/run_all.py [--out bench/results] [--quick] [--only forward_,matmul]

Runs: the 518x518 batch-1 forward against PyTorch (bench/forward.py, float32
sides), the
msjax-only sweeps over resolution (392, 518, 728; batch 1) and batch (1, 2, 4;
518), one ViT-S layer's attention (msjax's kernels, XLA's, PyTorch's;
bench/attention.py: the forward at batch 1 and 2, the forward and backward at
batch 2), the per-op profile of the one-anchor
forward (bench/xla_profile.py), the
DPT heads' conv gradients (bench/conv_grad.py), matmul throughput by dtype
(bench/matmul.py), the train step against PyTorch (bench/train_step.py), its
PyTorch side's per-op profile (bench/torch_profile.py), the data pipeline (bench/data.py) and the GPU script (bench/gpu.py: "not
measured" without one). Not here, as it takes ~16 minutes of fresh
processes: the allocator comparison (bench/allocator.py).
`--quick` lowers the run counts (a smoke test, not numbers to publish).
`run_all.json` in `--out` holds each job's wall time and the total
(`run_all_only_<jobs>.json` for an `--only` run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def jobs(quick: bool) -> list[tuple[str, list[str]]]:
  runs = ["--runs", "2", "--warmup", "1"] if quick else ["--runs", "5", "--warmup", "1"]
  sweep = [(f"forward_{size}_b1", ["forward.py", "--size", str(size), "--no-torch", "--sides", "metric_solver"])
           for size in (392, 728)]
  sweep += [(f"forward_518_b{batch}", ["forward.py", "--batch", str(batch), "--no-torch",
                                        "--sides", "metric_solver"]) for batch in (2, 4)]
  # The bfloat16-matmul sides (forward.py's default) are left to a run by hand:
  # with them the forward alone took ~11 of make bench's 15 minutes.
  float32_sides = ["--sides", "one_head,metric_solver,multi_anchor,auto"]
  return ([("forward_518_b1", ["forward.py", *float32_sides]
            + (runs if quick else ["--runs", "7", "--warmup", "2"]))]
          + [(name, args + runs) for name, args in sweep]
          + [(f"attention_518_b{batch}", ["attention.py", "--batch", str(batch), "--runs", "3" if quick else "10"])
             for batch in (1, 2)]
          + [("attention_backward_518_b2", ["attention.py", "--batch", "2", "--backward",
                                             "--runs", "3" if quick else "10"])]
          + [("profile_forward_518_b1", ["xla_profile.py", "--program", "forward", "--runs", "2" if quick else "3"]),
             ("conv_grad", ["conv_grad.py", "--runs", "2" if quick else "5"]),
             ("matmul", ["matmul.py", "--runs", "2" if quick else "7"]),
             ("train_step", ["train_step.py", "--rounds", "2" if quick else "5"]),
             ("torch_profile_train_518_b2", ["torch_profile.py"]),
             ("data", ["data.py", "--seconds", "2" if quick else "3"]),
             ("gpu", ["gpu.py"])])


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default=os.path.join(HERE, "results"))
  parser.add_argument("--quick", action="store_true")
  parser.add_argument("--only", default=None,
                      help="comma-separated job names or prefixes (e.g. forward_): rerun just those")
  args = parser.parse_args()
  os.makedirs(args.out, exist_ok=True)
  selected = jobs(args.quick)
  if args.only:
    prefixes = args.only.split(",")
    selected = [(name, argv) for name, argv in selected if any(name.startswith(p) for p in prefixes)]
    if not selected:
      parser.error(f"--only {args.only}: no job of {[name for name, _ in jobs(args.quick)]}")
  failed, walls, start_time = [], {}, time.perf_counter()
  for name, argv in selected:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, os.path.join(HERE, argv[0]), *argv[1:]],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    walls[name] = round(wall, 1)
    start = proc.stdout.find("{")
    if start < 0:
      # gpu.py exits 2 with its "not measured" JSON; anything else without JSON failed.
      failed.append(name)
      print(f"{name}: FAILED (exit {proc.returncode}) after {wall:.0f} s\n{proc.stderr[-2000:]}", flush=True)
      continue
    result = json.loads(proc.stdout[start:])
    with open(os.path.join(args.out, f"{name}.json"), "w") as f:
      json.dump(result, f, indent=1)
    summary = result.get("ratio_over_torch") or result.get("msjax_speedup") or result.get("median_s") \
        or result.get("gflop_s") or result.get("wall_s") \
        or result.get("reason") or ""
    print(f"{name}: {wall:.0f} s, {json.dumps(summary)}", flush=True)
    if proc.returncode not in (0, 2):
      failed.append(name)
  total = time.perf_counter() - start_time
  # Each job's wall time, for #10's "make bench in under 15 minutes".
  summary = "run_all.json" if not args.only else f"run_all_only_{args.only.replace(',', '_')}.json"
  with open(os.path.join(args.out, summary), "w") as f:
    json.dump({"benchmark": "run_all", "total_s": round(total, 1), "wall_s": walls, "failed": failed,
               "only": args.only, "quick": args.quick, "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
               "load_average_after": os.getloadavg()}, f, indent=1)
  print(f"run_all: {total / 60:.1f} min", flush=True)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
