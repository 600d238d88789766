"""The test suite's cost: wall and CPU time of `make test-fast`'s (or `make
test`'s) pytest command, and where the time goes (jax tracing, lowering and
XLA compiling, by test file). Prints one JSON object.

  .venv/bin/python bench/suite_cost.py [--tier fast|all] [--workers 2] [--cache cold|warm]
                                       [--top 15] [--out FILE]

CPU is user + system time of pytest and every process it starts. The per-test
seconds come from bench/suite_cost_plugin.py, loaded into each worker. The
tests' persistent compilation cache (tests/conftest.py) starts empty, as in a
clean clone (`--cache cold`), or filled by a run of the same tier first
(`--cache warm`: a rerun after an edit that changes no program; the filling
run's wall and CPU time are `cache_fill_run`).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _children_cpu() -> float:
  usage = resource.getrusage(resource.RUSAGE_CHILDREN)
  return usage.ru_utime + usage.ru_stime


def _versions() -> dict:
  import jax
  import jaxlib
  return dict(python=platform.python_version(), jax=jax.__version__, jaxlib=jaxlib.__version__)


def _commit() -> str:
  done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
  dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                         capture_output=True, text=True).stdout.strip()
  return done.stdout.strip() + ("+changes" if dirty else "")


def _run(command: list, env: dict) -> tuple[subprocess.CompletedProcess, float, float, dict]:
  """One pytest run: its process, wall and CPU seconds, and the plugin's
  per-test entries (node id -> seconds and jax phases)."""
  stats = tempfile.mkdtemp(prefix="msjax_suite_")
  try:
    cpu, start = _children_cpu(), time.monotonic()
    done = subprocess.run(command, cwd=REPO, env=dict(env, MSJAX_SUITE_STATS=stats), capture_output=True,
                          text=True)
    wall, cpu = time.monotonic() - start, _children_cpu() - cpu
    tests = {}
    for name in os.listdir(stats):
      with open(os.path.join(stats, name)) as f:
        tests.update(json.load(f))
  finally:
    shutil.rmtree(stats, ignore_errors=True)
  return done, wall, cpu, tests


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tier", choices=("fast", "all"), default="fast")
  parser.add_argument("--workers", type=int, default=2, help="pytest-xdist workers; 0: one process")
  parser.add_argument("--cache", choices=("cold", "warm"), default="cold",
                      help="the tests' compilation cache empty, or filled by a run of the tier first")
  parser.add_argument("--top", type=int, default=15, help="how many files and tests to list")
  parser.add_argument("--out", help="also write the JSON here")
  args = parser.parse_args()

  command = [sys.executable, "-m", "pytest", "-q", "-p", "suite_cost_plugin", "-p", "no:cacheprovider"]
  if args.workers:
    command += ["-n", str(args.workers), "--dist", "loadfile"]
  if args.tier == "fast":
    command += ["-m", "not slow"]
  command.append("tests")
  cache = tempfile.mkdtemp(prefix="msjax_suite_cache_")
  env = dict(os.environ, HF_HUB_OFFLINE="1", MSJAX_TEST_JAX_CACHE=os.path.join(cache, "jax"),
             PYTHONPATH=os.pathsep.join(filter(None, [os.path.join(REPO, "bench"), os.environ.get("PYTHONPATH")])))
  fill = None
  try:
    if args.cache == "warm":
      filled, wall, cpu, _ = _run(command, env)
      fill = dict(wall_s=round(wall, 1), cpu_s=round(cpu, 1))
      if filled.returncode != 0:
        sys.exit(f"bench/suite_cost.py: the run that fills the cache exited {filled.returncode}:\n"
                 f"{filled.stdout[-3000:]}")
    done, wall, cpu, tests = _run(command, env)
  finally:
    shutil.rmtree(cache, ignore_errors=True)

  by_file = collections.defaultdict(lambda: collections.Counter())
  phases = collections.Counter()
  for node, entry in tests.items():
    file_name = node.split("::")[0]
    by_file[file_name]["seconds"] += entry["seconds"]
    for phase in ("trace", "lower", "compile"):
      by_file[file_name][phase] += entry[phase][1]
      phases[f"{phase}_s"] += entry[phase][1]
      phases[f"{phase}_count"] += entry[phase][0]
  summary = re.findall(r"(\d+) (passed|failed|error|errors|skipped|deselected)", done.stdout[-2000:])

  def rounded(counter):
    return {k: round(v, 1) for k, v in counter.items()}

  result = dict(
      tier=args.tier, workers=args.workers, cache=args.cache, cache_fill_run=fill, commit=_commit(),
      machine=dict(
          cpus=os.cpu_count(), processor=platform.processor() or platform.machine(), system=platform.platform()),
      versions=_versions(), command=" ".join(command[1:]), returncode=done.returncode,
      tests={kind: int(n) for n, kind in summary}, wall_s=round(wall, 1), cpu_s=round(cpu, 1),
      test_seconds=round(sum(e["seconds"] for e in tests.values()), 1), jax=rounded(phases),
      slowest_files=[dict(file=f, **rounded(c)) for f, c in
                     sorted(by_file.items(), key=lambda kv: -kv[1]["seconds"])[:args.top]],
      slowest_tests=[dict(test=n, seconds=round(e["seconds"], 1)) for n, e in
                     sorted(tests.items(), key=lambda kv: -kv[1]["seconds"])[:args.top]])
  text = json.dumps(result, indent=1)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")
  if done.returncode != 0:
    sys.exit(f"bench/suite_cost.py: pytest exited {done.returncode}:\n{done.stdout[-3000:]}")


if __name__ == "__main__":
  main()
