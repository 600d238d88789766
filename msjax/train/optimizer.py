"""AdamW with a slower encoder, poly decay, clipping and optional accumulation.

The paper gives AdamW and one learning rate, 5e-6 (Sec. 4.1). Training the
randomly initialized parts (DPT heads, the anchor embedding table) 10x faster
than the pretrained encoder is msjax's choice, not the paper's: it follows
Depth Anything V2's metric fine-tuning (docs/METHOD.md, "Optimization"), and
`head_lr_multiplier=1` gives the paper's single rate. Parameters are told
apart by their top-level name: `pretrained` is the DINOv2 encoder, everything
else is "head".
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import optax

ENCODER_PARAMS = "pretrained"


def lr_schedule(base_lr: float, total_steps: int, warmup_steps: int = 0, power: float = 0.9,
                end_lr_fraction: float = 0.0) -> Callable:
  """Linear warmup from 0 to `base_lr`, then (1 - t)^power decay to `base_lr * end_lr_fraction`."""
  if total_steps < 1 or not 0 <= warmup_steps < total_steps:
    raise ValueError(f"lr schedule: need 0 <= warmup_steps ({warmup_steps}) < total_steps ({total_steps})")
  decay = optax.polynomial_schedule(init_value=base_lr, end_value=base_lr * end_lr_fraction, power=power,
                                    transition_steps=total_steps - warmup_steps)
  if not warmup_steps:
    return decay
  warmup = optax.linear_schedule(0.0, base_lr, warmup_steps)
  return optax.join_schedules([warmup, decay], [warmup_steps])


def param_groups(params: Any) -> Any:
  """'encoder' for every leaf under `pretrained`, 'head' for the rest (same tree as params)."""
  def group(path, _):
    top = path[0].key if hasattr(path[0], "key") else str(path[0])
    return "encoder" if top == ENCODER_PARAMS else "head"
  return jax.tree_util.tree_map_with_path(group, params)


def optimizer_steps(total_steps: int, accumulate_steps: int) -> int:
  """Number of real updates in a run of `total_steps` micro-steps."""
  return max(total_steps // max(accumulate_steps, 1), 1)


def make_optimizer(config, total_steps: int) -> tuple[optax.GradientTransformation, dict[str, Callable]]:
  """The optimizer and its lr schedules by group (functions of the update count).

  `config` keys: lr, head_lr_multiplier, weight_decay, b1, b2, warmup_steps,
  decay_power, end_lr_fraction, grad_clip_norm (0 = off), accumulate_steps.
  `total_steps` counts micro-steps; with accumulation the schedule runs over
  total_steps / accumulate_steps updates.
  """
  accumulate = int(config.get("accumulate_steps", 1))
  steps = optimizer_steps(total_steps, accumulate)
  warmup = int(config.get("warmup_steps", 0)) // max(accumulate, 1)
  schedules = {
      group: lr_schedule(config.lr * multiplier, steps, warmup, config.get("decay_power", 0.9),
                         config.get("end_lr_fraction", 0.0))
      for group, multiplier in (("encoder", 1.0), ("head", config.get("head_lr_multiplier", 10.0)))
  }

  def adamw(schedule):
    return optax.adamw(schedule, b1=config.get("b1", 0.9), b2=config.get("b2", 0.999),
                       weight_decay=config.get("weight_decay", 0.01))

  optimizer = optax.multi_transform({group: adamw(s) for group, s in schedules.items()}, param_groups)
  clip = config.get("grad_clip_norm", 0.0)
  if clip:
    optimizer = optax.chain(optax.clip_by_global_norm(clip), optimizer)
  if accumulate > 1:
    optimizer = optax.MultiSteps(optimizer, every_k_schedule=accumulate)
  return optimizer, schedules
