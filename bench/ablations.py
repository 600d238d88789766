"""The paper's ablations on synthetic scenes: trains four models, evaluates them,
writes docs/RESULTS.md and docs/pictures/ (regenerated, never edited by hand).

  .venv/bin/python bench/ablations.py [--workdir runs/ablations] [--scenes 48] [--config configs/demo.py]
                                      [--out docs/RESULTS.md] [--pictures docs/pictures]

Models, the variants of configs/demo.py (same encoder, data, seed, steps and
batch; tests/test_demo.py checks that they differ only where they should):
  full          Metric-Solver, 8 anchors, near head with mask, far head
  fixed_anchor  a pool of one anchor (20 m)
  no_mask       truncated targets, fusion by truncation at the anchor
  one_head      one DPT head, sigmoid * 80 m

Each is trained in sequence by `train.py --config configs/demo.py:NAME --workdir WORKDIR/NAME`
(a workdir that already holds the last step is kept as it is, so a rerun only
re-evaluates) and evaluated through the Predictor on the synthetic test split
(indoor: ground truth up to 10 m, outdoor: up to 80 m, flip TTA; the benchmark
protocols of msjax.evaluate.protocols) and on the Middlebury motorcycle. Prints
the results as one JSON object, also written to WORKDIR/results.json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

import jax
import numpy as np

from msjax import demo, demo_figures, viz
from msjax.data.sources import get_source
from msjax.evaluate import protocols
from msjax.inference import AUTO, Predictor

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = ("full", "fixed_anchor", "no_mask", "one_head")  # the variants of configs/demo.py
TABLE4_METRICS = (("d1", "δ1 ↑"), ("d2", "δ2 ↑"), ("abs_rel", "REL ↓"), ("rmse", "RMSE ↓"),
                  ("log10", "log10 ↓"))
HIGHER_IS_BETTER = {"d1", "d2", "d3"}
FIGURE_ANCHORS = (2.0, 10.0, 40.0, 120.0)  # the paper's Fig. 6 shows 10/20/40/80 m on KITTI
# The paper's Table 5 (vKITTI2 / Hypersim): columns whose best anchor is the matching one.
PAPER_TABLE5_DIAGONAL = {"d1": "6 of 6", "abs_rel": "4 of 6"}
TRAIN_LOG = "train.log"
TRAIN_TIME = "train_seconds.json"


def _rel(path: str) -> str:
  return os.path.relpath(path, REPO)


# ----------------------------------------------------------------------------- training


def _last_step(workdir: str) -> int:
  root = os.path.join(workdir, "checkpoints")
  steps = [int(n) for n in os.listdir(root) if n.isdigit()] if os.path.isdir(root) else []
  return max(steps, default=0)


def train(name: str, config_spec: str, workdir: str) -> dict:
  """Trains one model (`config_spec` is `path:variant`) unless its workdir already
  holds the last step; returns dict(config, steps, batch_size, seconds)."""
  config = demo.load_config(os.path.join(REPO, config_spec))
  total = int(config.total_steps)
  timing_path = os.path.join(workdir, TRAIN_TIME)
  seconds = 0.0
  if os.path.exists(timing_path):
    with open(timing_path) as f:
      seconds = json.load(f)["seconds"]
  if _last_step(workdir) < total:
    os.makedirs(workdir, exist_ok=True)
    print(f"[ablations] training {name} ({config_spec}, {total} steps) -> {_rel(workdir)}", file=sys.stderr, flush=True)
    start = time.perf_counter()
    with open(os.path.join(workdir, TRAIN_LOG), "a") as log:
      subprocess.run([sys.executable, os.path.join(REPO, "train.py"), "--config", os.path.join(REPO, config_spec),
                      "--workdir", workdir], check=True, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    seconds += time.perf_counter() - start
    with open(timing_path, "w") as f:
      json.dump({"seconds": seconds}, f)
  return dict(config=config_spec, steps=total, batch_size=int(config.batch_size), seconds=round(seconds, 1))


# ----------------------------------------------------------------------------- evaluation


def eval_anchors(name: str, predictor: Predictor, protocol: protocols.Protocol) -> list:
  """The anchors a model is scored at: the protocol's for the full model and no_mask
  (the full model also at every pool anchor and 'auto'), its only one for fixed_anchor."""
  if predictor.kind == "one_head":
    return [None]
  if name == "fixed_anchor":
    return list(predictor.anchors)
  if name == "full":
    return [*sorted(predictor.anchors), AUTO]
  return [protocol.default_anchor]


def main_anchor(name: str, predictor: Predictor, protocol: protocols.Protocol):
  """The anchor of a model's Table 4 row: the protocol's for the full model and no_mask."""
  return protocol.default_anchor if name in ("full", "no_mask") else eval_anchors(name, predictor, protocol)[0]


def mask_statistics(near_mask: demo.NearMask, samples, protocol, anchors) -> dict:
  """Per anchor: the fraction of valid pixels the mask calls near (p > 0.5), the
  fraction truly nearer than the anchor (sky is far), and the mask's accuracy."""
  stats = {demo.anchor_name(a): np.zeros(3) for a in anchors}
  count = 0
  for sample in samples:
    image, gt, valid = protocols.prepare_sample(sample, protocol)
    count += 1
    for a in anchors:
      called = near_mask(image, a)[valid] > 0.5
      near = gt[valid] <= a
      stats[demo.anchor_name(a)] += [called.mean(), near.mean(), (called == near).mean()]
  return {a: dict(zip(("predicted_near", "true_near", "accuracy"), (v / max(count, 1)).round(4).tolist()))
          for a, v in stats.items()}


