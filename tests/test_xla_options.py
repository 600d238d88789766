"""msjax's CPU compiler options: convolutions left to XLA, dots still YNNPACK's, same values."""

import re

import jax
import numpy as np
import pytest

from msjax import parallel, xla_options
from msjax.train import step as step_lib

pytestmark = pytest.mark.skipif(jax.default_backend() != "cpu", reason="CPU compiler options")


def _conv_and_dot(x, kernel, w):
  """A DPT head's 3x3 conv and a ViT's matmul: [B, H, W, C] -> ([B, H, W, C], [B, H, W, C])."""
  y = jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
  return y, x @ w


def _args():
  keys = jax.random.split(jax.random.key(0), 3)
  return (jax.random.normal(keys[0], (2, 16, 16, 32)), jax.random.normal(keys[1], (3, 3, 32, 32)) * 0.1,
          jax.random.normal(keys[2], (32, 32)) * 0.1)


def _ynn_ops(hlo: str) -> set[str]:
  """The opcodes inside the computations that YNNPACK fusions call, from compiled HLO text."""
  called = {re.search(r"calls=%([\w.\-]+)", line).group(1)
            for line in hlo.splitlines() if '"kind":"__ynn_fusion"' in line}
  ops, current = set(), None
  for line in hlo.splitlines():
    header = re.match(r"^%([\w.\-]+) \(", line)
    if header:
      current = header.group(1)
    elif line.startswith("}"):
      current = None
    elif current in called:
      ops.update(re.findall(r"= \S+ ([a-z\-]+)\(", line))
  return ops


def test_options_leave_convolutions_to_xla_and_dots_to_ynnpack():
  args = _args()
  default = _ynn_ops(jax.jit(_conv_and_dot).lower(*args).compile().as_text())
  # The premise: XLA's defaults give YNNPACK the convolution. If a jaxlib stops
  # doing so, the option has nothing left to do and should go.
  assert {"convolution", "dot"} <= default, default
  ours = _ynn_ops(jax.jit(_conv_and_dot, compiler_options=xla_options.compiler_options())
                  .lower(*args).compile().as_text())
  assert "dot" in ours and "convolution" not in ours, ours


def test_options_do_not_change_the_values():
  args = _args()
  ours = jax.jit(_conv_and_dot, compiler_options=xla_options.compiler_options())(*args)
  x, kernel, w = (np.asarray(a, np.float64) for a in args)
  padded = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
  conv = sum(padded[:, i:i + 16, j:j + 16] @ kernel[i, j] for i in range(3) for j in range(3))
  np.testing.assert_allclose(ours[0], conv, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(ours[1], x @ w, rtol=1e-5, atol=1e-5)


def test_only_on_cpu():
  assert xla_options.compiler_options("cpu") == xla_options.CPU
  assert xla_options.compiler_options("gpu") is None and xla_options.compiler_options("tpu") is None
  assert xla_options.fast_compile_options("gpu") is None


def test_the_train_step_is_compiled_with_them():
  mesh = parallel.make_mesh(1, 1, devices=jax.devices()[:1])
  x, kernel, w = _args()
  state = dict(kernel=kernel, w=w)
  shardings = jax.tree.map(lambda _: parallel.replicated(mesh), state)

  def step(state, batch):  # the shape of a train step: (new state, metrics)
    # Unreduced: YNNPACK's reductions take in the convolution they reduce.
    y, z = _conv_and_dot(batch["x"], state["kernel"], state["w"])
    return state, dict(y=y, z=z)

  jitted = step_lib.jit_train_step(step, mesh, shardings)
  ops = _ynn_ops(jitted.lower(state, dict(x=x)).compile().as_text())
  assert "dot" in ops and "convolution" not in ops, ops


def test_a_rejected_option_is_dropped_with_a_warning():
  with pytest.warns(UserWarning, match="rejects"):
    assert not xla_options._accepted((("xla_cpu_experimental_ynn_fusion_type", "NOT_A_FUSION_TYPE"),))
