"""msjax.representation against a NumPy reference written here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax import representation as rep

K = 0.025
EPS = 1e-6


def np_encode(d, a, k=K):
  d = np.asarray(d, np.float64)
  d_sn = np.zeros_like(d)
  d_tf = np.zeros_like(d)
  m = np.zeros_like(d)
  for i in np.ndindex(d.shape):
    di = d[i]
    ai = np.broadcast_to(a, d.shape)[i]
    if np.isnan(di):
      continue
    if di <= ai:
      d_sn[i] = di / ai
      m[i] = 1.0
    if di >= ai:
      d_tf[i] = 0.0 if np.isinf(di) else np.exp(-k * (di - ai))
  return d_sn, d_tf, m


def np_decode_far(d_tf, a, k=K, eps=EPS):
  d_tf = np.asarray(d_tf, np.float32)  # the threshold compares in float32, as msjax does
  out = a - np.log(np.clip(d_tf.astype(np.float64), np.float32(eps), 1.0)) / k
  return np.where(d_tf < np.float32(eps), np.inf, out)


def np_fuse(d_sn, d_tf, m, a, hard=False):
  near = a * np.asarray(d_sn, np.float64)
  far = np_decode_far(d_tf, a)
  out = np.empty(np.broadcast(near, far, m).shape)
  for i in np.ndindex(out.shape):
    mi, ni, fi = [np.broadcast_to(x, out.shape)[i] for x in (m, near, far)]
    if hard:
      out[i] = ni if mi > 0.5 else fi
    elif mi == 1.0:
      out[i] = ni
    else:
      out[i] = mi * ni + (1 - mi) * fi
  return out


def special_depths(rng, anchor, n=200):
  """Random depths plus zeros, tiny values, the anchor exactly, far values, inf, NaN."""
  d = rng.uniform(0, 3 * anchor, n).astype(np.float32)
  d[:6] = [0.0, 1e-7, anchor, np.nextafter(np.float32(anchor), np.float32(0)), 1e4, np.inf]
  d[6:9] = np.nan
  d[9] = anchor + 700.0  # past the eps limit of the far decode
  return d


@pytest.mark.parametrize("anchor", [2.0, 10.0, 80.0])
def test_encode_matches_numpy(anchor):
  d = special_depths(np.random.default_rng(0), anchor)
  got = [np.asarray(x) for x in rep.encode_targets(jnp.asarray(d), anchor, K)]
  want = np_encode(d, anchor)
  for g, w, name in zip(got, want, ("d_sn", "d_tf", "m")):
    assert g.dtype == np.float32, name
    np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-7, err_msg=name)
  # sky: far target 0 and mask 0; unknown: everything 0
  assert got[1][5] == 0 and got[2][5] == 0
  assert np.all(got[2][6:9] == 0) and np.all(got[0][6:9] == 0)
  # exactly the anchor is near (mask 1, d_sn 1) and its far target is 1
  assert got[0][2] == 1 and got[1][2] == 1 and got[2][2] == 1


def test_encode_broadcasts_per_example_anchor():
  rng = np.random.default_rng(1)
  d = rng.uniform(0, 50, (3, 4, 5)).astype(np.float32)
  anchors = np.array([2.0, 10.0, 40.0], np.float32)
  got = rep.encode_targets(d, anchors[:, None, None])
  for b in range(3):
    want = np_encode(d[b], anchors[b])
    for g, w in zip(got, want):
      np.testing.assert_allclose(np.asarray(g)[b], w, rtol=1e-6, atol=1e-7)


def test_decode_matches_numpy():
  rng = np.random.default_rng(2)
  d_tf = rng.uniform(0, 1, 100).astype(np.float32)
  d_tf[:4] = [0.0, EPS / 2, EPS, 1.0]
  np.testing.assert_allclose(np.asarray(rep.decode_far(d_tf, 20.0, K, EPS)), np_decode_far(d_tf, 20.0),
                             rtol=1e-5)
  assert np.isinf(rep.decode_far(0.0, 20.0)) and np.isinf(rep.decode_far(EPS / 2, 20.0))
  np.testing.assert_allclose(float(rep.decode_far(EPS, 20.0)), 20.0 + np.log(1e6) / K, rtol=1e-5)
  d_sn = rng.uniform(0, 1, 10).astype(np.float32)
  np.testing.assert_allclose(np.asarray(rep.decode_near(d_sn, 4.0)), 4.0 * d_sn, rtol=1e-6)


@pytest.mark.parametrize("hard", [False, True])
def test_fuse_matches_numpy(hard):
  rng = np.random.default_rng(3)
  d_sn = rng.uniform(0, 1, 300).astype(np.float32)
  d_tf = rng.uniform(0, 1, 300).astype(np.float32)
  m = rng.uniform(0, 1, 300).astype(np.float32)
  m[:3] = [0.0, 1.0, 0.5]
  d_tf[:6] = [0.0, 0.0, 0.3, 0.0, 0.0, 0.0]  # infinite far under m = 0 and m = 1
  m[3:6] = [1.0, 0.7, 0.2]
  got = np.asarray(rep.fuse(d_sn, d_tf, m, 10.0, K, EPS, hard=hard))
  want = np_fuse(d_sn, d_tf, m, 10.0, hard=hard)
  assert not np.isnan(got).any()
  np.testing.assert_allclose(got, want, rtol=1e-5)
  assert np.isinf(got[0]) and got[1] == pytest.approx(10.0 * d_sn[1])
  assert got[3] == pytest.approx(10.0 * d_sn[3])  # m == 1 with inf far is the near depth, not NaN


@pytest.mark.parametrize("anchor", [2.0, 6.0, 40.0, 120.0])
def test_round_trip_with_true_mask(anchor):
  d = special_depths(np.random.default_rng(4), anchor)
  d_sn, d_tf, m = rep.encode_targets(d, anchor)
  fused = np.asarray(rep.fuse(d_sn, d_tf, m, anchor))
  finite = np.isfinite(d) & (d - anchor < np.log(1 / EPS) / K)
  np.testing.assert_allclose(fused[finite], d[finite], rtol=1e-5, atol=1e-6)
  assert np.isinf(fused[5])  # sky comes back infinite
  assert np.isinf(fused[9])  # beyond the eps limit: reported as infinitely far


def test_vmapped_fusion_equals_numpy_loop():
  rng = np.random.default_rng(5)
  b, h, w = 4, 6, 7
  d_sn, d_tf, m = (rng.uniform(0, 1, (b, h, w)).astype(np.float32) for _ in range(3))
  anchors = np.array([2.0, 4.0, 20.0, 120.0], np.float32)
  for hard in (False, True):
    batched = jax.jit(jax.vmap(lambda s, t, p, a: rep.fuse(s, t, p, a, hard=hard)))
    got = np.asarray(batched(d_sn, d_tf, m, anchors))
    for i in range(b):
      np.testing.assert_allclose(got[i], np_fuse(d_sn[i], d_tf[i], m[i], anchors[i], hard), rtol=1e-5)


def test_truncated_round_trip_and_targets():
  rng = np.random.default_rng(6)
  d = rng.uniform(0.1, 300, 500).astype(np.float32)
  anchor = 20.0
  d_sn, d_tf, _ = rep.encode_targets_truncated(d, anchor)
  np.testing.assert_allclose(np.asarray(d_sn), np.minimum(d, anchor) / anchor, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(d_tf), np.exp(-K * np.maximum(d - anchor, 0)), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(rep.fuse_truncated(d_sn, d_tf, anchor)), d, rtol=1e-4)
  sky = rep.encode_targets_truncated(np.array([np.inf, np.nan], np.float32), anchor)
  assert [float(x[0]) for x in sky] == [1.0, 0.0, 0.0]
  assert [float(x[1]) for x in sky] == [0.0, 0.0, 0.0]


def np_fuse_auto(d_sn, m, d_tf_largest, anchors):
  """The `auto` rule pixel by pixel: the smallest anchor whose mask says near, else the largest's far."""
  out = np.empty(d_tf_largest.shape)
  largest = max(anchors)
  for i in np.ndindex(out.shape):
    near = [a for j, a in enumerate(anchors) if m[(j, *i)] > 0.5]
    if near:
      j = anchors.index(min(near))
      out[i] = anchors[j] * float(d_sn[(j, *i)])
    else:
      out[i] = np_decode_far(d_tf_largest[i], largest)
  return out


