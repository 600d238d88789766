"""The paper's ablations on synthetic scenes, in the paper's protocol: writes
docs/RESULTS.md and docs/pictures/ (regenerated, never edited by hand).

  .venv/bin/python bench/ablations.py [--workdir runs/ablations] [--scenes 32] [--seeds 0,1,2]
                                      [--steps 500] [--out docs/RESULTS.md] [--pictures docs/pictures]
                                      [--from_results]

Two stages, as the paper starts every Table 4 model from Depth Anything V2:
  1. `pretrained`: a one_head model (`configs/demo.py:one_head`) trained once on the
     synthetic scenes from scratch, the toy's Depth Anything V2. Kept when its
     workdir holds the last step.
  2. every variant of configs/demo.py fine-tuned from it, at each seed, with the same
     steps, data and optimizer (`configs/demo.py:variant=NAME,init=...,seed=S`):
       full          Metric-Solver, 8 anchors, additive anchor conditioning
       full_film     the same with FiLM (multiplicative) conditioning
       fixed_anchor  a pool of one anchor (20 m)
       no_mask       truncated targets, fusion by truncation at the anchor
       one_head      the pretrained one head fine-tuned further, SiLog loss
       one_head_l2   the same under Metric-Solver's L2 (on depth / 80 m)
     The Metric-Solver variants take the pretrained encoder and fresh heads (paper
     Sec. 4.1); the one_head variants the whole pretrained model.

Each model is scored through the Predictor on the synthetic test split (indoor:
ground truth up to 10 m, outdoor: up to 80 m, flip TTA, hard fusion; the protocols
of msjax.evaluate.protocols) under the two anchor rules of eval.py, `auto` and the
protocol's fixed anchor, and on the Middlebury motorcycle. Tables give the mean
and the standard deviation over seeds. Prints the results as one JSON object, also
written to WORKDIR/results.json.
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
CONFIG = "configs/demo.py"
PRETRAINED = "pretrained"  # stage 1's workdir name and its config variant, one_head
MODELS = ("full", "full_film", "fixed_anchor", "no_mask", "one_head", "one_head_l2")  # configs/demo.py
RULES = ("auto", "protocol")  # eval.py's --anchors rules
TABLE4_METRICS = (("d1", "δ1 ↑"), ("d2", "δ2 ↑"), ("abs_rel", "REL ↓"), ("rmse", "RMSE ↓"),
                  ("log10", "log10 ↓"))
HIGHER_IS_BETTER = {"d1", "d2", "d3"}
FIGURE_ANCHORS = (2.0, 10.0, 40.0, 120.0)  # the paper's Fig. 6 shows 10/20/40/80 m on KITTI
# The paper's Table 5 (vKITTI2 / Hypersim): columns whose best anchor is the matching one.
PAPER_TABLE5_DIAGONAL = {"d1": "6 of 6", "abs_rel": "4 of 6"}
TITLES = {"full": "full (add)", "full_film": "full (FiLM)", "fixed_anchor": "fixed anchor", "no_mask": "w/o mask",
          "one_head": "one head, SiLog", "one_head_l2": "one head, L2"}
PAPER_NAMES = {"fixed_anchor": "fix-anchor", "no_mask": "w/o mask head", "one_head": "baseline (one head)",
               "one_head_l2": "baseline (one head) under the L2 loss"}
TRAIN_LOG = "train.log"
TRAIN_TIME = "train_seconds.json"


def _rel(path: str) -> str:
  return os.path.relpath(path, REPO)


def is_metric_solver(name: str) -> bool:
  return not name.startswith("one_head")


# ----------------------------------------------------------------------------- training


def _last_step(workdir: str) -> int:
  root = os.path.join(workdir, "checkpoints")
  steps = [int(n) for n in os.listdir(root) if n.isdigit()] if os.path.isdir(root) else []
  return max(steps, default=0)


def train(name: str, config_spec: str, workdir: str, total_steps: int | None = None) -> dict:
  """Trains one model (`config_spec` is `path:arg`; `total_steps` overrides its
  steps) unless its workdir already holds the last step; returns dict(config,
  steps, batch_size, seconds)."""
  config = demo.load_config(os.path.join(REPO, config_spec))
  overrides = []
  if total_steps:
    overrides = [f"--config.{key}={total_steps}" for key in ("total_steps", "checkpoint_every", "eval_every")]
  total = int(total_steps or config.total_steps)
  timing_path = os.path.join(workdir, TRAIN_TIME)
  seconds = 0.0
  if os.path.exists(timing_path):
    with open(timing_path) as f:
      seconds = json.load(f)["seconds"]
  if _last_step(workdir) < total:
    os.makedirs(workdir, exist_ok=True)
    print(f"[ablations] training {name} ({config_spec}, {total} steps) -> {_rel(workdir)}", file=sys.stderr, flush=True)
    start = time.perf_counter()
    # One compilation cache for every run: the seeds of a variant compile the same programs.
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.join(os.path.dirname(workdir), "jax_cache"))
    with open(os.path.join(workdir, TRAIN_LOG), "a") as log:
      subprocess.run([sys.executable, os.path.join(REPO, "train.py"), "--config", os.path.join(REPO, config_spec),
                      *overrides, "--workdir", workdir], check=True, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                     env=env)
    seconds += time.perf_counter() - start
    with open(timing_path, "w") as f:
      json.dump({"seconds": seconds}, f)
  return dict(config=config_spec, steps=total, batch_size=int(config.batch_size), seconds=round(seconds, 1))


def finetune_spec(name: str, pretrained: str, seed: int, steps: int) -> str:
  return f"{CONFIG}:variant={name},init={pretrained},seed={seed},steps={steps}"


def run_dir(workdir: str, name: str, seed: int) -> str:
  return os.path.join(workdir, f"{name}_seed{seed}")


# ----------------------------------------------------------------------------- evaluation


def rule_anchor(name: str, pool, protocol: protocols.Protocol, rule: str):
  """The anchor a model is scored at under an anchor rule: `auto` or the protocol's
  for the full models; for fixed_anchor its only anchor under both rules; the
  protocol's for no_mask (its `auto` needs the near mask it does not have: None);
  no anchor for one_head."""
  if not is_metric_solver(name):
    return "none"
  if name == "fixed_anchor":
    return demo.anchor_name(pool[0])
  if rule == "auto":
    return None if name == "no_mask" else AUTO
  return demo.anchor_name(protocol.default_anchor)


def eval_anchors(name: str, predictor: Predictor, protocol: protocols.Protocol) -> list:
  """Every anchor scored: each pool anchor and `auto` for the full models (Table 5),
  the anchors of the two rules for the others."""
  if not is_metric_solver(name):
    return [None]
  if name.startswith("full"):
    return [*sorted(predictor.anchors), AUTO]
  if name == "fixed_anchor":
    return list(predictor.anchors)
  return [protocol.default_anchor]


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


def evaluate_model(name: str, predictor: Predictor, samples: dict) -> dict:
  """{scene type: demo.evaluate_scenes entry (+ `masks` for the full models)}."""
  out = {}
  for scene in demo.SCENE_TYPES:
    protocol = demo.protocol_of(scene)
    entry = demo.evaluate_scenes(predictor, samples[scene], protocol, eval_anchors(name, predictor, protocol),
                                 protocol.truncations if name.startswith("full") else ())
    if name.startswith("full"):
      entry["masks"] = mask_statistics(demo.NearMask(predictor), samples[scene], protocol,
                                       sorted(predictor.anchors))
    out[scene] = entry
  return out


def middlebury(name: str, predictor: Predictor, sample: dict) -> dict:
  """One model on the real Middlebury motorcycle (indoor protocol: up to 10 m, flip TTA)."""
  protocol = protocols.get_protocol("middlebury")
  anchors = {rule_anchor(name, predictor.anchors, protocol, rule) for rule in RULES} - {None}
  anchors = [None if a == "none" else a if a == AUTO else float(a) for a in sorted(anchors)]
  return demo.evaluate_scenes(predictor, [sample], protocol, anchors)


# ----------------------------------------------------------------------------- statistics over seeds


def seed_stats(values) -> dict:
  """mean, std (over seeds, ddof=1; 0 for one seed), n of a list of numbers."""
  values = np.asarray([v for v in values if v is not None], np.float64)
  if not len(values):
    return dict(mean=None, std=None, n=0)
  std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
  return dict(mean=float(values.mean()), std=std, n=int(len(values)))


def row(per_seed: dict, name: str, scene: str, rule: str) -> dict | None:
  """{metric: seed_stats} of one model's Table 4 cell group under an anchor rule;
  None where the rule does not apply (no_mask under `auto`)."""
  protocol = demo.protocol_of(scene)
  entries = []
  for seed_results in per_seed.values():
    anchor = rule_anchor(name, seed_results["pool"], protocol, rule)
    if anchor is None:
      return None
    entries.append(seed_results["synthetic"][scene]["anchors"][anchor]["metrics"])
  return {m: seed_stats([e[m] for e in entries]) for m in entries[0]}


def anchor_table(per_seed: dict, scene: str, key) -> dict:
  """{anchor: {metric: seed_stats}} of a full model: `key(entry)` picks the metrics
  from each anchor's entry (at the cap, or at one truncation depth)."""
  first = next(iter(per_seed.values()))["synthetic"][scene]["anchors"]
  return {a: {m: seed_stats([key(s["synthetic"][scene]["anchors"][a])[m] for s in per_seed.values()])
              for m in key(first[a])}
          for a in first}


