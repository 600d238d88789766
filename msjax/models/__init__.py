"""Models: the DINOv2 encoder, DPT heads, Metric-Solver and the one_head baseline.

`build_model(model_config)` turns a config (see `variants.py`) into a Flax module;
`tiny_config(name)` is a small config for tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from msjax import xla_options
from msjax.models.dpt import HIDDEN_FEATURES
from msjax.models.layers import normalize_images
from msjax.models.matmul import MATMUL_DTYPES
from msjax.models.metric_solver import MetricSolver
from msjax.models.one_head import OneHead
from msjax.models.variants import ANCHORS, ENCODERS, HEADS, encoder_spec, model_config, tiny_config

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

__all__ = ["ANCHORS", "ENCODERS", "HEADS", "MetricSolver", "OneHead", "build_model",
           "count_params", "init_params", "model_config", "normalize_images", "param_shapes", "tiny_config",
           "DTYPES"]


def build_model(model_config):
  """A `MetricSolver` or `OneHead` module for a model config (dict or ConfigDict)."""
  config = dict(model_config)
  name = config.get("name")
  dtype = config.get("dtype", "float32")
  if dtype not in DTYPES:
    raise ValueError(f"model config dtype {dtype!r}: expected one of {tuple(DTYPES)}")
  matmul_dtype = config.get("matmul_dtype") or "float32"  # absent from older checkpoints
  if matmul_dtype not in MATMUL_DTYPES:
    raise ValueError(f"model config matmul_dtype {matmul_dtype!r}: expected one of "
                     f"{tuple(MATMUL_DTYPES)}")
  common = dict(
      encoder=encoder_spec(config["encoder"]),
      head_features=int(config["head_features"]),
      head_out_channels=tuple(int(c) for c in config["head_out_channels"]),
      head_hidden_features=int(config.get("head_hidden_features") or HIDDEN_FEATURES),
      interpolate_offset=float(config.get("interpolate_offset", 0.1)),
      dtype=DTYPES[dtype],
      remat=bool(config.get("remat", False)),
      matmul_dtype=MATMUL_DTYPES[matmul_dtype],
  )
  if name == "metric_solver":
    anchors = tuple(float(a) for a in config["anchors"])
    return MetricSolver(anchors=anchors, anchor_dim=config.get("anchor_dim"), **common)
  if name == "one_head":
    relative = bool(config.get("relative", True))
    max_depth = config.get("max_depth")
    if not relative and not max_depth:
      raise ValueError("model config: a metric one_head (relative=False) needs max_depth")
    return OneHead(relative=relative, max_depth=None if relative else float(max_depth),
                   **common)
  raise ValueError(f"model config name {name!r}: expected 'metric_solver' or 'one_head'")


def _init_args(model_config, image_size):
  images = jnp.zeros((1, *image_size, 3), jnp.float32)
  return (images, jnp.zeros((1,), jnp.int32)) if model_config["name"] == "metric_solver" else (images,)


def param_shapes(model_config):
  """The `params` tree of a config as ShapeDtypeStructs: traced, nothing computed."""
  model = build_model(model_config)
  return jax.eval_shape(model.init, jax.random.key(0), *_init_args(model_config, (14, 14)))["params"]


def init_params(model_config, rng, image_size=(14, 14)):
  """The freshly initialized `params` of a config, from one jitted `model.init`.

  On CPU it is compiled without LLVM optimizations: Flax draws every parameter
  with its own random kernels (a threefry fold-in, the bits, the inverse-erf
  of a truncated normal), ~1600 fused kernels even for the tiny test model,
  and optimizing them was most of the compile time of a program that runs
  once. The values agree with an optimized build's to float32 rounding, not
  bit for bit (LLVM contracts multiply-adds differently).
  """
  args = _init_args(model_config, image_size)
  init = jax.jit(build_model(model_config).init).lower(rng, *args)
  return init.compile(compiler_options=xla_options.fast_compile_options())(rng, *args)["params"]


def count_params(model_config) -> int:
  return sum(int(np.prod(s.shape)) for s in jax.tree_util.tree_leaves(param_shapes(model_config)))
