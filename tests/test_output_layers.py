"""msjax/kernels/model/output_layers.py: the banded upsample-and-conv stages against a
float64 NumPy reference, their gradients against autodiff of the whole-map
computation, and the memory the banding saves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from msjax.models import layers
from msjax.kernels.model import output_layers
from msjax.kernels.model.output_layers import Stage
from msjax.kernels.options import KernelOptions


def numpy_upsample(x, size):
  """Bilinear, align_corners=True, float64: out[i] = x[i * (h - 1) / (H - 1)], interpolated."""
  for axis, out in ((1, size[0]), (2, size[1])):
    n = x.shape[axis]
    src = np.arange(out) * ((n - 1) / (out - 1) if out > 1 else 0.0)
    i0 = np.minimum(np.floor(src).astype(int), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    t = (src - i0).reshape([-1 if a == axis else 1 for a in range(x.ndim)])
    x = np.take(x, i0, axis) * (1 - t) + np.take(x, i1, axis) * t
  return x


def numpy_conv3x3(x, kernel, bias):
  xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  h, w = x.shape[1:3]
  return sum(np.einsum("bhwc,cd->bhwd", xp[:, i:i + h, j:j + w], kernel[i, j])
             for i in range(3) for j in range(3)) + bias


def numpy_reference(x, stages, convs, outputs):
  x = np.asarray(x, np.float64)
  for stage, (kernel, bias) in zip(stages, convs):
    x = numpy_conv3x3(numpy_upsample(x, stage.size), np.asarray(kernel, np.float64), np.asarray(bias, np.float64))
    if stage.relu:
      x = np.maximum(x, 0)
  return np.einsum("bhwc,cn->bhwn", x, np.asarray(outputs[0], np.float64)) + np.asarray(outputs[1], np.float64)


def whole_map(x, stages, convs, outputs):
  """The same computation over the whole map, with autodiff's gradients."""
  for stage, (kernel, bias) in zip(stages, convs):
    x = layers.resize_bilinear(x, stage.size, align_corners=True)
    x = lax.conv_general_dilated(x, kernel, (1, 1), ((1, 1), (1, 1)),
                                 dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias
    if stage.relu:
      x = jax.nn.relu(x)
  return jnp.einsum("bhwc,cn->bhwn", x, outputs[0]) + outputs[1]


def make_weights(rng, channels, n):
  convs = [(jnp.asarray(rng.normal(size=(3, 3, a, b)) / np.sqrt(9 * a), jnp.float32),
            jnp.asarray(rng.normal(size=(b,)) * 0.1, jnp.float32)) for a, b in zip(channels, channels[1:])]
  outputs = (jnp.asarray(rng.normal(size=(channels[-1], n)), jnp.float32),
             jnp.asarray(rng.normal(size=(n,)), jnp.float32))
  return convs, outputs


# (x shape, stages, channels per stage, outputs); the DPT head's pattern: two stages, ReLU in the last.
CASES = [
    ((2, 5, 6, 4), (Stage((10, 12), False), Stage((29, 31), True)), (4, 3, 5), 2),
    ((1, 7, 4, 3), (Stage((13, 9), True),), (3, 4), 1),
    ((2, 3, 3, 2), (Stage((6, 6), False), Stage((11, 14), True)), (2, 2, 3), 1),
    # Channels that msjax's CPU conv kernel gradient tiles (kw * C_in % 6, C_out % 16), as the heads'.
    ((1, 4, 5, 16), (Stage((8, 10), False), Stage((13, 15), True)), (16, 16, 16), 1),
    # Columns kept (W = w) and then downsampled: the stages that convolve after the upsample.
    ((1, 6, 8, 3), (Stage((9, 8), False), Stage((12, 5), True)), (3, 4, 2), 1),
]
# Bytes per band: one row per band, a few bands of uneven split, and the whole map in one band.
BAND_BYTES = (1, 700, 1 << 30)


def banded(band_bytes: int, **options):
  return KernelOptions(band_bytes=band_bytes, **options)


@pytest.mark.parametrize("fused", (True, False))
@pytest.mark.parametrize("band_bytes", BAND_BYTES)
@pytest.mark.parametrize("shape,stages,channels,n", CASES)
def test_values_match_numpy(shape, stages, channels, n, band_bytes, fused):
  """The forward's stages (the conv before the column upsample where the
  columns are upsampled, after it where they are not), with and without the
  fused output stage where its kernel runs (16 channels)."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  convs, outputs = make_weights(rng, channels, n)
  options = banded(band_bytes, fused_output_stage=fused)
  got = jax.jit(lambda x: output_layers.output_layers(x, stages, convs, outputs, options))(x)
  ref = numpy_reference(x, stages, convs, outputs)
  assert got.shape == ref.shape
  np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("band_bytes", BAND_BYTES[:2])
@pytest.mark.parametrize("shape,stages,channels,n", CASES)
def test_gradients_match_autodiff_of_the_whole_map(shape, stages, channels, n, band_bytes):
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  convs, outputs = make_weights(rng, channels, n)
  d_out = jnp.asarray(rng.normal(size=shape[:1] + stages[-1].size + (n,)), jnp.float32)
  in_bands = lambda x, c, o: output_layers.output_layers(x, stages, c, o, banded(band_bytes))
  ours = jax.jit(lambda *a: jax.vjp(in_bands, *a)[1](d_out))(x, convs, outputs)
  theirs = jax.jit(lambda *a: jax.vjp(lambda x, c, o: whole_map(x, stages, c, o), *a)[1](d_out))(x, convs, outputs)
  for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
    assert a.shape == b.shape and a.dtype == b.dtype
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))


def test_band_windows_cover_each_row_once():
  """Each band's interpolation rows sum to 1 inside the image and 0 in the halo outside it."""
  rows, windows = output_layers.plan(37, (Stage((74, 74), False), Stage((518, 518), True)),
                                     row_bytes=518 * 32 * 4, band_bytes=KernelOptions().band_bytes)
  assert 518 / rows >= 4  # a 518x518 output comes in several bands at the default size
  first, last = windows
  checks = [(last, np.arange(len(last.starts)) * rows, rows, 518, 74),  # the conv rows of each band
            (first, last.starts, last.interpolation.shape[-1], 74, 37)]  # the rows the last stage reads
  for w, out_starts, band_rows, out_rows, in_rows in checks:
    for k, start in enumerate(out_starts):
      conv_rows = np.arange(start - 1, start + band_rows + 1)
      inside = (conv_rows >= 0) & (conv_rows < out_rows)
      np.testing.assert_allclose(w.interpolation[k].sum(1), inside.astype(np.float32), atol=1e-6)
      assert 0 <= w.starts[k] and w.starts[k] + w.interpolation.shape[-1] <= in_rows


def test_row_taps_rebuild_the_windows():
  """The forward's 2 taps a row (indices, weights) add up to the dense windows the backward uses."""
  _, windows = output_layers.plan(37, (Stage((74, 74), False), Stage((518, 518), True)), row_bytes=518 * 32 * 4,
                                  band_bytes=KernelOptions().band_bytes)
  for w in windows:
    indices, weights = output_layers.row_taps(w.interpolation)
    assert indices.shape == weights.shape == w.interpolation.shape[:2] + (2,)
    rebuilt = np.zeros_like(w.interpolation)
    bands, rows = np.meshgrid(np.arange(indices.shape[0]), np.arange(indices.shape[1]), indexing="ij")
    for t in range(2):
      np.add.at(rebuilt, (bands, rows, indices[..., t]), weights[..., t])
    np.testing.assert_array_equal(rebuilt, w.interpolation)
  with pytest.raises(ValueError, match="more than 2 taps"):
    output_layers.row_taps(np.ones((1, 2, 3), np.float32))


def test_bfloat16_follows_float32():
  rng = np.random.default_rng(2)
  shape, stages, channels, n = CASES[0]
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  convs, outputs = make_weights(rng, channels, n)
  bf16 = lambda t: jax.tree.map(lambda a: a.astype(jnp.bfloat16), t)
  f = lambda x, c, o: output_layers.output_layers(x, stages, c, o, banded(700))
  ref = f(x, convs, outputs)
  got, vjp = jax.vjp(f, *bf16((x, convs, outputs)))
  assert got.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(got, np.float32), ref, atol=0.05 * float(jnp.max(jnp.abs(ref))))
  grads = vjp(jnp.ones_like(got))
  assert all(g.dtype == jnp.bfloat16 for g in jax.tree.leaves(grads))