def clearly_better(a: dict, b: dict, metric: str) -> bool:
  """a's mean better than b's by more than the two spreads together."""
  gap = a["mean"] - b["mean"] if metric in HIGHER_IS_BETTER else b["mean"] - a["mean"]
  return gap > a["std"] + b["std"]


def conditioning_decision(models: dict) -> dict:
  """`film` becomes the default only if its REL (mean of indoor and outdoor, both rules)
  is lower than `add`'s by more than the spreads over seeds; else `add` stays."""
  rel = {}
  for name in ("full", "full_film"):
    values = [row(models[name], name, scene, rule)["abs_rel"] for scene in demo.SCENE_TYPES for rule in RULES]
    rel[name] = dict(mean=float(np.mean([v["mean"] for v in values])), std=float(np.mean([v["std"] for v in values])))
  film_wins = clearly_better(rel["full_film"], rel["full"], "abs_rel")
  return dict(add=rel["full"], film=rel["full_film"], default="film" if film_wins else "add")


def anchor_decision(full: dict) -> dict:
  """Whether `auto` is at least as good as the best single pool anchor (one anchor for
  every scene, as a default must be), by REL averaged over the two scene types and seeds."""
  tables = {scene: anchor_table(full, scene, lambda e: e["metrics"]) for scene in demo.SCENE_TYPES}
  mean_rel = {a: (tables["indoor"][a]["abs_rel"]["mean"] + tables["outdoor"][a]["abs_rel"]["mean"]) / 2
              for a in tables["indoor"]}
  singles = {a: v for a, v in mean_rel.items() if a != AUTO}
  best = min(singles, key=singles.get)
  per_scene_best = {scene: min((a for a in tables[scene] if a != AUTO), key=lambda a: tables[scene][a]["abs_rel"]["mean"])
                    for scene in demo.SCENE_TYPES}
  return dict(auto_mean_rel=mean_rel[AUTO], best_single_anchor=best, best_single_mean_rel=singles[best],
              per_scene_best_anchor=per_scene_best, auto_is_default=mean_rel[AUTO] <= singles[best])


