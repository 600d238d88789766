"""Builds, caches and registers msjax's CPU kernels (XLA FFI custom calls).

The C++ sources beside this file are compiled on first use with the
system's C++ compiler (`$CXX`, else `c++`) against the XLA FFI headers that
jaxlib ships (`jax.ffi.include_dir()`), once per source, flags and jaxlib:
the library is cached under `$MSJAX_CACHE_DIR` (default
`$XDG_CACHE_HOME/msjax`, else `~/.cache/msjax`). The kernels need x86-64
with AVX2 and FMA. Where they cannot be had `available()` is False and
msjax runs XLA's own ops instead, with the same values: silently on another
CPU or with `MSJAX_CPU_KERNELS=0`, with one warning saying why where a
build was tried and failed (no compiler, a compiler error).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings

import jax

SOURCES = ("attention_cpu.cc", "attention_backward_cpu.cc", "conv_forward_cpu.cc", "conv_kernel_gradient_cpu.cc",
           "conv_winograd_cpu.cc")
HEADERS = ("conv_shape.h", "parallel_for.h", "qkv_shape.h", "simd.h")
TARGETS = {"msjax_token_attention_forward": "MsjaxTokenAttentionForward",
           "msjax_token_attention_backward": "MsjaxTokenAttentionBackward",
           "msjax_conv_forward": "MsjaxConvForward",
           "msjax_conv_winograd": "MsjaxConvWinograd",
           "msjax_conv_winograd_fused": "MsjaxConvWinogradFused",
           "msjax_conv_upsample_output": "MsjaxConvUpsampleOutput",
           "msjax_conv_kernel_gradient": "MsjaxConvKernelGradient"}
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-mavx2", "-mfma")
_HERE = os.path.dirname(os.path.abspath(__file__))


def _cpu_has_avx2_fma() -> bool:
  if platform.machine().lower() not in ("x86_64", "amd64"):
    return False
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("flags"):
          flags = set(line.split(":", 1)[1].split())
          return {"avx2", "fma"} <= flags
  except OSError:
    pass
  return False


def cache_dir() -> str:
  root = os.environ.get("MSJAX_CACHE_DIR") or os.path.join(
      os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "msjax")
  return os.path.join(root, "kernels")


def _library_path(compiler: str) -> str:
  digest = hashlib.sha256()
  for name in (*SOURCES, *HEADERS):
    with open(os.path.join(_HERE, name), "rb") as f:
      digest.update(f.read())
  digest.update(" ".join((compiler, *FLAGS, jax.ffi.include_dir(), jax.__version__)).encode())
  return os.path.join(cache_dir(), f"msjax_kernels_{digest.hexdigest()[:16]}.so")


def build(compiler: str | None = None) -> str:
  """Compiles the kernels (if not cached) and returns the library's path.
  Raises RuntimeError with the compiler's output on failure."""
  compiler = compiler or os.environ.get("CXX") or "c++"
  if shutil.which(compiler) is None:
    raise RuntimeError(f"no C++ compiler {compiler!r} on PATH (set $CXX)")
  path = _library_path(compiler)
  if os.path.exists(path):
    return path
  os.makedirs(os.path.dirname(path), exist_ok=True)
  # Built in a temporary directory and renamed: processes building at once
  # never load a half-written library.
  with tempfile.TemporaryDirectory(dir=os.path.dirname(path)) as work:
    # One compiler per source, all at once (a cold build one source after
    # another took several times as long), then one link.
    objects = [os.path.join(work, f"{name}.o") for name in SOURCES]
    commands = [[compiler, *FLAGS, "-I", jax.ffi.include_dir(), "-I", os.path.dirname(os.path.dirname(_HERE)),
                 "-c", os.path.join(_HERE, name), "-o", obj] for name, obj in zip(SOURCES, objects)]
    partial = os.path.join(work, "msjax_kernels.so")
    running = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in commands]
    errors = [process.communicate()[1] for process in running]  # all finish before any error is raised
    for command, process, stderr in zip(commands, running, errors):
      if process.returncode != 0:
        raise RuntimeError(f"building msjax's CPU kernels failed: {' '.join(command)}\n{stderr[-4000:]}")
    link = [compiler, *FLAGS, *objects, "-o", partial]
    done = subprocess.run(link, capture_output=True, text=True)
    if done.returncode != 0:
      raise RuntimeError(f"building msjax's CPU kernels failed: {' '.join(link)}\n{done.stderr[-4000:]}")
    os.replace(partial, path)
  return path


def unsupported_reason() -> str | None:
  """Why the kernels cannot run here before any build is tried, or None."""
  if os.environ.get("MSJAX_CPU_KERNELS", "1") == "0":
    return "MSJAX_CPU_KERNELS=0"
  if not sys.platform.startswith("linux") or not _cpu_has_avx2_fma():
    return "they need Linux on x86-64 with AVX2 and FMA"
  return None


@functools.cache
def available() -> bool:
  """Whether the CPU kernels are built, loaded and registered with XLA (once
  per process; a failed build is warned about once)."""
  if unsupported_reason() is not None:
    return False
  try:
    library = ctypes.cdll.LoadLibrary(build())
    for target, symbol in TARGETS.items():
      jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
  except (RuntimeError, OSError, AttributeError) as error:
    warnings.warn(f"msjax's CPU kernels are off ({str(error).splitlines()[0]}); XLA's ops run instead",
                  stacklevel=2)
    return False
  return True


def require() -> None:
  """Raises RuntimeError where the kernels are not available: for callers
  that should have checked a kernel's `supported()` first."""
  if not available():
    raise RuntimeError("msjax's CPU kernels are not available (see the warning above); check supported() first")
