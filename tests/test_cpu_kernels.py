"""msjax's CPU kernels (msjax/kernels: the attention forward and backward, the
conv forward, direct and Winograd, and kernel gradient): values against NumPy, the model's use of them against
XLA's ops, sharded jits, and the fallback where they cannot be built."""

import functools
import importlib.util
import os
import pathlib
import re
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax import lax

from msjax.kernels import attention as cpu_attention
from msjax.kernels import conv as cpu_conv
from msjax.kernels import library
from msjax.kernels.model import conv, output_layers
from msjax.kernels.model.attention import token_attention
from msjax.kernels.options import KernelOptions
import training_run
from test_conv import numpy_kernel_gradient

# Skipped only where the CPU (or MSJAX_CPU_KERNELS=0) rules the kernels out;
# where they should build, a failed build fails these tests.
needs_kernels = pytest.mark.skipif(library.unsupported_reason() is not None,
                                   reason=f"msjax's CPU kernels: {library.unsupported_reason()}")


@needs_kernels
def test_the_kernels_build_and_load_on_this_cpu():
  assert library.available()


def numpy_attention(qkv, heads):
  """(out `[..., N, width]`, log-sum-exp `[..., heads, N, 1]`) in float64."""
  *lead, n, three_width = qkv.shape
  d = three_width // (3 * heads)
  parts = np.asarray(qkv, np.float64).reshape(*lead, n, 3, heads, d)
  q, k, v = (np.moveaxis(parts[..., i, :, :], -2, -3) for i in range(3))  # [..., heads, N, d]
  logits = q @ np.swapaxes(k, -1, -2) / np.sqrt(d)
  peak = logits.max(-1, keepdims=True)
  weights = np.exp(logits - peak)
  total = weights.sum(-1, keepdims=True)
  out = np.moveaxis((weights / total) @ v, -3, -2).reshape(*lead, n, heads * d)
  return out, peak + np.log(total)


@needs_kernels
@pytest.mark.parametrize("batch, tokens, heads, head_dim", [
    (1, 1, 1, 16),     # one query and one key
    (2, 37, 3, 16),    # tokens past a 16-key panel and a 24-query block
    (1, 70, 2, 32),
    (2, 150, 2, 64),   # ViT-S's head_dim
])
def test_token_attention_forward_matches_numpy(batch, tokens, heads, head_dim):
  rng = np.random.default_rng(tokens)
  # Logits up to ~100: exp overflows float32 unless the row's peak is taken out.
  qkv = rng.normal(size=(batch, tokens, 3 * heads * head_dim)).astype(np.float32) * 3
  out, log_sum_exp = jax.jit(lambda x: cpu_attention.token_attention_forward(x, heads))(qkv)
  want_out, want_lse = numpy_attention(qkv, heads)
  assert out.shape == want_out.shape and log_sum_exp.shape == want_lse.shape
  # float32 sums: XLA's own attention is up to 1.5e-5 (out) and 6e-6
  # (log-sum-exp, ~20 here) off the same float64 reference, the kernel 3.3e-5
  # and 1.1e-5 (its 64-term dot products are one chain of FMAs).
  np.testing.assert_allclose(out, want_out, rtol=0, atol=6e-5)
  np.testing.assert_allclose(log_sum_exp, want_lse, rtol=0, atol=3e-5)


@needs_kernels
def test_token_attention_forward_under_vmap():
  """Leading axes (a vmap's included) are folded into the batch."""
  rng = np.random.default_rng(0)
  qkv = rng.normal(size=(3, 2, 29, 3 * 2 * 16)).astype(np.float32)
  out, log_sum_exp = jax.jit(jax.vmap(lambda x: cpu_attention.token_attention_forward(x, 2)))(qkv)
  want_out, want_lse = numpy_attention(qkv, 2)
  np.testing.assert_allclose(out, want_out, atol=2e-5)
  np.testing.assert_allclose(log_sum_exp, want_lse, atol=2e-5)


@needs_kernels
def test_token_attention_forward_rejects_a_head_dim_it_cannot_tile():
  qkv = jnp.ones((1, 8, 3 * 2 * 8), jnp.float32)
  assert not cpu_attention.supported(qkv, 2)
  with pytest.raises(Exception, match="head_dim must be a multiple of 16"):
    jax.block_until_ready(cpu_attention.token_attention_forward(qkv, 2))


def numpy_attention_grad(qkv, d_out, heads):
  """qkv's gradient `[..., N, 3 * width]` in float64, from the weights
  normalized directly (not from a log-sum-exp)."""
  *lead, n, three_width = qkv.shape
  d = three_width // (3 * heads)
  parts = np.asarray(qkv, np.float64).reshape(*lead, n, 3, heads, d)
  q, k, v = (np.moveaxis(parts[..., i, :, :], -2, -3) for i in range(3))  # [..., heads, N, d]
  d_out = np.moveaxis(np.asarray(d_out, np.float64).reshape(*lead, n, heads, d), -2, -3)
  logits = q @ np.swapaxes(k, -1, -2) / np.sqrt(d)
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  d_v = np.swapaxes(weights, -1, -2) @ d_out
  d_weights = d_out @ np.swapaxes(v, -1, -2)
  d_logits = weights * (d_weights - (d_weights * weights).sum(-1, keepdims=True)) / np.sqrt(d)
  grads = np.stack([d_logits @ k, np.swapaxes(d_logits, -1, -2) @ q, d_v], -4)  # [..., 3, heads, N, d]
  return np.moveaxis(grads, -2, -4).reshape(*lead, n, three_width)


@needs_kernels
@pytest.mark.parametrize("batch, tokens, heads, head_dim", [
    (1, 1, 1, 16),     # one query and one key
    (2, 37, 3, 16),    # a key block (48) with padding, queries past a 6-row tile
    (1, 70, 2, 32),    # two key blocks; one head per thread too few: each head's keys split
    (2, 150, 2, 64),   # ViT-S's head_dim, past a 96-query chunk
    (1, 300, 1, 64),   # one head: its 7 key blocks split into groups, their d_q summed
])
def test_token_attention_backward_matches_numpy(batch, tokens, heads, head_dim):
  rng = np.random.default_rng(tokens)
  qkv = rng.normal(size=(batch, tokens, 3 * heads * head_dim)).astype(np.float32) * 3
  d_out = rng.normal(size=(batch, tokens, heads * head_dim)).astype(np.float32)
  out, log_sum_exp = jax.jit(lambda x: cpu_attention.token_attention_forward(x, heads))(qkv)
  d_qkv = jax.jit(lambda *a: cpu_attention.token_attention_backward(*a, heads))(qkv, out, log_sum_exp, d_out)
  want = numpy_attention_grad(qkv, d_out, heads)
  assert d_qkv.shape == want.shape
  # Gradients up to ~30 here: XLA's own backward is up to 1.8e-4 off the
  # same float64 reference, the kernel 1.2e-4.
  np.testing.assert_allclose(d_qkv, want, rtol=0, atol=4e-4)


