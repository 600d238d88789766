"""Running benchmark protocols: per-image metrics averaged per dataset, a
resumable `results.json`, and the paper's tables in Markdown.

An evaluation config (`configs/eval.py:benchmark=...`, read by path) names benchmarks,
either one at top level or a list:

  config.protocol = 'nyu'                 # a name in protocols.PROTOCOLS
  config.source = 'nyu'                   # a name in msjax.data.sources
  config.root, config.split = ..., ...    # passed to the source
  config.source_kwargs = {...}            # any other source arguments
  config.name = 'nyu'                     # the dataset's key in results (default: protocol)
  config.anchor / max_depth / flip_tta / crop / truncations  # protocol overrides
or
  config.benchmarks = [ConfigDict(protocol=..., source=..., ...), ...]

Anchor rules (eval.py's `--anchors`, docs/METHOD.md "Evaluation anchors"):

  auto      (default) every pool anchor, each pixel from the smallest anchor
            whose mask says near (`representation.fuse_auto`): no scene prior,
            the setting of the paper's claim (Sec. 5) and of a paper-style
            comparison; a no_mask model, which has no mask, runs at its
            largest anchor
  protocol  each benchmark's fixed anchor (protocols.Protocol.anchor, by
            default its evaluation cap: 10 m indoors, 80 m outdoors), which
            uses the scene type
  sweep     Table 1 by `auto`, and Table 5: every pool anchor and `auto`
            scored at each of the protocol's truncation depths
  metres    that pool anchor on every benchmark (rule `fixed`)

`results.json` holds, per dataset, the protocol used, the anchor rule and the
anchor of its Table 1 numbers, the mean metrics, the number of images
evaluated, skipped (< MIN_VALID_PIXELS pixels) and failed (unreadable: their
messages), and with a sweep one metrics dict per (anchor, truncation depth).
A dataset already in it under the same request is not run again.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from typing import Any, Iterable

import numpy as np
import tqdm

from msjax.data import sources
from msjax.evaluate import protocols
from msjax.evaluate.metrics import METRIC_NAMES
from msjax.inference import AUTO, Predictor

AUTO_RULE, PROTOCOL_RULE, SWEEP_RULE, FIXED_RULE = "auto", "protocol", "sweep", "fixed"
RULES = {
    AUTO_RULE: "`auto`: every pool anchor, each pixel from the smallest anchor whose mask says near "
               "(no scene prior)",
    PROTOCOL_RULE: "`protocol`: each benchmark's fixed anchor, by default its evaluation cap "
                   "(uses the scene type)",
    SWEEP_RULE: "`sweep`: Table 1 by `auto`; Table 5 scores every pool anchor and `auto`",
    FIXED_RULE: "`fixed`: one pool anchor for every benchmark",
}
RESULTS_FILE = "results.json"
TABLES_FILE = "results.md"
SOURCE_KEYS = ("root", "split")
_ENTRY_KEYS = {"name", "protocol", "source", "source_kwargs", *SOURCE_KEYS}
_PROTOCOL_FIELDS = {f.name for f in dataclasses.fields(protocols.Protocol)} - {"name"}


@dataclasses.dataclass(frozen=True)
class Benchmark:
  """One dataset to evaluate: its key in results, protocol and source."""
  name: str
  protocol: protocols.Protocol
  source: str
  source_kwargs: dict


def benchmarks_from_config(config: Any) -> list[Benchmark]:
  """The benchmarks an evaluation config names (see the module docstring)."""
  config = _to_dict(config)
  entries = config.get("benchmarks")
  if entries is None:
    entries = [config]
  benchmarks = []
  for i, entry in enumerate(entries):
    entry = _to_dict(entry)
    for key in ("protocol", "source"):
      if key not in entry:
        raise KeyError(f"evaluation config: benchmark {i} has no {key!r}")
    unknown = sorted(set(entry) - _ENTRY_KEYS - _PROTOCOL_FIELDS)
    if unknown:
      raise KeyError(f"evaluation config: benchmark {i} ({entry['protocol']}): unknown keys {unknown}")
    overrides = {k: v for k, v in entry.items() if k in _PROTOCOL_FIELDS}
    protocol = protocols.get_protocol(entry["protocol"], **overrides)
    kwargs = dict(_to_dict(entry.get("source_kwargs") or {}))
    kwargs.update({k: entry[k] for k in SOURCE_KEYS if k in entry})
    benchmarks.append(Benchmark(entry.get("name", protocol.name), protocol, entry["source"], kwargs))
  names = [b.name for b in benchmarks]
  if len(set(names)) != len(names):
    raise ValueError(f"evaluation config: benchmark names repeat: {names}")
  return benchmarks


def _to_dict(value: Any) -> dict:
  return value.to_dict() if hasattr(value, "to_dict") else dict(value)


def _samples(source, limit: int | None) -> Iterable[tuple[dict | None, str | None]]:
  """(sample, None) or (None, error message) for each index of the source, up to `limit`."""
  count = len(source) if limit is None else min(len(source), int(limit))
  for index in range(count):
    try:
      sample = source[index]
      where = sample.get("meta", {}).get("path") or f"sample {index}"
      yield sources.check_sample(sample, where), None
    except sources.SampleError as e:
      yield None, str(e)


def _chunks(items: Iterable, size: int) -> Iterable[list]:
  chunk = []
  for item in items:
    chunk.append(item)
    if len(chunk) == size:
      yield chunk
      chunk = []
  if chunk:
    yield chunk


def _mean(per_image: list[dict]) -> dict[str, float] | None:
  if not per_image:
    return None
  return {name: float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}


def sweep_anchors(predictor: Predictor) -> list[float | str]:
  """The rows of the anchor sweep: every pool anchor in increasing order, then
  'auto' (which a no_mask model, having no near mask, cannot run)."""
  if not predictor.anchors:
    return []
  return [*sorted(predictor.anchors)] + ([] if predictor.truncated else [AUTO])


def anchor_label(anchor: float | str | None) -> str:
  """The key of an anchor in results.json: '10', 'auto', or 'none' (a one_head model)."""
  if anchor is None:
    return "none"
  if isinstance(anchor, str):
    return anchor
  return f"{float(anchor):g}"


def parse_anchors(anchors: str | float | None) -> tuple[str, float | str | None]:
  """(rule, anchor) of an `--anchors` value: ('auto', 'auto'), ('protocol', None),
  ('sweep', 'auto') or ('fixed', metres); None is 'auto'."""
  if anchors is None or anchors == AUTO_RULE:
    return AUTO_RULE, AUTO
  if anchors == PROTOCOL_RULE:
    return PROTOCOL_RULE, None
  if anchors == SWEEP_RULE:
    return SWEEP_RULE, AUTO
  try:
    return FIXED_RULE, float(anchors)
  except (TypeError, ValueError):
    raise ValueError(f"--anchors {anchors!r}: expected 'auto', 'protocol', 'sweep' or metres of a "
                     "pool anchor") from None


def table_anchor(predictor: Predictor, protocol: protocols.Protocol, rule: str,
                 anchor: float | str | None) -> float | str | None:
  """The anchor of a dataset's Table 1 numbers under `rule` (None for a one_head model).

  `auto` on a no_mask model, which has no mask to choose by, is its largest
  anchor: still one rule for every benchmark, with no scene prior.
  """
  if not predictor.anchors:
    return None
  if rule == PROTOCOL_RULE:
    return protocol.default_anchor
  if anchor == AUTO and predictor.truncated:
    return max(predictor.anchors)
  return anchor


def evaluate_benchmark(predictor: Predictor, benchmark: Benchmark, source, *,
                       anchors: str | float | None = AUTO_RULE,
                       limit: int | None = None, progress: bool = True) -> dict:
  """Evaluates one dataset; returns its results entry (see the module docstring).

  `anchors` is the anchor rule (`parse_anchors`); with 'sweep', every sweep
  anchor is also run and scored at each of the protocol's truncation depths.
  """
  protocol = benchmark.protocol
  rule, anchor = parse_anchors(anchors)
  sweep = rule == SWEEP_RULE
  anchor = table_anchor(predictor, protocol, rule, anchor)
  main_label = anchor_label(anchor)
  truncations = [anchor_label(t) for t in protocol.truncations]
  sweep_rows = [anchor_label(a) for a in sweep_anchors(predictor)] if sweep else []
  # Each distinct anchor runs once per image; the main anchor is usually a sweep row too.
  runs = {main_label: anchor, **{label: a for label, a in zip(sweep_rows, sweep_anchors(predictor))}}
  main: list[dict] = []
  swept: dict[str, dict[str, list]] = {row: {t: [] for t in truncations} for row in sweep_rows}
  skipped, failed = 0, []
  total = len(source) if limit is None else min(len(source), int(limit))
  bar = tqdm.tqdm(total=total, desc=benchmark.name, disable=not progress, unit="img")
  for chunk in _chunks(_samples(source, limit), predictor.batch_size):
    good = []
    for sample, error in chunk:
      if error is None:
        good.append(protocols.prepare_sample(sample, protocol))
      else:
        logging.warning("%s: %s", benchmark.name, error)
        failed.append(error)
    for label, run_anchor in runs.items():
      preds = predictor([g[0] for g in good], anchor=run_anchor, flip_tta=protocol.flip_tta)
      for pred, (_, depth, valid) in zip(preds, good):
        if label == main_label:
          metrics = protocols.image_metrics(pred, depth, valid, protocol)
          if metrics is None:
            skipped += 1
          else:
            main.append(metrics)
        if label in swept:
          for t, cap in zip(truncations, protocol.truncations):
            metrics = protocols.image_metrics(pred, depth, valid, protocol, max_depth=cap)
            if metrics is not None:
              swept[label][t].append(metrics)
    bar.update(len(chunk))
  bar.close()
  result = dict(
      protocol=dict(dataclasses.asdict(protocol), truncations=list(protocol.truncations)),
      source=benchmark.source,
      source_kwargs=benchmark.source_kwargs,
      anchor_rule=rule,
      anchor=main_label,
      limit=limit,
      metrics=_mean(main),
      images=len(main),
      skipped=skipped,
      failed=failed,
  )
  if sweep:
    result["sweep"] = {row: {t: _mean(swept[row][t]) for t in truncations} for row in sweep_rows}
  return result


def load_results(workdir: str) -> dict:
  path = os.path.join(workdir, RESULTS_FILE)
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    try:
      return json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not valid JSON ({e}); move it away to start over") from None


def save_results(workdir: str, results: dict) -> None:
  """Writes results.json (atomically: a crash never leaves half a file) and results.md."""
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, RESULTS_FILE)
  with open(path + ".tmp", "w") as f:
    json.dump(results, f, indent=2)
  os.replace(path + ".tmp", path)
  with open(os.path.join(workdir, TABLES_FILE), "w") as f:
    f.write(markdown_tables(results))


def _is_done(entry: dict | None, rule: str, anchor, limit: int | None) -> bool:
  """Whether a results entry already answers this request (same rule or anchor, limit, sweep)."""
  if entry is None or entry.get("limit") != limit or (rule == SWEEP_RULE and "sweep" not in entry):
    return False
  if entry.get("anchor") == anchor_label(None):  # one_head: no anchor to choose
    return True
  if rule in (AUTO_RULE, SWEEP_RULE):  # a sweep's Table 1 is `auto`
    return entry.get("anchor_rule") in (AUTO_RULE, SWEEP_RULE)
  if rule == PROTOCOL_RULE:
    return entry.get("anchor_rule") == PROTOCOL_RULE
  return entry.get("anchor") == anchor_label(anchor)


def run(config: Any, checkpoint: str, workdir: str, *, anchors: str | float | None = AUTO_RULE,
        limit: int | None = None, input_size: int | None = None,
        predictor: Predictor | None = None, progress: bool = True) -> dict:
  """Evaluates every benchmark of `config` not yet in WORKDIR/results.json.

  `anchors`: the anchor rule, 'auto' (default; also None), 'protocol',
  'sweep' or metres (see the module docstring). `limit`: images per
  benchmark. `predictor` replaces the checkpoint's (whose path still keys the
  results).
  """
  rule, anchor = parse_anchors(anchors)
  benchmarks = benchmarks_from_config(config)
  results = load_results(workdir)
  checkpoint = os.path.abspath(checkpoint)
  if results.get("checkpoint", checkpoint) != checkpoint:
    raise ValueError(f"{os.path.join(workdir, RESULTS_FILE)} holds results of checkpoint "
                     f"{results['checkpoint']}, not {checkpoint}: use another workdir")
  results["checkpoint"] = checkpoint
  datasets = results.setdefault("datasets", {})
  for benchmark in benchmarks:
    if _is_done(datasets.get(benchmark.name), rule, anchor, limit):
      logging.info("%s: already in %s, kept", benchmark.name, RESULTS_FILE)
      continue
    if predictor is None:
      predictor = Predictor.from_checkpoint(checkpoint, input_size=input_size)
    source = sources.get_source(benchmark.source, **benchmark.source_kwargs)
    datasets[benchmark.name] = evaluate_benchmark(predictor, benchmark, source, anchors=anchors,
                                                  limit=limit, progress=progress)
    save_results(workdir, results)
  save_results(workdir, results)
  return results


def _cell(value: float | None, digits: int = 3) -> str:
  return "-" if value is None else f"{value:.{digits}f}"


def markdown_tables(results: dict) -> str:
  """Table 1 (delta1, REL, RMSE per dataset) and, for swept datasets, Table 5."""
  datasets = results.get("datasets", {})
  names = list(datasets)
  lines = [f"Checkpoint: `{results.get('checkpoint', '?')}`", "", "## Metric depth (Table 1)", ""]
  lines.append("| | " + " | ".join(f"{n} δ1 ↑ | {n} REL ↓ | {n} RMSE ↓" for n in names) + " |")
  lines.append("|---|" + "---|" * (3 * len(names)))
  cells = []
  for n in names:
    m = datasets[n].get("metrics") or {}
    cells += [_cell(m.get("d1")), _cell(m.get("abs_rel")), _cell(m.get("rmse"))]
  lines.append("| msjax | " + " | ".join(cells) + " |")
  lines.append("")
  rules = list(dict.fromkeys(datasets[n].get("anchor_rule", "?") for n in names))
  lines.append("Anchor rule: " + "; ".join(RULES.get(r, f"`{r}`") for r in rules) + ".")
  lines.append("")
  lines.append("| dataset | anchor rule | anchor | images | skipped | failed |")
  lines.append("|---|---|---|---|---|---|")
  for n in names:
    d = datasets[n]
    lines.append(f"| {n} | {d.get('anchor_rule', '?')} | {d.get('anchor')} | {d.get('images')} | "
                 f"{d.get('skipped')} | {len(d.get('failed', []))} |")
  for n in names:
    sweep = datasets[n].get("sweep")
    if not sweep:
      continue
    truncations = list(next(iter(sweep.values())).keys()) if sweep else []
    lines += ["", f"## Anchors on {n} (Table 5): metrics on ground truth up to each depth", ""]
    lines.append("| anchor | " + " | ".join(f"≤{t} m δ1 ↑ | ≤{t} m REL ↓" for t in truncations) + " |")
    lines.append("|---|" + "---|" * (2 * len(truncations)))
    for a, row in sweep.items():
      cells = []
      for t in truncations:
        m = row.get(t) or {}
        cells += [_cell(m.get("d1")), _cell(m.get("abs_rel"))]
      label = a if a == AUTO else f"{a} m"
      lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"
