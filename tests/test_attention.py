"""msjax.models.attention against jax.nn.dot_product_attention: values and
gradients (its custom backward recomputes the weights)."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.kernels.model import attention
from msjax.kernels.model.attention import softmax_attention, token_attention


def reference(q, k, v):  # [B, heads, N, head_dim]; jax's API is [B, N, heads, head_dim]
  t = lambda x: x.transpose(0, 2, 1, 3)
  return t(jax.nn.dot_product_attention(t(q), t(k), t(v)))


def float64_reference(q, k, v, d_out):
  """(output, (d_q, d_k, d_v)) of softmax attention in float64 NumPy, the
  gradients written out: d_v = W^T d_out, d_S = W * (d_W - rowsum(W * d_W))."""
  q, k, v, d_out = (np.asarray(x, np.float64) for x in (q, k, v, d_out))
  scale = q.shape[-1] ** -0.5
  logits = np.einsum("bhqd,bhkd->bhqk", q, k) * scale
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  d_weights = np.einsum("bhqd,bhkd->bhqk", d_out, v)
  d_logits = weights * (d_weights - (weights * d_weights).sum(-1, keepdims=True))
  return (np.einsum("bhqk,bhkd->bhqd", weights, v),
          (np.einsum("bhqk,bhkd->bhqd", d_logits, k) * scale,
           np.einsum("bhqk,bhqd->bhkd", d_logits, q) * scale,
           np.einsum("bhqk,bhqd->bhkd", weights, d_out)))


@pytest.mark.parametrize("per_head", [True, False], ids=["per_head", "batched"])
@pytest.mark.parametrize("shape", [(2, 3, 17, 8), (1, 6, 50, 64), (1, 2, 1, 8)])
def test_attention_value_and_gradients_match_jax(shape, per_head):
  """On CPU, per (image, head) as msjax runs it there, and batched over heads
  as GPUs and TPUs run it; against float64 and against
  `jax.nn.dot_product_attention`, whose own float32 output is up to 1.1e-5
  off float64 here (msjax's 4.5e-6)."""
  rng = np.random.default_rng(0)
  q, k, v, d_out = (jnp.asarray(rng.normal(size=shape) * 2, jnp.float32) for _ in range(4))
  with contextlib.nullcontext() if per_head else attention.batched_heads():
    ours, ours_vjp = jax.vjp(lambda *a: softmax_attention(*a), q, k, v)
    ours_grads = jax.jit(ours_vjp)(d_out)
  exact, exact_grads = float64_reference(q, k, v, d_out)
  np.testing.assert_allclose(ours, exact, rtol=1e-5, atol=1e-5)
  for name, a, b in zip("qkv", ours_grads, exact_grads):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=f"d_{name} against float64")
  theirs, theirs_vjp = jax.vjp(reference, q, k, v)
  np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=3e-5)
  for name, a, b in zip("qkv", ours_grads, theirs_vjp(d_out)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=f"d_{name}")


def test_attention_gradient_saves_no_weights():
  """The residuals of the backward are q, k, v, the output and one value per
  query: nothing of size N x N."""
  q = k = v = jnp.zeros((1, 2, 64, 8))
  residuals = jax.vjp(softmax_attention, q, k, v)[1]
  sizes = [leaf.size for leaf in jax.tree.leaves(residuals)]
  assert max(sizes) == q.size, sizes


def test_batched_heads_gives_the_same_attention_and_gradients():
  """Under `batched_heads` (what the benchmarks count FLOPs with) the CPU
  forward and backward are batched over heads instead of looped: the same
  values."""
  rng = np.random.default_rng(1)
  q, k, v, d_out = (jnp.asarray(rng.normal(size=(2, 3, 40, 16)), jnp.float32) for _ in range(4))
  fresh = lambda: lambda *a: jax.vjp(softmax_attention, *a)[1](d_out)  # jax caches traces per function
  looped = jax.jit(fresh())(q, k, v)
  looped_jaxpr = str(jax.make_jaxpr(fresh())(q, k, v))
  with attention.batched_heads():
    batched = jax.jit(fresh())(q, k, v)
    batched_jaxpr = str(jax.make_jaxpr(fresh())(q, k, v))
  assert looped_jaxpr.count("scan") >= 2 and "scan" not in batched_jaxpr
  for name, a, b in zip("qkv", looped, batched):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=f"d_{name}")