@needs_kernels
def test_token_attention_backward_under_vmap_with_unbatched_arguments():
  """A vmap over d_out alone: the other arguments are broadcast to it."""
  rng = np.random.default_rng(2)
  qkv = rng.normal(size=(2, 29, 3 * 2 * 16)).astype(np.float32)
  d_outs = rng.normal(size=(3, 2, 29, 2 * 16)).astype(np.float32)
  out, log_sum_exp = cpu_attention.token_attention_forward(qkv, 2)
  backward = lambda d_out: cpu_attention.token_attention_backward(qkv, out, log_sum_exp, d_out, 2)
  d_qkv = jax.jit(jax.vmap(backward))(d_outs)
  for d_out, got in zip(d_outs, d_qkv):
    np.testing.assert_allclose(got, numpy_attention_grad(qkv, d_out, 2), atol=2e-5)


@needs_kernels
def test_token_attention_backward_rejects_mismatched_arguments():
  qkv = jnp.ones((1, 8, 3 * 2 * 16), jnp.float32)
  out, log_sum_exp = cpu_attention.token_attention_forward(qkv, 2)
  with pytest.raises(Exception, match="out, d_out or log_sum_exp does not match qkv"):
    jax.block_until_ready(cpu_attention.token_attention_backward(qkv, out, log_sum_exp, out[:, :4], 2))


def _compiled(fn, *args):
  return jax.jit(fn).lower(*args).compile()


@needs_kernels
def test_model_attention_uses_the_kernels_and_matches_xla():
  """token_attention's value and gradient with both kernels, with the
  forward's alone (XLA's backward from the kernel's log-sum-exp), the
  backward's alone (from XLA's) and with neither: the custom calls where
  `KernelOptions` says, the same values."""
  rng = np.random.default_rng(1)
  heads, head_dim = 2, 32
  qkv = jnp.asarray(rng.normal(size=(2, 53, 3 * heads * head_dim)) * 2, jnp.float32)
  d_out = jnp.asarray(rng.normal(size=(2, 53, heads * head_dim)), jnp.float32)

  def value_and_grad(qkv, options):
    out, vjp = jax.vjp(lambda t: token_attention(t, heads, options), qkv)
    return out, vjp(d_out)[0]

  results = {}
  for forward, backward in ((True, True), (True, False), (False, True), (False, False)):
    options = KernelOptions(attention_forward=forward, attention_backward=backward)
    text = (compiled := _compiled(lambda t: value_and_grad(t, options), qkv)).as_text()
    assert ("msjax_token_attention_forward" in text) == forward
    assert ("msjax_token_attention_backward" in text) == backward
    results[forward, backward] = compiled(qkv)
  xla = results[False, False]
  for kernels in (results[True, True], results[True, False], results[False, True]):
    for got, want in zip(kernels, xla):
      np.testing.assert_allclose(got, want, atol=3e-5)
  want_out = numpy_attention(np.asarray(qkv), heads)[0]
  np.testing.assert_allclose(results[True, True][0], want_out, atol=2e-5)
  np.testing.assert_allclose(results[True, True][1], numpy_attention_grad(np.asarray(qkv), np.asarray(d_out), heads),
                             atol=1e-4)


@needs_kernels
def test_bfloat16_keeps_xla_attention():
  qkv = jnp.ones((1, 8, 3 * 2 * 16), jnp.bfloat16)
  assert not cpu_attention.supported(qkv, 2)
  text = _compiled(lambda t: jax.vjp(lambda x: token_attention(x, 2), t)[1](t[..., :32])[0], qkv).as_text()
  assert "msjax_token_attention" not in text


_SHARDED = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from msjax.kernels.model.attention import token_attention
mesh = Mesh(np.array(jax.devices()), ("data",))
qkv = np.random.default_rng(0).normal(size=(4, 37, 3 * 2 * 16)).astype(np.float32)
sharded = jax.device_put(qkv, NamedSharding(mesh, P("data")))
value_and_grad = jax.value_and_grad(lambda t: jnp.sum(token_attention(t, 2) ** 2))
compiled = jax.jit(lambda t: (token_attention(t, 2), value_and_grad(t)[1])).lower(sharded).compile()
text = compiled.as_text()
out, grad = compiled(sharded)
alone, alone_grad = jax.jit(lambda t: (token_attention(t, 2), value_and_grad(t)[1]))(qkv)
print(text.count('custom_call_target="msjax_token_attention_forward"'),
      text.count('custom_call_target="msjax_token_attention_backward"'), "all-gather" in text,
      out.sharding.spec == P("data") and grad.sharding.spec == P("data"),
      max(float(jnp.abs(out - alone).max()), float(jnp.abs(grad - alone_grad).max())))
"""


@needs_kernels
def test_a_batch_sharded_jit_runs_the_kernels_on_each_devices_part():
  """Over 2 CPU devices: each runs the kernels on its half of the batch (no
  all-gather of qkv), and the output and qkv's gradient stay sharded, with
  the same values."""
  done = _fresh_process(_SHARDED, XLA_FLAGS=training_run.xla_flags(2), JAX_PLATFORMS="cpu")
  forward, backward, gathered, sharded, diff = done.stdout.split()
  assert (forward, backward, gathered, sharded) == ("1", "1", "False", "True"), done.stdout
  assert float(diff) < 1e-5


def _fresh_process(code, *args, **env):
  return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                        env={**os.environ, **env}, check=True)


def test_a_failed_build_warns_once_and_falls_back(tmp_path):
  """No compiler: one warning, `available()` False, and the model's
  attention runs XLA's ops with the same values."""
  code = ("import warnings, jax, jax.numpy as jnp\n"
          "from msjax.kernels import library\n"
          "from msjax.kernels.model.attention import token_attention\n"
          "with warnings.catch_warnings(record=True) as caught:\n"
          "  warnings.simplefilter('always')\n"
          "  ok = [library.available(), library.available()]\n"
          "  out = jax.jit(lambda t: token_attention(t, 2))(jnp.ones((1, 8, 96)))\n"
          "print(ok, len([w for w in caught if 'CPU kernels are off' in str(w.message)]), float(out.sum()))\n")
  done = _fresh_process(code, CXX="no-such-compiler", MSJAX_CACHE_DIR=str(tmp_path))
  assert done.stdout.split() == ["[False,", "False]", "1", "256.0"], done.stdout + done.stderr
  assert not list(tmp_path.rglob("*.so"))