# ----------------------------------------------------------------------------- pictures


def write_pictures(directory: str, samples: dict, predictors: dict, names) -> list[str]:
  """Fig. 5 (the models side by side), Fig. 6 (anchors 2/10/40/120 m with masks), a
  demo strip per scene type and the Middlebury strip, on the first test scene of
  each type, with one predictor per model (seed 0), each at the protocol's anchor."""
  os.makedirs(directory, exist_ok=True)
  full = predictors["full"]
  near_mask = demo.NearMask(full)
  paths = []

  def save(picture, filename):
    path = os.path.join(directory, filename)
    viz.write_rgb_png(path, picture)
    paths.append(path)

  def anchor_of(name, protocol):
    anchor = rule_anchor(name, predictors[name].anchors, protocol, "protocol")
    return None if anchor == "none" else float(anchor)

  for scene in demo.SCENE_TYPES:
    protocol = demo.protocol_of(scene)
    image, gt, valid = protocols.prepare_sample(samples[scene][0], protocol)
    predictions = [(TITLES[name], predictors[name](image, anchor=anchor_of(name, protocol), flip_tta=True))
                   for name in ("one_head", "no_mask", "fixed_anchor", "full") if name in names]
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


def _pm(stats: dict | None, digits=3) -> str:
  """'mean ± std' of seed_stats ('-' where a rule does not apply)."""
  if stats is None or stats["mean"] is None:
    return "-"
  return f"{stats['mean']:.{digits}f} ± {stats['std']:.{digits}f}" if stats["n"] > 1 else _f(stats["mean"], digits)


def table4(models: dict, names, rule: str) -> list[str]:
  lines = ["| model | anchor | " + " | ".join(f"{scene} {title}" for scene in demo.SCENE_TYPES
                                             for _, title in TABLE4_METRICS) + " |",
           "|---|---|" + "---|" * (2 * len(TABLE4_METRICS))]
  for name in names:
    cells, anchors = [], []
    for scene in demo.SCENE_TYPES:
      stats = row(models[name], name, scene, rule)
      pool = next(iter(models[name].values()))["pool"]
      anchor = rule_anchor(name, pool, demo.protocol_of(scene), rule)
      anchors.append("n/a" if anchor is None else anchor if anchor in (AUTO, "none") else f"{anchor} m")
      cells += [_pm(stats[m]) if stats else "-" for m, _ in TABLE4_METRICS]
    lines.append(f"| {TITLES[name]} | {' / '.join(dict.fromkeys(anchors))} | " + " | ".join(cells) + " |")
  return lines


