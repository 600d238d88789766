"""Which implementation of the encoder and the heads a model runs (`model.impl`).

- "reference": msjax/models/vit.py and dpt.py, stock Flax: what TPUs and GPUs run.
- "cpu": msjax/kernels/model/, the same networks with the same parameters,
  shaped for a CPU: msjax's C++ kernels, banded output layers, fused units
  and the custom gradients they need. Equal to the reference to float32
  rounding (tests/test_impl_parity.py).
- "auto": "cpu" when every device is a CPU and msjax.kernels imports, else
  "reference".

This module is the one place models/ reaches into msjax/kernels/; without
that package, "reference" and "auto" still work.
"""

from __future__ import annotations

import functools

import jax

from msjax.models import dpt, vit

IMPLS = ("auto", "reference", "cpu")


def _cpu_modules():
  from msjax.kernels.model import dpt as cpu_dpt  # pylint: disable=import-outside-toplevel
  from msjax.kernels.model import vit as cpu_vit  # pylint: disable=import-outside-toplevel
  return cpu_vit.DINOv2, cpu_dpt.DPTHead


def cpu_kernel_options(overrides=None) -> tuple:
  """A config's `cpu_kernels` (None or a mapping of msjax/kernels/options.py's
  KernelOptions fields to values) as sorted (name, value) items, hashable for
  a module field; checked against KernelOptions where msjax.kernels imports."""
  items = tuple(sorted(dict(overrides.items() if hasattr(overrides, "items") else overrides or ()).items()))
  try:
    from msjax.kernels.options import KernelOptions  # pylint: disable=import-outside-toplevel
  except ImportError:
    return items  # only impl 'cpu' reads them, and it cannot run here
  KernelOptions.from_overrides(items)
  return items


def cpu_available() -> bool:
  """Whether msjax's CPU form of the model can be imported."""
  try:
    _cpu_modules()
  except ImportError:
    return False
  return True


def resolve(impl: str, devices=None) -> str:
  """"reference" or "cpu" for a config's `impl` on `devices` (default: jax.devices())."""
  if impl not in IMPLS:
    raise ValueError(f"model config impl {impl!r}: expected one of {IMPLS}")
  if impl != "auto":
    return impl
  devices = jax.devices() if devices is None else devices
  on_cpu = all(device.platform == "cpu" for device in devices)
  return "cpu" if on_cpu and cpu_available() else "reference"


def modules(impl: str, cpu_kernels: tuple = ()):
  """(encoder class, head class) of a resolved `impl`; for "cpu", with the
  KernelOptions that the `cpu_kernels` items (`cpu_kernel_options`) override."""
  if impl == "reference":
    return vit.DINOv2, dpt.DPTHead
  if impl == "cpu":
    try:
      encoder, head = _cpu_modules()
      from msjax.kernels.options import KernelOptions  # pylint: disable=import-outside-toplevel
    except ImportError as error:
      raise ValueError(f"model config impl 'cpu': msjax's CPU kernels cannot be imported ({error}); "
                       f"use impl='reference'") from None
    options = KernelOptions.from_overrides(cpu_kernels)
    return functools.partial(encoder, options=options), functools.partial(head, options=options)
  raise ValueError(f"model impl {impl!r}: expected 'reference' or 'cpu' (resolve 'auto' first)")
