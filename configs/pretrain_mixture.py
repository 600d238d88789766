"""The paper's pretraining mixture: seven datasets (supplement, "Datasets for training").

`sources(data_dir)` is in the form `msjax.data.pipeline` reads: per dataset
the registered source `name`, its `kwargs` (root folder, split, and any other
reader argument) and a `weight`. The weight is the paper's pair count over the
total, so a sample comes from a dataset in proportion to its size, as pooling
all pairs would; `pairs` keeps the count. configs/pretrain_vitl.py trains on
it. The roots sit under one data folder; a different folder per dataset is an
edit of `ROOTS` below.

`get_config(data_dir)` (`configs/pretrain_mixture.py:/my/data`, default
"data") returns the mixture alone, as `config.data.sources`, for inspection.
"""

import ml_collections

from configs import common

# Pairs per dataset as the paper's supplement lists them.
PAIRS = {
    "eth3d": 454,
    "dsec": 63931,
    "vkitti2": 20000,
    "mvs_synth": 12000,
    "hypersim": 142350,
    "diml": 70030,
    "cityscapes": 174998,
}

# Folder under the data directory, and reader arguments, per dataset.
ROOTS = {
    "eth3d": ("eth3d", dict(split="train")),
    "dsec": ("dsec", dict(split="train")),
    # Scene20 is held out: configs/eval.py:benchmark=vkitti2 evaluates on it.
    "vkitti2": ("vkitti2", dict(split="train", scenes=common.VKITTI2_TRAIN_SCENES)),
    "mvs_synth": ("mvs_synth", dict(split="train", resolution="1080")),
    "hypersim": ("hypersim", dict(split="train")),
    "diml": ("diml", dict(split="train")),
    "cityscapes": ("cityscapes", dict(split=("train", "val", "test", "train_extra"))),
}


def sources(data_dir="data"):
  """The seven training sources under `data_dir`, weighted by their pair counts."""
  total = sum(PAIRS.values())
  return [dict(name=name, weight=PAIRS[name] / total, pairs=PAIRS[name],
               kwargs=dict(root=f"{data_dir}/{folder}", **kwargs))
          for name, (folder, kwargs) in ROOTS.items()]


def get_config(data_dir=None):
  data_dir = data_dir or "data"
  config = ml_collections.ConfigDict()
  config.data_dir = data_dir
  config.data = ml_collections.ConfigDict()
  config.data.sources = sources(data_dir)
  return config
