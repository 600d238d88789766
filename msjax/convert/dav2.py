"""Depth Anything V2 weights <-> msjax parameters.

msjax's Flax tree mirrors the official PyTorch state_dict, so the official
format maps mechanically: `blocks.3` <-> `blocks_3`, `weight` <-> `kernel`
(Linear transposed, Conv `[O, I, kh, kw]` -> `[kh, kw, I, O]`, ConvTranspose
`[I, O, kh, kw]` -> `[kh, kw, O, I]`, which is the same permutation), LayerNorm
`weight` <-> `scale`, Embedding `weight` <-> `embedding`. Hugging Face
checkpoints are first renamed to the official keys (their qkv is split, their
fusion layers are numbered from the deepest). Every key is accounted for:
missing, unknown or misshapen keys are an error that lists them.
"""

from __future__ import annotations

import re

import flax
import jax
import jax.numpy as jnp
import numpy as np

from msjax.models import ANCHORS, ENCODERS, init_params, model_config, param_shapes

_INDEXED = re.compile(r"^(.+)_(\d+)$")
_WEIGHT_LEAVES = ("kernel", "scale", "embedding")


def _to_numpy(value) -> np.ndarray:
  if hasattr(value, "detach"):  # a torch tensor; bfloat16 has no numpy dtype
    value = value.detach().cpu().float().numpy()
  return np.asarray(value, np.float32)


def _official_key(path) -> str:
  *modules, leaf = path
  names = [_INDEXED.sub(r"\1.\2", m) for m in modules]
  return ".".join(names + ["weight" if leaf in _WEIGHT_LEAVES else leaf])


def _to_flax(leaf: str, array: np.ndarray) -> np.ndarray:
  if leaf == "kernel" and array.ndim == 2:
    return array.T
  if leaf == "kernel" and array.ndim == 4:
    return array.transpose(2, 3, 1, 0)
  return array


def _to_torch(leaf: str, array: np.ndarray) -> np.ndarray:
  if leaf == "kernel" and array.ndim == 2:
    return array.T
  if leaf == "kernel" and array.ndim == 4:
    return array.transpose(3, 2, 0, 1)
  return array


def _list(keys, limit=12) -> str:
  keys = sorted(keys)
  more = f" ... and {len(keys) - limit} more" if len(keys) > limit else ""
  return ", ".join(keys[:limit]) + more


def params_from_state_dict(state_dict, config, source: str = "state_dict") -> dict:
  """Official-format (`pretrained.*`, `depth_head.*`, ...) weights -> Flax params."""
  return tree_from_state_dict(state_dict, param_shapes(config), source,
                              what=f"a {config['name']} model")


def tree_from_state_dict(state_dict, shapes, source: str = "state_dict",
                         what: str = "the model") -> dict:
  """Official-format weights -> the Flax tree whose leaf shapes are `shapes`.

  Every key must be used and every leaf filled; shapes must agree.
  """
  expected = flax.traverse_util.flatten_dict(flax.core.unfreeze(shapes))
  keys = {_official_key(p): p for p in expected}
  missing, unknown = set(keys) - set(state_dict), set(state_dict) - set(keys)
  if missing or unknown:
    raise ValueError(f"{source}: does not match {what}: "
                     f"missing keys [{_list(missing)}]; unknown keys [{_list(unknown)}]")
  flat = {}
  for key, path in keys.items():
    array = _to_flax(path[-1], _to_numpy(state_dict[key]))
    if array.shape != tuple(expected[path].shape):
      raise ValueError(f"{source}: key {key}: shape {_torch_shape(path[-1], array.shape)} "
                       f"!= expected {_torch_shape(path[-1], expected[path].shape)}")
    flat[path] = jnp.asarray(array)
  return flax.traverse_util.unflatten_dict(flat)


def _torch_shape(leaf, shape):
  return tuple(_to_torch(leaf, np.empty(shape, np.bool_)).shape)


def to_official_state_dict(params) -> dict[str, np.ndarray]:
  """Flax params -> official-style state_dict of float32 numpy arrays.

  one_head: `pretrained.*`, `depth_head.*` (loads into DAv2's `DepthAnythingV2`);
  metric_solver: `pretrained.*`, `anchor_embedding.weight`, `near_head.*` (with
  `anchor_proj.{i}`, FiLM's `anchor_scale.{i}` and `mask_conv`), `far_head.*`.
  """
  params = flax.core.unfreeze(params)
  if set(params) == {"params"}:
    params = params["params"]
  flat = flax.traverse_util.flatten_dict(params)
  return {_official_key(p): np.ascontiguousarray(_to_torch(p[-1], np.asarray(v, np.float32)))
          for p, v in flat.items()}


