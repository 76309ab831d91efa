"""square_bimodal: the square task with a two-strategy expert (ppguide_jax/envs/square.py).

The mode is drawn per episode at the stated rate and not observed; the physics and the
observation are square's; mode A succeeds as square's expert does and mode B at a stated, lower
rate (the per-mode rates over 200 demonstration-noise episodes are the slow test)."""
import jax
import numpy as np
import pytest

from ppguide_jax import envs
from ppguide_jax.data.demos import generate_demos


@pytest.mark.slow  # ~25 s (an MJX compile)
def test_mode_drawn_at_its_rate_and_not_observed():
  env = envs.make_env("square_bimodal", expert_mode_b_prob=0.3)
  keys = jax.random.split(jax.random.key(0), 400)
  state = jax.jit(jax.vmap(env.reset))(keys)
  mode = np.asarray(state.info["expert_mode"])
  assert set(np.unique(mode).tolist()) == {-1.0, 1.0}
  share_b = float(np.mean(mode < 0))
  assert abs(share_b - 0.3) < 3 * np.sqrt(0.3 * 0.7 / 400), share_b  # binomial: 3 standard errors
  np.testing.assert_array_equal(np.asarray(state.metrics["expert_mode"]), mode)
  offset = np.linalg.norm(np.asarray(state.info["expert_offset"]), axis=-1)
  np.testing.assert_allclose(offset, env.config.expert_mode_b_offset, rtol=1e-5)
  # The mode is not observed: the observation is square's feature vector, which does not hold it
  # (a second MJX compile, of square itself, would cost another 40 s on 2 cores).
  assert "expert_mode" not in state.info["features"] and "expert_offset" not in state.info["features"]
  np.testing.assert_array_equal(np.asarray(state.obs), np.asarray(jax.vmap(env._obs)(state.info["features"])))
  assert env.observation_size == envs.make_env("square").observation_size


@pytest.mark.slow  # one MJX compile and 200 episodes: ~5 min on 2 cores
def test_each_mode_succeeds_at_its_stated_rate():
  env = envs.make_env("square_bimodal", episode_length=200, expert_mode_b_prob=0.5)
  key, n = jax.random.key(0), 200
  demos = generate_demos(env, envs.get_expert("square_bimodal"), key, n, 0.1, batch_size=50)
  # generate_demos resets episode i from split(split(key, n)[i])[0].
  keys = jax.vmap(lambda k: jax.random.split(k)[0])(jax.random.split(key, n))
  mode = np.asarray(jax.jit(jax.vmap(lambda k: env.reset(k).info["expert_mode"]))(keys))
  success = np.asarray(demos.success)
  rate_a, rate_b = success[mode > 0].mean(), success[mode < 0].mean()
  assert rate_a >= 0.95, rate_a
  assert 0.3 <= rate_b <= 0.6, rate_b  # 44 / 93 measured at these settings (2026-12-21)
