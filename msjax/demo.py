"""The demo's evaluation: a trained checkpoint on held-out synthetic scenes.

  python -m msjax.demo --config configs/demo.py --workdir runs/demo

Reads the latest checkpoint of WORKDIR (what `train.py --config configs/demo.py
--workdir WORKDIR` wrote), runs the Predictor on `config.demo.test_scenes`
indoor and as many outdoor scenes of the synthetic source's test split (never
trained on; fixed seed), and writes

  WORKDIR/results.json      per scene type: the model at the benchmark
                            protocol's anchor (10 m indoors, 80 m outdoors) and
                            at 'auto', and the baseline that predicts each
                            scene's own median ground-truth depth everywhere
  WORKDIR/pictures/*.png    input | ground truth | prediction | near mask |
                            error map, for the first `config.demo.pictures`
                            scenes of each type

The metrics follow `msjax.evaluate.protocols` (synthetic_indoor: ground truth
up to 10 m; synthetic_outdoor: up to 80 m; flip TTA). Exit status 1 when the
model's abs_rel is not at least 20% below the median baseline's on both
scene types (`LEARNED_MARGIN`).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from typing import Iterable, Sequence

import jax
import numpy as np

from msjax import demo_figures, viz, xla_options
from msjax.data import synthetic
from msjax.data.sources import get_source
from msjax.evaluate import protocols
from msjax.evaluate.metrics import METRIC_NAMES, evaluation_mask
from msjax.inference import AUTO, Predictor, network_size, preprocess
from msjax.models import layers

SCENE_TYPES = ("indoor", "outdoor")
# Sky pixels are counted as predicted beyond the largest anchor of the pool and
# beyond 500 m (or inf); a one_head model capped at 80 m reaches neither.
SKY_THRESHOLDS_M = (120.0, 500.0)
# "Clearly learned": abs_rel at the protocol's anchor at least this fraction below
# the median baseline's, on both scene types.
LEARNED_MARGIN = 0.2


def test_samples(scene: str, size: Sequence[int], count: int, seed: int,
                 fov: Sequence[float] = synthetic.FOV_DEGREES) -> list[dict]:
  """The held-out scenes of one type: the synthetic test split, fixed seed, the
  training data's camera (`fov`, degrees)."""
  source = get_source("synthetic", split="test", scene=scene, size=tuple(size), num_samples=int(count), seed=int(seed),
                      fov=tuple(fov))
  return [source[i] for i in range(len(source))]


def test_fov(demo_config) -> tuple[float, float]:
  """The field of view of the test scenes: the config's `demo.fov`, else the source's default range."""
  return tuple(float(f) for f in demo_config.get("fov", synthetic.FOV_DEGREES))


def protocol_of(scene: str) -> protocols.Protocol:
  return protocols.get_protocol(f"synthetic_{scene}")


def median_prediction(gt: np.ndarray, valid: np.ndarray, protocol: protocols.Protocol) -> np.ndarray:
  """The baseline: the scene's own median ground-truth depth (over the evaluated pixels) everywhere."""
  mask = evaluation_mask(gt, valid, protocol.min_depth, protocol.max_depth)
  return np.full(gt.shape, np.median(gt[mask]), np.float32)


def sky_beyond(pred: np.ndarray, gt: np.ndarray, far: float) -> tuple[int, int]:
  """(sky pixels predicted beyond `far` metres or inf, sky pixels): sky is gt = inf."""
  sky = np.isposinf(gt)
  return int(np.sum(sky & (pred > far))), int(np.sum(sky))


def mean_metrics(per_image: Sequence[dict]) -> dict | None:
  if not per_image:
    return None
  return {name: float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}


def anchor_name(anchor) -> str:
  return "none" if anchor is None else anchor if isinstance(anchor, str) else f"{float(anchor):g}"


