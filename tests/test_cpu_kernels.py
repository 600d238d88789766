"""msjax's CPU kernels (msjax/kernels): values against NumPy, the model's use
of them against XLA's ops, and the fallback where they cannot be built."""

import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.kernels import attention as cpu_attention
from msjax.kernels import library
from msjax.models.attention import token_attention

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


def _compiled(fn, *args):
  jax.clear_caches()  # the custom_vjp's traces are cached per function
  return jax.jit(fn).lower(*args).compile()


@needs_kernels
def test_model_attention_uses_the_kernel_and_matches_xla(monkeypatch):
  """token_attention's value and gradient (the backward stays XLA's, from the
  kernel's log-sum-exp) with the kernel against the same without it."""
  rng = np.random.default_rng(1)
  heads, head_dim = 2, 32
  qkv = jnp.asarray(rng.normal(size=(2, 53, 3 * heads * head_dim)) * 2, jnp.float32)
  d_out = jnp.asarray(rng.normal(size=(2, 53, heads * head_dim)), jnp.float32)

  def value_and_grad(qkv):
    out, vjp = jax.vjp(lambda t: token_attention(t, heads), qkv)
    return out, vjp(d_out)[0]

  results = {}
  for enabled in (True, False):
    monkeypatch.setattr(cpu_attention, "ENABLED", enabled)
    compiled = _compiled(value_and_grad, qkv)
    assert ("msjax_token_attention_forward" in compiled.as_text()) == enabled
    results[enabled] = compiled(qkv)
  for kernel, xla in zip(results[True], results[False]):
    np.testing.assert_allclose(kernel, xla, atol=2e-5)
  np.testing.assert_allclose(results[True][0], numpy_attention(np.asarray(qkv), heads)[0], atol=2e-5)


@needs_kernels
def test_bfloat16_keeps_xla_attention():
  qkv = jnp.ones((1, 8, 3 * 2 * 16), jnp.bfloat16)
  assert not cpu_attention.supported(qkv, 2)
  assert "msjax_token_attention_forward" not in _compiled(lambda t: token_attention(t, 2), qkv).as_text()


_SHARDED = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from msjax.models.attention import token_attention
mesh = Mesh(np.array(jax.devices()), ("data",))
qkv = np.random.default_rng(0).normal(size=(4, 37, 3 * 2 * 16)).astype(np.float32)
sharded = jax.device_put(qkv, NamedSharding(mesh, P("data")))
compiled = jax.jit(lambda t: token_attention(t, 2)).lower(sharded).compile()
text = compiled.as_text()
out = compiled(sharded)
alone = jax.jit(lambda t: token_attention(t, 2))(qkv)
print(text.count('custom_call_target="msjax_token_attention_forward"'), "all-gather" in text,
      out.sharding.spec == P("data"), float(jnp.abs(out - alone).max()))
"""


@needs_kernels
def test_a_batch_sharded_jit_runs_the_kernel_on_each_devices_part():
  """Over 2 CPU devices: each runs the kernel on its half of the batch (no
  all-gather of qkv), and the output stays sharded, with the same values."""
  done = _fresh_process(_SHARDED, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  count, gathered, sharded, diff = done.stdout.split()
  assert (count, gathered, sharded) == ("1", "False", "True"), done.stdout
  assert float(diff) < 1e-6


def _fresh_process(code, **env):
  return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        env={**os.environ, **env}, check=True)


def test_a_failed_build_warns_once_and_falls_back(tmp_path):
  """No compiler: one warning, `available()` False, and the model's
  attention runs XLA's ops with the same values."""
  code = ("import warnings, jax, jax.numpy as jnp\n"
          "from msjax.kernels import library\n"
          "from msjax.models.attention import token_attention\n"
          "with warnings.catch_warnings(record=True) as caught:\n"
          "  warnings.simplefilter('always')\n"
          "  ok = [library.available(), library.available()]\n"
          "  out = jax.jit(lambda t: token_attention(t, 2))(jnp.ones((1, 8, 96)))\n"
          "print(ok, len([w for w in caught if 'CPU kernels are off' in str(w.message)]), float(out.sum()))\n")
  done = _fresh_process(code, CXX="no-such-compiler", MSJAX_CACHE_DIR=str(tmp_path))
  assert done.stdout.split() == ["[False,", "False]", "1", "256.0"], done.stdout + done.stderr
  assert not list(tmp_path.rglob("*.so"))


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

