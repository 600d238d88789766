"""msjax checkpoints <-> PyTorch files, for `msjax convert --to torch / --from torch`.

`export_torch(ckpt_dir, "model.safetensors")` writes the state_dict that
`msjax.convert.torch_model` loads (parameter names from
`msjax.convert.dav2.to_official_state_dict`) and `model.json` beside it: the
torch-side description (`torch_config`) plus the msjax model config under
`msjax`, so `import_torch` restores the checkpoint exactly. Weights are written
as float32 (bfloat16 only when asked: msjax trains in float32, and a bfloat16
copy loses bits). torch is imported only when a file is read or written.
"""

from __future__ import annotations

import json
import os

from msjax import checkpoint
from msjax.convert import dav2
from msjax.models import encoder_spec
from msjax.models.dpt import HIDDEN_FEATURES

FORMATS = ("safetensors", "pth")
DTYPES = ("float32", "bfloat16")
INPUT_SIZE = 518


def torch_config(model_config) -> dict:
  """The JSON written beside the weights: what `torch_model` needs, and the msjax config."""
  msjax_config = checkpoint.config_to_json(model_config)
  encoder = msjax_config["encoder"]
  config = dict(
      name=msjax_config["name"],
      encoder=dict(encoder_spec(encoder), patch_size=14),
      encoder_name=encoder if isinstance(encoder, str) else "custom",
      head_features=msjax_config["head_features"],
      head_out_channels=msjax_config["head_out_channels"],
      head_hidden_features=int(msjax_config.get("head_hidden_features") or HIDDEN_FEATURES),
      interpolate_offset=msjax_config.get("interpolate_offset", 0.1),
      input_size=msjax_config.get("input_size") or INPUT_SIZE,
  )
  if config["name"] == "metric_solver":
    config.update(anchors=msjax_config["anchors"], anchor_dim=msjax_config.get("anchor_dim"),
                  k=msjax_config["k"], eps=msjax_config["eps"],
                  truncated=bool(msjax_config.get("truncated", False)),
                  anchor_conditioning=msjax_config.get("anchor_conditioning") or "add",
                  default_anchor=msjax_config.get("default_anchor"))
  else:
    config.update(relative=msjax_config["relative"], max_depth=msjax_config.get("max_depth"))
  config["msjax"] = msjax_config
  return config


def config_path(weights_path: str) -> str:
  """`model.json` beside `model.safetensors` (or `model.pth`)."""
  return os.path.splitext(weights_path)[0] + ".json"


def export_torch(ckpt_dir: str, out_path: str, fmt: str | None = None,
                 dtype: str = "float32") -> list[str]:
  """Writes an msjax checkpoint (directory or training workdir) as a PyTorch file + JSON.

  `fmt` 'safetensors' or 'pth' (default: from the extension of `out_path`).
  Returns the paths written.
  """
  import torch
  from msjax.convert import torch_model

  fmt = fmt or ("pth" if out_path.endswith((".pth", ".pt")) else "safetensors")
  if fmt not in FORMATS:
    raise ValueError(f"format {fmt!r}: expected one of {FORMATS}")
  if dtype not in DTYPES:
    raise ValueError(f"dtype {dtype!r}: expected one of {DTYPES}")
  params, model_config = checkpoint.load_model(ckpt_dir)
  config = torch_config(model_config)
  config["dtype"] = dtype
  # Loading into the PyTorch module checks every name and shape now, not at deployment.
  model = torch_model.from_config(config)
  model.load_checked(dav2.to_official_state_dict(params), source=ckpt_dir)
  state_dict = {k: v.to(getattr(torch, dtype)).contiguous() for k, v in model.state_dict().items()}

  os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
  if fmt == "safetensors":
    from safetensors.torch import save_file
    save_file(state_dict, out_path, metadata={"format": "pt"})
  else:
    torch.save(state_dict, out_path)
  with open(config_path(out_path), "w") as f:
    json.dump(config, f, indent=2)
  return [out_path, config_path(out_path)]


def import_torch(path: str, out_dir: str) -> str:
  """A file written by `export_torch` (possibly fine-tuned in PyTorch) -> msjax checkpoint directory."""
  from msjax.convert import torch_model

  config = torch_model.read_config(path)
  if "msjax" not in config:
    raise ValueError(f"{config_path(path)}: no 'msjax' model config (not written by msjax convert --to torch)")
  state_dict = torch_model.read_state_dict(path)
  torch_model.from_config(config).load_checked(state_dict, source=path)
  model_config = checkpoint.config_from_json(config["msjax"])
  params = dav2.params_from_state_dict(state_dict, model_config, source=path)
  return checkpoint.save_model(out_dir, params, model_config)
