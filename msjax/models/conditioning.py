"""How a head is told its anchor (paper Sec. 3.2, docs/METHOD.md).

Each Metric-Solver head reads the four encoder features with the anchor's
embedding added to every patch token through a learned projection, one per
feature. The projections start at zero, so a head initialised from Depth
Anything V2 starts as DAv2's head.
"""

from __future__ import annotations

from typing import Callable


def condition_on_anchor(tokens, anchor_embedding, projection: Callable):
  """`tokens + projection(anchor_embedding)` at every token.

  tokens `[B, h, w, D]`, anchor_embedding `[B, E]` (one anchor per example) or
  `[A, B, E]` (A anchors for every example), projection `[..., E] -> [..., D]`
  -> `[B, h, w, D]` or `[A, B, h, w, D]`.
  """
  shift = projection(anchor_embedding)  # [(A,) B, D]
  return tokens + shift[..., None, None, :].astype(tokens.dtype)