def _planned_gradient_memory(layers: int, batch=1, heads=2, tokens=512, head_dim=32) -> int:
  """XLA's planned temporaries for the gradient of a chain of attention layers."""
  def chain(x):
    for _ in range(layers):
      q = x.reshape(batch, tokens, heads, head_dim).transpose(0, 2, 1, 3)
      out = softmax_attention(q, 1.5 * q, 0.5 * q)
      x = x + jnp.tanh(out.transpose(0, 2, 1, 3).reshape(x.shape))
    return jnp.sum(x * x)
  x = jnp.ones((batch, tokens, heads * head_dim))
  return jax.jit(jax.grad(chain)).lower(x).compile().memory_analysis().temp_size_in_bytes


def test_recomputed_weights_are_not_all_live_at_once():
  """Each layer's recomputed `[B, heads, N, N]` weights live only during its
  own backward: four more layers add 1.5 such buffers to the plan. Without
  the ties to d_out, XLA:CPU computed every layer's `q k^T` during the forward
  and kept them all (batched over heads: +5.3 buffers, 1.08 GB in the ViT-S
  train step), or, per head, copied every layer's k and v into the loop's
  layout there (+2.0 buffers)."""
  weights_bytes = 1 * 2 * 512 * 512 * 4
  growth = _planned_gradient_memory(6) - _planned_gradient_memory(2)
  assert growth < 1.75 * weights_bytes, growth / weights_bytes


def _split(qkv, heads):  # [B, N, 3 * width], laid out (3, heads, head_dim) -> 3 x [B, heads, N, head_dim]
  b, n, three_width = qkv.shape
  return np.moveaxis(np.asarray(qkv).reshape(b, n, 3, heads, -1), (2, 3), (0, 2))


def test_token_attention_value_and_gradient_match_jax():
  rng = np.random.default_rng(2)
  b, n, heads, head_dim = 2, 33, 3, 8
  qkv = jnp.asarray(rng.normal(size=(b, n, 3 * heads * head_dim)) * 2, jnp.float32)
  d_out = jnp.asarray(rng.normal(size=(b, n, heads * head_dim)), jnp.float32)

  def by_hand(qkv):  # jax's attention on torch's (3, heads, head_dim) layout
    q, k, v = jnp.moveaxis(qkv.reshape(b, n, 3, heads, head_dim), 2, 0)
    return jax.nn.dot_product_attention(q, k, v).reshape(b, n, heads * head_dim)

  ours, ours_vjp = jax.vjp(lambda t: token_attention(t, heads), qkv)
  theirs, theirs_vjp = jax.vjp(by_hand, qkv)
  np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(jax.jit(ours_vjp)(d_out)[0], theirs_vjp(d_out)[0], rtol=1e-4, atol=1e-4)
  # The same as the head-major form on the split projections.
  head_major = softmax_attention(*(jnp.asarray(x) for x in _split(qkv, heads)))
  np.testing.assert_allclose(ours, head_major.transpose(0, 2, 1, 3).reshape(ours.shape), rtol=1e-6, atol=1e-6)


def test_token_attention_keeps_qkv_and_the_output():
  qkv = jnp.zeros((1, 64, 3 * 2 * 8))
  residuals = jax.tree.leaves(jax.vjp(lambda t: token_attention(t, 2), qkv)[1])
  assert sorted(leaf.shape for leaf in residuals) == sorted([(1, 64, 48), (1, 64, 16), (1, 2, 64, 1)])


def _planned_block_chain_memory(token_major: bool, layers=4, tokens=512, heads=4, head_dim=32) -> int:
  """Planned temporaries of the gradient of qkv-projection + attention + proj blocks."""
  width = heads * head_dim

  def attend(qkv):
    if token_major:
      return token_attention(qkv, heads)
    q, k, v = qkv.reshape(1, tokens, 3, heads, head_dim).transpose(2, 0, 3, 1, 4)
    return softmax_attention(q, k, v).transpose(0, 2, 1, 3).reshape(1, tokens, width)

  def chain(x, w_qkv, w_proj):
    for i in range(layers):
      x = x + attend(x @ w_qkv[i]) @ w_proj[i]
    return jnp.sum(x * x)

  args = (jnp.ones((1, tokens, width)), jnp.full((layers, width, 3 * width), 0.01),
          jnp.full((layers, width, width), 0.01))
  compiled = jax.jit(jax.grad(chain, argnums=(0, 1, 2))).lower(*args).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_token_attention_plans_less_memory_than_head_major():
  """43 against 45 `[tokens, width]` buffers for 4 blocks here; without the
  ties in the backward, XLA kept the forward's q and k as well, and the two
  planned about the same (46 and 46)."""
  tokens_bytes = 512 * 128 * 4
  token_major = _planned_block_chain_memory(True)
  head_major = _planned_block_chain_memory(False)
  assert token_major <= head_major - tokens_bytes, (token_major / tokens_bytes, head_major / tokens_bytes)
