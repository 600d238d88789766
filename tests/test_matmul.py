"""`matmul_dtype`: Dense matmuls with bfloat16 inputs and float32 accumulation."""

import re

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from msjax.kernels.model import matmul
from msjax.models import build_model, tiny_config
from msjax.kernels.model import vit as cpu_vit
from msjax.models import vit

DIMS = (((1,), (0,)), ((), ()))  # [m, k] x [k, n]


def operands(seed=0):
  rng = np.random.default_rng(seed)
  return rng.normal(size=(64, 384)).astype(np.float32), rng.normal(size=(384, 96)).astype(np.float32)


def test_rounded_product_matches_numpy():
  a, b = operands()
  # The reference: both operands rounded to bfloat16, then an exact product.
  rounded = lambda x: x.astype(ml_dtypes.bfloat16).astype(np.float64)
  expected = rounded(a) @ rounded(b)
  got = matmul.dot_general(jnp.bfloat16)(jnp.asarray(a), jnp.asarray(b), DIMS)
  assert got.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-4)
  # The rounding is visible: the float32 product is further from it than the tolerance.
  assert np.abs(a.astype(np.float64) @ b.astype(np.float64) - expected).max() > 1e-2


def test_result_keeps_the_operand_dtype():
  a, b = operands()
  dot = matmul.dot_general(jnp.bfloat16)
  assert dot(jnp.asarray(a, jnp.bfloat16), jnp.asarray(b, jnp.bfloat16), DIMS).dtype == jnp.bfloat16
  assert matmul.dot_general(None) is jax.lax.dot_general


def test_gradients_are_rounded_products_too():
  a, b = operands(1)
  d_out = np.random.default_rng(2).normal(size=(64, 96)).astype(np.float32)
  out, vjp = jax.vjp(lambda a, b: matmul.dot_general(jnp.bfloat16)(a, b, DIMS), jnp.asarray(a), jnp.asarray(b))
  d_a, d_b = vjp(jnp.asarray(d_out))
  rounded = lambda x: x.astype(ml_dtypes.bfloat16).astype(np.float64)
  assert d_a.dtype == d_b.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(d_a), rounded(d_out) @ rounded(b).T, rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(np.asarray(d_b), rounded(a).T @ rounded(d_out), rtol=1e-5, atol=1e-4)


def test_gradients_keep_each_operand_dtype():
  a, b = (jnp.asarray(x) for x in operands(1))
  loss = lambda a, b: jnp.sum(matmul.dot_general(jnp.bfloat16)(a, b, DIMS).astype(jnp.float32))
  d_a, d_b = jax.grad(loss, argnums=(0, 1))(a.astype(jnp.bfloat16), b)
  assert (d_a.dtype, d_b.dtype) == (jnp.bfloat16, jnp.float32)


def test_only_a_dense_contraction_is_accepted():
  a, b = operands()
  with pytest.raises(ValueError, match="only a Dense layer's contraction"):
    matmul.dot_general(jnp.bfloat16)(jnp.asarray(a), jnp.asarray(a), (((1,), (1,)), ((), ())))


def bfloat16_dots(module, x):
  """The dot_generals of `module`'s forward with bfloat16 operands and a float32 result."""
  params = jax.eval_shape(module.init, jax.random.key(0), x)  # lowering needs the shapes only
  text = jax.jit(module.apply).lower(params, x).as_text()
  return [line for line in text.splitlines() if "dot_general" in line
          and re.search(r"\(tensor<[^>]*xbf16>, tensor<[^>]*xbf16>\) -> tensor<[^>]*xf32>", line)]


@pytest.mark.parametrize("encoder", [vit.DINOv2, cpu_vit.DINOv2], ids=["reference", "cpu"])
@pytest.mark.parametrize("ffn,per_block", [("mlp", 4), ("swiglu", 4)])
def test_every_dense_layer_of_the_encoder_and_nothing_else(ffn, per_block, encoder):
  x = jnp.zeros((1, 28, 28, 3))
  kw = dict(width=32, depth=2, heads=2, taps=(0, 1), ffn=ffn, grid=2)
  # qkv, proj and the two FFN layers of each block; not the attention products.
  assert len(bfloat16_dots(encoder(**kw, matmul_dtype=jnp.bfloat16), x)) == per_block * 2
  assert bfloat16_dots(encoder(**kw), x) == []


def test_model_config_rejects_an_unknown_matmul_dtype():
  with pytest.raises(ValueError, match="matmul_dtype 'float16'"):
    build_model(tiny_config("metric_solver", matmul_dtype="float16"))


def test_config_without_the_key_builds_float32_matmuls():
  config = dict(tiny_config("metric_solver"))
  del config["matmul_dtype"]  # a checkpoint written before the key existed
  assert build_model(config).matmul_dtype is None
  assert build_model(tiny_config("metric_solver", matmul_dtype="bfloat16")).matmul_dtype == jnp.bfloat16