def test_a_compiler_error_warns_once_and_leaves_nothing_behind(tmp_path):
  """A compiler that fails (`false`): one warning naming the failed build,
  and neither a library nor the build's temporary files in the cache."""
  code = ("import warnings\n"
          "from msjax.kernels import library\n"
          "with warnings.catch_warnings(record=True) as caught:\n"
          "  warnings.simplefilter('always')\n"
          "  ok = [library.available(), library.available()]\n"
          "print(ok, [str(w.message) for w in caught])\n")
  done = _fresh_process(code, CXX="false", MSJAX_CACHE_DIR=str(tmp_path))
  assert done.stdout.startswith("[False, False] [\"msjax's CPU kernels are off (building msjax's CPU kernels "
                                "failed: false"), done.stdout + done.stderr
  assert done.stdout.count("CPU kernels are off") == 1
  assert [p.name for p in tmp_path.rglob("*")] == ["kernels"]


def test_kernels_can_be_turned_off_without_a_warning(tmp_path):
  code = ("import warnings\nwarnings.simplefilter('error')\n"
          "from msjax.kernels import library\nprint(library.available())\n")
  done = _fresh_process(code, MSJAX_CPU_KERNELS="0", MSJAX_CACHE_DIR=str(tmp_path))
  assert done.stdout.strip() == "False", done.stderr


def test_another_cpu_falls_back_without_a_warning(monkeypatch):
  """A CPU without AVX2 (or not x86-64) is expected, not an error: no build
  is tried, nothing is warned, and the model's attention is XLA's."""
  monkeypatch.setattr(library, "_cpu_has_avx2_fma", lambda: False)
  library.available.cache_clear()
  try:
    with warnings.catch_warnings():
      warnings.simplefilter("error")
      assert library.unsupported_reason() is not None and not library.available()
      qkv = jnp.ones((1, 8, 3 * 2 * 16), jnp.float32)
      assert not cpu_attention.supported(qkv, 2)
  finally:
    library.available.cache_clear()  # the next test finds the real CPU again


@needs_kernels
def test_the_library_is_built_once_per_source(tmp_path):
  """A second process finds the cached library instead of compiling again."""
  code = "from msjax.kernels import library\nprint(library.build())\n"
  first = _fresh_process(code, MSJAX_CACHE_DIR=str(tmp_path)).stdout.strip()
  stamp = os.stat(first).st_mtime_ns
  second = _fresh_process(code, MSJAX_CACHE_DIR=str(tmp_path)).stdout.strip()
  assert second == first and os.stat(second).st_mtime_ns == stamp
  assert first.startswith(str(tmp_path))



@needs_kernels
@pytest.mark.parametrize("shape, kernel_hw, padding, out_channels", [
    ((1, 5, 7, 2), (3, 3), ((1, 1), (1, 1)), 16),     # kw * C_in = 6: one row tile
    ((2, 9, 11, 32), (3, 3), ((1, 1), (1, 1)), 32),   # the DPT output convs' channels
    ((3, 17, 19, 48), (3, 3), ((1, 1), (1, 1)), 64),  # layer1_rn's; more rows than a work item
    ((2, 20, 13, 6), (1, 1), ((0, 0), (0, 0)), 16),   # one tap
    ((1, 10, 12, 16), (3, 3), ((0, 2), (2, 0)), 32),  # uneven padding
    ((2, 3, 4, 5, 6), (3, 2), ((1, 0), (0, 1)), 16),  # two leading axes, an uneven kernel
])
def test_conv_kernel_gradient_matches_numpy(shape, kernel_hw, padding, out_channels):
  rng = np.random.default_rng(sum(shape))
  kh, kw = kernel_hw
  x = rng.normal(size=shape).astype(np.float32)
  ho, wo = shape[-3] + sum(padding[0]) - kh + 1, shape[-2] + sum(padding[1]) - kw + 1
  dy = rng.normal(size=(*shape[:-3], ho, wo, out_channels)).astype(np.float32)
  kernel_shape = (kh, kw, shape[-1], out_channels)
  assert cpu_conv.supported(x, dy, kernel_shape, padding)
  got = jax.jit(lambda x, dy: cpu_conv.kernel_gradient(x, dy, kernel_shape, padding))(x, dy)
  want = numpy_kernel_gradient(x, dy, kh, kw, padding)
  # Sums of up to ~2000 products of N(0, 1) values, ~45 in size: float32's
  # rounding, 3e-5 off at most here.
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-4 * max(1.0, np.abs(want).max() / 10))


def numpy_conv(x, kernel, padding):
  """y[..., h, w, :] = sum over i, j of x_pad[..., h + i, w + j, :] K[i, j] in float64."""
  lead = x.shape[:-3]
  x = np.asarray(x, np.float64).reshape(-1, *x.shape[-3:])
  kh, kw = kernel.shape[:2]
  xp = np.pad(x, ((0, 0), *padding, (0, 0)))
  ho, wo = xp.shape[1] - kh + 1, xp.shape[2] - kw + 1
  out = sum(np.einsum("bhwc,cd->bhwd", xp[:, i:i + ho, j:j + wo], np.asarray(kernel[i, j], np.float64))
            for i in range(kh) for j in range(kw))
  return out.reshape(*lead, ho, wo, kernel.shape[-1])


@needs_kernels
@pytest.mark.parametrize("shape, kernel_hw, padding, out_channels", [
    ((1, 5, 7, 3), (3, 3), ((1, 1), (1, 1)), 16),      # 7 pixels a row: one tile and a ragged one
    ((2, 9, 12, 32), (3, 3), ((1, 1), (1, 1)), 32),    # the output convs' channels, whole tiles
    ((2, 70, 19, 48), (3, 3), ((1, 1), (1, 1)), 64),   # layer1_rn's; 8 rows a work item
    ((2, 20, 13, 5), (1, 1), ((0, 0), (0, 0)), 48),    # one tap
    ((1, 10, 12, 16), (3, 3), ((0, 2), (2, 0)), 32),   # uneven padding
    ((1, 12, 9, 16), (3, 3), ((2, 2), (2, 2)), 16),    # an input gradient's padding (kh - 1)
    ((2, 3, 4, 5, 6), (2, 4), ((1, 0), (3, 0)), 16),   # two leading axes, an uneven kernel
    ((1, 6, 7, 200), (3, 3), ((1, 1), (1, 1)), 16),    # 600 inputs a tap row: two chunks of the kernel
])
def test_conv_forward_matches_numpy(shape, kernel_hw, padding, out_channels):
  rng = np.random.default_rng(sum(shape))
  x = rng.normal(size=shape).astype(np.float32)
  kernel = rng.normal(size=(*kernel_hw, shape[-1], out_channels)).astype(np.float32)
  assert cpu_conv.forward_supported(x, kernel, padding)
  got = jax.jit(lambda x, k: cpu_conv.forward(x, k, padding, tile=0))(x, kernel)
  want = numpy_conv(x, kernel, padding)
  assert got.shape == want.shape
  # Sums of up to 1800 products of N(0, 1) values: float32's rounding.
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * max(1.0, np.abs(want).max()))


def forward_targets(compiled_text: str) -> list[str]:
  """The conv forward kernels a compiled program calls, in order."""
  return re.findall(r'custom_call_target="(msjax_conv_(?:forward|winograd))"', compiled_text)


