"""The reference model's attention forms agree: "blocked" equals "xla" (values and
gradients, a last chunk shorter than the others), and a model config with an
unknown form is refused in one line."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax import models
from msjax.models import vit

from random_weights import random_params


def _qkv(b, n, heads, d, seed=0):
  return jax.random.normal(jax.random.key(seed), (b, n, 3 * heads * d), jnp.float32)


def _float64_attention(qkv, heads):
  """softmax(q k^T / sqrt(d)) v in NumPy float64, from the formula."""
  qkv = np.asarray(qkv, np.float64)
  b, n, _ = qkv.shape
  q, k, v = np.moveaxis(qkv.reshape(b, n, 3, heads, -1), 2, 0)
  logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  return np.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, n, -1)


def _blocked(qkv, heads, chunk):
  b, n, _ = qkv.shape
  q, k, v = (t[:, :, 0] for t in jnp.split(qkv.reshape(b, n, 3, heads, -1), 3, axis=2))
  return vit.blocked_attention(q, k, v, chunk).reshape(b, n, -1)


@pytest.mark.parametrize("n, chunk", [(37, 16), (37, 37), (50, 64)])  # 16+16+5 rows; one chunk; chunk > n
def test_blocked_equals_xla_and_float64(n, chunk):
  qkv = _qkv(2, n, 3, 8)
  blocked = jax.jit(lambda t: _blocked(t, 3, chunk))
  xla = jax.jit(lambda t: vit.dot_product_attention(t, 3, "xla"))
  expected = _float64_attention(qkv, 3)
  np.testing.assert_allclose(blocked(qkv), expected, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(blocked(qkv), xla(qkv), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(vit.dot_product_attention(qkv, 3, "blocked"), expected, rtol=1e-5, atol=1e-5)


def test_blocked_gradient_equals_xla():
  qkv = _qkv(2, 37, 3, 8)
  cotangent = jax.random.normal(jax.random.key(1), (2, 37, 24), jnp.float32)

  def grad(fn):
    return jax.jit(jax.grad(lambda t: jnp.sum(fn(t) * cotangent)))(qkv)

  blocked = grad(lambda t: _blocked(t, 3, 16))  # chunks of 16, 16 and 5 rows
  xla = grad(lambda t: vit.dot_product_attention(t, 3, "xla"))
  assert float(jnp.abs(xla).max()) > 1e-2  # a gradient that could be wrong
  np.testing.assert_allclose(blocked, xla, rtol=1e-4, atol=1e-5)


def test_blocked_keeps_no_n_by_n_array_for_the_backward():
  """The residuals of the blocked form's VJP are q, k, v-sized, not [B, heads, N, N]."""
  b, n, heads, d = 1, 96, 2, 4
  qkv = _qkv(b, n, heads, d)
  forms = {"xla": lambda t: vit.dot_product_attention(t, heads, "xla"), "blocked": lambda t: _blocked(t, heads, 32)}
  for form, keeps_square in (("xla", True), ("blocked", False)):
    _, vjp = jax.vjp(forms[form], qkv)
    shapes = [tuple(leaf.shape) for leaf in jax.tree.leaves(vjp)]
    has_square = any(len(s) >= 2 and s[-2:] == (n, n) for s in shapes)
    assert has_square == keeps_square, (form, shapes)


def _equations(jaxpr):
  """Every equation of a jaxpr, those of its sub-jaxprs (jax.checkpoint's) included."""
  for eqn in jaxpr.eqns:
    yield eqn
    for param in eqn.params.values():
      inner = getattr(param, "jaxpr", param)
      if isinstance(inner, jax.extend.core.Jaxpr):
        yield from _equations(inner)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_blocked_logits_in_the_input_dtype_softmax_in_float32(dtype):
  """The q k^T dot returns q's dtype (bfloat16 logits: half the HBM bytes on TPU);
  the exponentials run in float32 whatever the dtype; the output is in v's dtype."""
  b, n, heads, d, chunk = 1, 40, 2, 8, 16
  q, k, v = (jnp.zeros((b, n, heads, d), dtype) for _ in range(3))
  jaxpr = jax.make_jaxpr(lambda q, k, v: vit.blocked_attention(q, k, v, chunk))(q, k, v)
  eqns = list(_equations(jaxpr.jaxpr))
  logits = [e.outvars[0].aval for e in eqns if e.primitive.name == "dot_general"
            and e.outvars[0].aval.shape[-1] == n]
  assert [a.shape[2] for a in logits] == [16, 16, 8]  # one q k^T per chunk
  assert {a.dtype for a in logits} == {jnp.dtype(dtype)}
  assert {e.outvars[0].aval.dtype for e in eqns if e.primitive.name == "exp"} == {jnp.dtype(jnp.float32)}
  assert jaxpr.out_avals[0].dtype == dtype


def test_a_model_with_blocked_attention_equals_xla():
  config = models.tiny_config("one_head", relative=True)
  images = jax.random.uniform(jax.random.key(2), (1, 28, 42, 3))
  params = random_params(config)
  outputs = {}
  for form in ("xla", "blocked"):
    model = models.build_model(dict(config, attention=form), impl="reference")
    outputs[form] = np.asarray(jax.jit(model.apply)({"params": params}, images)["depth"])
  np.testing.assert_allclose(outputs["blocked"], outputs["xla"], rtol=1e-5, atol=1e-6)


def test_an_unknown_attention_is_refused_in_one_line():
  with pytest.raises(ValueError, match=r"model config attention 'flash': expected one of .*'blocked'"):
    models.build_model(models.tiny_config(attention="flash"), impl="reference")
