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

`results.json` holds, per dataset, the protocol used, the mean metrics, the
number of images evaluated, skipped (< MIN_VALID_PIXELS pixels) and failed
(unreadable: their messages), and with a sweep one metrics dict per
(anchor, truncation depth). A dataset already in it is not run again.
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


def evaluate_benchmark(predictor: Predictor, benchmark: Benchmark, source, *,
                       anchor: float | str | None = None, sweep: bool = False,
                       limit: int | None = None, progress: bool = True) -> dict:
  """Evaluates one dataset; returns its results entry (see the module docstring).

  `anchor` replaces the protocol's anchor; with `sweep`, every sweep anchor is
  also run and scored at each of the protocol's truncation depths.
  """
  protocol = benchmark.protocol
  anchor = (protocol.default_anchor if anchor is None else anchor) if predictor.anchors else None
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


def _is_done(entry: dict | None, protocol: protocols.Protocol, anchor, sweep: bool,
             limit: int | None) -> bool:
  """Whether a results entry already answers this request (same anchor, limit, sweep)."""
  if entry is None or entry.get("limit") != limit or (sweep and "sweep" not in entry):
    return False
  wanted = anchor_label(protocol.default_anchor if anchor is None else anchor)
  return entry.get("anchor") in (wanted, anchor_label(None))


def run(config: Any, checkpoint: str, workdir: str, *, anchors: str | float | None = None,
        limit: int | None = None, input_size: int | None = None,
        predictor: Predictor | None = None, progress: bool = True) -> dict:
  """Evaluates every benchmark of `config` not yet in WORKDIR/results.json.

  `anchors`: None (each protocol's anchor), 'sweep' (also Table 5), 'auto' or
  metres (that anchor for every benchmark). `limit`: images per benchmark.
  `predictor` replaces the checkpoint's (whose path still keys the results).
  """
  benchmarks = benchmarks_from_config(config)
  results = load_results(workdir)
  checkpoint = os.path.abspath(checkpoint)
  if results.get("checkpoint", checkpoint) != checkpoint:
    raise ValueError(f"{os.path.join(workdir, RESULTS_FILE)} holds results of checkpoint "
                     f"{results['checkpoint']}, not {checkpoint}: use another workdir")
  results["checkpoint"] = checkpoint
  datasets = results.setdefault("datasets", {})
  sweep = anchors == "sweep"
  anchor = None if anchors in (None, "sweep") else anchors if anchors == AUTO else float(anchors)
  for benchmark in benchmarks:
    if _is_done(datasets.get(benchmark.name), benchmark.protocol, anchor, sweep, limit):
      logging.info("%s: already in %s, kept", benchmark.name, RESULTS_FILE)
      continue
    if predictor is None:
      predictor = Predictor.from_checkpoint(checkpoint, input_size=input_size)
    source = sources.get_source(benchmark.source, **benchmark.source_kwargs)
    datasets[benchmark.name] = evaluate_benchmark(predictor, benchmark, source, anchor=anchor,
                                                  sweep=sweep, limit=limit, progress=progress)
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
  lines.append("| dataset | anchor | images | skipped | failed |")
  lines.append("|---|---|---|---|---|")
  for n in names:
    d = datasets[n]
    lines.append(f"| {n} | {d.get('anchor')} | {d.get('images')} | {d.get('skipped')} | "
                 f"{len(d.get('failed', []))} |")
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
