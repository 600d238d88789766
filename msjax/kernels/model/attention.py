"""Softmax attention that keeps no `[N, N]` weights for its gradient.

Autodiff of `softmax(q k^T) v` saves the attention weights of every layer for
the backward pass: for ViT-S at 518x518 (1370 tokens, 6 heads) that is 45 MB
per image per layer, 1.1 GB for a batch of 2 over 12 layers, and more in the
temporaries around it. As flash attention does, the gradient here saves only
the output and the per-query log-sum-exp `[B, heads, N]` and recomputes the
weights from q and k: one more `q k^T` product per layer, for 2 GB less
planned memory in a 12-layer chain at batch 2.

The products are two matmuls with the scale on q and a float32 softmax,
normalized after the second product (N x head_dim divides instead of N x N):
on XLA:CPU `jax.nn.dot_product_attention` lowered to vmapped reductions that
took half of the ViT-S forward (bench/xla_profile.py, docs/BENCHMARKS.md).
On CPU the forward and the backward run one (image, head) at a time
(`lax.map`, `KernelOptions.per_head_attention`): XLA fuses each head's
products and softmax into one kernel, and one head's weights (7.5 MB at
1370 tokens) stay nearer the cache than all heads'. The backward works on
the transposed weights `[keys, queries]`, so that none of its four products
contracts the weights' leading axis, which XLA:CPU runs slowly.

The recomputation is tied to the incoming gradient (`recompute.after`): left
free, XLA:CPU ran every layer's `q k^T` during the forward and kept all 12
(1.08 GB in the ViT-S train step at batch 2). `token_attention` is the form
the ViT blocks call, on the fused qkv projection and in its layout. Its
forward and backward on x86-64 CPUs with AVX2 and FMA are msjax's own
kernels (msjax/kernels/attention_cpu.cc and attention_backward_cpu.cc, XLA
FFI custom calls, faster than XLA's per-head form: docs/BENCHMARKS.md),
where `KernelOptions` has them; XLA's forms here run otherwise.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from msjax.kernels import attention as cpu_attention
from msjax.kernels.model import recompute
from msjax.kernels.options import KernelOptions


def _scaled(q):
  return q * jnp.asarray(q.shape[-1] ** -0.5, q.dtype)  # on q: N x head_dim products, not N x N


def _logits(q, k):
  return jnp.einsum("bhqd,bhkd->bhqk", _scaled(q), k, preferred_element_type=jnp.float32)


def _forward_dense(q, k, v):
  """(output `[B, heads, N, head_dim]`, log-sum-exp `[B, heads, N, 1]` float32)."""
  return _softmax_products(_scaled(q), k, v)


def _softmax_products(q, k, v):
  """`_forward_dense` on a scaled q, any leading axes `[..., N, head_dim]`."""
  logits = jnp.einsum("...qd,...kd->...qk", q, k, preferred_element_type=jnp.float32)
  peak = jnp.max(logits, axis=-1, keepdims=True)
  unnormalized = jnp.exp(logits - peak)
  total = jnp.sum(unnormalized, axis=-1, keepdims=True)
  # Normalized after the product: N x head_dim divides instead of N x N.
  out = jnp.einsum("...qk,...kd->...qd", unnormalized.astype(v.dtype), v,
                   preferred_element_type=jnp.float32)
  return (out / total).astype(v.dtype), peak + jnp.log(total)


def _forward_per_head(q, k, v):
  """`_forward_dense` one (image, head) at a time: the `[N, N]` weights of
  one head stay closer to the cache than those of all heads at once. q is
  scaled once, before the loop, not in each iteration."""
  b, h, n, d = q.shape
  per_head = lambda x: x.reshape(b * h, n, x.shape[-1])
  out, log_sum_exp = lax.map(lambda qkv: _softmax_products(*qkv),
                             (per_head(_scaled(q)), per_head(k), per_head(v)))
  return out.reshape(b, h, n, -1), log_sum_exp.reshape(b, h, n, 1)


def _forward(q, k, v, per_head_on_cpu: bool):
  # Per head on CPU only: on GPUs and TPUs a loop over heads would serialize
  # small kernels.
  cpu = _forward_per_head if per_head_on_cpu else _forward_dense
  return lax.platform_dependent(q, k, v, cpu=cpu, default=_forward_dense)


def token_attention(qkv, heads: int, options: KernelOptions = KernelOptions()):
  """A ViT block's attention in its own token-major layout: qkv
  `[B, N, 3 * width]`, the last axis laid out (3, heads, head_dim) as torch's
  fused qkv projection, -> `[B, N, width]`: `softmax(q k^T / sqrt(head_dim)) v`
  per head, the heads merged.

  Its gradient keeps qkv (the projection's output) and the output in this
  layout (the proj layer's input): with q, k, v split out before the
  attention, XLA kept the projection and the forward's q and k until the
  backward as well. `options` (msjax/kernels/options.py): msjax's kernels or
  XLA's forms, and XLA's per head or batched over heads.
  """
  return _token_attention_traced_once(qkv, heads, options)


def _split_heads(qkv, heads):  # [B, N, 3 * width] -> 3 x [B, heads, N, head_dim]
  b, n, three_width = qkv.shape
  return qkv.reshape(b, n, 3, heads, three_width // (3 * heads)).transpose(2, 0, 3, 1, 4)


def _merge_heads(x):  # [..., B, heads, N, head_dim] -> [..., B, N, heads * head_dim]
  *lead, b, h, n, d = x.shape
  return jnp.moveaxis(x, -3, -2).reshape(*lead, b, n, h * d)


def _unmerge_heads(x, heads):  # the inverse of _merge_heads for one [B, N, width]
  b, n, width = x.shape
  return x.reshape(b, n, heads, width // heads).transpose(0, 2, 1, 3)


def _gradients(q, k, v, out, log_sum_exp, d_out, per_head_on_cpu: bool = True):
  """(d_q, d_k, d_v) `[B, heads, N, head_dim]`, recomputing the weights: on
  CPU one (image, head) at a time, elsewhere batched."""
  # Softmax's backward: sum_k weights * d_weights is sum_d out * d_out per query.
  row = jnp.sum(d_out.astype(jnp.float32) * out.astype(jnp.float32), axis=-1, keepdims=True)
  # Tied: else XLA:CPU computes every layer's q k^T in the forward, and on
  # CPU copies k and v into the per-head loop's layout there.
  q, k, v = (recompute.after(x, d_out) for x in (q, k, v))
  cpu = _gradients_per_head if per_head_on_cpu else _gradients_dense
  return lax.platform_dependent(q, k, v, log_sum_exp, row, d_out, cpu=cpu, default=_gradients_dense)


def _gradients_per_head(q, k, v, log_sum_exp, row, d_out):
  """`_gradients_dense` one (image, head) at a time, key-major, for XLA:CPU:
  one head's `[N, N]` products (7.5 MB at 1370 tokens) stay nearer the
  cache, and with the weights transposed d_v and d_k are plain products,
  not ones that contract the weights' leading axis."""
  b, h, n, d = q.shape
  per_head = lambda x: x.reshape(b * h, n, x.shape[-1])
  grads = lax.map(lambda args: _head_gradients(*args),
                  tuple(map(per_head, (_scaled(q), k, v, log_sum_exp, row, d_out))))
  d_q, d_k, d_v = (g.reshape(b, h, n, d) for g in grads)
  return _scaled(d_q), d_k, d_v


def _head_gradients(q, k, v, log_sum_exp, row, d_out):
  """One head's gradients, q scaled, all `[N, head_dim]` (log_sum_exp and row
  `[N, 1]`), from the transposed weights `[N_keys, N_queries]`; d_q unscaled."""
  f32 = jnp.float32
  weights_t = jnp.exp(jnp.einsum("kd,qd->kq", k, q, preferred_element_type=f32) - log_sum_exp.T)
  d_v = jnp.einsum("kq,qd->kd", weights_t.astype(v.dtype), d_out)
  d_weights_t = jnp.einsum("kd,qd->kq", v, d_out, preferred_element_type=f32)
  d_logits_t = (weights_t * (d_weights_t - row.T)).astype(q.dtype)
  d_q = jnp.einsum("kq,kd->qd", d_logits_t, k)
  d_k = jnp.einsum("kq,qd->kd", d_logits_t, q)
  return d_q, d_k, d_v


def _gradients_dense(q, k, v, log_sum_exp, row, d_out):
  weights = jnp.exp(_logits(q, k) - log_sum_exp)  # [B, heads, N, N], float32
  d_v = jnp.einsum("bhqk,bhqd->bhkd", weights.astype(v.dtype), d_out)
  d_weights = jnp.einsum("bhqd,bhkd->bhqk", d_out, v, preferred_element_type=jnp.float32)
  d_logits = (weights * (d_weights - row)).astype(q.dtype)
  d_q = _scaled(jnp.einsum("bhqk,bhkd->bhqd", d_logits, k))
  d_k = jnp.einsum("bhqk,bhqd->bhkd", d_logits, _scaled(q))
  return d_q, d_k, d_v



@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _token_attention(qkv, heads, options):
  return _token_attention_fwd(qkv, heads, options)[0]


def _token_attention_fwd(qkv, heads, options):
  out, log_sum_exp = _token_forward(qkv, heads, options)
  return out, (qkv, out, log_sum_exp)


def _token_forward(qkv, heads, options: KernelOptions):
  """(out `[B, N, width]`, log-sum-exp `[B, heads, N, 1]`): on CPU msjax's
  kernel (msjax/kernels/attention_cpu.cc) where it runs and
  `options.attention_forward`, else XLA's."""
  def xla(qkv):
    out, log_sum_exp = _forward(*_split_heads(qkv, heads), options.per_head_attention)
    return _merge_heads(out), log_sum_exp
  if options.attention_forward and cpu_attention.supported(qkv, heads):
    return lax.platform_dependent(qkv, cpu=lambda qkv: cpu_attention.token_attention_forward(qkv, heads),
                                  default=xla)
  return xla(qkv)


def _token_attention_bwd(heads, options, residuals, d_out):
  """qkv's gradient: on CPU msjax's kernel
  (msjax/kernels/attention_backward_cpu.cc) where it runs and
  `options.attention_backward`, else XLA's."""
  def xla(qkv, out, log_sum_exp, d_out):
    # `_gradients` ties q, k and v to d_out, so the split is not the forward's:
    # else XLA merged the two and kept the forward's q and k besides qkv.
    grads = _gradients(*_split_heads(qkv, heads), _unmerge_heads(out, heads), log_sum_exp,
                       _unmerge_heads(d_out, heads), options.per_head_attention)
    b, n, three_width = qkv.shape
    d_qkv = _merge_heads(jnp.stack(grads))  # [3, B, N, width]
    return jnp.moveaxis(d_qkv, 0, 2).reshape(b, n, three_width)
  qkv = residuals[0]
  if options.attention_backward and cpu_attention.supported(qkv, heads) and d_out.dtype == jnp.float32:
    kernel = lambda *args: cpu_attention.token_attention_backward(*args, heads)
    return (lax.platform_dependent(*residuals, d_out, cpu=kernel, default=xla),)
  return (xla(*residuals, d_out),)


_token_attention.defvjp(_token_attention_fwd, _token_attention_bwd)
# Traced once per shapes, not once per block (conv.py's _conv2d_traced_once).
_token_attention_traced_once = jax.jit(_token_attention, static_argnums=(1, 2))