def _infer_config(state_dict, prefix: str, encoder, relative: bool, max_depth, source: str):
  """The one_head config of an official-format state_dict."""
  def shape(key):
    if key not in state_dict:
      raise ValueError(f"{source}: missing key {key}")
    return tuple(state_dict[key].shape)

  width = shape(f"{prefix}cls_token")[-1]
  depth = len({k.split(".")[2] for k in state_dict if k.startswith(f"{prefix}blocks.")})
  swiglu = f"{prefix}blocks.0.mlp.w12.weight" in state_dict
  if isinstance(encoder, dict) and "ffn" not in encoder:
    encoder = dict(encoder, ffn="swiglu" if swiglu else "mlp")
  if encoder is None:
    names = [n for n, e in ENCODERS.items() if (e["width"], e["depth"]) == (width, depth)]
    if not names:
      raise ValueError(f"{source}: no published encoder has width {width} and depth {depth}: "
                       "pass encoder= (a name or a dict)")
    encoder = names[0]
  head = dict(
      head_features=shape("depth_head.scratch.layer1_rn.weight")[0],
      head_out_channels=tuple(shape(f"depth_head.projects.{i}.weight")[0] for i in range(4)))
  if not relative and not max_depth:
    raise ValueError(f"{source}: a metric model (relative=False) needs max_depth")
  return model_config("one_head", encoder=encoder, relative=relative,
                      max_depth=None if relative else float(max_depth), **head)


def params_from_dav2_official(state_dict, encoder=None, relative: bool = True,
                              max_depth: float | None = None, source: str = "state_dict"):
  """An official Depth Anything V2 state_dict -> (Flax params, one_head config).

  `encoder` None infers vits/vitb/vitl/vitg from the widths; relative models
  end in ReLU, metric ones (relative=False) in `sigmoid * max_depth`.
  """
  config = _infer_config(state_dict, "pretrained.", encoder, relative, max_depth, source)
  return params_from_state_dict(state_dict, config, source), config


# Hugging Face -> official key renames. Layers with one official counterpart;
# split q/k/v and gate/up halves are joined separately.
_HF_RENAMES = [
    (r"backbone\.embeddings\.cls_token", "pretrained.cls_token"),
    (r"backbone\.embeddings\.mask_token", "pretrained.mask_token"),
    (r"backbone\.embeddings\.position_embeddings", "pretrained.pos_embed"),
    (r"backbone\.embeddings\.patch_embeddings\.projection\.(weight|bias)",
     r"pretrained.patch_embed.proj.\1"),
    (r"backbone\.encoder\.layer\.(\d+)\.norm([12])\.(weight|bias)",
     r"pretrained.blocks.\1.norm\2.\3"),
    (r"backbone\.encoder\.layer\.(\d+)\.attention\.(?:output\.dense|o_proj)\.(weight|bias)",
     r"pretrained.blocks.\1.attn.proj.\2"),
    (r"backbone\.encoder\.layer\.(\d+)\.layer_scale([12])\.lambda1", r"pretrained.blocks.\1.ls\2.gamma"),
    (r"backbone\.encoder\.layer\.(\d+)\.mlp\.(fc[12])\.(weight|bias)", r"pretrained.blocks.\1.mlp.\2.\3"),
    (r"backbone\.encoder\.layer\.(\d+)\.mlp\.weights_in\.(weight|bias)", r"pretrained.blocks.\1.mlp.w12.\2"),
    (r"backbone\.encoder\.layer\.(\d+)\.mlp\.(?:weights_out|down_proj)\.(weight|bias)",
     r"pretrained.blocks.\1.mlp.w3.\2"),
    (r"backbone\.layernorm\.(weight|bias)", r"pretrained.norm.\1"),
    (r"neck\.reassemble_stage\.layers\.(\d)\.projection\.(weight|bias)", r"depth_head.projects.\1.\2"),
    (r"neck\.reassemble_stage\.layers\.(\d)\.resize\.(weight|bias)", r"depth_head.resize_layers.\1.\2"),
    (r"neck\.convs\.(\d)\.weight",
     lambda m: f"depth_head.scratch.layer{int(m[1]) + 1}_rn.weight"),
    # HF numbers the fusion layers from the deepest: layers.0 is refinenet4.
    (r"neck\.fusion_stage\.layers\.(\d)\.projection\.(weight|bias)",
     lambda m: f"depth_head.scratch.refinenet{4 - int(m[1])}.out_conv.{m[2]}"),
    (r"neck\.fusion_stage\.layers\.(\d)\.residual_layer([12])\.convolution([12])\.(weight|bias)",
     lambda m: f"depth_head.scratch.refinenet{4 - int(m[1])}.resConfUnit{m[2]}.conv{m[3]}.{m[4]}"),
    (r"head\.conv1\.(weight|bias)", r"depth_head.scratch.output_conv1.\1"),
    (r"head\.conv2\.(weight|bias)", r"depth_head.scratch.output_conv2.0.\1"),
    (r"head\.conv3\.(weight|bias)", r"depth_head.scratch.output_conv2.2.\1"),
]
_HF_QKV = re.compile(r"backbone\.encoder\.layer\.(\d+)\.attention\."
                     r"(?:attention\.(query|key|value)|([qkv])_proj)\.(weight|bias)")
_HF_GATE_UP = re.compile(r"backbone\.encoder\.layer\.(\d+)\.mlp\.(gate|up)_proj\.(weight|bias)")