def evaluate_models(workdir: str, names, demo_config, scenes: int) -> tuple[dict, dict, dict]:
  """(results per model and scene type, test samples per scene type, predictors per model)."""
  samples = {scene: demo.test_samples(scene, demo_config.test_size, scenes, demo_config.seed,
                                      demo.test_fov(demo_config))
             for scene in demo.SCENE_TYPES}
  results, predictors = {}, {}
  for name in names:
    predictor = Predictor.from_checkpoint(os.path.join(workdir, name))
    predictors[name] = predictor
    results[name] = {}
    for scene in demo.SCENE_TYPES:
      protocol = demo.protocol_of(scene)
      print(f"[ablations] evaluating {name} on synthetic {scene}", file=sys.stderr, flush=True)
      entry = demo.evaluate_scenes(predictor, samples[scene], protocol, eval_anchors(name, predictor, protocol),
                                   protocol.truncations if name == "full" else ())
      if name == "full":
        entry["masks"] = mask_statistics(demo.NearMask(predictor), samples[scene], protocol,
                                         sorted(predictor.anchors))
      results[name][scene] = entry
  return results, samples, predictors


def main_row(name: str, entry: dict, protocol: protocols.Protocol) -> tuple[str, dict]:
  """(anchor name, metrics) of a model's Table 4 row on one scene type: the protocol's
  anchor for the full model and no_mask, the only one scored for the others."""
  anchors = entry["anchors"]
  anchor = demo.anchor_name(protocol.default_anchor) if name in ("full", "no_mask") else next(iter(anchors))
  return anchor, anchors[anchor]["metrics"]


def middlebury(predictors: dict) -> dict:
  """Each model on the real Middlebury motorcycle (indoor protocol: up to 10 m, flip TTA)."""
  protocol = protocols.get_protocol("middlebury")
  sample = get_source("middlebury")[0]
  models = {}
  for name, predictor in predictors.items():
    anchors = [protocol.default_anchor, AUTO] if name == "full" else eval_anchors(name, predictor, protocol)
    models[name] = demo.evaluate_scenes(predictor, [sample], protocol, anchors)
  depth = sample["depth"][sample["valid"]]
  return dict(models=models, image_size=list(sample["image"].shape[:2]),
              depth_range=[float(depth.min()), float(depth.max()), float(np.median(depth))])


