"""msjax.kernels.model.gelu.exact_gelu: the exact GELU against a float64 NumPy
reference and jax.nn.gelu, and the memory its gradient does not keep."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from msjax.kernels.model.gelu import exact_gelu


def _standard_normal_cdf(x):
  return 0.5 * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))


def _points():
  # Both tails (where erfc and the density underflow), zero and the bulk.
  rng = np.random.default_rng(0)
  return np.concatenate([rng.normal(size=500) * 3, [-40.0, -9.0, -1e-3, 0.0, 1e-3, 9.0, 40.0]])


def test_value_matches_numpy_and_jax():
  x = _points()
  ours = np.asarray(exact_gelu(jnp.asarray(x, jnp.float32)))
  np.testing.assert_allclose(ours, x * _standard_normal_cdf(x), rtol=1e-6, atol=1e-7)
  np.testing.assert_array_equal(ours, jax.nn.gelu(jnp.asarray(x, jnp.float32), approximate=False))


def test_gradient_matches_numpy_and_autodiff():
  x = _points()
  d_y = np.random.default_rng(1).normal(size=x.shape)
  density = np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
  expected = d_y * (_standard_normal_cdf(x) + x * density)
  x32, d_y32 = jnp.asarray(x, jnp.float32), jnp.asarray(d_y, jnp.float32)
  ours = np.asarray(jax.vjp(exact_gelu, x32)[1](d_y32)[0])
  np.testing.assert_allclose(ours, expected, rtol=1e-5, atol=1e-6)
  autodiff = jax.vjp(lambda t: jax.nn.gelu(t, approximate=False), x32)[1](d_y32)[0]
  np.testing.assert_allclose(ours, autodiff, rtol=1e-5, atol=1e-6)


def test_gradient_under_jit_and_in_bfloat16():
  x = jnp.linspace(-4, 4, 33, dtype=jnp.bfloat16)
  grad = jax.jit(jax.grad(lambda t: jnp.sum(exact_gelu(t)).astype(jnp.float32)))(x)
  assert grad.dtype == jnp.bfloat16
  xs = np.asarray(x, np.float64)
  expected = _standard_normal_cdf(xs) + xs * np.exp(-0.5 * xs * xs) / math.sqrt(2 * math.pi)
  np.testing.assert_allclose(np.asarray(grad, np.float64), expected, atol=2e-2)


def _planned_mlp_gradient_memory(gelu, layers=4, tokens=512, width=128) -> int:
  def chain(x, w1, w2):
    for i in range(layers):
      x = x + gelu(x @ w1[i]) @ w2[i]
    return jnp.sum(x * x)
  args = (jnp.ones((tokens, width)), jnp.full((layers, width, 4 * width), 0.01),
          jnp.full((layers, 4 * width, width), 0.01))
  compiled = jax.jit(jax.grad(chain, argnums=(0, 1, 2))).lower(*args).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_gradient_plans_less_memory_than_autodiff():
  """Autodiff keeps two more `[tokens, 4 * width]` buffers per layer than
  exact_gelu (which keeps x; fc2 needs the output either way). Untied from
  the incoming gradient, the recompute was merged with the forward's erfc and
  planned more than autodiff (22 against 18 buffers here)."""
  hidden_bytes = 512 * 4 * 128 * 4
  autodiff = _planned_mlp_gradient_memory(lambda h: jax.nn.gelu(h, approximate=False))
  ours = _planned_mlp_gradient_memory(exact_gelu)
  assert ours <= autodiff - 1.5 * 4 * hidden_bytes, (ours / hidden_bytes, autodiff / hidden_bytes)

