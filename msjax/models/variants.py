"""The published Depth Anything V2 sizes and the model configs built from them.

A model config is a dict / ConfigDict:
  name               'metric_solver' | 'one_head'
  encoder            'vits' | 'vitb' | 'vitl' | 'vitg', or a dict
                     (width, depth, heads, mlp_ratio, taps[, ffn, grid])
  head_features      DPT fusion width        (defaults: the published ones for
  head_out_channels  the four projection widths  a named encoder, tiny for a dict)
  head_hidden_features  the last hidden layer's width, at full resolution (32, DAv2's)
  interpolate_offset DINOv2's position-embedding offset (0.1)
  dtype              compute dtype 'float32' | 'bfloat16' (parameters, optimizer
                     state, losses and the output sigmoid/decode stay float32)
  matmul_dtype       'float32' | 'bfloat16': the encoder's Dense layers round their
                     inputs to it and accumulate in float32 (AMX tiles on CPU)
  remat_policy       'none' | 'dots_saveable' | 'dots_with_no_batch_dims_saveable' |
                     'full': what each ViT block keeps for the backward pass
                     (jax.checkpoint_policies; 'full' keeps only its input)
  attention          'xla' | 'cudnn' (NVIDIA GPUs): jax.nn.dot_product_attention's
                     implementation; 'blocked': msjax/models/vit.py's
                     blocked_attention (any platform, keeps no [N, N] logits)
  impl               'auto' | 'reference' | 'cpu' (msjax/models/impl.py)
  cpu_kernels        None, or a dict overriding fields of the CPU form's options
                     (msjax/kernels/options.py's KernelOptions: which kernels run,
                     band and chunk sizes), e.g. {'winograd': False}
metric_solver: anchors (metres), anchor_dim (None: encoder width), k, eps,
  anchor_conditioning 'add' | 'film' (msjax/models/conditioning.py).
one_head: relative (ReLU output) or max_depth (sigmoid * max_depth).
"""

from __future__ import annotations

import ml_collections

ANCHORS = (2.0, 4.0, 6.0, 10.0, 20.0, 40.0, 80.0, 120.0)

ENCODERS = {
    "vits": dict(width=384, depth=12, heads=6, mlp_ratio=4.0, ffn="mlp", taps=(2, 5, 8, 11)),
    "vitb": dict(width=768, depth=12, heads=12, mlp_ratio=4.0, ffn="mlp", taps=(2, 5, 8, 11)),
    "vitl": dict(width=1024, depth=24, heads=16, mlp_ratio=4.0, ffn="mlp",
                 taps=(4, 11, 17, 23)),
    "vitg": dict(width=1536, depth=40, heads=24, mlp_ratio=4.0, ffn="swiglu",
                 taps=(9, 19, 29, 39)),
}

HEADS = {
    "vits": dict(head_features=64, head_out_channels=(48, 96, 192, 384)),
    "vitb": dict(head_features=128, head_out_channels=(96, 192, 384, 768)),
    "vitl": dict(head_features=256, head_out_channels=(256, 512, 1024, 1024)),
    "vitg": dict(head_features=384, head_out_channels=(1536, 1536, 1536, 1536)),
}

TINY_ENCODER = dict(width=32, depth=4, heads=2, mlp_ratio=2.0, ffn="mlp", taps=(0, 1, 2, 3))
TINY_HEAD = dict(head_features=16, head_out_channels=(8, 16, 32, 32))

NAMES = ("metric_solver", "one_head")


def model_config(name: str = "metric_solver", encoder="vits", **overrides):
  """A complete model config for `name` with the published widths of `encoder`."""
  if name not in NAMES:
    raise ValueError(f"model name {name!r}: expected one of {NAMES}")
  if isinstance(encoder, str) and encoder not in ENCODERS:
    raise ValueError(f"encoder {encoder!r}: expected one of {tuple(ENCODERS)} or a dict")
  config = dict(name=name, encoder=encoder, interpolate_offset=0.1,
                dtype="float32", matmul_dtype="float32", remat_policy="none", attention="xla",
                impl="auto", cpu_kernels=None)
  config.update(HEADS[encoder] if isinstance(encoder, str) else TINY_HEAD)
  if name == "metric_solver":
    config.update(anchors=ANCHORS, anchor_dim=None, k=0.025, eps=1e-6, anchor_conditioning="add")
  else:
    config.update(relative=True, max_depth=None)
  unknown = set(overrides) - set(config)
  if unknown:
    raise ValueError(f"model config for {name!r}: unknown keys {sorted(unknown)}")
  config.update(overrides)
  return ml_collections.ConfigDict(config)


def tiny_config(name: str = "metric_solver", **overrides):
  """A ~0.2M-parameter config for tests (any image side that is a multiple of 14)."""
  encoder = overrides.pop("encoder", dict(TINY_ENCODER))
  return model_config(name, encoder=encoder, **overrides)


def encoder_spec(encoder) -> dict:
  """The encoder's dict (width, depth, heads, mlp_ratio, ffn, taps, ...)."""
  if isinstance(encoder, str):
    if encoder not in ENCODERS:
      raise ValueError(f"encoder {encoder!r}: expected one of {tuple(ENCODERS)} or a dict")
    return dict(ENCODERS[encoder])
  spec = dict(encoder)
  missing = {"width", "depth", "heads", "taps"} - set(spec)
  if missing:
    raise ValueError(f"encoder dict: missing keys {sorted(missing)}")
  unknown = set(spec) - {"width", "depth", "heads", "mlp_ratio", "ffn", "taps", "grid"}
  if unknown:
    raise ValueError(f"encoder dict: unknown keys {sorted(unknown)}")
  spec["taps"] = tuple(spec["taps"])
  return spec