def anchor_decision(full: dict) -> dict:
  """Whether 'auto' becomes the default anchor rule: when its REL, averaged over
  the two scene types at their caps, is at most that of the best single pool anchor
  (one anchor for every scene, as a default must be)."""
  indoor, outdoor = full["indoor"]["anchors"], full["outdoor"]["anchors"]
  mean_rel = {a: (indoor[a]["metrics"]["abs_rel"] + outdoor[a]["metrics"]["abs_rel"]) / 2 for a in indoor}
  singles = {a: v for a, v in mean_rel.items() if a != AUTO}
  best = min(singles, key=singles.get)
  per_scene_best = {scene: min((a for a in full[scene]["anchors"] if a != AUTO),
                               key=lambda a: full[scene]["anchors"][a]["metrics"]["abs_rel"])
                    for scene in demo.SCENE_TYPES}
  return dict(auto_mean_rel=mean_rel[AUTO], best_single_anchor=best, best_single_mean_rel=singles[best],
              per_scene_best_anchor=per_scene_best, auto_is_default=mean_rel[AUTO] <= singles[best])


# ----------------------------------------------------------------------------- pictures


def write_pictures(directory: str, samples: dict, predictors: dict, names) -> list[str]:
  """Fig. 5 (the models side by side), Fig. 6 (anchors 2/10/40/120 m with masks), a
  demo strip per scene type and the Middlebury strip, on the first test scene of each type."""
  os.makedirs(directory, exist_ok=True)
  full = predictors["full"]
  near_mask = demo.NearMask(full)
  titles = {"one_head": "one head (80 m cap)", "no_mask": "w/o mask", "fixed_anchor": "fixed anchor",
            "full": "ours (full)"}
  paths = []

  def save(picture, filename):
    path = os.path.join(directory, filename)
    viz.write_rgb_png(path, picture)
    paths.append(path)

  for scene in demo.SCENE_TYPES:
    protocol = demo.protocol_of(scene)
    image, gt, valid = protocols.prepare_sample(samples[scene][0], protocol)
    predictions = []
    for name in ("one_head", "no_mask", "fixed_anchor", "full"):
      if name in names:
        anchor = main_anchor(name, predictors[name], protocol)
        predictions.append((titles[name], predictors[name](image, anchor=anchor, flip_tta=True)))
    save(demo_figures.comparison_row(image, gt, predictions), f"ablation_{scene}.png")
    rows = [(f"{a:g} m", full(image, anchor=a, flip_tta=True), near_mask(image, a)) for a in FIGURE_ANCHORS]
    save(demo_figures.anchor_grid(image, gt, rows), f"anchors_{scene}.png")
    anchor = protocol.default_anchor
    strip = demo_figures.scene_strip(image, gt, full(image, anchor=anchor, flip_tta=True), near_mask(image, anchor),
                                     valid, f"{anchor:g} m")
    save(strip, f"demo_{scene}.png")
  protocol = protocols.get_protocol("middlebury")
  image, gt, valid = protocols.prepare_sample(get_source("middlebury")[0], protocol)
  anchor = protocol.default_anchor
  save(demo_figures.scene_strip(image, gt, full(image, anchor=anchor, flip_tta=True), near_mask(image, anchor), valid,
                                f"{anchor:g} m"), "middlebury.png")
  return paths


# ----------------------------------------------------------------------------- RESULTS.md


def _f(value, digits=3) -> str:
  return "-" if value is None else f"{value:.{digits}f}"


def _better(a: float, b: float, metric: str) -> bool:
  return a > b if metric in HIGHER_IS_BETTER else a < b


def table4(results: dict, names) -> list[str]:
  lines = ["| model | anchor | " + " | ".join(f"{scene} {title}" for scene in demo.SCENE_TYPES
                                             for _, title in TABLE4_METRICS) + " |",
           "|---|---|" + "---|" * (2 * len(TABLE4_METRICS))]
  rows = [(n, n, False) for n in names if n != "full"] + [("full", "full", False), ("full", "full, auto", True)]
  for name, label, auto in rows:
    cells, anchors = [], []
    for scene in demo.SCENE_TYPES:
      entry = results[name][scene]
      anchor, metrics = ((AUTO, entry["anchors"][AUTO]["metrics"]) if auto
                         else main_row(name, entry, demo.protocol_of(scene)))
      anchors.append(anchor if anchor in (AUTO, "none") else f"{anchor} m")
      cells += [_f(metrics[m]) for m, _ in TABLE4_METRICS]
    lines.append(f"| {label} | {' / '.join(dict.fromkeys(anchors))} | " + " | ".join(cells) + " |")
  return lines