def test_fuse_auto_matches_numpy():
  rng = np.random.default_rng(7)
  anchors = [10.0, 2.0, 120.0, 40.0]  # unsorted on purpose: the rule goes by depth, not by index
  shape = (len(anchors), 3, 8, 9)
  d_sn = rng.uniform(0, 1, shape).astype(np.float32)
  m = rng.uniform(0, 1, shape).astype(np.float32)
  m[:, 0, 0, :3] = [[0.2, 0.0, 0.5], [0.1, 0.3, 0.5], [0.4, 0.0, 0.5], [0.49, 0.0, 0.5]]  # none near
  m[:, 0, 1, 0] = [0.9, 0.9, 0.9, 0.9]  # every anchor says near: the 2 m one wins
  d_tf = rng.uniform(0, 1, shape[1:]).astype(np.float32)
  d_tf[0, 0, :2] = [0.0, EPS / 2]       # infinitely far where no anchor says near
  got = np.asarray(rep.fuse_auto(d_sn, m, d_tf, anchors, K, EPS))
  want = np_fuse_auto(d_sn, m, d_tf, anchors)
  np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert np.isinf(got[0, 0, :2]).all() and got[0, 0, 2] > 120.0  # m == 0.5 is not near
  assert got[0, 1, 0] == pytest.approx(2.0 * d_sn[1, 0, 1, 0])
  # Under jit, and the same on NumPy arrays (xp=np) as on jax arrays.
  np.testing.assert_allclose(np.asarray(jax.jit(lambda *x: rep.fuse_auto(*x, anchors))(d_sn, m, d_tf)), want,
                             rtol=1e-6)
  np.testing.assert_allclose(rep.fuse_auto(d_sn, m, d_tf, anchors, xp=np), want, rtol=1e-6)
  with pytest.raises(ValueError, match="4 anchors, but d_sn \\(3, 3, 8, 9\\)"):
    rep.fuse_auto(d_sn[:3], m[:3], d_tf, anchors)


def test_fuse_auto_with_true_masks_recovers_depth():
  """With each anchor's true targets, `auto` gives the depth back through the smallest covering anchor."""
  rng = np.random.default_rng(8)
  anchors = (2.0, 10.0, 80.0)
  d = rng.uniform(0.1, 150.0, (6, 7)).astype(np.float32)
  d[0, :2] = [np.inf, 1.5]
  targets = [rep.encode_targets(d, a) for a in anchors]
  d_sn = np.stack([np.asarray(t[0]) for t in targets])
  m = np.stack([np.asarray(t[2]) for t in targets])
  got = np.asarray(rep.fuse_auto(d_sn, m, targets[-1][1], anchors))
  finite = np.isfinite(d)
  np.testing.assert_allclose(got[finite], d[finite], rtol=1e-5)
  assert np.isinf(got[0, 0])
