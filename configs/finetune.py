"""Fine-tuning a pretrained Metric-Solver for 70 epochs on NYU Depth v2, KITTI
(Eigen split) or both.

`datasets=nyu+kitti` (the default) is the paper's Table 2 setup: one model
fine-tuned jointly on both training splits, mixed by size (Sec. 4.2: "our
single model outperforms the baselines on both indoor and outdoor
datasets"); evaluate it on both with configs/eval.py:benchmark=nyu+kitti.
`datasets=nyu` or `datasets=kitti` fine-tune on one domain, as the first block
of each Table 2 sub-table does.

  python train.py --config configs/finetune.py:data=/my/data,init=runs/pretrain_vitl \
      --workdir runs/finetune
  python train.py --config configs/finetune.py:datasets=nyu,data=/my/data --workdir runs/finetune_nyu
  python train.py --config configs/finetune.py:runlocal --workdir /tmp/try   # 2 tiny steps on a CPU

Config argument (comma-separated key=value): `datasets` (nyu, kitti or
nyu+kitti), `data` the folder holding `nyu/` (BTS's `sync` layout for
training, the labeled .mat for validation) and `kitti/` (the raw root, with
`data_depth_annotated/` inside), `init` the pretrained run or checkpoint (all
its parameters are loaded), `encoder`, `runlocal` (configs/common.py).

Validation during training, at the anchor of the paper's protocol and its
depth cap: NYU's official test images (10 m) for `nyu`, KITTI's Eigen test
images (80 m) for `kitti`. The joint run validates on NYU, the harder domain
for scale, so its best checkpoint is chosen by NYU's abs_rel alone; eval.py
reports both.
"""

import ml_collections
from ml_collections.config_dict import placeholder

from configs import common
from msjax.models import model_config

EPOCHS = 70
TRAIN_IMAGES = {
    "nyu": 24_231,  # BTS nyudepthv2_train_files_with_gt.txt
    "kitti": 23_158,  # lines of BTS eigen_train_files_with_gt.txt that have ground truth
}
DATASETS = ("nyu", "kitti", "nyu+kitti")


def _splits(data):
  """Per dataset: (training source, validation block)."""
  nyu = f"{data}/nyu"
  kitti = dict(root=f"{data}/kitti", depth_root=f"{data}/kitti/data_depth_annotated")
  return {
      "nyu": (dict(name="nyu", kwargs=dict(root=nyu, split="train", layout="sync")),
              dict(source=dict(name="nyu", kwargs=dict(root=nyu, split="test", layout="mat")),
                   crop_size=(476, 630), max_depth=10.0, anchor=10.0)),
      "kitti": (dict(name="kitti", kwargs=dict(kitti, split="eigen_train")),
                dict(source=dict(name="kitti", kwargs=dict(kitti, split="eigen_test")),
                     crop_size=(364, 1204), max_depth=80.0, anchor=80.0)),
  }


def get_config(arg=None):
  arg = common.parse_arg(arg, datasets="nyu+kitti", data="data", init="runs/pretrain_vitl", encoder="vitl",
                         runlocal=False)
  if arg.datasets not in DATASETS:
    raise ValueError(f"configs/finetune.py: datasets={arg.datasets!r}, expected one of {DATASETS}")
  names = arg.datasets.split("+")
  splits = _splits(arg.data)
  images = sum(TRAIN_IMAGES[name] for name in names)
  config = common.trainer(ml_collections.ConfigDict(), total_steps=EPOCHS * images // 32, batch_size=32)
  config.init_from = arg.init
  # Unset: every parameter of init_from (encoder, heads and anchor table).
  config.init_params = placeholder(tuple)

  # bfloat16 compute (parameters, AdamW state and losses stay float32); attention that keeps
  # no [B, heads, N, N] logits, and no remat: docs/SCALING.md's measurements chose them
  # (on NVIDIA GPUs --config.model.attention=cudnn is the fused kernel).
  config.model = model_config("metric_solver", arg.encoder, dtype="bfloat16", attention="blocked",
                              remat_policy="none")
  config.loss = dict(weights=(1.0, 1.0, 0.05), truncated=False)
  config.data = common.data(common.mixture_by_size({name: TRAIN_IMAGES[name] for name in names},
                                                   {name: splits[name][0] for name in names}))
  config.optimizer = common.finetune_optimizer()
  config.eval = dict(splits[names[0]][1], num_images=64, batch_size=8, min_depth=1e-3,
                     best_metric="abs_rel", best_mode="min")
  return common.runlocal(config) if arg.runlocal else config
