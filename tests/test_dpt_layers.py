"""msjax.models.layers: torch-compatible resizing and normalization; the CPU
head's resize by gathers (msjax/kernels/model/resample.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from msjax.kernels.model import resample
from msjax.models import layers


def torch_resize(x, mode, **kwargs):
  """F.interpolate on a channels-last numpy array."""
  t = torch.from_numpy(x.transpose(0, 3, 1, 2))
  return F.interpolate(t, mode=mode, **kwargs).numpy().transpose(0, 2, 3, 1)


@pytest.fixture(scope="module")
def image():
  return np.random.default_rng(0).normal(size=(2, 9, 13, 3)).astype(np.float32)


@pytest.mark.parametrize("align_corners", [True, False])
@pytest.mark.parametrize("size", [(37, 29), (5, 4), (9, 26), (1, 1)])
def test_bilinear_matches_torch(image, align_corners, size):
  ours = layers.resize_bilinear(jnp.asarray(image), size, align_corners=align_corners)
  ref = torch_resize(image, "bilinear", size=size, align_corners=align_corners)
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)


def test_bilinear_scale_factor_two_matches_torch(image):
  # The fusion block's `scale_factor=2` path.
  ours = layers.resize_bilinear(jnp.asarray(image), (18, 26), align_corners=True)
  ref = torch_resize(image, "bilinear", scale_factor=2, align_corners=True)
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)


@pytest.mark.parametrize("size", [(37, 29), (5, 4), (9, 13)])
def test_bicubic_size_matches_torch(image, size):
  ours = layers.resize_bicubic(jnp.asarray(image), size)
  ref = torch_resize(image, "bicubic", size=size, align_corners=False)
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)


@pytest.mark.parametrize("align_corners", [True, False])
def test_bicubic_align_corners_matches_torch(image, align_corners):
  ours = layers.resize_bicubic(jnp.asarray(image), (20, 7), align_corners=align_corners)
  ref = torch_resize(image, "bicubic", size=(20, 7), align_corners=align_corners)
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)


@pytest.mark.parametrize("grid", [(26, 37), (16, 12), (40, 58)])
def test_bicubic_scale_factor_matches_torch(grid):
  # DINOv2's position-embedding interpolation: scale_factor (g + 0.1) / 37.
  pos = np.random.default_rng(1).normal(size=(1, 37, 37, 8)).astype(np.float32)
  scale = tuple((g + 0.1) / 37 for g in grid)
  ours = layers.resize_bicubic(jnp.asarray(pos), grid, scale_factor=scale)
  ref = torch_resize(pos, "bicubic", scale_factor=scale, align_corners=False)
  assert ref.shape[1:3] == grid
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)
  # The scale-factor mapping is not the size mapping: the test can tell them apart.
  by_size = torch_resize(pos, "bicubic", size=grid, align_corners=False)
  assert np.abs(by_size - ref).max() > 1e-3


@pytest.mark.parametrize("mode,align_corners,size", [
    ("bilinear", True, (37, 29)), ("bilinear", False, (5, 4)), ("bicubic", False, (20, 7)),
    ("bicubic", True, (4, 30))])
def test_resize_gradient_matches_torch(image, mode, align_corners, size):
  # Autodiff of the interpolation-matrix product against torch's autograd,
  # up and down, with border taps.
  cotangent = np.random.default_rng(3).normal(size=(2, *size, 3)).astype(np.float32)
  resize = layers.resize_bilinear if mode == "bilinear" else layers.resize_bicubic
  _, vjp = jax.vjp(lambda x: resize(x, size, align_corners=align_corners), jnp.asarray(image))
  ours = np.asarray(jax.jit(vjp)(jnp.asarray(cotangent))[0])
  x = torch.from_numpy(image.transpose(0, 3, 1, 2).copy()).requires_grad_()
  out = F.interpolate(x, size=size, mode=mode, align_corners=align_corners)
  out.backward(torch.from_numpy(cotangent.transpose(0, 3, 1, 2).copy()))
  np.testing.assert_allclose(ours, x.grad.numpy().transpose(0, 2, 3, 1), atol=1e-5)


@pytest.mark.parametrize("align_corners,size", [(True, (37, 29)), (False, (5, 4)), (True, (4, 30))])
def test_cpu_gather_resize_matches_torch(image, align_corners, size):
  """The CPU head's bilinear resize by gathers, its gradient a hand-written
  transposed resampling (custom_vjp): values and gradients against torch."""
  cotangent = np.random.default_rng(4).normal(size=(2, *size, 3)).astype(np.float32)
  ours, vjp = jax.vjp(lambda x: resample.resize_bilinear(x, size, align_corners=align_corners),
                      jnp.asarray(image))
  grad = np.asarray(jax.jit(vjp)(jnp.asarray(cotangent))[0])
  x = torch.from_numpy(image.transpose(0, 3, 1, 2).copy()).requires_grad_()
  out = F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)
  out.backward(torch.from_numpy(cotangent.transpose(0, 3, 1, 2).copy()))
  np.testing.assert_allclose(np.asarray(ours), out.detach().numpy().transpose(0, 2, 3, 1), atol=1e-5)
  np.testing.assert_allclose(grad, x.grad.numpy().transpose(0, 2, 3, 1), atol=1e-5)


def test_normalize_images():
  images = np.random.default_rng(2).integers(0, 256, size=(2, 4, 5, 3), dtype=np.uint8)
  mean = np.array([0.485, 0.456, 0.406])
  std = np.array([0.229, 0.224, 0.225])
  ref = (images / 255.0 - mean) / std
  ours = layers.normalize_images(images)
  assert ours.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-6)