def table5(full: dict) -> tuple[list[str], dict]:
  header, rule, columns = "| anchor |", "|---|", []
  for scene in demo.SCENE_TYPES:
    for t in demo.protocol_of(scene).truncations:
      header += f" {scene} ≤{t:g} m δ1 ↑ | {scene} ≤{t:g} m REL ↓ |"
      rule += "---|---|"
      columns.append((scene, demo.anchor_name(t)))
  tables = {(scene, t): anchor_table(full, scene, lambda e, t=t: e["truncations"][t]) for scene, t in columns}
  best = {}
  for key, table in tables.items():
    singles = {a: v for a, v in table.items() if a != AUTO}
    best[key] = (max(singles, key=lambda a: singles[a]["d1"]["mean"]),
                 min(singles, key=lambda a: singles[a]["abs_rel"]["mean"]))
  lines = [header, rule]
  for a in tables[columns[0]]:
    cells = []
    for key in columns:
      d1, rel = _pm(tables[key][a]["d1"]), _pm(tables[key][a]["abs_rel"])
      cells += [f"**{d1}**" if best[key][0] == a else d1, f"**{rel}**" if best[key][1] == a else rel]
    lines.append(f"| {a if a == AUTO else a + ' m'} | " + " | ".join(cells) + " |")
  return lines, best


def verdict_of(matches: int, total: int) -> str:
  return "**agrees**" if matches == total else "**agrees in part**" if matches else "**does not agree**"


def sky_fraction(per_seed: dict, anchor: str, threshold: str, percent: bool = False) -> dict:
  """seed_stats of the fraction (or percentage) of outdoor sky pixels predicted beyond `threshold`."""
  scale = 100.0 if percent else 1.0
  return seed_stats([scale * s["synthetic"]["outdoor"]["anchors"][anchor]["sky"]["beyond"][threshold]
                     / max(s["synthetic"]["outdoor"]["anchors"][anchor]["sky"]["pixels"], 1)
                     for s in per_seed.values()])


