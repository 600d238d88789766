"""The XLA compiler options of msjax's own jits on CPU, each measured to help.

XLA:CPU in jaxlib 0.10 hands three kinds of op to YNNPACK by default
(`xla_cpu_experimental_ynn_fusion_type`: REDUCE, INDIVIDUAL_DOT and
INDIVIDUAL_CONVOLUTION). Its convolutions were slower than XLA's own on the
DPT heads' 3x3 convs, so msjax keeps YNNPACK for dots and reductions and
leaves convolutions to XLA; turning YNNPACK's reductions off too made the
train step slower, so they stay. A YNNPACK reduction can still take in the
convolution it reduces (tests/test_xla_options.py). The A/Bs, their machine
and date are in docs/BENCHMARKS.md.

The options go to each jit (`compiler_options`), not into XLA_FLAGS: that is
the user's, read once per process, before msjax could change it. Only on
CPU; elsewhere there are none. A user's own jit around `model.apply` gets
XLA's defaults unless it passes `compiler_options=xla_options.compiler_options()`
too, or the process runs with
`XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=-individual_convolution`
(the same set). jax accepts compiler options only on the outermost jit, so
msjax's jitted functions (the train and eval steps, the predictors) are not
for calling inside another jit.
"""

from __future__ import annotations

import functools
import warnings

import jax

_YNN = "LIBRARY_FUSION_TYPE_"
# XLA's default set (jaxlib 0.10.2) less INDIVIDUAL_CONVOLUTION.
CPU = {"xla_cpu_experimental_ynn_fusion_type": f"{_YNN}REDUCE,{_YNN}INDIVIDUAL_DOT"}
# For programs that run once (the random initializers): LLVM's optimizations
# tripled their compile time and bought nothing.
CPU_FAST_COMPILE = {"xla_backend_optimization_level": 0}


def compiler_options(platform: str | None = None) -> dict | None:
  """`CPU` for jits on `platform` (default: jax's default backend), else None."""
  return _on_cpu(CPU, platform)


def fast_compile_options(platform: str | None = None) -> dict | None:
  """`CPU_FAST_COMPILE` on CPU, else None."""
  return _on_cpu(CPU_FAST_COMPILE, platform)


def mesh_platform(mesh) -> str:
  """The platform of a `jax.sharding.Mesh`'s devices ("cpu", "gpu", "tpu")."""
  return mesh.devices.flat[0].platform


def _on_cpu(options: dict, platform: str | None) -> dict | None:
  if (platform or jax.default_backend()) != "cpu" or not _accepted(tuple(options.items())):
    return None
  return dict(options)


@functools.cache
def _accepted(options: tuple) -> bool:
  """Whether this jaxlib knows the options: one that does not would fail every
  compile, so they are dropped with a warning instead."""
  try:
    jax.jit(lambda x: x + 1).lower(1.0).compile(compiler_options=dict(options))
  except Exception as error:  # XLA reports an unknown option or value as a generic error
    warnings.warn(f"msjax.xla_options: this jaxlib rejects {dict(options)}, compiling without them: "
                  f"{str(error).splitlines()[0]}")
    return False
  return True
