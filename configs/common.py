"""What the training configs share: the config argument, the trainer's fields,
the fine-tuning optimizer, the data block and the `runlocal` mode.

A config imports it as `from configs import common` (configs are a package of
the repository: train.py and eval.py sit beside it, so its root is on
`sys.path` when they run). Code under msjax/ never imports a config.
"""

import ml_collections
from ml_collections.config_dict import placeholder

# Virtual KITTI 2 has no official split: msjax holds Scene20 out for validation
# (configs/eval.py:benchmark=vkitti2) and trains on the other four.
VKITTI2_TRAIN_SCENES = ("Scene01", "Scene02", "Scene06", "Scene18")
VKITTI2_VAL_SCENES = ("Scene20",)

_TRUE = ("1", "true", "yes", "")
_FALSE = ("0", "false", "no")


def parse_arg(arg, **defaults):
  """The config argument `key=value,key=value` over `defaults`, as a ConfigDict.

  Each value takes the type of its default; a bare key sets a boolean to True
  (`configs/pretrain_vitl.py:runlocal`). An unknown key or a malformed value
  raises a one-line ValueError naming it.
  """
  values = dict(defaults)
  for item in filter(None, (arg or "").split(",")):
    key, has_value, value = item.partition("=")
    if key not in defaults:
      raise ValueError(f"config argument {key!r}: expected one of {sorted(defaults)}")
    default = defaults[key]
    if isinstance(default, bool):
      if value.lower() not in _TRUE + _FALSE:
        raise ValueError(f"config argument {key}={value!r}: expected true or false")
      values[key] = value.lower() in _TRUE
    elif not has_value:
      raise ValueError(f"config argument {key!r}: expected {key}=VALUE")
    elif isinstance(default, int):
      try:
        values[key] = int(value)
      except ValueError:
        raise ValueError(f"config argument {key}={value!r}: expected an integer") from None
    else:
      values[key] = value
  return ml_collections.ConfigDict(values)


def trainer(config, *, total_steps, batch_size=32, every=2_000):
  """The run's bookkeeping fields on `config`: steps, batch, logging, checkpoints."""
  config.seed = 0
  config.total_steps = total_steps
  config.batch_size = batch_size
  config.log_every = 50
  config.checkpoint_every = every
  config.eval_every = every
  config.keep = 3
  config.max_consecutive_bad_steps = 20
  config.async_checkpoints = True
  config.mesh = dict(data=-1, fsdp=1, min_size_to_shard=2 ** 18)
  return config


def finetune_optimizer():
  """AdamW at the paper's 5e-6, poly decay 0.9, no warm-up.

  The heads and the anchor table take 10x the encoder's rate: msjax's choice,
  not the paper's (it gives one rate). Depth Anything V2's metric fine-tuning
  trains its decoder at 10x the encoder's rate, and msjax does the same.
  """
  return dict(lr=5e-6, head_lr_multiplier=10.0, weight_decay=0.01, b1=0.9, b2=0.999, warmup_steps=0,
              decay_power=0.9, end_lr_fraction=0.0, grad_clip_norm=0.0, accumulate_steps=1)


def data(sources, crop_size=(518, 518)):
  """The training data block: a weighted mixture of `sources`, read by 8 grain workers."""
  return dict(sources=list(sources), crop_size=crop_size, worker_count=8, prefetch=2)


def mixture_by_size(sizes, sources):
  """`sources` (name -> dict(name, kwargs)) weighted by `sizes` (name -> image count)."""
  total = sum(sizes.values())
  return [dict(source, weight=sizes[name] / total) for name, source in sources.items()]


def runlocal(config):
  """`config` turned into a run a laptop CPU finishes in a minute or two (big_vision's `runlocal`).

  The same model kind, anchor pool, loss and optimizer on a tiny encoder;
  2 steps of batch 2 on synthetic scenes, a checkpoint and a validation at
  step 2, no initial checkpoint. It exercises everything of a pod config but
  its data readers and sizes.
  """
  from msjax.models import tiny_config  # configs may import msjax; msjax never imports configs

  model = config.model
  kept = {key: model[key] for key in ("anchors", "k", "eps", "relative", "max_depth") if key in model}
  tiny = tiny_config(model.name, **kept)
  for key in ("truncated",):
    if key in model:
      tiny[key] = model[key]
  config.model = tiny
  config.total_steps = 2
  config.batch_size = 2
  config.log_every = 1
  config.checkpoint_every = 2
  config.eval_every = 2
  config.keep = 1
  config.async_checkpoints = False
  config.init_from = placeholder(str)
  config.init_params = placeholder(tuple)
  config.mesh = dict(data=-1, fsdp=1, min_size_to_shard=2 ** 18)
  scenes = dict(split="train", size=(42, 56), num_samples=8, scene="mixed")
  config.data = dict(sources=[dict(name="synthetic", weight=1.0, kwargs=scenes)], crop_size=(28, 28),
                     worker_count=0, prefetch=2)
  config.eval.source = dict(name="synthetic", kwargs=dict(split="val", size=(42, 56), num_samples=2,
                                                          scene="mixed"))
  config.eval.num_images = 2
  config.eval.batch_size = 2
  config.eval.crop_size = (28, 28)
  return config
