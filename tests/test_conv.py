"""msjax/kernels/model/conv.py: the chunked kernel gradient against a NumPy reference,
the custom-gradient conv against XLA's own, and the module against nn.Conv."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from msjax.kernels.model import conv
from msjax.kernels.options import KernelOptions

DEFAULT = KernelOptions()


def numpy_kernel_gradient(x, dy, kh, kw, padding):
  """dK[i, j] = sum over b, h, w of x_pad[b, h + i, w + j, :]^T dy[b, h, w, :]
  (b: every leading axis)."""
  x = np.asarray(x, np.float64).reshape(-1, *x.shape[-3:])
  dy = np.asarray(dy, np.float64).reshape(-1, *dy.shape[-3:])
  xp = np.pad(x, ((0, 0), *padding, (0, 0)))
  ho, wo = dy.shape[1:3]
  out = np.zeros((kh, kw, x.shape[-1], dy.shape[-1]))
  for i in range(kh):
    for j in range(kw):
      out[i, j] = np.einsum("bhwc,bhwd->cd", xp[:, i:i + ho, j:j + wo], dy)
  return out


def xla_conv(x, kernel, padding):
  return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))


CASES = [  # (x shape, kernel hw, padding, chunk)
    ((2, 9, 11, 3), (3, 3), ((1, 1), (1, 1)), 16),   # several chunks, a partial last one
    ((1, 6, 5, 4), (3, 3), ((1, 1), (1, 1)), 1000),  # one chunk longer than the map
    ((2, 7, 8, 5), (1, 1), ((0, 0), (0, 0)), 9),     # 1x1: one tap
    ((2, 8, 9, 2), (3, 3), ((0, 0), (0, 0)), 7),     # no padding: output smaller than x
    ((1, 10, 7, 3), (3, 2), ((0, 2), (1, 0)), 5),    # uneven kernel and padding
]


@pytest.mark.parametrize("shape,kernel_hw,padding,chunk", CASES)
def test_kernel_gradient_matches_numpy(shape, kernel_hw, padding, chunk):
  rng = np.random.default_rng(0)
  x = rng.normal(size=shape).astype(np.float32)
  kh, kw = kernel_hw
  ho = shape[1] + sum(padding[0]) - kh + 1
  wo = shape[2] + sum(padding[1]) - kw + 1
  dy = rng.normal(size=(shape[0], ho, wo, 6)).astype(np.float32)
  got = conv.kernel_gradient(jnp.asarray(x), jnp.asarray(dy), (kh, kw), padding, chunk=chunk)
  np.testing.assert_allclose(np.asarray(got), numpy_kernel_gradient(x, dy, kh, kw, padding),
                             rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("shape", [(2, 96, 98, 64), (1, 5, 6, 8)])  # chunked path; XLA's path
def test_conv2d_value_and_gradients_match_xla(shape):
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.normal(size=shape), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, shape[-1], 16)) * 0.1, jnp.float32)
  dy = jnp.asarray(rng.normal(size=shape[:3] + (16,)), jnp.float32)
  padding = ((1, 1), (1, 1))
  if shape[0] == 2:  # make sure this case exercises the chunked kernel gradient
    assert shape[1] * shape[2] >= DEFAULT.min_chunks * conv._chunk_rows(3 * shape[-1], DEFAULT.chunk_bytes)
  ours = conv.conv2d(x, kernel, padding)
  theirs, theirs_vjp = jax.vjp(lambda x, k: xla_conv(x, k, padding), x, kernel)
  # The forward is msjax's Winograd kernel on CPU (F(4x4, 3x3) at 98 columns,
  # F(2x2, 3x3) at 6): its own rounding, ~1e-5 of the largest value at most.
  np.testing.assert_allclose(ours, theirs, rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(theirs))))
  # One program for the forward and backward: a jitted `ours_vjp` would take x in as a constant.
  ours_gradients = jax.jit(lambda x, k, dy: jax.vjp(lambda x, k: conv.conv2d(x, k, padding), x, k)[1](dy))
  for a, b in zip(ours_gradients(x, kernel, dy), theirs_vjp(dy)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))


def test_conv_module_is_a_drop_in_for_flax_conv():
  x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 7, 9, 5)), jnp.float32)
  key = jax.random.key(3)
  for ours, flax_conv in [
      (conv.Conv(4, (3, 3), padding=((1, 1), (1, 1))), nn.Conv(4, (3, 3), padding=((1, 1), (1, 1)))),
      (conv.Conv(4, (1, 1), use_bias=False), nn.Conv(4, (1, 1), padding="VALID", use_bias=False)),
  ]:
    params = ours.init(key, x)
    flax_params = flax_conv.init(key, x)
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, flax_params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(flax_params)):
      np.testing.assert_array_equal(a, b)  # same names, shapes and initializers
    np.testing.assert_allclose(ours.apply(params, x), flax_conv.apply(params, x), rtol=1e-6, atol=1e-6)


def _planned_chain_gradient_memory(layers, side=256, channels=8) -> int:
  def chain(x, kernels):
    for i in range(layers):
      x = jax.nn.relu(conv.conv2d(x, kernels[i], ((1, 1), (1, 1))))
    return jnp.sum(x * x)
  args = (jnp.ones((1, side, side, channels)), jnp.full((layers, 3, 3, channels, channels), 0.01))
  return jax.jit(jax.grad(chain, argnums=(0, 1))).lower(*args).compile().memory_analysis().temp_size_in_bytes


def test_kernel_gradient_pads_x_in_the_backward():
  """Each layer keeps its input (one map); the kernel gradient's padded,
  flattened copy of it must wait for the backward. Untied from dy, XLA made
  every layer's copy during the forward: 4 more layers planned 8.5 more maps."""
  assert 256 * 256 >= DEFAULT.min_chunks * conv._chunk_rows(3 * 8, DEFAULT.chunk_bytes)  # the chunked kernel gradient
  one_map = 256 * 256 * 8 * 4
  added = _planned_chain_gradient_memory(8) - _planned_chain_gradient_memory(4)
  assert added < 5.5 * one_map, added / one_map


