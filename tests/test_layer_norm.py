"""msjax.kernels.model.layer_norm against flax's nn.LayerNorm (values, gradients,
parameters) and a float64 NumPy reference, and the memory its gradient does
not keep."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.kernels.model import matmul
from msjax.kernels.model.layer_norm import LayerNorm, layer_norm, layer_norm_dense


def _inputs(shape=(2, 7, 48)):
  rng = np.random.default_rng(0)
  x = rng.normal(size=shape) * 3 + 1.5  # an offset: the mean matters
  params = {"scale": rng.normal(size=shape[-1]), "bias": rng.normal(size=shape[-1])}
  d_y = rng.normal(size=shape)
  as32 = lambda a: jnp.asarray(a, jnp.float32)
  return x, params, d_y, as32(x), jax.tree.map(as32, {"params": params}), as32(d_y)


def test_parameters_match_flax():
  x = jnp.zeros((3, 10))
  ours = jax.tree.map(jnp.shape, LayerNorm(1e-6).init(jax.random.PRNGKey(0), x))
  flax = jax.tree.map(jnp.shape, nn.LayerNorm(1e-6).init(jax.random.PRNGKey(0), x))
  assert ours == flax


def test_value_matches_numpy_and_flax():
  x, params, _, x32, variables, _ = _inputs()
  mean = x.mean(-1, keepdims=True)
  expected = (x - mean) / np.sqrt(x.var(-1, keepdims=True) + 1e-6) * params["scale"] + params["bias"]
  ours = LayerNorm(1e-6).apply(variables, x32)
  np.testing.assert_allclose(ours, expected, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(ours, nn.LayerNorm(1e-6).apply(variables, x32), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [None, jnp.bfloat16])
def test_gradients_match_flax(dtype):
  _, _, _, x32, variables, d_y32 = _inputs()
  ours, ours_vjp = jax.vjp(LayerNorm(1e-6, dtype=dtype).apply, variables, x32)
  flax, flax_vjp = jax.vjp(nn.LayerNorm(1e-6, dtype=dtype).apply, variables, x32)
  assert ours.dtype == flax.dtype
  np.testing.assert_allclose(np.asarray(ours, np.float32), np.asarray(flax, np.float32), rtol=1e-2, atol=1e-2)
  d_y = d_y32.astype(ours.dtype)
  tolerance = 1e-4 if dtype is None else 2e-2
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(jax.jit(ours_vjp)(d_y)),
                          jax.tree.leaves(flax_vjp(d_y))):
    np.testing.assert_allclose(a, b, rtol=tolerance, atol=tolerance, err_msg=str(path))


def test_input_gradient_matches_float64_finite_differences():
  x, params, d_y, x32, variables, d_y32 = _inputs((1, 3, 16))

  def loss64(t):  # <d_y, layer_norm(t)> in float64
    y = (t - t.mean(-1, keepdims=True)) / np.sqrt(t.var(-1, keepdims=True) + 1e-6)
    return np.sum(d_y * (y * params["scale"] + params["bias"]))

  step = 1e-6
  expected = np.zeros_like(x)
  for index in np.ndindex(x.shape):
    e = np.zeros_like(x)
    e[index] = step
    expected[index] = (loss64(x + e) - loss64(x - e)) / (2 * step)
  ours = jax.vjp(lambda t: LayerNorm(1e-6).apply(variables, t), x32)[1](d_y32)[0]
  np.testing.assert_allclose(ours, expected, rtol=1e-3, atol=1e-4)


def _planned_gradient_memory(norm, layers=4, tokens=1024, width=128) -> int:
  def chain(variables, x, w):
    for i in range(layers):
      x = x + jnp.tanh(norm.apply(variables, x) @ w[i])
    return jnp.sum(x * x)
  x = jnp.ones((tokens, width))
  variables = norm.init(jax.random.PRNGKey(0), x)
  w = jnp.full((layers, width, width), 0.01)
  compiled = jax.jit(jax.grad(chain, argnums=(0, 1, 2))).lower(variables, x, w).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_gradient_plans_less_memory_than_flax():
  """12.5 against 17.5 `[tokens, width]` buffers here; without the tie to the
  incoming gradient, XLA hoisted the recompute and the gap closed."""
  tokens_bytes = 1024 * 128 * 4
  ours = _planned_gradient_memory(LayerNorm(1e-6))
  flax = _planned_gradient_memory(nn.LayerNorm(1e-6))
  assert ours <= flax - 2 * tokens_bytes, (ours / tokens_bytes, flax / tokens_bytes)


def _dense_inputs(rng, shape=(2, 7, 48), n=20):
  x = jnp.asarray(rng.normal(size=shape) * 3 + 1.5, jnp.float32)
  scale, bias = (jnp.asarray(rng.normal(size=shape[-1]), jnp.float32) for _ in range(2))
  kernel = jnp.asarray(rng.normal(size=(shape[-1], n)) * 0.2, jnp.float32)
  return x, scale, bias, kernel, jnp.asarray(rng.normal(size=n), jnp.float32)


def _flax_norm_then_dense(x, scale, bias, kernel, dense_bias, dot=jax.lax.dot_general):
  y = nn.LayerNorm(1e-6).apply({"params": {"scale": scale, "bias": bias}}, x)
  return dot(y, kernel, (((y.ndim - 1,), (0,)), ((), ()))) + dense_bias


def test_layer_norm_dense_matches_numpy_and_flax_then_dense():
  rng = np.random.default_rng(4)
  args = _dense_inputs(rng)
  d_out = jnp.asarray(rng.normal(size=(2, 7, 20)), jnp.float32)
  ours, ours_vjp = jax.vjp(lambda *a: layer_norm_dense(*a, 1e-6, jnp.dtype(jnp.float32)), *args)
  x, scale, bias, kernel, dense_bias = (np.asarray(a, np.float64) for a in args)
  y = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-6) * scale + bias
  np.testing.assert_allclose(ours, y @ kernel + dense_bias, rtol=1e-5, atol=1e-5)
  theirs_vjp = jax.vjp(_flax_norm_then_dense, *args)[1]
  for got, want in zip(jax.jit(ours_vjp)(d_out), theirs_vjp(d_out)):
    assert got.shape == want.shape and got.dtype == want.dtype
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(want))))


def test_layer_norm_dense_with_rounded_matmuls_matches_flax_then_dense():
  rng = np.random.default_rng(5)
  args = _dense_inputs(rng, (11, 32), 16)
  dot = matmul.dot_general(jnp.bfloat16)
  d_out = jnp.asarray(rng.normal(size=(11, 16)), jnp.float32)
  ours, ours_vjp = jax.vjp(lambda *a: layer_norm_dense(*a, 1e-6, jnp.dtype(jnp.float32), dot), *args)
  theirs, theirs_vjp = jax.vjp(lambda *a: _flax_norm_then_dense(*a, dot), *args)
  np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)
  for got, want in zip(ours_vjp(d_out), theirs_vjp(d_out)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(want))))


def _planned_norm_dense_gradient_memory(fused, layers=4, tokens=1024, width=128) -> int:
  def chain(x, w, scale, bias):
    for i in range(layers):
      args = (x, scale[i], bias[i], w[i], jnp.zeros(width))
      x = x + jnp.tanh(layer_norm_dense(*args, 1e-6, jnp.dtype(jnp.float32)) if fused
                       else layer_norm(*args[:3], 1e-6, jnp.dtype(jnp.float32)) @ w[i])
    return jnp.sum(x * x)
  args = (jnp.ones((tokens, width)), jnp.full((layers, width, width), 0.01),
          jnp.ones((layers, width)), jnp.zeros((layers, width)))
  compiled = jax.jit(jax.grad(chain, argnums=(0, 1, 2, 3))).lower(*args).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_layer_norm_dense_does_not_keep_the_normalized_tokens():
  """Each layer of the chain keeps its input and its tanh; layer_norm then a
  matmul also keeps the normalized tokens for the kernel's gradient, which
  layer_norm_dense recomputes: 4 more layers add 7.7 buffers fused, 11.7
  unfused (and 11.7 fused without the tie)."""
  tokens_bytes = 1024 * 128 * 4
  added = lambda fused: (_planned_norm_dense_gradient_memory(fused, layers=8)
                         - _planned_norm_dense_gradient_memory(fused, layers=4)) / tokens_bytes
  fused, unfused = added(True), added(False)
  assert fused <= unfused - 3, (fused, unfused)