def table5(full: dict) -> list[str]:
  header, rule, columns = "| anchor |", "|---|", []
  for scene in demo.SCENE_TYPES:
    for t in demo.protocol_of(scene).truncations:
      header += f" {scene} ≤{t:g} m δ1 ↑ | {scene} ≤{t:g} m REL ↓ |"
      rule += "---|---|"
      columns.append((scene, demo.anchor_name(t)))
  lines = [header, rule]
  best = {}
  for scene, t in columns:
    anchors = {a: v["truncations"][t] for a, v in full[scene]["anchors"].items() if a != AUTO}
    best[(scene, t)] = (max(anchors, key=lambda a: anchors[a]["d1"]), min(anchors, key=lambda a: anchors[a]["abs_rel"]))
  for a in full["indoor"]["anchors"]:
    cells = []
    for scene, t in columns:
      m = full[scene]["anchors"][a]["truncations"][t]
      d1, rel = _f(m["d1"]), _f(m["abs_rel"])
      cells += [f"**{d1}**" if best[(scene, t)][0] == a else d1, f"**{rel}**" if best[(scene, t)][1] == a else rel]
    lines.append(f"| {a if a == AUTO else a + ' m'} | " + " | ".join(cells) + " |")
  return lines, best


def verdict_of(matches: int, total: int) -> str:
  return "**agrees**" if matches == total else "**agrees in part**" if matches else "**does not agree**"


def claims(results: dict, names, best5: dict, decision: dict) -> list[str]:
  """The paper's claims, each checked against the synthetic numbers."""
  out = []
  for other, paper in (("fixed_anchor", "fix-anchor"), ("no_mask", "w/o mask head")):
    if other not in names:
      continue
    parts, wins_all = [], True
    for scene in demo.SCENE_TYPES:
      protocol = demo.protocol_of(scene)
      _, full_m = main_row("full", results["full"][scene], protocol)
      _, other_m = main_row(other, results[other][scene], protocol)
      wins = [m for m, _ in TABLE4_METRICS if _better(full_m[m], other_m[m], m)]
      wins_all &= len(wins) == len(TABLE4_METRICS)
      parts.append(f"{scene} {len(wins)} of {len(TABLE4_METRICS)} metrics (REL {_f(full_m['abs_rel'])} vs "
                   f"{_f(other_m['abs_rel'])})")
    verdict = "**agrees**" if wins_all else "**does not fully agree**"
    out.append(f"- Table 4, full vs {paper}: the paper's full model is best on every metric. Here the full model "
               f"is better on {'; '.join(parts)}: {verdict}.")
  if "one_head" in names:
    full_sky = results["full"]["outdoor"]["anchors"]["80"]["sky"]
    one_sky = results["one_head"]["outdoor"]["anchors"]["none"]["sky"]
    frac = lambda sky, t: sky["beyond"][t] / max(sky["pixels"], 1)
    parts = [f"beyond {t} m: full {100 * frac(full_sky, t):.1f}%, one head {100 * frac(one_sky, t):.1f}%"
             for t in full_sky["beyond"]]
    verdicts = {t: frac(full_sky, t) > 0.5 and frac(one_sky, t) < 0.5 for t in full_sky["beyond"]}
    verdict = ("**agrees**" if all(verdicts.values()) else "**does not agree**" if not any(verdicts.values()) else
               "**agrees beyond " + ", ".join(f"{t} m" for t, v in verdicts.items() if v) + " only**")
    out.append(f"- Fig. 5, sky: one head with an 80 m cap cannot predict beyond it; the sliding anchor can. Of "
               f"{full_sky['pixels']} outdoor sky pixels, predicted {'; '.join(parts)}: {verdict}.")
  for metric, label in (("d1", "δ1"), ("abs_rel", "REL")):
    index = 0 if metric == "d1" else 1
    matches = [(scene, t) for (scene, t), b in best5.items() if b[index] == t]
    out.append(f"- Table 5 ({label}): the paper finds a truncation depth best served by the anchor equal to it "
               f"({PAPER_TABLE5_DIAGONAL[metric]} columns in its table). Here {len(matches)} of {len(best5)} columns: "
               + ", ".join(f"≤{t} m best at {b[index]} m" for (scene, t), b in best5.items())
               + f": {verdict_of(len(matches), len(best5))}.")
  grows = []
  for scene in demo.SCENE_TYPES:
    masks = results["full"][scene]["masks"]
    fractions = [masks[a]["predicted_near"] for a in sorted(masks, key=float)]
    grows.append(all(b >= a - 1e-3 for a, b in zip(fractions, fractions[1:])))
  out.append(f"- Fig. 6: the near mask grows with the anchor. Predicted near fraction non-decreasing in the anchor: "
             f"indoor {'yes' if grows[0] else 'no'}, outdoor {'yes' if grows[1] else 'no'}: "
             f"{'**agrees**' if all(grows) else '**does not agree**'}.")
  out.append(f"- DESIGN.md: `auto` becomes the default only when at least as good as the best single anchor: "
             f"{'**it is**' if decision['auto_is_default'] else '**it is not**'} (mean REL "
             f"{_f(decision['auto_mean_rel'])} vs {_f(decision['best_single_mean_rel'])} at "
             f"{decision['best_single_anchor']} m).")
  return out


