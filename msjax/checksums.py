"""Checksums of checkpoint steps: what was saved, checked when it is read.

Once a save has committed, each process writes
`msjax_checksums.process_<i>.json` into the step directory: the CRC-32 of the
bytes of every array shard it saved and of each JSON item (msjax/checkpoint.py
saves and restores; this module writes and checks). A mismatch, an unreadable
array or non-finite parameters is a `CorruptCheckpoint`, one line naming the
step directory and the part.
"""

from __future__ import annotations

import json
import os
import re
import zlib
from typing import Any, Mapping

import jax
import numpy as np

FORMAT = 1


class CorruptCheckpoint(ValueError):
  """A checkpoint step whose files do not hold what was saved; the message is one
  line naming the step directory and the part (array or JSON item)."""


def _checksums_path(step_dir: str, process: int) -> str:
  return os.path.join(step_dir, f"msjax_checksums.process_{process}.json")


def _crc32(array: np.ndarray) -> int:
  array = np.ascontiguousarray(array)
  return zlib.crc32(array.reshape(-1).view(np.uint8)) if array.size else 0


def _index(index: tuple, shape: tuple) -> tuple[tuple[int, int], ...]:
  """A shard's index (slices) as ((start, stop), ...) over the array's shape."""
  return tuple(slice_.indices(dim)[:2] for slice_, dim in zip(index, shape))


def _local_shards(leaf) -> list[tuple[tuple, Any]]:
  """(index, data) of the shards this process holds, one per distinct index."""
  if isinstance(leaf, jax.Array):
    return [(_index(s.index, leaf.shape), s.data) for s in leaf.addressable_shards if s.replica_id == 0]
  array = np.asarray(leaf)
  return [(tuple((0, d) for d in array.shape), array)]


def array_checksums(tree: Any) -> dict:
  """{leaf path: dict(shape, dtype, shards=[dict(index, crc32)])} of this process's shards."""
  entries = {}
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    shape, dtype = tuple(np.shape(leaf)), str(leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype)
    shards = [dict(index=[list(i) for i in index], crc32=_crc32(np.asarray(data)))
              for index, data in _local_shards(leaf)]
    entries[jax.tree_util.keystr(path)] = dict(shape=list(shape), dtype=dtype, shards=shards)
  return entries


def _json_checksum(data: Any) -> int:
  return zlib.crc32(json.dumps(data, sort_keys=True).encode())


def checksums_of(arrays: Mapping[str, Any], json_items: Mapping[str, Any]) -> dict:
  """The checksum record of one save: array items (pytrees) and JSON items (plain data)."""
  return dict(format=FORMAT, process=jax.process_index(),
              arrays={name: array_checksums(tree) for name, tree in arrays.items()},
              json={name: _json_checksum(data) for name, data in json_items.items()})


def write_checksums(step_dir: str, record: dict) -> None:
  """Writes this process's checksum file into a committed step directory (atomically)."""
  path = _checksums_path(step_dir, record["process"])
  with open(path + ".tmp", "w") as f:
    json.dump(record, f)
  os.replace(path + ".tmp", path)


def read_checksums(step_dir: str) -> dict | None:
  """Every process's checksum files of a step merged, or None where there are none."""
  names = sorted(n for n in os.listdir(step_dir) if re.fullmatch(r"msjax_checksums\.process_\d+\.json", n))
  if not names:
    return None
  merged = dict(arrays={}, json={})
  for name in names:
    path = os.path.join(step_dir, name)
    try:
      with open(path) as f:
        record = json.load(f)
    except (OSError, ValueError) as e:
      raise CorruptCheckpoint(f"{path}: checksum file unreadable ({_first_line(e)})") from None
    for item, entries in record.get("arrays", {}).items():
      for key, entry in entries.items():
        known = merged["arrays"].setdefault(item, {}).setdefault(key, dict(entry, shards=[]))
        known["shards"] += entry["shards"]
    merged["json"].update(record.get("json", {}))
  return merged


def _first_line(error: BaseException) -> str:
  text = str(error).strip()
  return text.splitlines()[0] if text else type(error).__name__


def verify_arrays(step_dir: str, item: str, tree: Any, checksums: dict | None,
                  check_finite: bool) -> None:
  """Raises CorruptCheckpoint unless every array of a restored item matches its checksums
  (the shards this process can see) and, with `check_finite`, holds no NaN or inf."""
  entries = None if checksums is None else checksums["arrays"].get(item)
  if checksums is not None and entries is None:
    raise CorruptCheckpoint(f"{step_dir}: the checksum file lists no {item!r}")
  where = os.path.join(step_dir, item)
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    key = jax.tree_util.keystr(path)
    local = {index: data for index, data in _local_shards(leaf)}
    full = None
    if not isinstance(leaf, jax.Array) or leaf.is_fully_addressable:
      full = np.asarray(leaf)
    entry = None if entries is None else entries.get(key)
    if entries is not None and entry is None:
      raise CorruptCheckpoint(f"{where}: array {key} is not in the checksum file")
    if entry is not None and tuple(entry["shape"]) != tuple(np.shape(leaf)):
      raise CorruptCheckpoint(f"{where}: array {key} has shape {tuple(np.shape(leaf))}, "
                              f"{tuple(entry['shape'])} when saved")
    for shard in entry["shards"] if entry is not None else ():
      index = tuple(tuple(i) for i in shard["index"])
      if index in local:
        data = np.asarray(local[index])
      elif full is not None:
        data = full[tuple(slice(a, b) for a, b in index)]
      else:
        continue  # held by another process, which checks it
      if _crc32(data) != shard["crc32"]:
        raise CorruptCheckpoint(f"{where}: array {key} does not match the checksum written when it was "
                                "saved (a corrupt file)")
    if check_finite and jax.dtypes.issubdtype(full.dtype if full is not None else leaf.dtype, np.inexact):
      parts = [full] if full is not None else [np.asarray(d) for d in local.values()]
      if not all(np.isfinite(p).all() for p in parts):
        raise CorruptCheckpoint(f"{where}: array {key} holds NaN or inf values")


def verify_json(step_dir: str, item: str, data: Any, checksums: dict | None) -> None:
  if checksums is None or item not in checksums["json"]:
    return
  if _json_checksum(data) != checksums["json"][item]:
    raise CorruptCheckpoint(f"{os.path.join(step_dir, item)}: does not match the checksum written when it "
                            "was saved (a corrupt file)")


def read_error(step_dir: str, item: str, error: BaseException) -> CorruptCheckpoint:
  """A restore failure as one line: the item, the array when orbax's cause names it, the cause."""
  causes, e = [], error
  while e is not None and len(causes) < 10:
    causes.append(e)
    e = e.__cause__ or e.__context__
  text = " ".join(str(c) for c in causes)
  array = re.search(r'Error reading "([^"/]+)/', text)
  innermost = _first_line(causes[-1])
  what = f"array {array.group(1)}" if array else "unreadable"
  if array:
    what += " unreadable"
  return CorruptCheckpoint(f"{os.path.join(step_dir, item)}: {what} ({innermost[:300]})")


def agree_across_processes(message: str | None, step_dir: str) -> str | None:
  """Every process's verdict on a step, so all of them fall back (or fail) together."""
  if jax.process_count() == 1:
    return message
  from jax.experimental import multihost_utils
  bad = multihost_utils.process_allgather(np.int32(message is not None))
  if message is None and np.any(bad):
    return f"{step_dir}: another process found this step corrupt (see its log)"
  return message
