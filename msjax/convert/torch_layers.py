"""DINOv2 and the Depth Anything V2 DPT head in PyTorch, with the official parameter names.

The networks of `msjax.convert.torch_model` (which holds the models, decoding
and loading). Needs torch only. The DPT head optionally takes an anchor
embedding (`anchor_proj.{i}`: Linear anchor_dim -> width, added to every patch
token of the i-th tapped feature) and gives a mask logit (`mask_conv`, a 1x1
conv on the last hidden feature), as msjax.models.dpt does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


# DINOv2 encoder.

class Attention(nn.Module):

  def __init__(self, width: int, heads: int):
    super().__init__()
    self.heads = heads
    self.qkv = nn.Linear(width, 3 * width)
    self.proj = nn.Linear(width, width)

  def forward(self, x):  # [B, N, C]
    b, n, c = x.shape
    q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
    x = F.scaled_dot_product_attention(q, k, v)  # [B, heads, N, C / heads]
    return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):

  def __init__(self, width: int, hidden: int):
    super().__init__()
    self.fc1 = nn.Linear(width, hidden)
    self.fc2 = nn.Linear(hidden, width)

  def forward(self, x):
    return self.fc2(F.gelu(self.fc1(x)))


class SwiGLU(nn.Module):
  """DINOv2's fused SwiGLU FFN (vitg); its hidden width is 2/3 of the MLP's, rounded up to 8."""

  def __init__(self, width: int, hidden: int):
    super().__init__()
    hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
    self.w12 = nn.Linear(width, 2 * hidden)
    self.w3 = nn.Linear(hidden, width)

  def forward(self, x):
    x1, x2 = self.w12(x).chunk(2, dim=-1)
    return self.w3(F.silu(x1) * x2)


class LayerScale(nn.Module):

  def __init__(self, width: int):
    super().__init__()
    self.gamma = nn.Parameter(torch.ones(width))

  def forward(self, x):
    return x * self.gamma


class Block(nn.Module):

  def __init__(self, width: int, heads: int, mlp_ratio: float, ffn: str):
    super().__init__()
    self.norm1 = nn.LayerNorm(width, eps=1e-6)
    self.attn = Attention(width, heads)
    self.ls1 = LayerScale(width)
    self.norm2 = nn.LayerNorm(width, eps=1e-6)
    self.mlp = {"mlp": Mlp, "swiglu": SwiGLU}[ffn](width, int(width * mlp_ratio))
    self.ls2 = LayerScale(width)

  def forward(self, x):
    x = x + self.ls1(self.attn(self.norm1(x)))
    return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):

  def __init__(self, width: int, patch_size: int):
    super().__init__()
    self.proj = nn.Conv2d(3, width, patch_size, stride=patch_size)

  def forward(self, x):  # [B, 3, H, W] -> [B, N, C]
    return self.proj(x).flatten(2).transpose(1, 2)


class DINOv2(nn.Module):

  def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float = 4.0,
               ffn: str = "mlp", patch_size: int = 14, grid: int = 37, offset: float = 0.1):
    super().__init__()
    self.patch_size = patch_size
    self.offset = offset
    self.patch_embed = PatchEmbed(width, patch_size)
    self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
    self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, width))
    # Unused at inference; kept so official DINOv2 / Depth Anything V2 state_dicts load strictly.
    self.mask_token = nn.Parameter(torch.zeros(1, width))
    self.blocks = nn.ModuleList(Block(width, heads, mlp_ratio, ffn) for _ in range(depth))
    self.norm = nn.LayerNorm(width, eps=1e-6)

  def position_embedding(self, grid_h: int, grid_w: int):  # [1, 1 + grid_h * grid_w, C]
    n = self.pos_embed.shape[1] - 1
    if grid_h * grid_w == n and grid_h == grid_w:
      return self.pos_embed
    # DINOv2's interpolation: bicubic by a scale factor (not to a size), with its offset.
    side = int(math.sqrt(n))
    patch = self.pos_embed[:, 1:].float().reshape(1, side, side, -1).permute(0, 3, 1, 2)
    scale = ((grid_h + self.offset) / math.sqrt(n), (grid_w + self.offset) / math.sqrt(n))
    patch = F.interpolate(patch, scale_factor=scale, mode="bicubic", antialias=False)
    patch = patch.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
    return torch.cat([self.pos_embed[:, :1].float(), patch], dim=1).to(self.pos_embed.dtype)

  def forward(self, images, taps):
    """Normed patch tokens of the tapped blocks: a list of [B, N, C]."""
    grid_h, grid_w = images.shape[2] // self.patch_size, images.shape[3] // self.patch_size
    x = self.patch_embed(images)
    x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
    x = x + self.position_embedding(grid_h, grid_w)
    features = []
    for i, block in enumerate(self.blocks[:max(taps) + 1]):
      x = block(x)
      if i in taps:
        features.append(self.norm(x)[:, 1:])
    return features


# Depth Anything V2's DPT head.

class ResidualConvUnit(nn.Module):

  def __init__(self, features: int):
    super().__init__()
    self.conv1 = nn.Conv2d(features, features, 3, padding=1)
    self.conv2 = nn.Conv2d(features, features, 3, padding=1)

  def forward(self, x):
    return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):

  def __init__(self, features: int):
    super().__init__()
    self.resConfUnit1 = ResidualConvUnit(features)
    self.resConfUnit2 = ResidualConvUnit(features)
    self.out_conv = nn.Conv2d(features, features, 1)

  def forward(self, x, skip=None, size=None):
    if skip is not None:
      x = x + self.resConfUnit1(skip)
    x = self.resConfUnit2(x)
    if size is None:
      x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
    else:
      x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    return self.out_conv(x)


class DPTHead(nn.Module):
  """The DPT head; with `anchor_dim` it is anchor-conditioned, with `mask` it also gives a mask logit."""

  def __init__(self, width: int, features: int, out_channels, anchor_dim: int | None = None,
               mask: bool = False, hidden: int = 32, film: bool = False):
    super().__init__()
    c = list(out_channels)
    self.projects = nn.ModuleList(nn.Conv2d(width, ci, 1) for ci in c)
    self.resize_layers = nn.ModuleList([
        nn.ConvTranspose2d(c[0], c[0], 4, stride=4),
        nn.ConvTranspose2d(c[1], c[1], 2, stride=2),
        nn.Identity(),
        nn.Conv2d(c[3], c[3], 3, stride=2, padding=1),
    ])
    self.scratch = nn.Module()
    for i, ci in enumerate(c, start=1):
      setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(ci, features, 3, padding=1, bias=False))
      setattr(self.scratch, f"refinenet{i}", FusionBlock(features))
    self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
    # Indices 0 and 2 hold the convs, as in Depth Anything V2's nn.Sequential.
    self.scratch.output_conv2 = nn.Sequential(
        nn.Conv2d(features // 2, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, 1, 1))
    if anchor_dim is not None:
      self.anchor_proj = nn.ModuleList(nn.Linear(anchor_dim, width) for _ in c)
      if film:  # msjax/models/conditioning.py: tokens * scale(e) + shift(e)
        self.anchor_scale = nn.ModuleList(nn.Linear(anchor_dim, width) for _ in c)
    if mask:
      self.mask_conv = nn.Conv2d(hidden, 1, 1)

  def forward(self, features, grid_hw, anchor=None):
    """Pre-activation depth [B, H, W] at 14x the grid, and the mask logit [B, H, W] (or None).

    `features`: four [B, N, C] token maps; `anchor`: [B, anchor_dim] embeddings.
    """
    layers = []
    for i, x in enumerate(features):
      if anchor is not None and hasattr(self, "anchor_scale"):
        x = x * self.anchor_scale[i](anchor)[:, None] + self.anchor_proj[i](anchor)[:, None]
      elif anchor is not None:
        x = x + self.anchor_proj[i](anchor)[:, None]
      x = x.transpose(1, 2).reshape(x.shape[0], x.shape[2], *grid_hw)
      layers.append(self.resize_layers[i](self.projects[i](x)))
    s = self.scratch
    l1, l2, l3, l4 = (getattr(s, f"layer{i}_rn")(x) for i, x in enumerate(layers, start=1))
    path = s.refinenet4(l4, size=l3.shape[2:])
    path = s.refinenet3(path, l3, size=l2.shape[2:])
    path = s.refinenet2(path, l2, size=l1.shape[2:])
    path = s.refinenet1(path, l1)
    out = s.output_conv1(path)
    out = F.interpolate(out, size=(grid_hw[0] * 14, grid_hw[1] * 14), mode="bilinear", align_corners=True)
    hidden = s.output_conv2[1](s.output_conv2[0](out))
    depth = s.output_conv2[2](hidden)[:, 0]
    mask_logit = self.mask_conv(hidden)[:, 0] if hasattr(self, "mask_conv") else None
    return depth, mask_logit
