"""How a head is told its anchor (paper Sec. 3.2, docs/METHOD.md).

Each Metric-Solver head reads the four encoder features modulated by the
anchor's embedding, through learned projections, one per feature:
- "add" (the default): the projection is added to every patch token;
- "film": every token is scaled per channel by one projection and shifted by
  another (FiLM, Perez et al. 2018).
The paper says the heads are modulated by the anchor and leaves the form
open: both are msjax's choices. The projections start at a zero shift and a
unit scale, so a head initialised from Depth Anything V2 starts as DAv2's.
"""

from __future__ import annotations

from typing import Callable

CONDITIONINGS = ("add", "film")


def condition_on_anchor(tokens, anchor_embedding, projection: Callable, scale: Callable | None = None):
  """`tokens + projection(e)`, or with `scale` `tokens * scale(e) + projection(e)`,
  at every token (e = anchor_embedding).

  tokens `[B, h, w, D]`, anchor_embedding `[B, E]` (one anchor per example) or
  `[A, B, E]` (A anchors for every example), projection and scale `[..., E] ->
  [..., D]` -> `[B, h, w, D]` or `[A, B, h, w, D]`.
  """
  shift = projection(anchor_embedding)[..., None, None, :].astype(tokens.dtype)  # [(A,) B, 1, 1, D]
  if scale is None:
    return tokens + shift
  return tokens * scale(anchor_embedding)[..., None, None, :].astype(tokens.dtype) + shift