class NearMask:
  """`near_mask(image, anchor) -> [H, W]` probability that a pixel is nearer than
  the anchor (sigmoid of the near head's mask logit), at the image's size,
  with the Predictor's preprocessing and no flip."""

  def __init__(self, predictor: Predictor):
    self.predictor = predictor
    model = predictor.model

    def probability(params, x, anchor_idx, out_size):
      x = (x - np.asarray(layers.IMAGENET_MEAN, np.float32)) / np.asarray(layers.IMAGENET_STD, np.float32)
      logit = model.apply({"params": params}, x, anchor_idx)["mask_logit"]  # [B, h, w]
      logit = layers.resize_bilinear(logit[..., None], out_size, align_corners=True)[..., 0]
      return jax.nn.sigmoid(logit)

    self._probability = jax.jit(probability, static_argnames="out_size",
                                compiler_options=xla_options.compiler_options())

  def __call__(self, image: np.ndarray, anchor: float) -> np.ndarray:
    mode, index = self.predictor.anchor_mode(anchor)
    if mode != "fixed":
      raise ValueError(f"near mask: anchor {anchor!r} is not one pool anchor")
    size = image.shape[:2]
    x = preprocess(image, network_size(*size, self.predictor.input_size))[None]
    out = self._probability(self.predictor.params, x, np.array([index], np.int32), out_size=tuple(size))
    return np.asarray(out)[0]


def evaluate_scenes(predictor: Predictor, samples: Iterable[dict], protocol: protocols.Protocol,
                    anchors: Sequence, truncations: Sequence[float] = ()) -> dict:
  """Mean metrics per anchor of `anchors` (None for a one_head model).

  Returns dict(images, anchors={name: dict(metrics at the protocol's cap,
  truncations={depth: metrics}, sky=dict(pixels=sky pixels, beyond={threshold: pixels
  predicted beyond it})}, median_baseline=metrics). Images with too few evaluated
  pixels are left out.
  """
  prepared = [protocols.prepare_sample(sample, protocol) for sample in samples]
  prepared = [(image, gt, valid) for image, gt, valid in prepared
              if evaluation_mask(gt, valid, protocol.min_depth, protocol.max_depth).sum() >= protocols.MIN_VALID_PIXELS]
  results = dict(images=len(prepared), anchors={})
  for anchor in anchors:
    preds = predictor([image for image, _, _ in prepared], anchor=anchor, flip_tta=protocol.flip_tta)
    at_cap, at_truncation = [], {anchor_name(t): [] for t in truncations}
    sky = dict(pixels=0, beyond={anchor_name(t): 0 for t in SKY_THRESHOLDS_M})
    for pred, (_, gt, valid) in zip(preds, prepared):
      at_cap.append(protocols.image_metrics(pred, gt, valid, protocol))
      for t in truncations:
        metrics = protocols.image_metrics(pred, gt, valid, protocol, max_depth=t)
        if metrics is not None:
          at_truncation[anchor_name(t)].append(metrics)
      for t in SKY_THRESHOLDS_M:
        beyond, pixels = sky_beyond(pred, gt, t)
        sky["beyond"][anchor_name(t)] += beyond
      sky["pixels"] += pixels
    results["anchors"][anchor_name(anchor)] = dict(
        metrics=mean_metrics(at_cap), truncations={t: mean_metrics(v) for t, v in at_truncation.items()},
        sky=sky)
  results["median_baseline"] = mean_metrics([protocols.image_metrics(median_prediction(gt, valid, protocol), gt,
                                                                     valid, protocol) for _, gt, valid in prepared])
  return results


def write_scene_pictures(predictor: Predictor, near_mask: NearMask, samples: Sequence[dict],
                         protocol: protocols.Protocol, directory: str, prefix: str) -> list[str]:
  """One `scene_strip` per sample at the protocol's anchor; returns the paths."""
  os.makedirs(directory, exist_ok=True)
  anchor = protocol.default_anchor
  paths = []
  for i, sample in enumerate(samples):
    image, gt, valid = protocols.prepare_sample(sample, protocol)
    pred = predictor(image, anchor=anchor, flip_tta=protocol.flip_tta)
    strip = demo_figures.scene_strip(image, gt, pred, near_mask(image, anchor), valid, f"{anchor:g} m")
    path = os.path.join(directory, f"{prefix}_{i}.png")
    viz.write_rgb_png(path, strip)
    paths.append(path)
  return paths