@needs_kernels
@pytest.mark.parametrize("tile", [2, 4])
@pytest.mark.parametrize("kernel_hw", [(3, 3), (3, 1)])
@pytest.mark.parametrize("shape, padding, out_channels", [
    ((1, 5, 7, 8), ((1, 1), (1, 1)), 16),      # smaller than one 4x4 tile's rows, ragged columns
    ((2, 9, 12, 32), ((1, 1), (1, 1)), 96),    # the output convs' channels (96: a 3x1 conv's 3 x 32)
    ((2, 70, 19, 48), ((1, 1), (1, 1)), 64),   # layer1_rn's channels, many tile rows
    ((1, 10, 12, 16), ((0, 2), (2, 0)), 32),   # uneven padding
    ((1, 12, 9, 16), ((2, 2), (2, 2)), 16),    # an input gradient's padding (kh - 1)
    ((2, 3, 4, 5, 8), ((1, 0), (0, 1)), 16),   # two leading axes, one-sided padding
    ((1, 6, 57, 200), ((1, 1), (1, 1)), 16),   # 15 tiles of 4 a row (57 of 1 for 3x1): more than one chunk
])
def test_conv_winograd_matches_numpy(shape, padding, out_channels, kernel_hw, tile):
  rng = np.random.default_rng(sum(shape) + tile + kernel_hw[1])
  x = rng.normal(size=shape).astype(np.float32)
  kernel = rng.normal(size=(*kernel_hw, shape[-1], out_channels)).astype(np.float32)
  assert cpu_conv.winograd_supported(x, kernel, padding)
  compiled = jax.jit(lambda x, k: cpu_conv.forward(x, k, padding, tile=tile)).lower(x, kernel).compile()
  assert forward_targets(compiled.as_text()) == ["msjax_conv_winograd"]
  got = compiled(x, kernel)
  want = numpy_conv(x, kernel, padding)
  assert got.shape == want.shape
  # The transforms' rounding: at most 4e-7 (m = 2) and 8e-6 (m = 4) of the
  # largest value in these cases, against 1e-6 for the direct kernel.
  bound = {2: 2e-6, 4: 2e-5}[tile]
  np.testing.assert_allclose(got, want, rtol=0, atol=bound * np.abs(want).max())


@needs_kernels
def test_winograd_tile_by_width_and_channels():
  padding = ((1, 1), (1, 1))
  tile = lambda h, w, c, d=64, k=(3, 3), **options: cpu_conv.winograd_tile(
      jnp.zeros((1, h, w, c), jnp.float32), jnp.zeros((*k, c, d), jnp.float32), padding, KernelOptions(**options))
  assert tile(148, 148, 64) == 4 and tile(74, 74, 64) == 4 and tile(5, 64, 64) == 4
  assert tile(37, 37, 64) == 2 and tile(19, 19, 64) == 2 and tile(80, 63, 64) == 2  # narrower than winograd_wide
  assert tile(37, 37, 64, winograd_wide=32) == 4 and tile(74, 74, 64, winograd_wide=75) == 2
  assert tile(19, 19, 384) == 0  # more channels than winograd_max_channels: the direct kernel
  assert tile(19, 19, 384, winograd_max_channels=384) == 2
  assert tile(20, 8, 64, d=96, k=(3, 1)) == 4  # a 3x1 kernel: tiles of 4 rows by 1 column, at any width
  assert tile(148, 148, 12) == 0 and tile(148, 148, 64, k=(1, 1)) == 0 and tile(148, 148, 64, d=8) == 0
  assert tile(148, 148, 64, k=(1, 3)) == 0
  assert tile(148, 148, 64, winograd=False) == 0 and tile(148, 148, 64, conv_forward=False) == 0


@needs_kernels
def test_conv_winograd_rejects_what_it_cannot_run():
  x, padding = jnp.ones((1, 8, 8, 12), jnp.float32), ((1, 1), (1, 1))
  with pytest.raises(ValueError, match="no Winograd form with 4x4 tiles .* 3x3 or 3x1 float32 kernel, C_in a multiple of 8"):
    cpu_conv.forward(x, jnp.ones((3, 3, 12, 16), jnp.float32), padding, tile=4)
  with pytest.raises(ValueError, match="no Winograd form with 3x3 tiles"):
    cpu_conv.forward(x[..., :8], jnp.ones((3, 3, 8, 16), jnp.float32), padding, tile=3)


@needs_kernels
def test_conv_forward_under_vmap_with_a_shared_or_a_batched_kernel():
  """A vmap over images passes the kernel once; a vmap over kernels runs
  one call per kernel (lax.map)."""
  rng = np.random.default_rng(4)
  padding = ((1, 1), (1, 1))
  # 4 input channels: the direct kernel; 8: the Winograd one, whose kernel
  # transform is batched with the kernels.
  for channels, target in ((4, "msjax_conv_forward"), (8, "msjax_conv_winograd")):
    x = rng.normal(size=(3, 2, 7, 8, channels)).astype(np.float32)
    kernels = rng.normal(size=(3, 3, 3, channels, 16)).astype(np.float32)
    conv_ = lambda x, k: cpu_conv.forward(x, k, padding)
    over_images = jax.jit(jax.vmap(conv_, in_axes=(0, None)))
    text = over_images.lower(x, kernels[0]).compile().as_text()
    assert forward_targets(text) == [target] and "while" not in text
    np.testing.assert_allclose(over_images(x, kernels[0]), numpy_conv(x, kernels[0], padding), rtol=0, atol=1e-4)
    over_both = jax.jit(jax.vmap(conv_))(x, kernels)
    for n in range(3):
      np.testing.assert_allclose(over_both[n], numpy_conv(x[n], kernels[n], padding), rtol=0, atol=1e-4)


@needs_kernels
def test_conv_forward_rejects_output_channels_it_cannot_tile():
  x, kernel = jnp.ones((1, 4, 4, 3), jnp.float32), jnp.ones((3, 3, 3, 8), jnp.float32)
  assert not cpu_conv.forward_supported(x, kernel, ((1, 1), (1, 1)))
  with pytest.raises(Exception, match="C_out a multiple of 16"):
    jax.block_until_ready(cpu_conv.forward(x, kernel, ((1, 1), (1, 1))))
  with pytest.raises(ValueError, match="has no output"):
    cpu_conv.forward(jnp.ones((1, 1, 4, 3), jnp.float32), jnp.ones((3, 3, 3, 16), jnp.float32),
                     ((0, 0), (1, 1)))


@needs_kernels
def test_conv_kernel_gradient_rejects_channels_it_cannot_tile():
  x, dy = jnp.ones((1, 4, 4, 3), jnp.float32), jnp.ones((1, 4, 4, 8), jnp.float32)
  assert not cpu_conv.supported(x, dy, (3, 3, 3, 8), ((1, 1), (1, 1)))
  with pytest.raises(Exception, match="kw \\* C_in must be a multiple of 6 and C_out of 16"):
    jax.block_until_ready(cpu_conv.kernel_gradient(x, dy, (3, 3, 3, 8), ((1, 1), (1, 1))))