def test_banding_bounds_the_planned_memory_of_the_gradient():
  """The whole map's gradient keeps several full-resolution tensors; the
  banded one a few bands' and the chunked kernel gradient's working set
  (here 1.2 full maps against 4.3 for the whole map and 5.7 in one band)."""
  rng = np.random.default_rng(3)
  stages = (Stage((96, 96), False), Stage((192, 192), True))
  x = jnp.asarray(rng.normal(size=(2, 48, 48, 16)), jnp.float32)
  convs, outputs = make_weights(rng, (16, 16, 16), 2)

  def temp_bytes(f):
    loss = lambda x, c, o: jnp.sum(f(x, c, o) ** 2)
    compiled = jax.jit(jax.grad(loss, argnums=(0, 1, 2))).lower(x, convs, outputs).compile()
    return compiled.memory_analysis().temp_size_in_bytes

  full_map = 2 * 192 * 192 * 16 * 4  # one [B, H, W, C] float32 tensor
  in_bands = temp_bytes(lambda x, c, o: output_layers.output_layers(x, stages, c, o, banded(192 * 16 * 4 * 16)))
  one_band = temp_bytes(lambda x, c, o: output_layers.output_layers(x, stages, c, o, banded(1 << 30)))
  whole = temp_bytes(lambda x, c, o: whole_map(x, stages, c, o))
  assert whole > 3 * full_map and one_band > 3 * full_map
  assert in_bands < whole / 2 and in_bands < one_band / 3, (in_bands / full_map, one_band / full_map,
                                                           whole / full_map)


