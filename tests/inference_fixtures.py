"""Tiny random-weight models and checkpoints for the inference, predict and eval tests.

Parameters are drawn in NumPy from the shapes `models.param_shapes` gives, which
is far cheaper than compiling `model.init`; every weight is non-zero (the
anchor projections too), so different anchors give different outputs.
"""

import jax
import numpy as np

from msjax import checkpoint
from msjax import models

ANCHORS = (2.0, 10.0, 80.0)
INPUT_SIZE = 56


def tiny_model_config(name="metric_solver"):
  if name == "metric_solver":
    return models.tiny_config(name, anchors=ANCHORS)
  return models.tiny_config(name, relative=False, max_depth=20.0)


def random_params(model_config, seed=0):
  """A params tree for `model_config`: kernels ~ N(0, 1/fan_in), norms at 1, the rest N(0, 0.1^2)."""
  shapes = models.param_shapes(model_config)
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = path[-1].key
    if name == "kernel":
      fan_in = int(np.prod(leaf.shape[:-1]))
      return (rng.normal(size=leaf.shape) / np.sqrt(fan_in)).astype(np.float32)
    if name in ("scale", "gamma"):
      return np.ones(leaf.shape, np.float32)
    if name == "embedding":
      return rng.normal(size=leaf.shape).astype(np.float32)
    return (0.1 * rng.normal(size=leaf.shape)).astype(np.float32)

  return jax.tree_util.tree_map_with_path(draw, shapes)


def save_tiny_checkpoint(directory, name="metric_solver", seed=0):
  """Writes a tiny random model with `checkpoint.save_model`; returns (params, model_config)."""
  model_config = tiny_model_config(name)
  params = random_params(model_config, seed)
  checkpoint.save_model(str(directory), params, model_config)
  return params, model_config


def read_ply(path):
  """A minimal binary little-endian PLY reader written from the format's spec: the vertices."""
  data = open(path, "rb").read()
  header, body = data.split(b"end_header\n", 1)
  lines = header.decode("ascii").splitlines()
  assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
  count = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
  types = {"float": "<f4", "uchar": "u1"}
  fields = [(line.split()[2], types[line.split()[1]]) for line in lines if line.startswith("property")]
  return np.frombuffer(body, dtype=fields, count=count)