@needs_kernels
def test_model_conv_uses_the_kernel_gradient_and_matches_xla():
  """conv2d's gradients with the kernel and with the XLA form, against
  XLA's own autodiff of the convolution."""
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.normal(size=(2, 23, 29, 32)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 32, 16)) * 0.1, jnp.float32)
  dy = jnp.asarray(rng.normal(size=(2, 23, 29, 16)), jnp.float32)
  padding = ((1, 1), (1, 1))
  gradients = lambda options: lambda x, k: jax.vjp(lambda x, k: conv.conv2d(x, k, padding, False, options),
                                                   x, k)[1](dy)
  want = jax.vjp(lambda x, k: lax.conv_general_dilated(x, k, (1, 1), padding, dimension_numbers=(
      "NHWC", "HWIO", "NHWC")), x, kernel)[1](dy)
  for enabled in (True, False):
    compiled = _compiled(gradients(KernelOptions(conv_kernel_gradient=enabled)), x, kernel)
    assert ("msjax_conv_kernel_gradient" in compiled.as_text()) == enabled
    for got, expected in zip(compiled(x, kernel), want):
      np.testing.assert_allclose(got, expected, rtol=0, atol=1e-4 * float(jnp.abs(expected).max()))


@needs_kernels
def test_model_conv_runs_the_forward_kernel_in_its_forward_and_input_gradient():
  rng = np.random.default_rng(6)
  x = jnp.asarray(rng.normal(size=(2, 15, 20, 16)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(3, 3, 16, 32)) * 0.1, jnp.float32)
  dy = jnp.asarray(rng.normal(size=(2, 15, 20, 32)), jnp.float32)
  padding = ((1, 1), (1, 1))
  value_and_vjp = lambda options: lambda x, k: (lambda y, vjp: (y, *vjp(dy)))(*jax.vjp(
      lambda x, k: conv.conv2d(x, k, padding, False, options), x, k))
  y, *want = jax.vjp(lambda x, k: lax.conv_general_dilated(x, k, (1, 1), padding, dimension_numbers=(
      "NHWC", "HWIO", "NHWC")), x, kernel)
  want = [y, *want[0](dy)]
  for forward in (True, False):
    compiled = _compiled(value_and_vjp(KernelOptions(conv_forward=forward)), x, kernel)
    # The forward, and the input gradient (the output gradient convolved with
    # the flipped kernel): 16 and 32 input channels, 20 columns: Winograd
    # with 2x2 tiles.
    assert forward_targets(compiled.as_text()) == (["msjax_conv_winograd"] * 2 if forward else [])
    for got, expected in zip(compiled(x, kernel), want):
      np.testing.assert_allclose(got, expected, rtol=0, atol=1e-4 * float(jnp.abs(expected).max()))


_SHARDED_CONV = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from msjax.kernels.model import conv, output_layers
mesh = Mesh(np.array(jax.devices()), ("data",))
rng = np.random.default_rng(0)
x = rng.normal(size=(4, 13, 11, 32)).astype(np.float32)
kernel = (rng.normal(size=(3, 3, 32, 16)) * 0.1).astype(np.float32)
grad = jax.jit(jax.grad(lambda x, k: jnp.sum(conv.conv2d(x, k, ((1, 1), (1, 1))) ** 2), argnums=(0, 1)))
sharded = jax.device_put(x, NamedSharding(mesh, P("data")))
text = grad.lower(sharded, kernel).compile().as_text()
diff = max(float(jnp.abs(a - b).max()) for a, b in zip(grad(sharded, kernel), grad(x, kernel)))
print(text.count('custom_call_target="msjax_conv_kernel_gradient"'), text.count('custom_call_target="msjax_conv_winograd"'),
      "all-gather" in text, "all-reduce" in text, diff)
"""


@needs_kernels
def test_a_batch_sharded_conv_gradient_runs_the_kernel_on_each_devices_part():
  """Over 2 CPU devices: each runs the kernels on its own images (the
  forward and the input gradient with the whole kernel), and their kernel
  gradients are summed by one all-reduce: x is never gathered."""
  done = _fresh_process(_SHARDED_CONV, XLA_FLAGS=training_run.xla_flags(2), JAX_PLATFORMS="cpu")
  count, forward_count, gathered, reduced, diff = done.stdout.split()
  assert (count, forward_count, gathered, reduced) == ("1", "2", "False", "True"), done.stdout
  assert float(diff) < 1e-3


_CACHED_TWICE = """
import os, sys, jax, jax.numpy as jnp, numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from msjax.kernels import conv
cache = os.environ["JAX_COMPILATION_CACHE_DIR"]  # with the rest of the tests' cache options
mesh = Mesh(np.array(jax.devices()), ("data",))
rng = np.random.default_rng(0)
x, dy = rng.normal(size=(2, 8, 8, 2)).astype(np.float32), rng.normal(size=(2, 8, 8, 16)).astype(np.float32)
sharded = [jax.device_put(a, NamedSharding(mesh, P("data"))) for a in (x, dy)]

def program(padding):
  def kernel_gradient(x, dy):  # one name for both: the module name is part of the key
    return conv.kernel_gradient(x, dy, (3, 3, 2, 16), padding)
  return jax.jit(kernel_gradient)

for padding in (((1, 1), (1, 1)), ((0, 2), (0, 2))):
  forward = lambda k: lax.conv_general_dilated(x, k, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))
  want = jax.vjp(forward, np.zeros((3, 3, 2, 16), np.float32))[1](dy)[0]
  print(float(jnp.abs(program(padding)(*sharded) - want).max() / jnp.abs(want).max()))
