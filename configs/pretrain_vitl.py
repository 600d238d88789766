"""Pretraining as in the paper: ViT-L initialized from Depth Anything V2, the
seven training datasets mixed by size (configs/pretrain_mixture.py), 518x518
crops, AdamW lr 5e-6, weight decay 0.01, poly decay 0.9, 205K steps. The heads
and the anchor table train at 10x the encoder's rate: msjax's choice (the
paper gives one rate; Depth Anything V2's metric fine-tuning trains its
decoder at 10x).

  msjax convert --from dav2 depth_anything_v2_vitl.pth --into metric_solver --out runs/dav2_vitl
  python train.py --config configs/pretrain_vitl.py:data=/my/data,init=runs/dav2_vitl \
      --workdir runs/pretrain_vitl [--config.batch_size=64 --config.mesh.fsdp=8 ...]
  python train.py --config configs/pretrain_vitl.py:runlocal --workdir /tmp/try   # 2 tiny steps on a CPU

Config argument (comma-separated key=value): `data` the folder holding one
folder per dataset (default "data"), `init` the converted Depth Anything V2
checkpoint (default "runs/dav2_vitl"), `encoder` (default "vitl"), `runlocal`
(a tiny encoder, 2 steps on synthetic scenes: configs/common.py).
"""

import ml_collections
from ml_collections.config_dict import placeholder

from configs import common
from configs import pretrain_mixture
from msjax.models import model_config


def get_config(arg=None):
  arg = common.parse_arg(arg, data="data", init="runs/dav2_vitl", encoder="vitl", runlocal=False)
  config = common.trainer(ml_collections.ConfigDict(), total_steps=205_000, every=5_000)
  config.batch_size = 32  # global: 4 per GPU on the paper's 8 H100s
  config.init_from = arg.init
  config.init_params = ("pretrained",)  # the encoder; heads and anchors start random, as in the paper

  # bfloat16 compute (parameters, AdamW state and losses stay float32); attention that keeps
  # no [B, heads, N, N] logits, and no remat: docs/SCALING.md's measurements chose them
  # (on NVIDIA GPUs --config.model.attention=cudnn is the fused kernel).
  config.model = model_config("metric_solver", arg.encoder, dtype="bfloat16", attention="blocked",
                              remat_policy="none")
  config.loss = dict(weights=(1.0, 1.0, 0.05), truncated=False)
  config.data = common.data(pretrain_mixture.sources(arg.data))
  config.optimizer = common.finetune_optimizer()

  # Held out: Hypersim's val split, by eval.py's default anchor rule (anchor unset: auto; docs/METHOD.md).
  config.eval = dict(
      source=dict(name="hypersim", kwargs=dict(root=f"{arg.data}/hypersim", split="val")),
      num_images=64, batch_size=8, crop_size=(518, 518), min_depth=1e-3, max_depth=placeholder(float),
      anchor=placeholder(float),
      best_metric="abs_rel", best_mode="min")
  return common.runlocal(config) if arg.runlocal else config
