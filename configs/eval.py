"""Evaluation configs: one table of the benchmarks eval.py knows.

  python eval.py --config configs/eval.py:benchmark=nyu,data=/my/data --checkpoint DIR --workdir OUT
  python eval.py --config configs/eval.py:benchmark=nyu+kitti,data=/my/data --checkpoint DIR --workdir OUT
  python eval.py --config configs/eval.py:benchmark=synthetic --checkpoint DIR --workdir OUT --anchors sweep

Config argument (comma-separated key=value): `benchmark`, one name of
`BENCHMARKS` below or several joined by `+` (default "synthetic"), and `data`,
the folder holding one folder per dataset (default "data"). One benchmark is
returned at top level (`--config.root=...`, `--config.anchor=...` override
its fields); several as `config.benchmarks`. Each entry names a source reader
(`source`, `root`, `split`, `source_kwargs`) and a protocol of
`msjax/evaluate/protocols.py`; any field of `protocols.Protocol` (anchor,
max_depth, flip_tta, ...) set beside them overrides the protocol.

  nyu             NYU Depth v2, the official 654 test images of the labeled .mat
  kitti           KITTI, Eigen test split (652 images with ground truth)
  ibims           iBims-1 (the ibims1_core_raw copy)
  diode_indoor    DIODE validation, indoor scans
  diode_outdoor   DIODE validation, outdoor scans
  hypersim        Hypersim, the official validation split (metadata_images_split_scene_v1.csv)
  synthia         SYNTHIA-SEQS (the variant the paper used is not stated; msjax/data/sources/synthia.py)
  vkitti2         Virtual KITTI 2's Scene20, every variation: vKITTI2 has no official
                  split, so msjax holds Scene20 out of every training config
  synthetic       the embedded data, no download: procedural indoor rooms and outdoor
                  streets (the synthetic source's test split, never trained on) and the
                  real Middlebury motorcycle image that scikit-image ships
"""

import ml_collections

from configs import common


def _dataset(source, split, protocol=None, **source_kwargs):
  def entry(data):
    return dict(protocol=protocol or source, source=source, root=f"{data}/{source}", split=split,
                source_kwargs={key: value(data) if callable(value) else value
                               for key, value in source_kwargs.items()})
  return entry


def _synthetic(scene):
  return dict(protocol=f"synthetic_{scene}", source="synthetic", split="test",
              source_kwargs=dict(scene=scene, size=(240, 320), num_samples=100))


BENCHMARKS = {
    "nyu": [_dataset("nyu", "test", layout="mat")],
    "kitti": [_dataset("kitti", "eigen_test", depth_root=lambda data: f"{data}/kitti/data_depth_annotated")],
    "ibims": [_dataset("ibims", "test")],
    "diode_indoor": [_dataset("diode", "val", protocol="diode_indoor", scene="indoors")],
    "diode_outdoor": [_dataset("diode", "val", protocol="diode_outdoor", scene="outdoor")],
    "hypersim": [_dataset("hypersim", "val")],
    "synthia": [_dataset("synthia", "test", variant="seqs")],
    "vkitti2": [_dataset("vkitti2", "val", scenes=common.VKITTI2_VAL_SCENES)],
    "synthetic": [lambda data: _synthetic("indoor"), lambda data: _synthetic("outdoor"),
                  lambda data: dict(protocol="middlebury", source="middlebury")],
}


def get_config(arg=None):
  arg = common.parse_arg(arg, benchmark="synthetic", data="data")
  names = arg.benchmark.split("+")
  unknown = [name for name in names if name not in BENCHMARKS]
  if unknown:
    raise ValueError(f"configs/eval.py: benchmark {unknown[0]!r}, expected one of {sorted(BENCHMARKS)}")
  entries = [ml_collections.ConfigDict(entry(arg.data)) for name in names for entry in BENCHMARKS[name]]
  if len(entries) == 1:
    return entries[0]
  config = ml_collections.ConfigDict()
  config.benchmarks = entries
  return config