def results_markdown(report: dict, names, out: str) -> str:
  results, decision = report["synthetic"], report["anchor_decision"]
  train_rows = ["| model | config | steps | batch | training wall time |", "|---|---|---|---|---|"]
  for name in names:
    t = report["training"][name]
    train_rows.append(f"| {name} | `{t['config']}` | {t['steps']} | {t['batch_size']} | {t['seconds'] / 60:.1f} min |")
  table5_lines, best5 = table5(results["full"])
  test = report["test"]
  masks = ["| anchor | " + " | ".join(f"{s} predicted near | {s} truly near | {s} mask accuracy"
                                     for s in demo.SCENE_TYPES) + " |", "|---|" + "---|" * 6]
  for a in sorted(results["full"]["indoor"]["masks"], key=float):
    cells = [_f(results["full"][s]["masks"][a][k], 3) for s in demo.SCENE_TYPES
             for k in ("predicted_near", "true_near", "accuracy")]
    masks.append(f"| {a} m | " + " | ".join(cells) + " |")
  thresholds = list(results["full"]["outdoor"]["anchors"]["80"]["sky"]["beyond"])
  sky_rows = ["| model | anchor | " + " | ".join(f"sky predicted beyond {t} m or inf" for t in thresholds) + " |",
              "|---|---|" + "---|" * len(thresholds)]
  for name, anchor in (("full", "80"), ("full", AUTO), ("one_head", "none")):
    if name in names:
      sky = results[name]["outdoor"]["anchors"][anchor]["sky"]
      cells = [f"{100 * sky['beyond'][t] / max(sky['pixels'], 1):.1f}%" for t in thresholds]
      sky_rows.append(f"| {name} | {anchor} | " + " | ".join(cells) + " |")
  mb = report["middlebury"]
  mb_rows = ["| model | anchor | δ1 ↑ | REL ↓ | RMSE ↓ | log10 ↓ |", "|---|---|---|---|---|---|"]
  for name in names:
    for anchor, entry in mb["models"][name]["anchors"].items():
      m = entry["metrics"]
      mb_rows.append(f"| {name} | {anchor} | {_f(m['d1'])} | {_f(m['abs_rel'])} | {_f(m['rmse'])} | {_f(m['log10'])} |")
  baseline = mb["models"]["full"]["median_baseline"]
  mb_rows.append(f"| median of the ground truth | - | {_f(baseline['d1'])} | {_f(baseline['abs_rel'])} | "
                 f"{_f(baseline['rmse'])} | {_f(baseline['log10'])} |")
  median_rows = ["| | indoor REL ↓ | outdoor REL ↓ |", "|---|---|---|"]
  median_rows.append("| full, protocol anchor | " + " | ".join(
      _f(main_row("full", results["full"][s], demo.protocol_of(s))[1]["abs_rel"]) for s in demo.SCENE_TYPES) + " |")
  median_rows.append("| each scene's median ground-truth depth | " + " | ".join(
      _f(results["full"][s]["median_baseline"]["abs_rel"]) for s in demo.SCENE_TYPES) + " |")
  pictures = "\n".join(f"![{os.path.basename(p)}]({os.path.relpath(os.path.join(REPO, p), os.path.dirname(out))})"
                       for p in report["pictures"])
  m = report["machine"]
  decision_text = (
      f"`auto` mean REL over indoor (≤10 m) and outdoor (≤80 m): {_f(decision['auto_mean_rel'])}; the best single "
      f"anchor for both, {decision['best_single_anchor']} m: {_f(decision['best_single_mean_rel'])} "
      "(per scene type the "
      f"best anchors are {decision['per_scene_best_anchor']['indoor']} m indoors and "
      f"{decision['per_scene_best_anchor']['outdoor']} m outdoors, a choice that needs to know the scene type). "
      + ("**Decision: `auto` becomes the default anchor rule** (`default_anchor='auto'` in the model config)."
         if decision["auto_is_default"] else
         "**Decision: `auto` does not become the default**; the Predictor keeps its default (the largest pool anchor) "
         "and the benchmark protocols their cap-sized anchors."))
  sections = [
      "# Results: the paper's ablations on synthetic scenes",
      "",
      f"Generated by `bench/ablations.py` on {report['date']} (commit `{report['commit']}`); do not edit by hand. "
      f"Machine: {m['cpus']} CPUs ({m['platform']}), jax {m['jax']}, load average {m['load_average']} at the start "
      + ("(other jobs were running, so the wall times are pessimistic)."
         if m["load_average"] >= 0.5 * m["cpus"] else "(nothing else was running)."),
      "",
      "Everything here is trained from scratch on the procedural scenes of `msjax/data/synthetic.py` (rooms 2-10 m, "
      "streets with sky; 70% rooms, one 60-degree camera, as `configs/demo.py` says) for minutes on a CPU: a tiny ViT, not the paper's ViT-L fine-tuned on seven datasets. "
      "The numbers test the method's mechanics (anchors, masks, far branch, sky) at toy scale; they are not "
      "comparable with the paper's.",
      "",
      f"Test set: the synthetic source's `test` split (never trained on), seed {test['seed']}, {test['scenes']} indoor "
      f"and {test['scenes']} outdoor scenes of {test['size'][0]}x{test['size'][1]} pixels, field of view "
      f"{'-'.join(f'{f:g}' for f in sorted(set(test['fov'])))} degrees. Metrics per image, then "
      "averaged; indoor ground truth up to 10 m, outdoor up to 80 m, flip TTA, hard fusion "
      "(`msjax.evaluate.protocols`).",
      "",
      "## Training",
      "",
      *train_rows,
      "",
      "## The model learns: full model vs predicting each scene's median depth",
      "",
      *median_rows,
      "",
      "## Table 4: model design (synthetic)",
      "",
      "The full model and `no_mask` use the protocol's anchor (10 m indoors, 80 m outdoors), `fixed_anchor` its only "
      "anchor, `one_head` none (sigmoid times 80 m).",
      "",
      *table4(results, names),
      "",
      "## Table 5: anchors (full model, synthetic)",
      "",
      "Each row runs the full model at one anchor (or `auto`); each column scores it on the ground truth up to a "
      "truncation depth. Bold: the best anchor of the column.",
      "",
      *table5_lines,
      "",
      "## The default anchor rule",
      "",
      decision_text,
      "",
      "## Sky",
      "",
      f"The {results['full']['outdoor']['anchors']['80']['sky']['pixels']} sky pixels of the outdoor test scenes "
      "(ground truth `inf`). The far head decodes `a - ln(d_tf) / k`, so 500 m past an anchor needs "
      "`d_tf < exp(-0.025 * 500) = 3.7e-6`: a sigmoid trained by squared error approaches 0 only slowly (its "
      "gradient vanishes as d_tf^2), so the 500 m column asks more of a short training run than the 120 m one.",
      "",
      *sky_rows,
      "",
      "## Near masks per anchor (full model)",
      "",
      "Fraction of pixels the near mask calls near (p > 0.5), the fraction truly nearer than the anchor, and the "
      "mask's per-pixel accuracy.",
      "",
      *masks,
      "",
      "## Middlebury motorcycle (real, out of domain)",
      "",
      "The one real image with metric ground truth available here (`skimage.data.stereo_motorcycle`, "
      f"{mb['image_size'][0]}x{mb['image_size'][1]}, ground truth "
      f"{mb['depth_range'][0]:.1f}-{mb['depth_range'][1]:.1f} m, "
      f"median {mb['depth_range'][2]:.1f} m), through the Predictor at the demo's input size. The models never saw a "
      "real photograph and the Predictor shrinks it to the demo's small input: an honest out-of-domain check, "
      "not a benchmark.",
      "",
      *mb_rows,
      "",
      "## Where the synthetic results agree with the paper",
      "",
      *claims(results, names, best5, decision),
      "",
      "## Pictures",
      "",
      "`ablation_*`: the paper's Fig. 5 (one head, w/o mask, fixed anchor, full); `anchors_*`: Fig. 6, the same "
      "scene under anchors 2, 10, 40 and 120 m with their near masks (white = near); `demo_*` and `middlebury`: "
      "input, ground truth, prediction, near mask and abs rel error (black 0, yellow ≥ 0.5, grey not evaluated).",
      "",
      pictures,
      "",
  ]
  return "\n".join(sections)