print(sum(name.startswith("jit_kernel_gradient") for name in os.listdir(cache)))
"""


@needs_kernels
def test_sharded_programs_of_two_kernel_attributes_keep_two_cache_entries(tmp_path):
  """The tests' compilation cache leaves the partitioner's Python object id
  out of the key (tests/conftest.py), so the key must see the kernel another
  way: two 2-device programs that differ only in the conv kernel gradient's
  padding attribute (same shapes) are two cache entries, and the second runs
  its own kernel, not one read back for the first."""
  done = _fresh_process(_CACHED_TWICE, XLA_FLAGS=training_run.xla_flags(2), JAX_PLATFORMS="cpu",
                        **training_run.cache_environment(tmp_path / "cache"))
  first, second, entries = done.stdout.split()
  assert float(first) < 1e-5 and float(second) < 1e-5, done.stdout
  assert entries == "2", done.stdout


def test_kernel_names_follow_the_static_arguments_and_the_source(tmp_path):
  """What a sharded program's custom call is named by (batched.kernel_name):
  the FFI function, its static arguments, core_rank, shared, and its source."""
  from msjax.kernels import batched

  name = lambda *static: batched.kernel_name(functools.partial(cpu_conv._ffi, *static), 3)
  assert name(3, 3, 16, 16, 1, 1) == name(3, 3, 16, 16, 1, 1)
  assert len({name(3, 3, 16, 16, 1, 1), name(3, 3, 16, 16, 0, 2), name(3, 3, 16, 32, 1, 1)}) == 3
  assert name(3, 3, 16, 16, 1, 1).startswith("msjax.kernels.conv._ffi(3, 3, 16, 16, 1, 1) core_rank=3 shared=()")
  partial = functools.partial(cpu_conv._forward_ffi, (8, 8), 16, 1, 1, "msjax_conv_forward")
  assert batched.kernel_name(partial, 3, (1,)) != batched.kernel_name(partial, 3, ())

  module = tmp_path / "edited_kernel.py"
  names = []
  for body in ("return x", "return x + 1"):
    module.write_text(f"def ffi(x):\n  {body}\n")
    batched._source_digest.cache_clear()
    spec = importlib.util.spec_from_file_location("edited_kernel", module)
    loaded = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loaded)
    names.append(batched.kernel_name(loaded.ffi, 2))
  assert names[0] != names[1] and names[0].split(" source=")[0] == names[1].split(" source=")[0]


def test_custom_partitioning_is_only_in_batched():
  """batched.py is where msjax's custom calls get the name that keeps their
  programs apart in the tests' cache (the test above); a custom_partitioning
  elsewhere would go without one."""
  repo = pathlib.Path(training_run.REPO)
  users = [str(path.relative_to(repo)) for path in sorted((repo / "msjax").rglob("*.py"))
           if "custom_partitioning" in path.read_text()]
  assert users == ["msjax/kernels/batched.py"], users


@needs_kernels
def test_kernel_gradients_are_bit_exact_from_call_to_call():
  """Whichever thread runs which part, the same sums in the same order: a
  resumed training run must match a straight one (tests/test_resume.py)."""
  rng = np.random.default_rng(5)
  x = rng.normal(size=(2, 64, 40, 32)).astype(np.float32)
  dy = rng.normal(size=(2, 64, 40, 16)).astype(np.float32)
  conv_gradient = jax.jit(lambda x, dy: cpu_conv.kernel_gradient(x, dy, (3, 3, 32, 16), ((1, 1), (1, 1))))
  kernel = rng.normal(size=(3, 3, 32, 16)).astype(np.float32)
  conv_forward = jax.jit(lambda x, k: cpu_conv.forward(x, k, ((1, 1), (1, 1)), tile=0))
  conv_winograd = {tile: jax.jit(lambda x, k, t=tile: cpu_conv.forward(x, k, ((1, 1), (1, 1)), tile=t))
                   for tile in (2, 4)}
  qkv = rng.normal(size=(1, 300, 3 * 16)).astype(np.float32)  # one head: its keys split into groups
  d_out = rng.normal(size=(1, 300, 16)).astype(np.float32)
  out, log_sum_exp = cpu_attention.token_attention_forward(qkv, 1)
  attention_gradient = jax.jit(lambda *a: cpu_attention.token_attention_backward(*a, 1))
  taps = output_layers.conv_column_taps(40, 71)
  last_stage = jax.jit(lambda x, k, b, *w: cpu_conv.upsample_output(x, None, k, taps, b, w, True))
  stage_weights = (kernel, *(rng.normal(size=s).astype(np.float32) for s in ((16,), (16, 2), (2,))))
  for gradient, args in ((conv_gradient, (x, dy)), (conv_forward, (x, kernel)), (conv_winograd[2], (x, kernel)),
                         (conv_winograd[4], (x, kernel)), (last_stage, (x, *stage_weights)),
                         (attention_gradient, (qkv, out, log_sum_exp, d_out))):
    first = np.asarray(gradient(*args)).tobytes()
    assert all(np.asarray(gradient(*args)).tobytes() == first for _ in range(8))


def numpy_upsample_output(x_rows, kernel, out_width, bias, out_kernel, out_bias, relu):
  """A DPT head's last output stage the plain way, in float64: x_rows
  `[..., R + 2, w, C]`'s columns upsampled (bilinear, align_corners) to
  out_width, the 3x3 conv (column padding 1; the rows' halo is in x_rows),
  bias, ReLU if `relu`, the 1x1 conv -> `[..., R, out_width, n]`."""
  x = np.asarray(x_rows, np.float64)
  w = x.shape[-2]
  src = np.arange(out_width) * ((w - 1) / (out_width - 1) if out_width > 1 else 0.0)
  i0 = np.minimum(np.floor(src).astype(int), w - 1)
  i1 = np.minimum(i0 + 1, w - 1)
  t = (src - i0)[:, None]
  up = x[..., i0, :] * (1 - t) + x[..., i1, :] * t
  up = np.pad(up, [(0, 0)] * (up.ndim - 2) + [(1, 1), (0, 0)])
  rows, k = x.shape[-3] - 2, np.asarray(kernel, np.float64)
  y = sum(up[..., i:i + rows, j:j + out_width, :] @ k[i, j] for i in range(3) for j in range(3))
  y = y + np.asarray(bias, np.float64)
  if relu:
    y = np.maximum(y, 0)
  return y @ np.asarray(out_kernel, np.float64) + np.asarray(out_bias, np.float64)


def _numpy_upsample_rows(x, out_rows):
  """x `[B, h, w, C]`'s rows upsampled (bilinear, align_corners) to out_rows."""
  h = x.shape[1]
  src = np.arange(out_rows) * ((h - 1) / (out_rows - 1) if out_rows > 1 else 0.0)
  i0 = np.minimum(np.floor(src).astype(int), h - 1)
  i1 = np.minimum(i0 + 1, h - 1)
  t = (src - i0)[:, None, None]
  return x[:, i0] * (1 - t) + x[:, i1] * t


def _last_stage_arguments(rng, shape, out_channels, outputs):
  channels = shape[-1]
  x = rng.normal(size=shape).astype(np.float32)
  kernel = (rng.normal(size=(3, 3, channels, out_channels)) / np.sqrt(9 * channels)).astype(np.float32)
  bias = (rng.normal(size=out_channels) * 0.1).astype(np.float32)
  out_kernel = rng.normal(size=(out_channels, outputs)).astype(np.float32)
  out_bias = rng.normal(size=outputs).astype(np.float32)
  return x, kernel, bias, out_kernel, out_bias


@needs_kernels
@pytest.mark.parametrize("shape, out_width, out_channels, outputs, relu", [
    ((1, 3, 5, 8), 9, 16, 1, True),           # one row: less than a tile of 4 rows
    ((2, 11, 7, 8), 13, 16, 2, False),        # 9 rows: two tiles and a ragged one; no ReLU
    ((2, 3, 6, 20, 16), 37, 32, 2, True),     # two leading axes
    ((1, 6, 60, 32), 103, 32, 2, True),       # a DPT head's channels; 60 columns: two chunks of tiles
    ((1, 4, 12, 16), 12, 64, 1, True),        # columns kept (W = w)
    ((2, 7, 9, 16), 17, 16, 0, False),        # no 1x1 conv after it: the stage before the last
])
@pytest.mark.parametrize("interpolate_rows", (False, True))
def test_conv_upsample_output_matches_numpy(shape, out_width, out_channels, outputs, relu, interpolate_rows):
  """x holds the conv's rows, or they are interpolated from x's (2 taps a
  row, zero weights at the top and bottom: the conv's zero padding)."""
  rng = np.random.default_rng(sum(shape) + out_width)
  x, kernel, bias, out_kernel, out_bias = _last_stage_arguments(rng, shape, out_channels, max(outputs, 1))
  rows, conv_rows = None, x
  if interpolate_rows:
    count = shape[-3] + 3  # conv input rows from x's shape[-3]
    row_indices = rng.integers(0, shape[-3], size=(count, 2)).astype(np.int32)
    row_weights = rng.uniform(size=(count, 2)).astype(np.float32)
    row_weights[[0, -1]] = 0
    rows = (row_indices, row_weights)
    conv_rows = (np.take(x.astype(np.float64), row_indices[:, 0], -3) * row_weights[:, :1, None]
                 + np.take(x.astype(np.float64), row_indices[:, 1], -3) * row_weights[:, 1:, None])
  taps = output_layers.conv_column_taps(shape[-2], out_width)
  weights = None if outputs == 0 else (out_kernel, out_bias)
  assert cpu_conv.upsample_output_supported(x, kernel, bias, None if outputs == 0 else out_kernel)
  got = jax.jit(lambda x, k, b, w: cpu_conv.upsample_output(x, rows, k, taps, b, w, relu))(x, kernel, bias, weights)
  want = numpy_upsample_output(conv_rows, kernel, out_width, bias, *(
      (np.eye(out_channels), np.zeros(out_channels)) if outputs == 0 else (out_kernel, out_bias)), relu)
  assert got.shape == want.shape
  # F(4, 3)'s rounding (test_conv_winograd_matches_numpy) through 6 taps and the 1x1 conv.
  np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * np.abs(want).max())


