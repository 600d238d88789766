"""The paper's ablations (Table 4, Fig. 5) at scale: ViT-L on Virtual KITTI 2
and Hypersim (equal weights), the encoder from Depth Anything V2 and the rest
random, 40K steps; every variant the same but for its model and loss.

  python train.py --config configs/ablation.py:variant=fixed_anchor,data=/my/data,init=runs/dav2_vitl \
      --workdir runs/ablation_fixed_anchor

  full          Metric-Solver as pretrained: 8 anchors, near head with mask, far head
  fixed_anchor  "fix-anchor": a pool of one anchor, 20 m, so the representation
                no longer slides with the scene
  no_mask       "w/o mask head": truncated targets (near min(d, a) / a, far
                exp(-k max(d - a, 0)), both heads on every valid pixel), no mask
                loss, the depth fused by truncation, a * d_sn - ln(d_tf) / k
  one_head      a single DPT head, sigmoid * 80 m, exactly Depth Anything V2's
                metric model, trained with its SiLog loss

Config argument (comma-separated key=value): `variant` (default "full"),
`data` the folder holding `vkitti2/` and `hypersim/`, `init` a converted
Depth Anything V2 checkpoint (its encoder is loaded), `encoder` (default
"vitl"), `runlocal` (configs/common.py). configs/demo.py has the same four
variants as a toy on synthetic scenes.
"""

import ml_collections
from ml_collections.config_dict import placeholder

from configs import common
from msjax.models import model_config

VARIANTS = ("full", "fixed_anchor", "no_mask", "one_head")
FIXED_ANCHOR = 20.0
ONE_HEAD_MAX_DEPTH = 80.0


def _model_and_loss(variant, encoder):
  if variant == "one_head":
    return model_config("one_head", encoder, relative=False, max_depth=ONE_HEAD_MAX_DEPTH), dict()
  if variant == "fixed_anchor":
    return model_config("metric_solver", encoder, anchors=(FIXED_ANCHOR,)), dict(weights=(1.0, 1.0, 0.05),
                                                                                  truncated=False)
  model = model_config("metric_solver", encoder)
  if variant == "no_mask":
    model.truncated = True  # the checkpoint tells the Predictor to fuse by truncation
    return model, dict(weights=(1.0, 1.0, 0.0))
  return model, dict(weights=(1.0, 1.0, 0.05), truncated=False)


def get_config(arg=None):
  arg = common.parse_arg(arg, variant="full", data="data", init="runs/dav2_vitl", encoder="vitl",
                         runlocal=False)
  if arg.variant not in VARIANTS:
    raise ValueError(f"configs/ablation.py: variant={arg.variant!r}, expected one of {VARIANTS}")
  config = common.trainer(ml_collections.ConfigDict(), total_steps=40_000)
  config.init_from = arg.init
  config.init_params = ("pretrained",)

  config.model, config.loss = _model_and_loss(arg.variant, arg.encoder)
  vkitti2 = f"{arg.data}/vkitti2"
  config.data = common.data([
      dict(name="vkitti2", weight=0.5,
           kwargs=dict(root=vkitti2, split="train", scenes=common.VKITTI2_TRAIN_SCENES)),
      dict(name="hypersim", weight=0.5, kwargs=dict(root=f"{arg.data}/hypersim", split="train")),
  ])
  config.optimizer = common.finetune_optimizer()
  # Held out: Virtual KITTI 2's Scene20 (as configs/eval.py:benchmark=vkitti2), at the largest anchor.
  config.eval = dict(
      source=dict(name="vkitti2", kwargs=dict(root=vkitti2, split="val", scenes=common.VKITTI2_VAL_SCENES)),
      num_images=64, batch_size=8, crop_size=(364, 1204), min_depth=1e-3, max_depth=80.0,
      anchor=placeholder(float),
      best_metric="abs_rel", best_mode="min")
  return common.runlocal(config) if arg.runlocal else config
