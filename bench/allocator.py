"""The train step under glibc's malloc, tcmalloc and jemalloc (LD_PRELOAD), msjax and PyTorch.

XLA:CPU allocates a program's temporaries afresh on every call: glibc serves
blocks this large with mmap and returns them with munmap, so every step
faults every page in again. tcmalloc keeps freed memory mapped. This script
measures what that costs: each (framework, allocator) pair runs in a fresh
process (LD_PRELOAD is read at start-up), the pairs alternating round by
round; each process builds bench/train_step.py's step, runs 2 warm-up
steps, then `--steps` timed ones. Allocators not installed are reported as
such (Debian: `apt-get install libtcmalloc-minimal4 libjemalloc2`).

  python bench/allocator.py [--size 518] [--batch 2] [--steps 3] [--rounds 2]
                            [--allocators glibc,tcmalloc,jemalloc]

With `--allocators glibc` it is the train step of bench/train_step.py with
each framework alone in its process. The measured numbers are in
docs/BENCHMARKS.md ("The memory allocator").
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
LIBRARIES = {"tcmalloc": "libtcmalloc_minimal.so.4", "jemalloc": "libjemalloc.so.2"}
CHILD = """
import json, resource, sys, time
sys.path.insert(0, {here!r})
import train_step as b
run = b.BUILDERS[{framework!r}]({size}, {batch})
run(); run()
times, faults = [], []
for _ in range({steps}):
  before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
  tic = time.perf_counter(); run(); times.append(time.perf_counter() - tic)
  faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps(dict(step_s=times, minor_faults=faults, peak_rss_mb=b.peak_rss_mb())))
"""


def find_library(name: str) -> str | None:
  for directory in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib"):
    found = sorted(glob.glob(os.path.join(directory, name)))
    if found:
      return found[0]
  return None


def run_child(framework: str, preload: str | None, args) -> dict:
  env = dict(os.environ)
  env.pop("LD_PRELOAD", None)
  if preload:
    env["LD_PRELOAD"] = preload
  code = CHILD.format(here=HERE, framework=framework, size=args.size, batch=args.batch, steps=args.steps)
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
  if out.returncode:
    raise RuntimeError(f"{framework} under {preload or 'glibc'} failed (exit {out.returncode}): "
                       f"{out.stderr.strip().splitlines()[-1] if out.stderr.strip() else ''}")
  return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--size", type=int, default=518)
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--steps", type=int, default=3, help="timed steps per process")
  parser.add_argument("--rounds", type=int, default=2, help="processes per (framework, allocator)")
  parser.add_argument("--allocators", default="glibc," + ",".join(LIBRARIES),
                      help="comma-separated, from glibc," + ",".join(LIBRARIES))
  args = parser.parse_args()
  chosen = args.allocators.split(",")
  unknown = sorted(set(chosen) - {"glibc", *LIBRARIES})
  if unknown:
    raise SystemExit(f"bench/allocator.py: --allocators: unknown {', '.join(unknown)}; "
                     f"expected some of glibc,{','.join(LIBRARIES)}")

  allocators = {"glibc": None} if "glibc" in chosen else {}
  missing = []
  for name, library in LIBRARIES.items():
    if name not in chosen:
      continue
    path = find_library(library)
    if path:
      allocators[name] = path
    else:
      missing.append(name)
  samples = {(f, a): [] for f in ("msjax", "torch") for a in allocators}
  for _ in range(args.rounds):
    for (framework, allocator), runs in samples.items():
      runs.append(run_child(framework, allocators[allocator], args))

  result = dict(benchmark="allocator", model="metric_solver vits train step (bench/train_step.py)",
                size=args.size, batch=args.batch, steps=args.steps, rounds=args.rounds,
                libraries={name: path for name, path in allocators.items() if path},
                not_installed=missing,
                machine=dict(cpu_count=os.cpu_count(), platform=platform.platform(),
                             load_average=os.getloadavg()))
  for framework in ("msjax", "torch"):
    result[framework] = {}
    for allocator in allocators:
      runs = samples[(framework, allocator)]
      steps = [t for r in runs for t in r["step_s"]]
      result[framework][allocator] = dict(
          median_step_s=statistics.median(steps), step_s=steps,
          minor_faults_per_step=statistics.median(f for r in runs for f in r["minor_faults"]),
          peak_rss_mb=max(r["peak_rss_mb"] for r in runs))
  result["msjax_over_torch"] = {a: result["msjax"][a]["median_step_s"] / result["torch"][a]["median_step_s"]
                                for a in allocators}
  print(json.dumps(result, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
