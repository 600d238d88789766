"""msjax.models.layer_norm against flax's nn.LayerNorm (values, gradients,
parameters) and a float64 NumPy reference, and the memory its gradient does
not keep."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.models.layer_norm import LayerNorm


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
