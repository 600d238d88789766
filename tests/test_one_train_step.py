"""The tiny Metric-Solver's jitted train step, built as train.py builds it, on
a one-device mesh: good steps move the parameters and count, and a batch with
one NaN pixel is skipped with parameters and optimizer state bit-identical.
The fast tier's one train step; the same on 8 devices and other meshes, with
the CPU form: tests/test_sharding.py (slow)."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from msjax import models, parallel
from msjax.train import optimizer as optimizer_lib
from msjax.train import state as state_lib
from msjax.train import step as step_lib

from random_weights import random_params
from training_run import random_batch


def test_good_steps_update_and_a_nan_batch_is_skipped():
  config = models.tiny_config(impl="reference")  # the step TPUs and GPUs run; it compiles faster
  model = models.build_model(config)
  optimizer, _ = optimizer_lib.make_optimizer(
      ml_collections.ConfigDict(dict(lr=1e-3, grad_clip_norm=1.0, weight_decay=0.01)), total_steps=10)
  mesh = parallel.make_mesh(1, 1)
  _, shardings = state_lib.abstract_train_state(model, config, optimizer, mesh, seed=0, image_size=(28, 28))
  params = random_params(config)  # any weights: the step is under test, not the initializer
  zero = lambda: jnp.zeros((), jnp.int32)  # one buffer each: the step donates its state
  state = jax.device_put(state_lib.TrainState(
      params=params, opt_state=jax.jit(optimizer.init)(params), step=zero(), rng=jax.random.PRNGKey(0),
      bad_steps=zero(), consecutive_bad=zero()), shardings)
  train_step = step_lib.jit_train_step(
      step_lib.train_step_fn(step_lib.make_loss_fn(model, config, {}), optimizer), mesh, shardings)

  losses = []
  for seed in range(2):
    before = jax.device_get(state.params)
    state, metrics = train_step(state, parallel.global_batch(random_batch(seed, size=4), mesh))
    losses.append(float(metrics["loss"]))
    assert bool(metrics["finite"]) and int(state.step) == seed + 1
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(state.params))]
    assert np.mean(moved) > 0.9  # (the mask token has no gradient)
  assert np.isfinite(losses).all() and losses[0] != losses[1]

  before = jax.device_get((state.params, state.opt_state))
  state, metrics = train_step(state, parallel.global_batch(random_batch(2, size=4, nan=True), mesh))
  after = jax.device_get((state.params, state.opt_state))
  assert all(np.asarray(a).tobytes() == np.asarray(b).tobytes()
             for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))
  counts = (bool(metrics["finite"]), int(metrics["bad_steps"]), int(metrics["consecutive_bad"]), int(state.step))
  assert counts == (False, 1, 1, 3)
