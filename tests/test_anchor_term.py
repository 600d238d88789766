"""msjax/kernels/model/anchor_term.py: the anchor's term computed on a small grid and
tiled out equals the head run on the tokens with the shift added to each.

- `tile_out` against a NumPy map built row by row from its row classes.
- `DPTHead(feats, anchor_embedding)` with A anchors at once (`[A, B, E]`)
  against the same head's parameters run unconditioned on
  `feats[i] + anchor_proj_i(embedding[a])` for each anchor, at grids of both
  parities, below, at and above the small grid's size.
"""

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.kernels.model import anchor_term
from msjax.kernels.model.dpt import DPTHead
from msjax.models.vit import PATCH


def numpy_map(rows, period, border, seed=0):
  """`[rows, 3]`: the first and last `border` rows each their own, the others
  by their phase (row mod period), from one table of random values."""
  table = np.random.default_rng(seed).normal(size=(2 * border + period, 3)).astype(np.float32)
  def row_class(y):
    if y < border:
      return y
    if y >= rows - border:
      return border + period + (y - (rows - border))
    return border + y % period
  return table[[row_class(y) for y in range(rows)]]


@pytest.mark.parametrize("small,length,period,border", [
    (36, 148, 4, 1), (12, 148, 4, 1), (18, 74, 2, 1), (9, 37, 1, 1), (5, 19, 1, 2), (5, 20, 1, 2),
    (14, 30, 2, 3)])
def test_tile_out_equals_the_map_built_row_by_row(small, length, period, border):
  x = jnp.asarray(numpy_map(small, period, border))[None, :, None, :]  # [1, small, 1, 3]
  for axis, arr in ((1, x), (2, x.transpose(0, 2, 1, 3))):
    got = np.asarray(anchor_term.tile_out(arr, axis, length, anchor_term.Repetition(period, border)))
    want = numpy_map(length, period, border)
    np.testing.assert_array_equal(got.reshape(length, 3), want)


def test_tile_out_refuses_a_length_out_of_phase():
  x = jnp.zeros((1, 12, 1, 3))
  with pytest.raises(ValueError, match="12 rows .* out to 150 rows"):
    anchor_term.tile_out(x, 1, 150, anchor_term.Repetition(4, 1))


def test_small_grid_keeps_the_parity():
  assert [anchor_term.small_grid(n) for n in (1, 9, 10, 11, 12, 37, 38)] == [1, 9, 10, 9, 10, 9, 10]


D, E = 32, 8


@pytest.fixture(scope="module")
def head_and_params():
  head = DPTHead(16, (8, 16, 16, 32), with_mask=True, hidden_features=8)
  feats = [jnp.zeros((1, 3, 3, D))] * 4
  shapes = jax.eval_shape(head.init, jax.random.key(0), feats, jnp.zeros((1, E)))["params"]
  rng = np.random.default_rng(0)
  flat = {path: jnp.asarray(rng.normal(scale=0.3, size=s.shape), jnp.float32)
          for path, s in flax.traverse_util.flatten_dict(shapes).items()}
  return head, flax.traverse_util.unflatten_dict(flat)


@pytest.mark.parametrize("grid", [(1, 1), (3, 2), (10, 9), (11, 12), (13, 10), (20, 17)])
def test_head_equals_the_shift_added_to_every_token(head_and_params, grid):
  head, params = head_and_params
  rng = np.random.default_rng(sum(grid))
  feats = [jnp.asarray(rng.normal(size=(2, *grid, D)), jnp.float32) for _ in range(4)]
  embedding = jnp.asarray(rng.normal(size=(3, 2, E)), jnp.float32)  # 3 anchors, 2 images
  got = jax.jit(head.apply)({"params": params}, feats, embedding)
  assert got["depth"].shape == (3, 2, grid[0] * PATCH, grid[1] * PATCH)

  proj = [params[f"anchor_proj_{i}"] for i in range(4)]
  unconditioned = {k: v for k, v in params.items() if not k.startswith("anchor_proj_")}
  for a in range(3):
    shifted = [f + (embedding[a] @ p["kernel"] + p["bias"])[:, None, None, :] for f, p in zip(feats, proj)]
    want = jax.jit(head.apply)({"params": unconditioned}, shifted)
    for key in ("depth", "mask"):
      scale = float(np.abs(want[key]).max())
      np.testing.assert_allclose(np.asarray(got[key][a]), np.asarray(want[key]), atol=2e-5 * scale,
                                 rtol=0, err_msg=f"{key}, anchor {a}")
