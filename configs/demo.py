"""Demo: a tiny ViT with both Metric-Solver heads, trained from scratch on
procedural synthetic scenes. Minutes on 2 CPU cores (`make demo`).

  python train.py --config configs/demo.py --workdir runs/demo
  python -m msjax.demo --config configs/demo.py --workdir runs/demo

The config argument is a variant, the paper's ablations (Table 4, Fig. 5) at
the same data, seed, steps and batch:

  full          (default) Metric-Solver: 8 anchors, near head with mask, far head
  full_film     the same, the anchor conditioning multiplicative (FiLM) instead of additive
  fixed_anchor  a pool of one anchor, 20 m (as configs/ablation.py:variant=fixed_anchor)
  no_mask       truncated targets, no mask loss, fusion by truncation at the anchor
  one_head      one DPT head, sigmoid * 80 m (Depth Anything V2 metric), SiLog loss
  one_head_l2   the same head under Metric-Solver's L2 loss (on depth / 80 m)

or `key=value,...` with `variant`, `init`, `seed` and `steps`. `init` (a
workdir or model directory holding a one_head model) makes the run a
fine-tune, the paper's protocol: every Metric-Solver variant takes the
encoder of that model and fresh heads (Sec. 4.1), a one_head variant the whole
model; `steps` (default FINETUNE_STEPS) and the optimizer are the fine-tune's.
bench/ablations.py trains the one_head model once, then every variant from it:

  python train.py --config configs/demo.py:one_head --workdir runs/ablations/pretrained
  python train.py --config configs/demo.py:variant=fixed_anchor,init=runs/ablations/pretrained,seed=1 \
      --workdir runs/ablations/fixed_anchor_seed1

configs/ablation.py has the paper's own ablation runs (ViT-L on vKITTI2 and
Hypersim); these are their toy twins.
"""

import ml_collections
from ml_collections.config_dict import placeholder

from configs import common
from msjax.models import ANCHORS, model_config

FIXED_ANCHOR = 20.0
ONE_HEAD_MAX_DEPTH = 80.0
# Steps of a fine-tune from the pretrained one_head model (bench/ablations.py).
FINETUNE_STEPS = 500
VARIANTS = ("full", "full_film", "fixed_anchor", "no_mask", "one_head", "one_head_l2")
ENCODER = dict(width=96, depth=6, heads=3, mlp_ratio=4.0, ffn="mlp", taps=(1, 2, 4, 5))
HEAD = dict(head_features=32, head_out_channels=(24, 48, 96, 96))
HEAD_HIDDEN_FEATURES = 8
# Square scenes rendered at the network's input size: training sees whole scenes
# (flipped and colour-jittered), and the Predictor feeds test scenes as they are.
CROP = 84
SCENE_SIZE = (CROP, CROP)
INDOOR_FRACTION = 0.7
# One camera, as a real data set has (NYU, KITTI): with a field of view drawn
# from 45-90 degrees, a scene's scale was hidden behind the unknown focal length.
FOV = (60.0, 60.0)


def _model(variant):
  if variant.startswith("one_head"):
    config = model_config("one_head", dict(ENCODER), relative=False, max_depth=ONE_HEAD_MAX_DEPTH, **HEAD)
  else:
    anchors = (FIXED_ANCHOR,) if variant == "fixed_anchor" else ANCHORS  # the paper's pool
    config = model_config("metric_solver", dict(ENCODER), anchors=anchors, **HEAD)
    config.truncated = variant == "no_mask"
    config.anchor_conditioning = "film" if variant == "full_film" else "add"
  # 8 hidden features instead of DAv2's 32 in the heads' last layer: it runs at the full 84 px.
  config.head_hidden_features = HEAD_HIDDEN_FEATURES
  config.input_size = CROP
  return config


def _loss(variant):
  if variant.startswith("one_head"):
    return dict(kind="l2" if variant == "one_head_l2" else "silog")
  if variant == "no_mask":
    return dict(weights=(1.0, 1.0, 0.0), truncated=True)
  return dict(weights=(1.0, 1.0, 0.05), truncated=False)