@needs_kernels
def test_conv_upsample_output_runs_where_its_tiles_fit():
  supported = lambda c=32, d=32, k=(3, 3), dtype=jnp.float32, **options: cpu_conv.upsample_output_supported(
      jnp.zeros((1, 6, 10, c), jnp.float32), jnp.zeros((*k, c, d), dtype), jnp.zeros((d,), jnp.float32),
      jnp.zeros((d, 2), jnp.float32), KernelOptions(**options))
  assert supported() and supported(c=128, d=128) and supported(c=8, d=16)
  assert not supported(c=12) and not supported(c=136)  # C: a multiple of 8, at most 128
  assert not supported(d=24) and not supported(d=8)  # D 8 .. 128 a power of two, 3 D a multiple of 16
  assert not supported(k=(1, 3)) and not supported(dtype=jnp.bfloat16)
  assert not supported(fused_output_stage=False)


@needs_kernels
def test_conv_upsample_output_rejects_taps_outside_the_map():
  rng = np.random.default_rng(2)
  x, kernel, bias, out_kernel, out_bias = _last_stage_arguments(rng, (1, 4, 6, 8), 16, 1)
  taps = output_layers.conv_column_taps(7, 12)  # taps for 7 columns, the map has 6
  with pytest.raises(Exception, match="msjax_conv_upsample_output: an index is outside y's w S columns"):
    jax.block_until_ready(cpu_conv.upsample_output(x, None, kernel, taps, bias, (out_kernel, out_bias), True))
  rows = (np.array([[0, 1], [2, 4], [3, 3]], np.int32), np.ones((3, 2), np.float32))  # x has 4 rows
  with pytest.raises(Exception, match="msjax_conv_upsample_output: a row index is outside x's rows"):
    jax.block_until_ready(cpu_conv.upsample_output(x, rows, kernel, output_layers.conv_column_taps(6, 9), bias,
                                                   None, True))
  with pytest.raises(ValueError, match="2 conv input rows give no output row"):
    cpu_conv.upsample_output(x[:, :2], None, kernel, output_layers.conv_column_taps(6, 9), bias, None, True)


@needs_kernels
def test_conv_upsample_output_under_vmap_over_images():
  rng = np.random.default_rng(3)
  x, kernel, bias, out_kernel, out_bias = _last_stage_arguments(rng, (3, 2, 7, 9, 8), 16, 2)
  taps = output_layers.conv_column_taps(9, 17)
  over_images = jax.jit(jax.vmap(lambda x: cpu_conv.upsample_output(x, None, kernel, taps, bias,
                                                                   (out_kernel, out_bias), True)))
  text = over_images.lower(x).compile().as_text()
  assert text.count('custom_call_target="msjax_conv_upsample_output"') == 1 and "while" not in text
  want = numpy_upsample_output(x, kernel, 17, bias, out_kernel, out_bias, True)
  np.testing.assert_allclose(over_images(x), want, rtol=0, atol=2e-5 * np.abs(want).max())


@needs_kernels
@pytest.mark.parametrize("enabled", (True, False))
def test_output_layers_run_their_last_stage_in_one_kernel(enabled):
  """Each of the banded forward's conv-first stages (and the 1x1 conv after
  the last) is one call of msjax_conv_upsample_output where it runs; the
  values do not depend on it."""
  rng = np.random.default_rng(7)
  stages = (output_layers.Stage((10, 12), False), output_layers.Stage((19, 23), True))
  x = jnp.asarray(rng.normal(size=(2, 5, 6, 16)), jnp.float32)
  convs = [(jnp.asarray(rng.normal(size=(3, 3, 16, c)) / 12, jnp.float32),
            jnp.asarray(rng.normal(size=(c,)) * 0.1, jnp.float32)) for c in (16, 32)]
  outputs = (jnp.asarray(rng.normal(size=(32, 2)), jnp.float32), jnp.asarray(rng.normal(size=(2,)), jnp.float32))
  options = KernelOptions(fused_output_stage=enabled, band_bytes=700)
  run = jax.jit(lambda x: output_layers.output_layers(x, stages, convs, outputs, options))
  text = run.lower(x).compile().as_text()
  assert text.count('custom_call_target="msjax_conv_upsample_output"') == (2 if enabled else 0)
  # The plain form: each stage's rows upsampled (with the conv's zero rows
  # around them), then numpy_upsample_output's columns and conv, 1x1 last.
  want = np.asarray(x, np.float64)
  for stage, (kernel, bias) in zip(stages, convs):
    rows = np.pad(_numpy_upsample_rows(want, stage.size[0]), ((0, 0), (1, 1), (0, 0), (0, 0)))
    want = numpy_upsample_output(rows, kernel, stage.size[1], bias, np.eye(kernel.shape[-1]),
                                 np.zeros(kernel.shape[-1]), stage.relu)
  want = want @ np.asarray(outputs[0], np.float64) + np.asarray(outputs[1], np.float64)
  got = run(x)
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * np.abs(want).max())