def test_unrolled_bands_count_every_band_for_the_cost_analysis():
  """XLA counts a loop's body once: banded, the FLOP count falls short of the
  convs' own; with `unrolled_bands` it counts every band (the same values).
  Conv first, a stage's 3x3 conv runs as a [3, 1, C, 3 D] conv on its input's w
  columns: w / W of the multiply-adds."""
  rng = np.random.default_rng(4)
  shape, stages, channels, n = CASES[0]  # [2, 5, 6, 4] -> (10, 12) 4 -> 3 -> (29, 31) 3 -> 5 -> 2
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  convs, outputs = make_weights(rng, channels, n)
  columns = (6, 12)  # the columns each stage's conv runs on
  conv_flops = 2 * 2 * (10 * columns[0] * 9 * 4 * 3 + 29 * columns[1] * 9 * 3 * 5 + 29 * 31 * 5 * 2)
  f = lambda unrolled: jax.jit(lambda x: output_layers.output_layers(
      x, stages, convs, outputs, banded(700, unrolled_bands=unrolled)))
  banded_flops, banded_values = f(False).lower(x).compile().cost_analysis()["flops"], f(False)(x)
  unrolled_flops = f(True).lower(x).compile().cost_analysis()["flops"]
  np.testing.assert_allclose(f(True)(x), banded_values, rtol=1e-6, atol=1e-6)
  # Above the convs' count: the resamplings (6 taps a pixel, conv first) and the bands' halos.
  assert banded_flops < conv_flops / 2 < conv_flops <= unrolled_flops < 2 * conv_flops, (
      banded_flops, unrolled_flops, conv_flops)
