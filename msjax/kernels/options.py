"""Which of msjax's CPU fast paths run, and their sizes: one frozen value.

The CPU form of the model (msjax/kernels/model/) takes a `KernelOptions` as
an argument, down to each function that chooses between a kernel and XLA's
ops, and never reads a module-level setting: two options give two programs,
and jit's cache keeps them apart (the options are a static argument of
every custom gradient and a field of every module that reads them). A model
config's `cpu_kernels` (a dict of field overrides, msjax/models/variants.py)
builds one; bench/ab_setting.py compares two.

The defaults are what msjax runs; each other value is an A/B or a tool:
- `without_kernels()`: XLA's own ops everywhere (the values agree to float32
  rounding);
- `for_cost_analysis()`: besides, the attention batched over heads and the
  output layers' bands unrolled, so that XLA's cost analysis, which counts
  a loop's body once and a custom call not at all, counts every FLOP.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class KernelOptions:
  """The CPU form's choices; every field's default is msjax's behaviour."""
  # msjax/kernels/attention_cpu.cc for a ViT block's attention forward, and
  # attention_backward_cpu.cc for its backward (False: XLA's forms of
  # msjax/kernels/model/attention.py).
  attention_forward: bool = True
  attention_backward: bool = True
  # XLA's attention form on CPU one (image, head) at a time (`lax.map`);
  # False: batched over heads, as GPUs and TPUs run it.
  per_head_attention: bool = True
  # msjax/kernels/conv_forward_cpu.cc (or the Winograd kernel) for a stride-1
  # conv's forward and input gradient (False: XLA's conv; it also turns off
  # Winograd and the fused residual unit, which are forms of this kernel).
  conv_forward: bool = True
  # msjax/kernels/conv_kernel_gradient_cpu.cc for a conv's kernel gradient
  # (False: the chunked XLA form of msjax/kernels/model/conv.py, or XLA's own).
  conv_kernel_gradient: bool = True
  # Winograd's F(m x m, 3 x 3) for 3x3 and 3x1 convs (False: the direct
  # forward kernel); up to `winograd_max_channels` input channels, with 4x4
  # output tiles at outputs at least `winograd_wide` wide, 2x2 below.
  winograd: bool = True
  winograd_max_channels: int = 128
  winograd_wide: int = 64
  # DAv2's residual conv unit as two fused Winograd calls (msjax_conv_winograd_fused).
  fused_residual_unit: bool = True
  # A DPT head's conv-first output stage in one kernel (msjax_conv_upsample_output;
  # False: its ops one after another).
  fused_output_stage: bool = True
  # Bytes of one band of a head's last resolution, per image
  # (msjax/kernels/model/output_layers.py).
  band_bytes: int = 4 * 1024 * 1024
  # The bands' forward as an unrolled loop (the same arithmetic): for XLA's
  # cost analysis only, which counts a loop's body once.
  unrolled_bands: bool = False
  # Bytes of the stacked input per step of the chunked kernel gradient, and
  # the fewest chunks per image for which it runs instead of XLA's own
  # (msjax/kernels/model/conv.py).
  chunk_bytes: int = 1024 * 1024
  min_chunks: int = 4

  def __post_init__(self):
    for field in dataclasses.fields(self):
      value = getattr(self, field.name)
      if field.type == "bool" and not isinstance(value, bool):
        raise ValueError(f"KernelOptions {field.name} (model config cpu_kernels): expected True or False, got {value!r}")
      if field.type == "int" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"KernelOptions {field.name} (model config cpu_kernels): expected a positive integer, "
                         f"got {value!r}")

  @classmethod
  def from_overrides(cls, overrides=None) -> KernelOptions:
    """The defaults with `overrides` (a mapping of field names to values, or
    its items) applied; an unknown name is an error that names it."""
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - {field.name for field in dataclasses.fields(cls)})
    if unknown:
      raise ValueError(f"model config cpu_kernels: unknown keys {unknown}; expected some of "
                       f"{[field.name for field in dataclasses.fields(cls)]}")
    return cls(**overrides)

  def overrides(self) -> tuple:
    """The fields that differ from the defaults, as sorted (name, value) items:
    what a model config's `cpu_kernels` holds to build these options."""
    default = KernelOptions()
    return tuple(sorted((field.name, getattr(self, field.name)) for field in dataclasses.fields(self)
                        if getattr(self, field.name) != getattr(default, field.name)))

  def without_kernels(self) -> KernelOptions:
    """These options with every kernel off: XLA's ops only."""
    return dataclasses.replace(self, attention_forward=False, attention_backward=False, conv_forward=False,
                               conv_kernel_gradient=False, fused_residual_unit=False, fused_output_stage=False)

  @classmethod
  def for_cost_analysis(cls) -> KernelOptions:
    """XLA's ops, the attention batched over heads and the bands unrolled:
    a program whose every FLOP XLA's cost analysis counts."""
    return dataclasses.replace(cls().without_kernels(), per_head_attention=False, unrolled_bands=True)
