"""The `synthetic` source: procedural indoor rooms and outdoor streets
(`msjax.data.synthetic`), the embedded default for the demo and the tests.

Sample `index` of a split is rendered from its own generator, seeded by
(seed, split, index): deterministic, random access, and the splits never share
a scene. Ground truth is exact and everywhere valid, sky included (at `inf`).
"""

from __future__ import annotations

import numpy as np

from msjax.data import synthetic
from msjax.data.sources.base import register_source

_SPLITS = {"train": 0, "val": 1, "test": 2}
_SCENES = ("indoor", "outdoor", "mixed")


@register_source("synthetic")
class SyntheticSource:
  """Procedural scenes of `size` (H, W) pixels; `scene` is 'indoor',
  'outdoor' or 'mixed' (each sample an even draw between the two); `fov`, the
  range of the field of view in degrees (equal ends: one camera, as a real data
  set has)."""

  def __init__(self, split: str = "train", size=(224, 224), num_samples: int = 10_000, scene: str = "mixed",
               seed: int = 0, cache: bool = False, fov: tuple[float, float] = synthetic.FOV_DEGREES):
    if split not in _SPLITS:
      raise ValueError(f"synthetic: split must be one of {sorted(_SPLITS)}, got {split!r}")
    if scene not in _SCENES:
      raise ValueError(f"synthetic: scene must be one of {_SCENES}, got {scene!r}")
    size = (size, size) if isinstance(size, int) else tuple(int(s) for s in size)
    if len(size) != 2 or min(size) < 1:
      raise ValueError(f"synthetic: size must be (H, W) with positive sides, got {size}")
    if num_samples < 1:
      raise ValueError(f"synthetic: num_samples must be positive, got {num_samples}")
    fov = tuple(float(f) for f in fov)
    if len(fov) != 2 or not 0 < fov[0] <= fov[1] < 180:
      raise ValueError(f"synthetic: fov must be (low, high) degrees with 0 < low <= high < 180, got {fov}")
    self.split, self.size, self.num_samples, self.scene, self.seed = split, size, int(num_samples), scene, int(seed)
    self.fov = fov
    self._cache: dict[int, dict] | None = {} if cache else None

  def __len__(self) -> int:
    return self.num_samples

  def __getitem__(self, index: int) -> dict:
    index = int(index)
    if not 0 <= index < self.num_samples:
      raise IndexError(f"synthetic: index {index} out of range [0, {self.num_samples})")
    if self._cache is None:
      return self._render(index)
    if index not in self._cache:
      self._cache[index] = self._render(index)
    sample = self._cache[index]
    # Copies: the pipeline's transforms may write into the arrays they are given.
    return {key: value.copy() if isinstance(value, np.ndarray) else dict(value) if isinstance(value, dict)
            else value for key, value in sample.items()}

  def _render(self, index: int) -> dict:
    rng = np.random.default_rng([self.seed, _SPLITS[self.split], index])
    scene = self.scene if self.scene != "mixed" else synthetic.SCENE_TYPES[int(rng.integers(2))]
    image, depth, focal = synthetic.render_scene(rng, self.size, scene, self.fov)
    return {
        "image": image,
        "depth": depth,
        "valid": np.ones(self.size, bool),
        "meta": {"dataset": "synthetic", "id": f"{self.split}/{index}", "scene": scene, "focal": focal,
                 "path": f"synthetic://{self.split}/{self.seed}/{index}"},
    }
