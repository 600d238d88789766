"""The anchor's term in a DPT head's first four maps, computed on a small grid.

A Metric-Solver head adds the anchor's shift `s_i` `[B, D]` to every token of
the four features it reads, then runs DAv2's layers before the first ReLU:
`projects`, `resize_layers` and `scratch.layer{n}_rn`, all convolutions or
transposed convolutions. That prefix P is affine, so

    P(x + s) = P(x) + (P(s) - P(0)).

P(x) does not depend on the anchor: a head given every anchor of the pool at
once (`DPTHead` with an `[A, B, E]` embedding, as `MetricSolver.multi_anchor`
and `auto_heads` call it) computes it once instead of once per anchor (P(0)
too), and runs the rest of the head on the A B maps as one batch. P(s) - P(0)
is P's linear part applied to a map that is the same at every token, so it
repeats across the map, with the resize factor as its period, except within a
few pixels of the edges, where the convolutions read their zero padding. It is
computed on a grid of at most 10 x 10 tokens and tiled out to the map's size:
`auto` at 518x518 saves 7 of its 8 near heads' prefixes.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax.numpy as jnp
from jax import lax

# The largest grid side computed; larger sides take 9 or 10, whichever has
# their parity (see `small_grid`).
MAX_SMALL = 10


class Repetition(NamedTuple):
  """How one of the prefix's output maps repeats along each axis: rows
  `border` or more from either end equal the rows `period` away."""
  period: int
  border: int


def small_grid(n: int) -> int:
  """The grid side that reproduces every distinct row of a side of `n` tokens.

  DAv2's stride-2 `resize_layers.3` reads its zero padding in its last output
  row when n is odd, so the small side keeps n's parity; with that layer's
  and `layer4_rn`'s padding, 2 rows at each end of its map differ from the
  rest, and 9 or 10 tokens (5 rows) leave one interior row to repeat.
  """
  return n if n <= MAX_SMALL else MAX_SMALL - n % 2


def tile_out(x, axis: int, length: int, repetition: Repetition):
  """`x` `[..., n, ...]`, a map with `repetition` along `axis`, as the same map
  `length` rows long: its first and last `border` rows, and between them its
  interior rows repeated with their period. `length - n` must be a multiple
  of the period, so that the last rows have the same phase."""
  n = x.shape[axis]
  period, border = repetition
  if n == length:
    return x
  start = -(-border // period) * period  # the first whole period clear of the border
  if (length - n) % period or start + period > n - border or length < 2 * border:
    raise ValueError(f"cannot tile a map of {n} rows (period {period}, border {border}) "
                     f"out to {length} rows")
  block = lax.slice_in_dim(x, start, start + period, axis=axis)  # rows of phase 0 .. period-1
  reps = [1] * x.ndim
  reps[axis] = -(-length // period)
  repeated = jnp.tile(block, reps)  # row t has phase t mod period
  return jnp.concatenate([lax.slice_in_dim(x, 0, border, axis=axis),
                          lax.slice_in_dim(repeated, border, length - border, axis=axis),
                          lax.slice_in_dim(x, n - border, n, axis=axis)], axis=axis)


def anchor_terms(prefix: Callable, shifts: Sequence, grid: tuple[int, int],
                 sizes: Sequence[tuple[int, int]], repetitions: Sequence[Repetition]):
  """P(s) - P(0) at full size.

  prefix: four token maps `[b, h, w, D]` -> four maps `[b, H_i, W_i, C]`
    (affine, and with `repetitions` for a map equal at every token);
  shifts: four `[B, D]`; grid: the tokens' (h, w); sizes: the four (H_i, W_i)
  at that grid. Returns four `[B, H_i, W_i, C]`.
  """
  small = (small_grid(grid[0]), small_grid(grid[1]))
  constant = [jnp.broadcast_to(s[:, None, None, :], (s.shape[0], *small, s.shape[-1])) for s in shifts]
  zero = [jnp.zeros((1, *small, s.shape[-1]), s.dtype) for s in shifts]
  terms = []
  for with_shift, without, (height, width), repetition in zip(
      prefix(constant), prefix(zero), sizes, repetitions):
    term = with_shift - without
    terms.append(tile_out(tile_out(term, 1, height, repetition), 2, width, repetition))
  return terms