def _commit() -> str:
  try:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO,
                          check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--workdir", default=os.path.join(REPO, "runs", "ablations"))
  parser.add_argument("--scenes", type=int, default=48, help="test scenes per scene type")
  parser.add_argument("--out", default=os.path.join(REPO, "docs", "RESULTS.md"))
  parser.add_argument("--pictures", default=os.path.join(REPO, "docs", "pictures"))
  parser.add_argument("--config", default="configs/demo.py", help="a config file with the four variants")
  parser.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of " + ",".join(MODELS))
  args = parser.parse_args(argv)
  names = [n for n in MODELS if n in args.models.split(",")]
  if "full" not in names:
    raise SystemExit("bench/ablations.py: --models must include 'full'")
  load = os.getloadavg()[0]
  training = {name: train(name, f"{args.config}:{name}", os.path.join(args.workdir, name)) for name in names}
  demo_config = demo.load_config(os.path.join(REPO, args.config)).demo
  results, samples, predictors = evaluate_models(args.workdir, names, demo_config, args.scenes)
  report = dict(
      date=datetime.date.today().isoformat(), commit=_commit(),
      machine=dict(cpus=os.cpu_count(), platform=platform.platform(), jax=jax.__version__, load_average=round(load, 1)),
      test=dict(split="test", seed=int(demo_config.seed), scenes=args.scenes, size=list(demo_config.test_size),
                fov=list(demo.test_fov(demo_config))),
      training=training, synthetic=results, anchor_decision=anchor_decision(results["full"]),
      middlebury=middlebury(predictors),
  )
  report["pictures"] = [_rel(p) for p in write_pictures(args.pictures, samples, predictors, names)]
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  with open(args.out, "w") as f:
    f.write(results_markdown(report, names, os.path.abspath(args.out)))
  with open(os.path.join(args.workdir, "results.json"), "w") as f:
    json.dump(report, f, indent=2)
  print(json.dumps(report))
  return 0


if __name__ == "__main__":
  sys.exit(main())