def _parse(arg):
  """A bare variant name (`configs/demo.py:no_mask`) or `key=value,...`."""
  if arg and "=" not in arg:
    arg = f"variant={arg}"
  arg = common.parse_arg(arg, variant="full", init="", seed=0, steps=FINETUNE_STEPS)
  if arg.variant not in VARIANTS:
    raise ValueError(f"configs/demo.py: variant {arg.variant!r}, expected one of {VARIANTS}")
  return arg


def get_config(arg=None):
  arg = _parse(arg)
  variant = arg.variant
  config = ml_collections.ConfigDict()
  config.seed = arg.seed
  # Sized so that `make demo` stays well within 15 minutes on 2 cores with its set-up
  # (docs/BENCHMARKS.md). Short sweeps at equal steps found lr 1e-3, batch 4 (twice the
  # steps) and a 2x wider, deeper encoder no better.
  config.total_steps = 2200
  config.batch_size = 8
  config.log_every = 25
  config.checkpoint_every = 400
  config.eval_every = 400
  config.keep = 2
  config.max_consecutive_bad_steps = 20
  config.async_checkpoints = True
  config.init_from = placeholder(str)  # a model directory or workdir to start from
  config.init_params = placeholder(tuple)  # its top-level parameter names to take; unset: all

  config.mesh = dict(data=-1, fsdp=1, min_size_to_shard=2 ** 18)
  config.model = _model(variant)
  config.loss = _loss(variant)

  # Indoor rooms are the harder half (their scale is read from small cues: tiles,
  # a door, furniture), so they get 70% of the samples. Rendered once, then cached.
  def scenes(scene, count):
    return dict(split="train", size=SCENE_SIZE, num_samples=count, scene=scene, fov=FOV, cache=True)
  config.data = dict(sources=[dict(name="synthetic", weight=INDOOR_FRACTION, kwargs=scenes("indoor", 2800)),
                              dict(name="synthetic", weight=1 - INDOOR_FRACTION, kwargs=scenes("outdoor", 1200))],
                     crop_size=(CROP, CROP), worker_count=0, prefetch=2)

  # From scratch, so much faster than the paper's fine-tuning rate.
  config.optimizer = dict(lr=5e-4, head_lr_multiplier=2.0, weight_decay=0.01, b1=0.9, b2=0.999,
                          warmup_steps=50, decay_power=0.9, end_lr_fraction=0.0, grad_clip_norm=1.0,
                          accumulate_steps=1)

  config.eval = dict(
      source=dict(name="synthetic", kwargs=dict(split="val", size=SCENE_SIZE, num_samples=16, scene="mixed",
                                               fov=FOV)),
      num_images=16, batch_size=8, crop_size=(CROP, CROP), min_depth=1e-3, max_depth=placeholder(float),
      anchor=placeholder(float),
      best_metric="abs_rel", best_mode="min")

  # msjax.demo and bench/ablations.py: held-out scenes of the synthetic test split.
  config.demo = dict(test_size=SCENE_SIZE, test_scenes=24, seed=0, pictures=3, fov=FOV)
  return _finetune(config, variant, arg) if arg.init else config


def _finetune(config, variant, arg):
  """The fine-tune from a pretrained one_head model: its encoder for a Metric-Solver
  variant (the heads stay random, as the paper's DPT heads), all of it for a
  one_head variant. One checkpoint and one validation, at the end."""
  config.init_from = arg.init
  config.init_params = None if variant.startswith("one_head") else ("pretrained",)
  config.total_steps = arg.steps
  config.checkpoint_every = config.eval_every = arg.steps
  config.keep = 1
  # A pretrained encoder takes a fifth of the from-scratch rate; the heads take 10x
  # the encoder's (the ratio of configs/common.py's fine-tuning optimizer).
  config.optimizer.lr = 1e-4
  config.optimizer.head_lr_multiplier = 10.0
  config.optimizer.warmup_steps = 20
  return config