@needs_kernels
@pytest.mark.parametrize("relu_input, relu_output, with_residual", [
    (True, True, False),    # a residual unit's first conv
    (False, False, True),   # its second, the unit's input added
    (True, False, True),
])
@pytest.mark.parametrize("shape, out_channels", [((2, 9, 70, 16), 16), ((1, 2, 5, 7, 8), 32)])
def test_conv_winograd_fused_matches_numpy(shape, out_channels, relu_input, relu_output, with_residual):
  rng = np.random.default_rng(sum(shape) + 2 * relu_input + relu_output)
  padding = ((1, 1), (1, 1))
  x = rng.normal(size=shape).astype(np.float32)
  kernel = rng.normal(size=(3, 3, shape[-1], out_channels)).astype(np.float32)
  bias = rng.normal(size=out_channels).astype(np.float32)
  residual = rng.normal(size=(*shape[:-1], out_channels)).astype(np.float32) if with_residual else None
  assert cpu_conv.fused_supported(x, kernel, padding)
  got = jax.jit(lambda x, k, b, *r: cpu_conv.fused_forward(x, k, padding, b, *r, relu_input=relu_input,
                                                           relu_output=relu_output))(
      x, kernel, bias, *([residual] if with_residual else []))
  want = numpy_conv(np.maximum(x, 0) if relu_input else x, kernel, padding) + bias
  if with_residual:
    want = want + residual
  if relu_output:
    want = np.maximum(want, 0)
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 * np.abs(want).max())


@needs_kernels
def test_conv_winograd_fused_rejects_what_it_cannot_run():
  padding = ((1, 1), (1, 1))
  x, kernel, bias = jnp.ones((1, 8, 8, 12), jnp.float32), jnp.ones((3, 3, 12, 16), jnp.float32), jnp.ones(16)
  assert not cpu_conv.fused_supported(x, kernel, padding)  # 12 input channels: no Winograd form
  with pytest.raises(ValueError, match="no fused Winograd form for x"):
    cpu_conv.fused_forward(x, kernel, padding, bias)
  x, kernel = jnp.ones((1, 8, 8, 8), jnp.float32), jnp.ones((3, 3, 8, 16), jnp.float32)
  with pytest.raises(Exception, match="msjax_conv_winograd_fused: the residual must have y's shape"):
    jax.block_until_ready(cpu_conv.fused_forward(x, kernel, padding, bias, residual=jnp.ones((1, 8, 7, 16))))


@needs_kernels
@pytest.mark.parametrize("fused", (True, False))
def test_residual_unit_fuses_its_forward_and_keeps_the_plain_gradients(fused):
  """The unit's forward is two fused Winograd calls and nothing else on the
  map where the kernel runs; its values are the plain form's, and so are its
  gradients (autodiff of the plain form, not of the fused calls)."""
  from msjax.kernels.model import residual_unit
  rng = np.random.default_rng(8)
  x = jnp.asarray(rng.normal(size=(2, 9, 70, 16)), jnp.float32)
  weights = [jnp.asarray(a, jnp.float32) for a in (rng.normal(size=(3, 3, 16, 16)) / 12, rng.normal(size=16) * 0.1,
                                                     rng.normal(size=(3, 3, 16, 16)) / 12, rng.normal(size=16) * 0.1)]
  options = KernelOptions(fused_residual_unit=fused)
  unit = jax.jit(lambda *a: residual_unit.residual_unit(*a, options))
  text = unit.lower(x, *weights).compile().as_text()
  assert text.count('custom_call_target="msjax_conv_winograd_fused"') == (2 if fused else 0)
  assert text.count('custom_call_target="msjax_conv_winograd"') == (0 if fused else 2)
  # float64 NumPy: relu, conv, bias, relu, conv, bias, + x.
  k1, b1, k2, b2 = (np.asarray(w, np.float64) for w in weights)
  hidden = np.maximum(numpy_conv(np.maximum(np.asarray(x, np.float64), 0), k1, ((1, 1), (1, 1))) + b1, 0)
  want = numpy_conv(hidden, k2, ((1, 1), (1, 1))) + b2 + np.asarray(x, np.float64)
  np.testing.assert_allclose(unit(x, *weights), want, rtol=0, atol=2e-5 * np.abs(want).max())
  loss = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(f(*a) ** 2), argnums=tuple(range(5))))
  got = loss(lambda *a: residual_unit.residual_unit(*a, options))(x, *weights)
  plain = loss(residual_unit.plain)(x, *weights)
  for a, b in zip(got, plain):
    np.testing.assert_array_equal(a, b)


@needs_kernels
def test_model_config_cpu_kernels_reach_every_kernel():
  """`model.cpu_kernels` (KernelOptions overrides) chooses the kernels of the
  whole CPU form: its defaults call each of them, the overrides none; two
  configs give two programs in one process, with nothing cleared between."""
  from msjax import models
  targets = ("msjax_token_attention_forward", "msjax_token_attention_backward", "msjax_conv_winograd_fused",
             "msjax_conv_upsample_output", "msjax_conv_winograd", "msjax_conv_kernel_gradient")
  images = jax.ShapeDtypeStruct((1, 28, 42, 3), jnp.float32)
  anchor = jax.ShapeDtypeStruct((1,), jnp.int32)
  off = dict(attention_forward=False, attention_backward=False, conv_forward=False, conv_kernel_gradient=False,
             fused_residual_unit=False, fused_output_stage=False)
  for overrides, called in ((None, set(targets)), (off, set())):
    model = models.build_model(models.tiny_config(impl="cpu", cpu_kernels=overrides))
    params = jax.eval_shape(model.init, jax.random.key(0), images, anchor)["params"]
    loss = lambda p, x: sum(jnp.sum(v) for v in model.apply({"params": p}, x, jnp.zeros((1,), jnp.int32)).values())
    # The forward (the fused residual units run only there) and the gradient.
    text = "".join(jax.jit(f).lower(params, images).as_text() for f in (loss, jax.grad(loss)))
    assert {t for t in targets if f"@{t}(" in text or f'"{t}"' in text} == called, (overrides, text.count("msjax"))


def test_model_config_cpu_kernels_are_checked():
  from msjax import models
  with pytest.raises(ValueError, match=r"model config cpu_kernels: unknown keys \['winogard'\]"):
    models.build_model(models.tiny_config(cpu_kernels={"winogard": False}))
  with pytest.raises(ValueError, match="KernelOptions band_bytes .* expected a positive integer, got 0"):
    models.build_model(models.tiny_config(cpu_kernels={"band_bytes": 0}))
