"""DAv2's residual conv unit: relu, conv, relu, conv, plus the input.

  unit(x) = conv2(relu(conv1(relu(x)) + b1)) + b2 + x    (3x3 convs, padding 1)

On CPU, where msjax's Winograd kernel runs the convs
(msjax/kernels/conv.py's `fused_forward`), the ReLUs, biases and the sum
run inside the two convs: the first ReLU as the conv copies its input rows,
the rest as it stores each output. XLA ran each as a pass of its own over
the map, reading and writing `[8, 148, 148, 64]` (45 MB) in the 16-head
multi_anchor program's largest fusion blocks.

Only the forward is fused. Under a gradient the unit is the plain form
above, and its gradients are autodiff's of that form (msjax/kernels/model/conv.py's
conv2d): the same ops as before, at the same cost.
"""

from __future__ import annotations

import functools

import jax
from jax import lax

from msjax.kernels import conv as cpu_conv
from msjax.kernels.model import conv
from msjax.kernels.options import KernelOptions

PAD = ((1, 1), (1, 1))


def plain(x, k1, b1, k2, b2, options: KernelOptions = KernelOptions()):
  """The unit as separate ops: x `[B, H, W, C]`, kernels `[3, 3, C, C]`, biases `[C]`."""
  out = conv.conv2d(jax.nn.relu(x), k1, PAD, False, options) + b1
  out = conv.conv2d(jax.nn.relu(out), k2, PAD, False, options) + b2
  return out + x


def _fused(x, k1, b1, k2, b2, options):
  hidden = cpu_conv.fused_forward(x, k1, PAD, b1, relu_input=True, relu_output=True, options=options)
  return cpu_conv.fused_forward(hidden, k2, PAD, b2, residual=x, options=options)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _unit(x, k1, b1, k2, b2, options):
  return lax.platform_dependent(x, k1, b1, k2, b2, cpu=functools.partial(_fused, options=options),
                                default=functools.partial(plain, options=options))


def _unit_fwd(x, k1, b1, k2, b2, options):
  return jax.vjp(functools.partial(plain, options=options), x, k1, b1, k2, b2)  # the residuals: plain's own


def _unit_bwd(options, plain_vjp, d_out):
  del options
  return plain_vjp(d_out)


_unit.defvjp(_unit_fwd, _unit_bwd)
_unit_traced_once = jax.jit(_unit, static_argnums=5)  # traced once per shapes (conv.py's _conv2d_traced_once)


def residual_unit(x, k1, b1, k2, b2, options: KernelOptions = KernelOptions()):
  """`plain(...)`'s values; its forward fused on CPU where the kernel runs
  and `options.fused_residual_unit`."""
  if cpu_conv.fused_supported(x, k1, PAD, options) and all(a.dtype == x.dtype for a in (k1, b1, k2, b2)):
    return _unit_traced_once(x, k1, b1, k2, b2, options)
  return plain(x, k1, b1, k2, b2, options)
