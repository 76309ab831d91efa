"""Demo generation, filtering, subsets and storage, on a toy env (compiles in a second) whose
episode lengths can be worked out by hand."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from ppguide_jax.data import demos as demos_lib
from ppguide_jax.envs.base import Expert, ExpertState


class PushEnv(Env):
  """x starts uniform in [0, 0.5) and moves by 0.1 * action; solved once x >= 1."""

  episode_length = 20

  def reset(self, rng):
    x = jax.random.uniform(rng, (), maxval=0.5)
    return State(pipeline_state=None, obs=jnp.stack([x, 0.0]), reward=jnp.zeros(()),
                 done=jnp.zeros(()), metrics={"success": jnp.zeros(())}, info={"x": x})

  def step(self, state, action):
    x = state.info["x"] + 0.1 * action[0]
    success = jnp.maximum(state.metrics["success"], (x >= 1.0).astype(jnp.float32))
    return state.replace(obs=jnp.stack([x, state.obs[1] + 1]), metrics={"success": success},
                         info={"x": x})

  observation_size = 2
  action_size = 1
  backend = "toy"


def _expert(direction):
  def init(env_state):
    del env_state
    return ExpertState(phase=jnp.zeros((), jnp.int32), phase_steps=jnp.zeros((), jnp.int32))

  def step(state, env_state, key, noise_std):
    del env_state
    a = jnp.clip(direction + noise_std * jax.random.normal(key, (1,)), -1.0, 1.0)
    return state, a

  return Expert(init=init, step=step)


ENV = PushEnv()
FORWARD = _expert(1.0)
BACKWARD = _expert(-1.0)


@pytest.fixture(scope="module")
def demos():
  return demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.0)


def test_shapes_and_lengths(demos):
  assert demos.obs.shape == (10, 20, 2)
  assert demos.actions.shape == (10, 20, 1)
  assert demos.length.shape == (10,) and demos.length.dtype == jnp.int32
  assert demos.success.shape == (10,) and demos.success.dtype == jnp.bool_
  assert bool(demos.success.all())
  x0 = np.asarray(demos.obs[:, 0, 0])
  # From x0, k steps of +0.1 reach 1 at k = ceil((1 - x0) / 0.1): length counts that step.
  expected = np.ceil((1.0 - x0) / 0.1 - 1e-5).astype(int)
  np.testing.assert_array_equal(np.asarray(demos.length), expected)
  # obs[t] is the observation the action at t was chosen from.
  np.testing.assert_allclose(np.asarray(demos.obs[:, 1, 0]), x0 + 0.1, atol=1e-6)


@pytest.mark.parametrize("batch_size", [3, 4, 10])
def test_batched_generation_equals_one_call(demos, batch_size):
  noisy_one = demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.3)
  noisy = demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.3, batch_size=batch_size)
  for a, b in zip(jax.tree_util.tree_leaves(noisy_one), jax.tree_util.tree_leaves(noisy)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_progress_after_each_batch_and_the_same_demos():
  calls = []
  plain = demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.3, batch_size=4)
  tracked = demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.3, batch_size=4,
                                     on_batch=lambda done, total: calls.append((done, total)))
  assert calls == [(4, 10), (8, 10), (10, 10)]  # three batches of 4, the last padded
  for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(tracked)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  one = []
  demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 10, 0.3, on_batch=lambda d, t: one.append((d, t)))
  assert one == [(10, 10)]


def test_failures_have_full_length_and_are_filtered(demos):
  failed = demos_lib.generate_demos(ENV, BACKWARD, jax.random.key(1), 4, 0.0)
  assert not bool(failed.success.any())
  np.testing.assert_array_equal(np.asarray(failed.length), [20] * 4)
  both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), demos, failed)
  kept = demos_lib.keep_successful(both)
  assert kept.num_episodes == 10 and bool(kept.success.all())
  np.testing.assert_array_equal(np.asarray(kept.obs), np.asarray(demos.obs))


def test_noise_is_applied_and_clipped():
  noisy = demos_lib.generate_demos(ENV, FORWARD, jax.random.key(0), 4, 0.5, horizon=7)
  a = np.asarray(noisy.actions)
  assert a.shape == (4, 7, 1)
  assert np.all(np.abs(a) <= 1.0) and np.any(a < 1.0)


def test_subset(demos):
  assert demos_lib.subset(demos, 0.1, jax.random.key(0)).num_episodes == 1
  assert demos_lib.subset(demos, 0.01, jax.random.key(0)).num_episodes == 1
  half = demos_lib.subset(demos, 0.5, jax.random.key(0))
  assert half.num_episodes == 5
  rows = {tuple(np.asarray(o).ravel()) for o in demos.obs}
  assert all(tuple(np.asarray(o).ravel()) in rows for o in half.obs)
  assert len({tuple(np.asarray(o).ravel()) for o in half.obs}) == 5
  with pytest.raises(ValueError):
    demos_lib.subset(demos, 0.0, jax.random.key(0))


def test_save_load_round_trip(demos, tmp_path):
  path = tmp_path / "sub" / "demos.npz"
  demos_lib.save_demos(path, demos)
  assert os.listdir(path.parent) == ["demos.npz"]  # no temp file left behind
  loaded = demos_lib.load_demos(path)
  for name in ("obs", "actions", "length", "success"):
    np.testing.assert_array_equal(np.asarray(getattr(loaded, name)), np.asarray(getattr(demos, name)))
  assert loaded.length.dtype == jnp.int32 and loaded.success.dtype == jnp.bool_


def test_load_errors_name_the_file(tmp_path):
  missing = tmp_path / "missing.npz"
  with pytest.raises(FileNotFoundError, match="missing.npz"):
    demos_lib.load_demos(missing)
  corrupt = tmp_path / "corrupt.npz"
  corrupt.write_bytes(b"not an npz at all")
  with pytest.raises(ValueError, match="corrupt.npz"):
    demos_lib.load_demos(corrupt)
  wrong = tmp_path / "wrong.npz"
  np.savez(wrong, obs=np.zeros((2, 3, 4)))
  with pytest.raises(ValueError, match="wrong.npz"):
    demos_lib.load_demos(wrong)
