"""The jitted train and validation steps over the ('data', 'fsdp') mesh.

A batch is a dict of global arrays, examples split over every device:
  image  uint8   [B, H, W, 3]   normalized inside the step
  depth  float32 [B, H, W]      metres, inf for sky
  valid  bool    [B, H, W]
  index  int     [B]            the example's global index in the run's stream

Everything random happens inside the step from `state.rng`, the step number
and the example index, so a run gives the same anchors and the same updates
whatever the device count.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from msjax import losses, parallel, representation, xla_options
from msjax.models.layers import normalize_images
from msjax.train.state import TrainState

BATCH_KEYS = ("image", "depth", "valid", "index")
AUTO = "auto"


def sample_anchor_indices(rng, step, example_index, num_anchors: int):
  """One anchor per example, uniform over the pool: int32 [B].

  key = fold_in(fold_in(rng, step), global example index): a function of the
  example alone, not of where it sits in the batch or which device holds it.
  """
  step_key = jax.random.fold_in(rng, step)
  draw = lambda i: jax.random.randint(jax.random.fold_in(step_key, i), (), 0, num_anchors)
  return jax.vmap(draw)(jnp.asarray(example_index, jnp.uint32)).astype(jnp.int32)


def is_truncated(model_config, loss_config) -> bool:
  """Whether the model is the `no_mask` ablation: model config `truncated=True`.

  It is a property of the model, not only of its loss: the Predictor reads it
  from the checkpoint's model config to fuse by truncation.
  """
  truncated = bool(model_config.get("truncated", False))
  if "truncated" in loss_config and bool(loss_config["truncated"]) != truncated:
    raise ValueError(f"loss.truncated={loss_config['truncated']} but model.truncated={truncated}: "
                     "set model.truncated (the no_mask ablation), so that checkpoints say how to fuse")
  return truncated


def make_loss_fn(model, model_config, loss_config) -> Callable:
  """loss_fn(params, batch, rng, step) -> (loss, metrics) for either model kind."""
  name = model_config["name"]
  if name == "metric_solver":
    anchors = np.asarray(tuple(model_config["anchors"]), np.float32)
    weights = tuple(loss_config.get("weights", losses.DEFAULT_WEIGHTS))
    truncated = is_truncated(model_config, loss_config)
    k = float(model_config.get("k", representation.DEFAULT_K))

    def loss_fn(params, batch, rng, step):
      anchor_idx = sample_anchor_indices(rng, step, batch["index"], len(anchors))
      outputs = model.apply({"params": params}, normalize_images(batch["image"]), anchor_idx)
      anchor = jnp.asarray(anchors)[anchor_idx]  # [B] metres
      return losses.metric_solver_loss(outputs, batch["depth"], batch["valid"], anchor,
                                       k=k, weights=weights, truncated=truncated)
    return loss_fn

  if name == "one_head":
    if model_config.get("relative", True):
      raise ValueError("training a one_head needs the metric variant: relative=False and max_depth")
    max_depth = float(model_config["max_depth"])
    kinds = {"silog": losses.one_head_loss, "l2": losses.one_head_l2_loss}
    kind = loss_config.get("kind", "silog")
    if kind not in kinds:
      raise ValueError(f"loss.kind={kind!r} for a one_head model: expected one of {sorted(kinds)}")
    one_head_loss = kinds[kind]

    def loss_fn(params, batch, rng, step):
      del rng, step  # one_head draws nothing
      depth = model.apply({"params": params}, normalize_images(batch["image"]))["depth"]
      return one_head_loss(depth, batch["depth"], batch["valid"], max_depth=max_depth)
    return loss_fn
  raise ValueError(f"model config name {name!r}: expected 'metric_solver' or 'one_head'")


def train_step_fn(loss_fn: Callable, optimizer: optax.GradientTransformation) -> Callable:
  """The unjitted step: (state, batch) -> (state, metrics)."""

  def train_step(state: TrainState, batch: dict):
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, metrics), grads = grad_fn(state.params, batch, state.rng, state.step)
    grad_norm = optax.tree.norm(grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    # A divergent learning rate shows as a finite gradient with a non-finite update.
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(optax.tree.norm(updates))
    params = optax.apply_updates(state.params, updates)
    # A non-finite step leaves params and optimizer state exactly as they were.
    keep_if_bad = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
    consecutive_bad = jnp.where(finite, 0, state.consecutive_bad + 1)
    new_state = state.replace(
        params=keep_if_bad(params, state.params),
        opt_state=keep_if_bad(opt_state, state.opt_state),
        step=state.step + 1,
        bad_steps=state.bad_steps + (~finite).astype(jnp.int32),
        consecutive_bad=consecutive_bad,
    )
    metrics = dict(metrics, grad_norm=grad_norm, finite=finite, bad_steps=new_state.bad_steps,
                   consecutive_bad=consecutive_bad)
    return new_state, metrics

  return train_step


def jit_train_step(train_step: Callable, mesh, state_shardings: TrainState) -> Callable:
  """One jit over the mesh: explicit shardings, the incoming state donated."""
  return jax.jit(
      train_step,
      in_shardings=(state_shardings, parallel.batch_sharding(mesh)),
      out_shardings=(state_shardings, parallel.replicated(mesh)),
      donate_argnums=(0,),
      compiler_options=xla_options.compiler_options(xla_options.mesh_platform(mesh)),
  )


def eval_anchor(model_config, loss_config, anchor: float | str | None = None) -> float | str:
  """The anchor a Metric-Solver is validated at: 'auto' or metres of a pool entry.

  None means what eval.py and the Predictor do by default: 'auto' (no scene
  prior), or the largest anchor for a `truncated` (no_mask) model, which has no
  mask to choose by.
  """
  pool = tuple(float(a) for a in model_config["anchors"])
  truncated = is_truncated(model_config, loss_config)
  if anchor is None:
    return max(pool) if truncated else AUTO
  if isinstance(anchor, str) and anchor == AUTO:
    if truncated:
      raise ValueError("eval anchor 'auto' needs the near mask; this no_mask (truncated) model has none: "
                       "set eval.anchor to metres of a pool anchor")
    return AUTO
  try:
    anchor = float(anchor)
  except (TypeError, ValueError):
    raise ValueError(f"eval anchor {anchor!r}: expected 'auto', metres of a pool anchor, or None") from None
  if anchor not in pool:
    raise ValueError(f"eval anchor {anchor:g} m is not in the model's pool {pool}")
  return anchor


def make_eval_step(model, model_config, loss_config, mesh, params_shardings,
                   anchor: float | str | None = None, hard_fusion: bool = True) -> Callable:
  """eval_step(params, images uint8 [B, H, W, 3]) -> metres [B, H, W], jitted over the mesh.

  Metric-Solver fuses as msjax.inference.Predictor and eval.py do, so that a
  validation number is the number eval.py would report on the same images
  (docs/METHOD.md, "Fusion" and "The auto rule"): `anchor` is resolved by
  `eval_anchor` (default 'auto': `representation.fuse_auto` over every pool
  anchor); a fixed anchor fuses hard by default (`hard_fusion=False`: soft,
  m * near + (1 - m) * far); a `truncated` (no_mask) model fuses by
  truncation. one_head predicts metres.
  """
  name = model_config["name"]
  if name == "metric_solver":
    pool = tuple(float(a) for a in model_config["anchors"])
    anchor = eval_anchor(model_config, loss_config, anchor)
    k = float(model_config.get("k", representation.DEFAULT_K))
    eps = float(model_config.get("eps", representation.DEFAULT_EPS))
    truncated = is_truncated(model_config, loss_config)

    def predict(params, images):
      x = normalize_images(images)
      if anchor == AUTO:
        out = model.apply({"params": params}, x, method="auto_heads")  # near, mask_logit [B, A, H, W]
        return representation.fuse_auto(jnp.moveaxis(out["near"], 1, 0),
                                        jax.nn.sigmoid(jnp.moveaxis(out["mask_logit"], 1, 0)), out["far"],
                                        pool, k, eps)
      idx = jnp.full((images.shape[0],), pool.index(anchor), jnp.int32)
      out = model.apply({"params": params}, x, idx)
      if truncated:
        return representation.fuse_truncated(out["near"], out["far"], anchor, k, eps)
      return representation.fuse(out["near"], out["far"], jax.nn.sigmoid(out["mask_logit"]), anchor, k, eps,
                                 hard=hard_fusion)
  else:
    def predict(params, images):
      return model.apply({"params": params}, normalize_images(images))["depth"]

  return jax.jit(predict, in_shardings=(params_shardings, parallel.batch_sharding(mesh)),
                 out_shardings=parallel.replicated(mesh),
                 compiler_options=xla_options.compiler_options(xla_options.mesh_platform(mesh)))
