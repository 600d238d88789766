"""bench/ablations.py's statistics over seeds and its decisions, on hand-made results."""

import importlib.util
import os

import numpy as np
import pytest

PATH = os.path.join(os.path.dirname(__file__), "..", "bench", "ablations.py")


@pytest.fixture(scope="module")
def ablations():
  spec = importlib.util.spec_from_file_location("msjax_bench_ablations", PATH)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def _seed(pool, anchors_rel: dict) -> dict:
  """One seed's results: every scene type with the given REL per anchor name."""
  metrics = lambda rel: dict(d1=1 - rel, d2=1 - rel / 2, abs_rel=rel, rmse=10 * rel, log10=rel / 3)
  scene = dict(anchors={a: dict(metrics=metrics(rel)) for a, rel in anchors_rel.items()})
  return dict(pool=list(pool), synthetic=dict(indoor=scene, outdoor=scene))


def test_seed_stats_is_the_mean_and_sample_std(ablations):
  values = [0.31, 0.29, 0.36]
  stats = ablations.seed_stats(values)
  assert stats["n"] == 3
  np.testing.assert_allclose(stats["mean"], np.mean(values))
  np.testing.assert_allclose(stats["std"], np.std(values, ddof=1))
  assert ablations.seed_stats([0.5]) == dict(mean=0.5, std=0.0, n=1)


def test_rows_follow_the_anchor_rules(ablations):
  pool = (2.0, 10.0, 80.0)
  full = {str(s): _seed(pool, {"2": 0.5, "10": 0.3 + s / 100, "80": 0.2, "auto": 0.25}) for s in range(3)}
  assert ablations.row(full, "full", "indoor", "protocol")["abs_rel"]["mean"] == pytest.approx(0.31)
  assert ablations.row(full, "full", "outdoor", "protocol")["abs_rel"]["mean"] == pytest.approx(0.2)
  assert ablations.row(full, "full", "indoor", "auto")["abs_rel"]["mean"] == pytest.approx(0.25)
  no_mask = {"0": _seed(pool, {"10": 0.4, "80": 0.3})}
  assert ablations.row(no_mask, "no_mask", "indoor", "auto") is None  # auto needs the near mask
  fixed = {"0": _seed((20.0,), {"20": 0.35})}
  for rule in ("auto", "protocol"):
    assert ablations.row(fixed, "fixed_anchor", "outdoor", rule)["abs_rel"]["mean"] == 0.35
  one_head = {"0": _seed((), {"none": 0.45})}
  assert ablations.row(one_head, "one_head", "indoor", "auto")["d1"]["mean"] == pytest.approx(0.55)


@pytest.mark.parametrize("film_rel, expected", [(0.20, "film"), (0.295, "add"), (0.40, "add")])
def test_film_becomes_the_default_only_when_better_beyond_the_spread(ablations, film_rel, expected):
  pool = (10.0, 80.0)
  spread = (-0.01, 0.0, 0.01)
  models = {"full": {str(s): _seed(pool, {"10": 0.3 + d, "80": 0.3 + d, "auto": 0.3 + d})
                     for s, d in enumerate(spread)},
            "full_film": {str(s): _seed(pool, {"10": film_rel + d, "80": film_rel + d, "auto": film_rel + d})
                          for s, d in enumerate(spread)}}
  decision = ablations.conditioning_decision(models)
  assert decision["default"] == expected
  np.testing.assert_allclose(decision["add"]["mean"], 0.3)
  np.testing.assert_allclose(decision["film"]["mean"], film_rel)