def claims(models: dict, names, best5: dict, anchors: dict, conditioning: dict) -> list[str]:
  """The paper's claims, each checked against the synthetic numbers, beside their spread."""
  out = []
  for rule in RULES:
    for other in ("fixed_anchor", "no_mask", "one_head", "one_head_l2"):
      if other not in names or row(models[other], other, "indoor", rule) is None:
        continue
      parts, wins_all, clear = [], True, 0
      for scene in demo.SCENE_TYPES:
        full_m, other_m = row(models["full"], "full", scene, rule), row(models[other], other, scene, rule)
        wins = [m for m, _ in TABLE4_METRICS if _better(full_m[m]["mean"], other_m[m]["mean"], m)]
        clear += sum(clearly_better(full_m[m], other_m[m], m) for m, _ in TABLE4_METRICS)
        wins_all &= len(wins) == len(TABLE4_METRICS)
        parts.append(f"{scene} {len(wins)} of {len(TABLE4_METRICS)} metrics (REL {_pm(full_m['abs_rel'])} vs "
                     f"{_pm(other_m['abs_rel'])})")
      verdict = "**agrees**" if wins_all else "**does not fully agree**"
      out.append(f"- Table 4 (`{rule}`), full vs {PAPER_NAMES[other]}: the paper's full model is best on every "
                 f"metric. Here the full model's mean is better on {'; '.join(parts)}: {verdict}. It is better by more "
                 f"than the two spreads together on {clear} of the {2 * len(TABLE4_METRICS)}.")
  if "one_head" in names:
    thresholds = list(next(iter(models["full"].values()))["synthetic"]["outdoor"]["anchors"]["80"]["sky"]["beyond"])
    parts, verdicts = [], {}
    for t in thresholds:
      full_sky, one_sky = sky_fraction(models["full"], "80", t), sky_fraction(models["one_head"], "none", t)
      parts.append(f"beyond {t} m: full {100 * full_sky['mean']:.1f}%, one head {100 * one_sky['mean']:.1f}%")
      verdicts[t] = full_sky["mean"] > 0.5 and one_sky["mean"] < 0.5
    verdict = ("**agrees**" if all(verdicts.values()) else "**does not agree**" if not any(verdicts.values()) else
               "**agrees beyond " + ", ".join(f"{t} m" for t, v in verdicts.items() if v) + " only**")
    out.append(f"- Fig. 5, sky: one head with an 80 m cap cannot predict beyond it; the sliding anchor can. "
               f"Outdoor sky pixels predicted (mean over seeds) {'; '.join(parts)}: {verdict}.")
  for metric, label in (("d1", "δ1"), ("abs_rel", "REL")):
    index = 0 if metric == "d1" else 1
    matches = [(scene, t) for (scene, t), b in best5.items() if b[index] == t]
    out.append(f"- Table 5 ({label}): the paper finds a truncation depth best served by the anchor equal to it "
               f"({PAPER_TABLE5_DIAGONAL[metric]} columns in its table). Here, by the mean over seeds, "
               f"{len(matches)} of {len(best5)} columns: "
               + ", ".join(f"≤{t} m best at {b[index]} m" for (scene, t), b in best5.items())
               + f": {verdict_of(len(matches), len(best5))}.")
  grows = []
  for scene in demo.SCENE_TYPES:
    per_anchor = {}
    for s in models["full"].values():
      for a, v in s["synthetic"][scene]["masks"].items():
        per_anchor.setdefault(a, []).append(v["predicted_near"])
    fractions = [np.mean(per_anchor[a]) for a in sorted(per_anchor, key=float)]
    grows.append(all(b >= a - 1e-3 for a, b in zip(fractions, fractions[1:])))
  out.append(f"- Fig. 6: the near mask grows with the anchor. Predicted near fraction (mean over seeds) "
             f"non-decreasing in the anchor: indoor {'yes' if grows[0] else 'no'}, outdoor "
             f"{'yes' if grows[1] else 'no'}: {'**agrees**' if all(grows) else '**does not agree**'}.")
  out.append(f"- docs/METHOD.md: `auto` is the benchmark default; here it is "
             f"{'at least as good as' if anchors['auto_is_default'] else 'worse than'} the best single anchor "
             f"(mean REL {_f(anchors['auto_mean_rel'])} vs {_f(anchors['best_single_mean_rel'])} at "
             f"{anchors['best_single_anchor']} m).")
  if conditioning is None:
    return out
  add, film = conditioning["add"], conditioning["film"]
  out.append(f"- Conditioning (not in the paper, which says only that the heads are modulated by the anchor): "
             f"mean REL over both scene types and both rules, add {_f(add['mean'])} ± {_f(add['std'])}, FiLM "
             f"{_f(film['mean'])} ± {_f(film['std'])}: **`{conditioning['default']}` stays the default**."
             if conditioning["default"] == "add" else
             f"- Conditioning: mean REL add {_f(add['mean'])} ± {_f(add['std'])}, FiLM {_f(film['mean'])} ± "
             f"{_f(film['std'])}: **FiLM is better beyond the spread**.")
  return out


def _better(a: float, b: float, metric: str) -> bool:
  return a > b if metric in HIGHER_IS_BETTER else a < b


def conditioning_section(conditioning: dict | None) -> list[str]:
  if conditioning is None:
    return []
  add, film = conditioning["add"], conditioning["film"]
  return ["## Anchor conditioning: add or FiLM", "",
          f"Mean REL over indoor and outdoor under both rules (the spread: the mean of the cells' standard "
          f"deviations over seeds): add {_f(add['mean'])} ± {_f(add['std'])}, FiLM {_f(film['mean'])} ± "
          f"{_f(film['std'])}. FiLM becomes the default only if better by more than the two spreads together. "
          f"**Decision: `model.anchor_conditioning = \"{conditioning['default']}\"` "
          + ("stays the default.**" if conditioning["default"] == "add" else "becomes the default.**"), ""]