@pytest.mark.parametrize("factor", [4, 2])
def test_block_transposed_conv_is_a_drop_in_for_flax_conv_transpose(factor):
  x = jnp.asarray(np.random.default_rng(4).normal(size=(2, 3, 5, 6)), jnp.float32)
  ours = conv.BlockTransposedConv(4, factor)
  theirs = nn.ConvTranspose(4, (factor, factor), strides=(factor, factor), padding="VALID",
                            transpose_kernel=True)
  key = jax.random.key(5)
  params, flax_params = ours.init(key, x), theirs.init(key, x)
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(flax_params)):
    np.testing.assert_array_equal(a, b)  # same names, shapes and initializers
  params = jax.tree.map(lambda a: a + 0.1, params)  # a nonzero bias
  d_y = jnp.asarray(np.random.default_rng(6).normal(size=(2, 3 * factor, 5 * factor, 4)), jnp.float32)
  out, vjp = jax.vjp(ours.apply, params, x)
  flax_out, flax_vjp = jax.vjp(theirs.apply, params, x)
  np.testing.assert_allclose(out, flax_out, rtol=1e-5, atol=1e-5)
  for a, b in zip(jax.tree.leaves(vjp(d_y)), jax.tree.leaves(flax_vjp(d_y))):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_in_loop_uses_the_chunked_kernel_gradient_on_small_maps():
  """A small map keeps XLA's kernel gradient, except inside a loop body
  (`in_loop`), where XLA:CPU ran it 40-100x slower: there the chunked one
  (a scan over chunks) runs, with the same values."""
  rng = np.random.default_rng(7)
  x = jnp.asarray(rng.normal(size=(2, 6, 7, 4)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 4, 5)), jnp.float32)
  dy = jnp.asarray(rng.normal(size=(2, 6, 7, 5)), jnp.float32)
  assert 6 * 7 < DEFAULT.min_chunks * conv._chunk_rows(3 * 4, DEFAULT.chunk_bytes)
  gradient = lambda in_loop: lambda x, k: jax.vjp(
      lambda x, k: conv.conv2d(x, k, ((1, 1), (1, 1)), in_loop), x, k)[1](dy)
  assert "scan" not in str(jax.make_jaxpr(gradient(False))(x, kernel))
  assert "scan" in str(jax.make_jaxpr(gradient(True))(x, kernel))
  for a, b in zip(jax.jit(gradient(True))(x, kernel), gradient(False)(x, kernel)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