def official_from_hf(state_dict, source: str = "state_dict") -> dict[str, np.ndarray]:
  """Hugging Face `DepthAnythingForDepthEstimation` keys -> official DAv2 keys.

  Takes both the older (`attention.attention.query`, `mlp.weights_in`) and the
  newer (`attention.q_proj`, `mlp.gate_proj`) spellings.
  """
  out, parts, unknown = {}, {}, []
  for key, value in state_dict.items():
    if m := _HF_QKV.fullmatch(key):
      part = "qkv".index((m[2] or m[3])[0])
      parts.setdefault(f"pretrained.blocks.{m[1]}.attn.qkv.{m[4]}", {})[part] = value
      continue
    if m := _HF_GATE_UP.fullmatch(key):
      parts.setdefault(f"pretrained.blocks.{m[1]}.mlp.w12.{m[3]}", {})[
          ("gate", "up").index(m[2])] = value
      continue
    for pattern, target in _HF_RENAMES:
      if m := re.fullmatch(pattern, key):
        out[target(m) if callable(target) else m.expand(target)] = _to_numpy(value)
        break
    else:
      unknown.append(key)
  if unknown:
    raise ValueError(f"{source}: unknown Hugging Face keys [{_list(unknown)}]")
  for key, pieces in parts.items():
    count = 3 if ".attn.qkv." in key else 2
    if sorted(pieces) != list(range(count)):
      raise ValueError(f"{source}: {key} is missing some of its {count} split parts")
    out[key] = np.concatenate([_to_numpy(pieces[i]) for i in range(count)], axis=0)
  if "pretrained.mask_token" not in out and "pretrained.cls_token" in out:
    # Configs with use_mask_token=False drop this unused token.
    out["pretrained.mask_token"] = np.zeros((1, out["pretrained.cls_token"].shape[-1]), np.float32)
  return out


def params_from_hf(state_dict, encoder=None, relative: bool = True,
                   max_depth: float | None = None, source: str = "state_dict"):
  """A Hugging Face Depth Anything V2 state_dict -> (Flax params, one_head config).

  A state_dict does not say whether the model is relative or metric: pass
  `relative=False, max_depth=...` (config.json's `depth_estimation_type`,
  `max_depth`) for metric checkpoints.
  """
  return params_from_dav2_official(official_from_hf(state_dict, source), encoder,
                                   relative, max_depth, source)


def metric_solver_from_dav2(params_one_head, model_config_one_head,
                            init_heads_from_dav2: bool = False, anchors=ANCHORS,
                            seed=0, anchor_dim: int | None = None, anchor_conditioning: str = "add"):
  """A Metric-Solver whose encoder is a Depth Anything V2 encoder.

  Heads random (`seed`: an int or a PRNG key), or both copied from the DAv2 head with
  `init_heads_from_dav2`; the anchor embedding, the zero-initialized anchor
  projections and the mask conv are always fresh. Returns (params, config).
  """
  src = dict(model_config_one_head)
  config = model_config(
      "metric_solver", encoder=src["encoder"], head_features=src["head_features"],
      head_out_channels=tuple(src["head_out_channels"]),
      interpolate_offset=src.get("interpolate_offset", 0.1), dtype=src.get("dtype", "float32"),
      matmul_dtype=src.get("matmul_dtype", "float32"),
      remat_policy=src.get("remat_policy") or ("full" if src.get("remat") else "none"),
      attention=src.get("attention") or "xla", impl=src.get("impl") or "auto",
      anchors=tuple(float(a) for a in anchors), anchor_dim=anchor_dim,
      anchor_conditioning=anchor_conditioning)
  key = jax.random.key(seed) if isinstance(seed, int) else seed
  params = flax.core.unfreeze(init_params(config, key))
  one_head = flax.core.unfreeze(params_one_head)
  if set(one_head) == {"params"}:
    one_head = one_head["params"]
  _check_same_shapes(one_head["pretrained"], params["pretrained"], "pretrained")
  params["pretrained"] = one_head["pretrained"]
  if init_heads_from_dav2:
    for head in ("near_head", "far_head"):
      fresh = {k: v for k, v in params[head].items()
               if k.startswith(("anchor_proj_", "anchor_scale_")) or k == "mask_conv"}
      dav2 = {k: v for k, v in params[head].items() if k not in fresh}
      _check_same_shapes(one_head["depth_head"], dav2, f"depth_head -> {head}")
      params[head] = {**jax.tree_util.tree_map(jnp.array, one_head["depth_head"]), **fresh}
  return params, config


def _check_same_shapes(given, expected, what: str):
  shapes = lambda tree: {"/".join(p): tuple(v.shape) for p, v in
                         flax.traverse_util.flatten_dict(tree).items()}
  g, e = shapes(given), shapes(expected)
  if g != e:
    diff = sorted(k for k in set(g) | set(e) if g.get(k) != e.get(k))
    raise ValueError(f"{what}: parameter trees differ at [{_list(diff)}]")