def run_demo(config, workdir: str) -> dict:
  """Evaluates WORKDIR's latest checkpoint; writes results.json and pictures; returns the results."""
  demo_config = config.demo
  predictor = Predictor.from_checkpoint(workdir)
  near_mask = NearMask(predictor)
  results = dict(checkpoint=os.path.abspath(workdir), model=predictor.kind, train_steps=int(config.total_steps),
                 test=dict(source="synthetic", split="test", seed=int(demo_config.seed),
                           size=list(demo_config.test_size), fov=list(test_fov(demo_config)),
                           scenes_per_type=int(demo_config.test_scenes)),
                 scenes={}, pictures=[])
  for scene in SCENE_TYPES:
    protocol = protocol_of(scene)
    samples = test_samples(scene, demo_config.test_size, demo_config.test_scenes, demo_config.seed,
                           test_fov(demo_config))
    anchor = protocol.default_anchor
    evaluated = evaluate_scenes(predictor, samples, protocol, [anchor, AUTO])
    model, auto = evaluated["anchors"][anchor_name(anchor)], evaluated["anchors"][AUTO]
    results["scenes"][scene] = dict(
        protocol=protocol.name, cap_m=protocol.max_depth, images=evaluated["images"],
        anchor=anchor_name(anchor), model=model["metrics"], auto=auto["metrics"],
        median_baseline=evaluated["median_baseline"], sky=model["sky"])
    results["pictures"] += write_scene_pictures(predictor, near_mask, samples[:int(demo_config.pictures)],
                                                protocol, os.path.join(workdir, "pictures"), scene)
  results["learned"] = all(s["model"]["abs_rel"] <= (1 - LEARNED_MARGIN) * s["median_baseline"]["abs_rel"]
                           for s in results["scenes"].values())
  with open(os.path.join(workdir, "results.json"), "w") as f:
    json.dump(results, f, indent=2)
  return results


def summary(results: dict, workdir: str) -> str:
  lines = [f"Held-out synthetic scenes (test split, seed {results['test']['seed']}, "
           f"{results['test']['scenes_per_type']} per type), abs_rel (lower is better):",
           f"  {'':8} {'model':>14} {'model auto':>11} {'median baseline':>16}"]
  for scene, s in results["scenes"].items():
    model = f"{s['model']['abs_rel']:.3f} @ {s['anchor']} m"
    lines.append(f"  {scene:8} {model:>14} {s['auto']['abs_rel']:>11.3f} {s['median_baseline']['abs_rel']:>16.3f}")
  below = [f"{scene} {100 * (1 - s['model']['abs_rel'] / s['median_baseline']['abs_rel']):.0f}%"
           for scene, s in results["scenes"].items()]
  verdict = "has" if results["learned"] else "has NOT"
  lines += [f"The model {verdict} clearly learned: abs_rel below the per-scene median depth's by {', '.join(below)} "
            f"(the bar: {100 * LEARNED_MARGIN:.0f}% on both scene types).",
            f"Results: {os.path.join(workdir, 'results.json')}",
            f"Pictures (input | ground truth | prediction | near mask | error): {os.path.join(workdir, 'pictures')}/"]
  return "\n".join(lines)


def load_config(spec: str):
  """`get_config(arg)` of a config file read by path, `path[:arg]` as train.py's
  --config takes it (configs are data, never imported as modules)."""
  path, _, arg = spec.partition(":")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"config file {path!r} does not exist")
  # A config may import its siblings (`from configs import common`), as it can
  # under train.py, which sits beside the configs/ folder.
  root = os.path.dirname(os.path.dirname(os.path.abspath(path)))
  if root not in sys.path:
    sys.path.append(root)
  module_spec = importlib.util.spec_from_file_location("msjax_demo_config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  return module.get_config(arg) if arg else module.get_config()


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m msjax.demo", description=__doc__.splitlines()[0])
  parser.add_argument("--config", default="configs/demo.py", help="the demo's training config (its `demo` section)")
  parser.add_argument("--workdir", default="runs/demo", help="the training workdir to evaluate")
  args = parser.parse_args(argv)
  results = run_demo(load_config(args.config), args.workdir)
  print(summary(results, args.workdir))
  return 0 if results["learned"] else 1


if __name__ == "__main__":
  sys.exit(main())
