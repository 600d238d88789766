"""msjax.losses against a NumPy reference written here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax import losses

from random_weights import random_params

K = 0.025


def np_bce(logit, target):
  return np.maximum(logit, 0) - logit * target + np.log1p(np.exp(-np.abs(logit)))


def np_loss(near, far, logit, depth, valid, anchors, weights=(1.0, 1.0, 0.05)):
  sn, n_sn, tf, n_tf, bce, n_v = 0.0, 0, 0.0, 0, 0.0, 0
  for b in range(depth.shape[0]):
    a = anchors[b]
    for i in np.ndindex(depth.shape[1:]):
      d = depth[b][i]
      if not valid[b][i] or np.isnan(d):
        continue
      n_v += 1
      is_near = d <= a
      bce += np_bce(logit[b][i], float(is_near))
      if is_near:
        sn += (near[b][i] - d / a) ** 2
        n_sn += 1
      else:
        target = 0.0 if np.isinf(d) else np.exp(-K * (d - a))
        tf += (far[b][i] - target) ** 2
        n_tf += 1
  l_sn, l_tf, l_m = sn / max(n_sn, 1), tf / max(n_tf, 1), bce / max(n_v, 1)
  return weights[0] * l_sn + weights[1] * l_tf + weights[2] * l_m, (l_sn, l_tf, l_m)


def make_batch(seed, b=3, h=5, w=6):
  rng = np.random.default_rng(seed)
  depth = rng.uniform(0.0, 60.0, (b, h, w)).astype(np.float32)
  depth[0, 0, :3] = [np.inf, np.nan, 0.0]
  depth[1, 1, 1] = 10.0  # exactly the anchor of example 1
  valid = rng.uniform(size=(b, h, w)) > 0.2
  valid[0, 0, :2] = True  # sky valid, NaN marked valid must still be ignored
  outputs = dict(near=rng.uniform(0, 1, (b, h, w)).astype(np.float32),
                 far=rng.uniform(0, 1, (b, h, w)).astype(np.float32),
                 mask_logit=rng.normal(0, 3, (b, h, w)).astype(np.float32))
  anchors = np.array([4.0, 10.0, 40.0], np.float32)[:b]
  return outputs, depth, valid, anchors


@pytest.mark.parametrize("seed", [0, 1])
def test_loss_matches_numpy(seed):
  outputs, depth, valid, anchors = make_batch(seed)
  loss, terms = jax.jit(lambda o, d, v, a: losses.metric_solver_loss(o, d, v, a, k=K))(
      outputs, depth, valid, anchors)
  want, (l_sn, l_tf, l_m) = np_loss(outputs["near"], outputs["far"], outputs["mask_logit"],
                                    depth, valid, anchors)
  np.testing.assert_allclose(float(loss), want, rtol=1e-5)
  np.testing.assert_allclose([float(terms["loss_sn"]), float(terms["loss_tf"]), float(terms["loss_mask"])],
                             [l_sn, l_tf, l_m], rtol=1e-5)


def test_weights_are_used():
  outputs, depth, valid, anchors = make_batch(2)
  _, terms = losses.metric_solver_loss(outputs, depth, valid, anchors)
  loss, _ = losses.metric_solver_loss(outputs, depth, valid, anchors, weights=(2.0, 0.5, 1.0))
  want = 2.0 * terms["loss_sn"] + 0.5 * terms["loss_tf"] + 1.0 * terms["loss_mask"]
  np.testing.assert_allclose(float(loss), float(want), rtol=1e-6)


@pytest.mark.parametrize("case", ["no_near", "no_far", "no_valid"])
def test_gradients_finite_for_empty_regions(case):
  outputs, depth, valid, anchors = make_batch(3)
  if case == "no_near":
    depth = np.full_like(depth, 100.0)
    depth[0, 0, 0] = np.inf
  elif case == "no_far":
    depth = np.full_like(depth, 1.0)
  else:
    valid = np.zeros_like(valid)
  params = {k: jnp.asarray(v) for k, v in outputs.items()}
  loss_fn = lambda p: losses.metric_solver_loss(p, depth, valid, anchors)[0]
  loss, grads = jax.value_and_grad(loss_fn)(params)
  assert np.isfinite(float(loss))
  for name, g in grads.items():
    assert np.all(np.isfinite(np.asarray(g))), name
  _, terms = losses.metric_solver_loss(params, depth, valid, anchors)
  empty = {"no_near": "loss_sn", "no_far": "loss_tf", "no_valid": "loss_mask"}[case]
  assert float(terms[empty]) == 0.0
  if case == "no_near":
    assert np.all(np.asarray(grads["near"]) == 0)
  if case == "no_valid":
    assert float(loss) == 0.0 and all(np.all(np.asarray(g) == 0) for g in grads.values())


def test_truncated_loss_matches_numpy():
  outputs, depth, valid, anchors = make_batch(4)
  _, terms = losses.metric_solver_loss(outputs, depth, valid, anchors, truncated=True)
  keep = valid & ~np.isnan(depth)
  a = anchors[:, None, None]
  d = np.where(keep, depth, 0)
  t_sn = np.minimum(d, a) / a
  t_tf = np.exp(-K * np.maximum(d - a, 0))
  np.testing.assert_allclose(float(terms["loss_sn"]), np.mean((outputs["near"] - t_sn)[keep] ** 2), rtol=1e-5)
  np.testing.assert_allclose(float(terms["loss_tf"]), np.mean((outputs["far"] - t_tf)[keep] ** 2), rtol=1e-5)
  assert float(terms["loss_mask"]) == 0.0


def test_one_head_silog_matches_numpy():
  rng = np.random.default_rng(5)
  depth = rng.uniform(0.5, 100, (2, 4, 5)).astype(np.float32)
  depth[0, 0, 0] = np.inf
  valid = rng.uniform(size=depth.shape) > 0.1
  pred = rng.uniform(0.5, 80, depth.shape).astype(np.float32)
  loss, _ = losses.one_head_loss(pred, depth, valid, max_depth=80.0)
  m = valid & (depth >= 1e-3) & (depth <= 80.0)
  g = np.log(depth[m]) - np.log(pred[m])
  np.testing.assert_allclose(float(loss), np.sqrt(np.mean(g ** 2) - 0.5 * np.mean(g) ** 2), rtol=1e-5)
  grad = jax.grad(lambda p: losses.one_head_loss(p, depth, np.zeros_like(valid), max_depth=80.0)[0])(pred)
  assert np.all(np.isfinite(np.asarray(grad)))


def test_one_head_l2_matches_numpy_and_ignores_sky_and_far_pixels():
  rng = np.random.default_rng(6)
  depth = rng.uniform(0.5, 100, (2, 4, 5)).astype(np.float32)
  depth[0, 0, 0] = np.inf
  depth[1, 0, 0] = np.nan
  valid = rng.uniform(size=depth.shape) > 0.1
  pred = rng.uniform(0.5, 80, depth.shape).astype(np.float32)
  loss, terms = losses.one_head_l2_loss(pred, depth, valid, max_depth=80.0)
  m = valid & (depth >= 1e-3) & (depth <= 80.0)
  np.testing.assert_allclose(float(loss), np.mean(((pred[m] - depth[m]) / 80.0) ** 2), rtol=1e-5)
  assert float(terms["loss"]) == float(loss)
  grad = jax.grad(lambda p: losses.one_head_l2_loss(p, depth, valid, max_depth=80.0)[0])(pred)
  assert np.all(np.isfinite(np.asarray(grad))) and np.all(np.asarray(grad)[~m] == 0)


def test_one_head_loss_kind_is_chosen_by_the_config():
  from msjax import models
  from msjax.train import step
  config = models.tiny_config("one_head", relative=False, max_depth=80.0)
  model = models.build_model(config)
  params = random_params(config)  # any weights: the loss is under test, not the initializer
  rng = np.random.default_rng(7)
  batch = dict(image=rng.uniform(size=(1, 28, 28, 3)).astype(np.float32),
               depth=rng.uniform(1, 60, (1, 28, 28)).astype(np.float32), valid=np.ones((1, 28, 28), bool))
  depth = model.apply({"params": params}, models.normalize_images(batch["image"]))["depth"]
  for kind, reference in (("silog", losses.one_head_loss), ("l2", losses.one_head_l2_loss)):
    loss, _ = step.make_loss_fn(model, config, dict(kind=kind))(params, batch, None, 0)
    expected, _ = reference(depth, batch["depth"], batch["valid"], max_depth=80.0)
    np.testing.assert_allclose(float(loss), float(expected), rtol=1e-5)
  with pytest.raises(ValueError, match="loss.kind='l1'"):
    step.make_loss_fn(model, config, dict(kind="l1"))


def test_loss_is_independent_of_batch_split():
  """Per-term normalisation over the whole batch: a global mean, not a mean of means."""
  outputs, depth, valid, anchors = make_batch(6)
  whole, _ = losses.metric_solver_loss(outputs, depth, valid, anchors)
  want, _ = np_loss(outputs["near"], outputs["far"], outputs["mask_logit"], depth, valid, anchors)
  np.testing.assert_allclose(float(whole), want, rtol=1e-5)
  halves = [losses.metric_solver_loss({k: v[s] for k, v in outputs.items()}, depth[s], valid[s], anchors[s])[0]
            for s in (slice(0, 1), slice(1, 3))]
  assert abs(float(halves[0] + halves[1]) / 2 - float(whole)) > 1e-6  # a mean of means would differ