def results_markdown(report: dict, names, out: str) -> str:
  models, proto = report["models"], report["protocol"]
  full = models["full"]
  training = report["training"]
  stage1 = training[PRETRAINED]
  train_rows = ["| model | config | init | steps | batch | seeds | training wall time per run |", "|---|---|---|---|---|---|---|",
                f"| pretrained (stage 1) | `{CONFIG}:one_head` | random | {stage1['steps']} | {stage1['batch_size']} | "
                f"0 | {stage1['seconds'] / 60:.1f} min |"]
  for name in names:
    runs = training[name]
    minutes = np.mean([r["seconds"] for r in runs]) / 60
    init = "its encoder, fresh heads" if is_metric_solver(name) else "all of it"
    train_rows.append(f"| {TITLES[name]} | `{CONFIG}:variant={name},init=...,seed=S` | {init} | {runs[0]['steps']} | "
                      f"{runs[0]['batch_size']} | {len(runs)} | {minutes:.1f} min |")
  table5_lines, best5 = table5(full)
  thresholds = list(next(iter(full.values()))["synthetic"]["outdoor"]["anchors"]["80"]["sky"]["beyond"])
  sky_rows = ["| model | anchor | " + " | ".join(f"sky predicted beyond {t} m or inf" for t in thresholds) + " |",
              "|---|---|" + "---|" * len(thresholds)]
  for name, anchor in (("full", "80"), ("full", AUTO), ("full_film", "80"), ("one_head", "none"),
                       ("one_head_l2", "none")):
    if name in names:
      cells = [_pm(sky_fraction(models[name], anchor, t, percent=True), 1) + "%" for t in thresholds]
      sky_rows.append(f"| {TITLES[name]} | {anchor} | " + " | ".join(cells) + " |")
  masks = ["| anchor | " + " | ".join(f"{s} predicted near | {s} truly near | {s} mask accuracy"
                                     for s in demo.SCENE_TYPES) + " |", "|---|" + "---|" * 6]
  first = next(iter(full.values()))["synthetic"]
  for a in sorted(first["indoor"]["masks"], key=float):
    cells = [_pm(seed_stats([s["synthetic"][scene]["masks"][a][k] for s in full.values()]))
             for scene in demo.SCENE_TYPES for k in ("predicted_near", "true_near", "accuracy")]
    masks.append(f"| {a} m | " + " | ".join(cells) + " |")
  mb_rows = ["| model | anchor | δ1 ↑ | REL ↓ | RMSE ↓ | log10 ↓ |", "|---|---|---|---|---|---|"]
  for name in names:
    first_mb = next(iter(models[name].values()))["middlebury"]
    for anchor in first_mb["anchors"]:
      stats = {m: seed_stats([s["middlebury"]["anchors"][anchor]["metrics"][m] for s in models[name].values()])
               for m in ("d1", "abs_rel", "rmse", "log10")}
      mb_rows.append(f"| {TITLES[name]} | {anchor} | " + " | ".join(_pm(stats[m]) for m in stats) + " |")
  baseline = next(iter(full.values()))["middlebury"]["median_baseline"]
  mb_rows.append(f"| median of the ground truth | - | {_f(baseline['d1'])} | {_f(baseline['abs_rel'])} | "
                 f"{_f(baseline['rmse'])} | {_f(baseline['log10'])} |")
  median_rows = ["| | indoor REL ↓ | outdoor REL ↓ |", "|---|---|---|"]
  median_rows.append("| full (add), protocol anchor | " + " | ".join(
      _pm(row(full, "full", s, "protocol")["abs_rel"]) for s in demo.SCENE_TYPES) + " |")
  median_rows.append("| pretrained one head (stage 1, before any fine-tune) | " + " | ".join(
      _f(report["pretrained"][s]["anchors"]["none"]["metrics"]["abs_rel"]) for s in demo.SCENE_TYPES) + " |")
  median_rows.append("| each scene's median ground-truth depth | " + " | ".join(
      _f(first[s]["median_baseline"]["abs_rel"]) for s in demo.SCENE_TYPES) + " |")
  pictures = "\n".join(f"![{os.path.basename(p)}]({os.path.relpath(os.path.join(REPO, p), os.path.dirname(out))})"
                       for p in report["pictures"])
  m = report["machine"]
  anchors, conditioning = report["anchor_decision"], report["conditioning_decision"]
  seeds = ", ".join(str(s) for s in proto["seeds"])
  sections = [
      "# Results: the paper's ablations on synthetic scenes",
      "",
      f"Generated by `bench/ablations.py` on {report['date']} (commit `{report['commit']}`) in "
      f"{report['wall_minutes']:.0f} minutes; do not edit by hand. "
      f"Machine: {m['cpus']} CPUs ({m['platform']}), jax {m['jax']}, load average {m['load_average']} at the start "
      + ("(other jobs were running, so the wall times are pessimistic)."
         if m["load_average"] >= 0.5 * m["cpus"] else "(nothing else was running)."),
      "",
      "Everything here runs on the procedural scenes of `msjax/data/synthetic.py` (rooms 2-10 m, streets with sky; "
      "70% rooms, one 60-degree camera, as `configs/demo.py` says), for minutes on a CPU, with a tiny ViT: not the "
      "paper's ViT-L on seven datasets. The numbers test the method's mechanics (anchors, masks, far branch, sky) at "
      "toy scale; they are not comparable with the paper's.",
      "",
      "The protocol mirrors the paper's. Stage 1 trains a one-head model from scratch, once: the toy's Depth "
      "Anything V2. Stage 2 fine-tunes every Table 4 variant from it with the same steps, data and optimizer: the "
      "Metric-Solver variants take its encoder and fresh heads (paper Sec. 4.1), the one-head baselines all of it. "
      f"Each variant runs at seeds {seeds} (head initialisation, data order and anchor draws); tables give the mean "
      "± the standard deviation over seeds. The one-head baseline runs under two losses, Depth Anything V2's SiLog "
      "and Metric-Solver's L2 (on depth / 80 m), so that the comparison with the full model is loss-controlled.",
      "",
      "Read the one-head rows with their start in mind: their head was trained in stage 1 and goes on, while the "
      "Metric-Solver heads start at random, as the paper's do. A fine-tune this short favours the baselines; "
      "`fixed_anchor` and `no_mask` start as the full model does, so they are the design comparison that is fair "
      "at any length, and the pretrained one head's own row below shows how far the fresh heads still have to go.",
      "",
      f"Test set: the synthetic source's `test` split (never trained on), seed {report['test']['seed']}, "
      f"{report['test']['scenes']} indoor and {report['test']['scenes']} outdoor scenes of "
      f"{report['test']['size'][0]}x{report['test']['size'][1]} pixels. Metrics per image, then averaged; indoor "
      "ground truth up to 10 m, outdoor up to 80 m, flip TTA, hard fusion (`msjax.evaluate.protocols`). Two anchor "
      "rules, as `eval.py --anchors`: `auto` (the paper's no-prior setting and eval.py's default) and `protocol` "
      "(10 m indoors, 80 m outdoors: it knows the scene type).",
      "",
      "## Training",
      "",
      *train_rows,
      "",
      "## The models learn",
      "",
      *median_rows,
      "",
      "## Table 4: model design (synthetic), anchor rule `auto`",
      "",
      "`fixed_anchor` runs at its only anchor, the one-head models at none; `no_mask` has no `auto` (it needs the "
      "near mask).",
      "",
      *table4(models, names, "auto"),
      "",
      "## Table 4, anchor rule `protocol`",
      "",
      *table4(models, names, "protocol"),
      "",
      "## Table 5: anchors (full model, add, synthetic)",
      "",
      "Each row runs the full model at one anchor (or `auto`); each column scores it on the ground truth up to a "
      "truncation depth. Bold: the best single anchor of the column by the mean.",
      "",
      *table5_lines,
      "",
      *conditioning_section(conditioning),
      "## The `auto` rule against one anchor for every scene",
      "",
      f"`auto` mean REL over indoor (≤10 m) and outdoor (≤80 m): {_f(anchors['auto_mean_rel'])}; the best single "
      f"anchor for both, {anchors['best_single_anchor']} m: {_f(anchors['best_single_mean_rel'])} (per scene type "
      f"the best anchors are {anchors['per_scene_best_anchor']['indoor']} m indoors and "
      f"{anchors['per_scene_best_anchor']['outdoor']} m outdoors, a choice that needs to know the scene type).",
      "",
      "## Sky",
      "",
      "The sky pixels of the outdoor test scenes (ground truth `inf`). The far head decodes `a - ln(d_tf) / k`, so "
      "500 m past an anchor needs `d_tf < exp(-0.025 * 500) = 3.7e-6`: a sigmoid trained by squared error "
      "approaches 0 only slowly (its gradient vanishes as d_tf^2), so the 500 m column asks more of a short run "
      "than the 120 m one.",
      "",
      *sky_rows,
      "",
      "## Near masks per anchor (full model, add)",
      "",
      "Fraction of pixels the near mask calls near (p > 0.5), the fraction truly nearer than the anchor, and the "
      "mask's per-pixel accuracy.",
      "",
      *masks,
      "",
      "## Middlebury motorcycle (real, out of domain)",
      "",
      "The one real image with metric ground truth available here (`skimage.data.stereo_motorcycle`, "
      f"{report['middlebury']['image_size'][0]}x{report['middlebury']['image_size'][1]}, ground truth "
      f"{report['middlebury']['depth_range'][0]:.1f}-{report['middlebury']['depth_range'][1]:.1f} m, median "
      f"{report['middlebury']['depth_range'][2]:.1f} m), through the Predictor at the demo's input size. The models "
      "never saw a real photograph: an honest out-of-domain check, not a benchmark.",
      "",
      *mb_rows,
      "",
      "## Where the synthetic results agree with the paper",
      "",
      *claims(models, names, best5, anchors, conditioning),
      "",
      "## Pictures",
      "",
      "Seed 0 of each model. `ablation_*`: the paper's Fig. 5 (one head, w/o mask, fixed anchor, full); `anchors_*`: "
      "Fig. 6, the same scene under anchors 2, 10, 40 and 120 m with their near masks (white = near); `demo_*` and "
      "`middlebury`: input, ground truth, prediction, near mask and abs rel error (black 0, yellow ≥ 0.5, grey not "
      "evaluated).",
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
  parser.add_argument("--scenes", type=int, default=32, help="test scenes per scene type")
  parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds of every fine-tune")
  parser.add_argument("--steps", type=int, default=None, help="steps of each fine-tune (configs/demo.py's default)")
  parser.add_argument("--pretrain_steps", type=int, default=None,
                      help="steps of the pretrained one head (configs/demo.py's total_steps)")
  parser.add_argument("--out", default=os.path.join(REPO, "docs", "RESULTS.md"))
  parser.add_argument("--pictures", default=os.path.join(REPO, "docs", "pictures"))
  parser.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of " + ",".join(MODELS))
  parser.add_argument("--from_results", action="store_true",
                      help="rewrite --out from WORKDIR/results.json only: no training, evaluation or pictures")
  args = parser.parse_args(argv)
  if args.from_results:
    path = os.path.join(args.workdir, "results.json")
    if not os.path.isfile(path):
      raise SystemExit(f"bench/ablations.py --from_results: {path} does not exist (a copy of the published run: "
                       "bench/results/ablations_2026-12-20/, as --workdir)")
    with open(path) as f:
      report = json.load(f)
    with open(args.out, "w") as f:
      f.write(results_markdown(report, [n for n in MODELS if n in report["models"]], os.path.abspath(args.out)))
    return 0
  names = [n for n in MODELS if n in args.models.split(",")]
  if "full" not in names:
    raise SystemExit("bench/ablations.py: --models must include 'full'")
  seeds = [int(s) for s in args.seeds.split(",")]
  start, load = time.perf_counter(), os.getloadavg()[0]
  demo_module_config = demo.load_config(os.path.join(REPO, CONFIG))
  steps = args.steps or int(demo.load_config(os.path.join(REPO, f"{CONFIG}:variant=full,init=x")).total_steps)

  pretrained_dir = os.path.join(args.workdir, PRETRAINED)
  pretrain_spec = f"{CONFIG}:one_head"
  if args.pretrain_steps:  # a shorter stage 1 (a smoke run): the config's own total_steps otherwise
    pretrained_dir += f"_{args.pretrain_steps}"
  training = {PRETRAINED: train(PRETRAINED, pretrain_spec, pretrained_dir, args.pretrain_steps)}
  for name in names:
    training[name] = [train(name, finetune_spec(name, pretrained_dir, seed, steps), run_dir(args.workdir, name, seed))
                      for seed in seeds]

  demo_config = demo_module_config.demo
  samples = {scene: demo.test_samples(scene, demo_config.test_size, args.scenes, demo_config.seed,
                                      demo.test_fov(demo_config))
             for scene in demo.SCENE_TYPES}
  mb_sample = get_source("middlebury")[0]
  pretrained = Predictor.from_checkpoint(pretrained_dir)
  models, first_seed = {}, {}
  for name in names:
    models[name] = {}
    for seed in seeds:
      print(f"[ablations] evaluating {name} seed {seed}", file=sys.stderr, flush=True)
      predictor = Predictor.from_checkpoint(run_dir(args.workdir, name, seed))
      first_seed.setdefault(name, predictor)
      models[name][str(seed)] = dict(pool=[float(a) for a in (predictor.anchors or ())],
                                     synthetic=evaluate_model(name, predictor, samples),
                                     middlebury=middlebury(name, predictor, mb_sample))
  depth = mb_sample["depth"][mb_sample["valid"]]
  report = dict(
      date=datetime.date.today().isoformat(), commit=_commit(),
      machine=dict(cpus=os.cpu_count(), platform=platform.platform(), jax=jax.__version__, load_average=round(load, 1)),
      protocol=dict(seeds=seeds, finetune_steps=steps, pretrain_steps=training[PRETRAINED]["steps"]),
      test=dict(split="test", seed=int(demo_config.seed), scenes=args.scenes, size=list(demo_config.test_size),
                fov=list(demo.test_fov(demo_config))),
      training=training, models=models,
      pretrained=evaluate_model("one_head", pretrained, samples),
      middlebury=dict(image_size=list(mb_sample["image"].shape[:2]),
                      depth_range=[float(depth.min()), float(depth.max()), float(np.median(depth))]),
      anchor_decision=anchor_decision(models["full"]),
      conditioning_decision=conditioning_decision(models) if "full_film" in names else None,
  )
  report["pictures"] = [_rel(p) for p in write_pictures(args.pictures, samples, first_seed, names)]
  report["wall_minutes"] = (time.perf_counter() - start) / 60
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  with open(args.out, "w") as f:
    f.write(results_markdown(report, names, os.path.abspath(args.out)))
  with open(os.path.join(args.workdir, "results.json"), "w") as f:
    json.dump(report, f, indent=2)
  print(json.dumps(report))
  return 0


if __name__ == "__main__":
  sys.exit(main())
