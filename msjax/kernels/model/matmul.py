"""Dense matmuls with bfloat16 inputs and float32 accumulation (`matmul_dtype`).

On CPUs with AMX (Intel Sapphire Rapids and later) XLA:CPU multiplies on
the AMX tiles only a bfloat16 dot that accumulates into float32
(`preferred_element_type=float32`): several times the float32 rate, and
that of a bfloat16 dot that returns bfloat16, which is what
`dtype="bfloat16"` alone gives (bench/matmul.py, docs/BENCHMARKS.md).
XLA:CPU ignores `precision` and the dot algorithm presets (a float32 dot
gave identical results under every one), so the rounding is explicit here.

With `matmul_dtype="bfloat16"` each Dense layer of the encoder (qkv, proj,
MLP) rounds both its input and its kernel to bfloat16 and accumulates in
float32; the activations, LayerNorm, softmax, residuals and the heads stay
in the model's `dtype`. The attention products and the 3x3 convs are left
out, measured no faster: the attention is bound by its softmax's `exp`, and
XLA:CPU's convolution does not use AMX (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

MATMUL_DTYPES = {"float32": None, "bfloat16": jnp.bfloat16}  # None: the model's dtype


def _product(x, y, matmul_dtype, spec):
  return jnp.einsum(spec, x.astype(matmul_dtype), y.astype(matmul_dtype),
                    preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _rounded_matmul(x, kernel, matmul_dtype):
  return _product(x, kernel, matmul_dtype, "...k,kn->...n")


def _rounded_matmul_fwd(x, kernel, matmul_dtype):
  # The rounded operands are the residuals: half the memory of float32 ones.
  dtypes = jnp.zeros((), x.dtype), jnp.zeros((), kernel.dtype)  # what the gradients are cast to
  x, kernel = x.astype(matmul_dtype), kernel.astype(matmul_dtype)
  return _product(x, kernel, matmul_dtype, "...k,kn->...n"), (x, kernel, dtypes)


def _rounded_matmul_bwd(matmul_dtype, residuals, d_out):
  # The gradient products are rounded the same way, so they run on AMX too.
  # Autodiff's own transpose multiplies the float32 cotangent by the bfloat16
  # operand, which XLA:CPU runs as a float32 dot, and rounds the gradient to
  # bfloat16 after it: as accurate, but about as slow as float32
  # (docs/BENCHMARKS.md).
  x, kernel, (x_dtype, kernel_dtype) = residuals
  d_x = _product(d_out, kernel, matmul_dtype, "...n,kn->...k")
  d_kernel = _product(x.reshape(-1, x.shape[-1]), d_out.reshape(-1, d_out.shape[-1]),
                      matmul_dtype, "mk,mn->kn")
  return d_x.astype(x_dtype.dtype), d_kernel.astype(kernel_dtype.dtype)


_rounded_matmul.defvjp(_rounded_matmul_fwd, _rounded_matmul_bwd)


def rounded_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None,
                        *, matmul_dtype):
  """A Dense layer's `lax.dot_general` (`lhs [..., k]`, `rhs [k, n]`) with both
  operands rounded to `matmul_dtype` and float32 accumulation, forward and
  gradients; returned in the operands' common dtype (gradients in each
  operand's)."""
  del precision, preferred_element_type  # XLA:CPU ignores the one; the other is float32 by design
  if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or rhs.ndim != 2:
    raise ValueError(f"rounded_dot_general: only a Dense layer's contraction ([..., k] x [k, n]), "
                     f"got dimension_numbers {dimension_numbers} for shapes {lhs.shape} x {rhs.shape}")
  out_dtype = jnp.result_type(lhs, rhs)
  return _rounded_matmul(lhs, rhs, matmul_dtype).astype(out_dtype)


def dense_product(dot_general, x, kernel):
  """A Dense layer's product `x [..., k] @ kernel [k, n]` by `dot_general`
  (lax.dot_general or what `dot_general(matmul_dtype)` returns)."""
  return dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))


def dot_general(matmul_dtype=None):
  """The `dot_general` for `nn.Dense(dot_general=...)`: XLA's own for None."""
  if matmul_dtype is None:
    return lax.dot_general
  return functools.partial(rounded_dot_general, matmul_dtype=matmul_dtype)
