"""msjax.kernels.model.recompute.after: the value is x's, and the compiled program
still reads the gradient (what it is for is tested by the planned-memory
tests of test_attention, test_gelu and test_layer_norm)."""

import jax
import jax.numpy as jnp
import numpy as np

from msjax.kernels.model.recompute import after


def test_value_is_unchanged_in_each_dtype():
  rng = np.random.default_rng(0)
  for dtype in (jnp.float32, jnp.bfloat16):
    x = jnp.asarray(rng.normal(size=(3, 5)), dtype)
    g = jnp.asarray(rng.normal(size=(2, 7)) * 1e30, jnp.float32)
    y = jax.jit(after)(x, g)
    assert y.dtype == x.dtype
    np.testing.assert_array_equal(np.asarray(y, np.float32), np.asarray(x, np.float32))


def test_xla_keeps_the_dependency():
  """XLA must not fold `0 * g` away: an infinite g makes the result NaN."""
  x = jnp.ones((4,))
  y = jax.jit(after)(x, jnp.array([jnp.inf, 1.0]))
  assert np.isnan(np.asarray(y)).all()
