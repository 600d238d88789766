"""msjax.kernels.model.scaled_dense: `(activation(a) @ kernel + bias) * gamma` against
a float64 NumPy reference, its gradients against autodiff of the unfused
layers, and the memory its gradient does not keep."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.kernels.model import matmul
from msjax.kernels.model.gelu import exact_gelu
from msjax.kernels.model.scaled_dense import scaled_dense


def numpy_gelu(x):
  return x * 0.5 * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))


def unfused(a, kernel, bias, gamma, activation=None, dot=None):
  """nn.Dense after the activation, then LayerScale, as autodiff sees them."""
  x = a if activation is None else activation(a)
  z = x @ kernel if dot is None else dot(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
  return (z + bias) * gamma


def _arguments(rng, shape=(2, 7, 12), n=5):
  return (jnp.asarray(rng.normal(size=shape) * 2, jnp.float32),
          jnp.asarray(rng.normal(size=(shape[-1], n)), jnp.float32),
          jnp.asarray(rng.normal(size=(n,)), jnp.float32), jnp.asarray(rng.normal(size=(n,)), jnp.float32))


@pytest.mark.parametrize("activation", [None, exact_gelu])
def test_values_and_gradients_match_numpy_and_autodiff(activation):
  rng = np.random.default_rng(0)
  args = _arguments(rng)
  d_y = jnp.asarray(rng.normal(size=(2, 7, 5)), jnp.float32)
  ours, ours_vjp = jax.vjp(lambda *t: scaled_dense(*t, activation), *args)
  a, kernel, bias, gamma = (np.asarray(t, np.float64) for t in args)
  x = a if activation is None else numpy_gelu(a)
  np.testing.assert_allclose(ours, (x @ kernel + bias) * gamma, rtol=1e-5, atol=1e-5)
  theirs_vjp = jax.vjp(lambda *t: unfused(*t, activation), *args)[1]
  for got, want in zip(jax.jit(ours_vjp)(d_y), theirs_vjp(d_y)):
    assert got.shape == want.shape and got.dtype == want.dtype
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(want))))


def test_gamma_gradient_is_exact_where_gamma_is_zero():
  """gamma's gradient comes from x^T d_y, not from the kernel gradient divided by gamma."""
  rng = np.random.default_rng(1)
  a, kernel, bias, _ = _arguments(rng)
  gamma = jnp.zeros(5)
  d_y = jnp.asarray(rng.normal(size=(2, 7, 5)), jnp.float32)
  got = jax.vjp(lambda g: scaled_dense(a, kernel, bias, g), gamma)[1](d_y)[0]
  z = np.asarray(a, np.float64) @ np.asarray(kernel) + np.asarray(bias)
  want = np.einsum("bmn,bmn->n", np.asarray(d_y, np.float64), z)
  assert np.all(np.isfinite(got))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


def test_rounded_matmuls_match_the_unfused_layers():
  rng = np.random.default_rng(2)
  args = _arguments(rng, (9, 16), 8)
  dot = matmul.dot_general(jnp.bfloat16)
  d_y = jnp.asarray(rng.normal(size=(9, 8)), jnp.float32)
  ours, ours_vjp = jax.vjp(lambda *t: scaled_dense(*t, exact_gelu, dot), *args)
  theirs, theirs_vjp = jax.vjp(lambda *t: unfused(*t, exact_gelu, dot), *args)
  np.testing.assert_array_equal(ours, theirs)
  # The kernel gradient rounds d_y where autodiff rounds d_y * gamma: bf16-level differences.
  for got, want in zip(ours_vjp(d_y), theirs_vjp(d_y)):
    np.testing.assert_allclose(got, want, rtol=2e-2, atol=2e-2 * float(jnp.max(jnp.abs(want))))


def _planned_mlp_gradient_memory(fc2, layers=4, tokens=512, width=128) -> int:
  def chain(x, w1, w2):
    for i in range(layers):
      x = x + fc2(x @ w1[i], w2[i], jnp.zeros(width), jnp.full(width, 0.5), exact_gelu)
    return jnp.sum(x * x)
  args = (jnp.ones((tokens, width)), jnp.full((layers, width, 4 * width), 0.01),
          jnp.full((layers, 4 * width, width), 0.01))
  compiled = jax.jit(jax.grad(chain, argnums=(0, 1, 2))).lower(*args).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_gradient_keeps_one_hidden_buffer_per_layer():
  """The unfused layers keep h, the GELU's output and fc2's output per layer;
  scaled_dense keeps h (6.5 against 10 hidden buffers here; 9.5 without the tie)."""
  hidden_bytes = 512 * 4 * 128 * 4
  theirs = _planned_mlp_gradient_memory(unfused)
  ours = _planned_mlp_gradient_memory(scaled_dense)
  assert ours <= theirs - 2.5 * hidden_bytes, (ours / hidden_bytes, theirs / hidden_bytes)
