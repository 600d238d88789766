"""A pytest plugin for bench/suite_cost.py: per test, the seconds jax spent
tracing, lowering and compiling (jax.monitoring's duration events) and the
test's own setup + call + teardown time, written as JSON by each process that
runs tests when pytest ends."""

import json
import os
import time

import jax
import pytest

PHASES = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
          "backend_compile_duration": "compile"}
_current = ["(collection)"]
_tests: dict[str, dict] = {}


def _entry(node_id: str) -> dict:
  return _tests.setdefault(node_id, {"seconds": 0.0, **{p: [0, 0.0] for p in PHASES.values()}})


def _on_duration(event: str, duration: float, **_):
  phase = PHASES.get(event.rsplit("/", 1)[-1])
  if phase:
    counts = _entry(_current[0])[phase]
    counts[0] += 1
    counts[1] += duration


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
  # Timed here, in the process that runs the test (an xdist controller sees its reports too).
  _current[0], start = item.nodeid, time.perf_counter()
  yield
  _entry(item.nodeid)["seconds"] += time.perf_counter() - start
  _current[0] = "(between tests)"


def pytest_unconfigure(config):
  folder = os.environ.get("MSJAX_SUITE_STATS")
  if folder and _tests:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(folder, f"{worker}.json"), "w") as f:
      json.dump(_tests, f)
