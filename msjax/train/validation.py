"""Periodic validation during training: a fixed held-out set, per-image depth metrics.

The images are read once, resized to cover `crop_size` and centre-cropped
(the deterministic twin of the training transform), so the numbers of one run
are comparable from step to step. Metric-Solver's depth is fused as eval.py
and the Predictor fuse it (step.make_eval_step, docs/METHOD.md): the `auto`
anchor rule unless `anchor` is set, hard fusion unless `hard_fusion` is
False, so the best checkpoint is picked by the number eval.py reports. The
images are centre crops without flip TTA: a progress signal on held-out
images, not a benchmark protocol (that is `eval.py`).
"""

from __future__ import annotations

import jax
import numpy as np

from msjax.data import pipeline, transforms
from msjax.data.sources import get_source
from msjax.evaluate.metrics import METRIC_NAMES, depth_metrics, evaluation_mask
from msjax.train.step import make_eval_step

MIN_VALID_PIXELS = 16


def center_crop_sample(sample: dict, crop_size) -> dict:
  height, width = transforms.crop_shape(crop_size)
  sample = transforms.resize_to_cover(sample, height, width)
  in_height, in_width = sample["depth"].shape
  return transforms.crop(sample, (in_height - height) // 2, (in_width - width) // 2, height, width)


class Validation:
  """`validation(params) -> dict(val/<metric>=mean over images, val/images=n)`.

  eval_config keys: source (dict(name, kwargs)), num_images, batch_size,
  crop_size, min_depth, max_depth (None: no cap), anchor ('auto', metres of a
  pool anchor, or None: 'auto', the largest for a no_mask model), hard_fusion
  (default True; False: soft fusion at a fixed anchor).
  """

  def __init__(self, eval_config, model, model_config, loss_config, mesh, params_shardings):
    source_config = eval_config.source
    source = get_source(source_config.name, **dict(source_config.get("kwargs") or {}))
    count = min(int(eval_config.get("num_images", 16)), len(source))
    samples = [center_crop_sample(pipeline.read_sample(source, i, source_config.name), eval_config.crop_size)
               for i in range(count)]
    self.images = np.stack([s["image"] for s in samples])  # [N, h, w, 3] uint8
    self.depth = np.stack([s["depth"] for s in samples])  # [N, h, w]
    self.valid = np.stack([s["valid"] for s in samples])  # [N, h, w]
    batch_size = int(eval_config.get("batch_size", mesh.size))
    if batch_size % mesh.size:
      raise ValueError(f"eval.batch_size={batch_size} is not divisible by the {mesh.size} devices of the mesh")
    self.batch_size = batch_size
    self.min_depth = float(eval_config.get("min_depth", 1e-3))
    max_depth = eval_config.get("max_depth")
    self.max_depth = None if max_depth is None else float(max_depth)
    self.mesh = mesh
    self.predict = make_eval_step(model, model_config, loss_config, mesh, params_shardings,
                                  anchor=eval_config.get("anchor"),
                                  hard_fusion=bool(eval_config.get("hard_fusion", True)))

  def _global_images(self, images: np.ndarray):
    # Every process holds the whole validation batch; each contributes its block of rows.
    per_process = len(images) // jax.process_count()
    start = jax.process_index() * per_process
    local = images[start:start + per_process]
    sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(("data", "fsdp")))
    return jax.make_array_from_process_local_data(sharding, local)

  def __call__(self, params) -> dict:
    per_image = []
    for start in range(0, len(self.images), self.batch_size):
      images = self.images[start:start + self.batch_size]
      real = len(images)
      if real < self.batch_size:  # pad the last batch with copies; their predictions are dropped
        images = np.concatenate([images, np.repeat(images[-1:], self.batch_size - real, axis=0)])
      pred = np.asarray(jax.device_get(self.predict(params, self._global_images(images))))[:real]
      for j in range(real):
        gt, valid = self.depth[start + j], self.valid[start + j]
        if evaluation_mask(gt, valid, self.min_depth, self.max_depth).sum() < MIN_VALID_PIXELS:
          continue
        per_image.append(depth_metrics(pred[j], gt, valid, self.min_depth, self.max_depth))
    if not per_image:
      raise ValueError(f"validation: none of the {len(self.images)} images has {MIN_VALID_PIXELS} "
                       f"ground-truth pixels in [{self.min_depth}, {self.max_depth}]")
    means = {f"val/{name}": float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}
    return dict(means, **{"val/images": len(per_image)})
