import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion.windows import make_windows, window_indices
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer

from helpers.random_policy import net_init

TINY = dict(obs_dim=3, act_dim=2, down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_steps=10)


def test_normalizer_maps_to_unit_interval_and_back():
  rng = np.random.default_rng(0)
  obs = rng.normal(size=(50, 3)) * [1, 10, 0]  # last dim constant
  act = rng.uniform(-3, 5, size=(50, 2))
  n = fit_normalizer(obs, act)
  o = np.asarray(n.normalize_obs(obs))
  np.testing.assert_allclose(o[:, :2].min(0), -1, atol=1e-5)
  np.testing.assert_allclose(o[:, :2].max(0), 1, atol=1e-5)
  np.testing.assert_allclose(o[:, 2], 0, atol=1e-6)
  np.testing.assert_allclose(n.unnormalize_act(n.normalize_act(act)), act, atol=1e-5)
  with pytest.raises(ValueError, match="NaN"):
    fit_normalizer(np.full((2, 3), np.nan), act[:2])


@pytest.mark.parametrize("override,match", [
    (dict(action_horizon=17), "action_horizon"), (dict(schedule="cosine"), "schedule"),
    (dict(sampler="dpm"), "sampler"), (dict(obs_horizon=0), "obs_horizon"),
    (dict(pred_horizon=15), "pred_horizon"), (dict(num_inference_steps=11), "num_inference_steps"),
    (dict(obs_horizon=4, action_horizon=14), "exceed")])
def test_bad_policy_config(override, match):
  with pytest.raises(ValueError, match=match):
    PolicyConfig(**{**TINY, **override})


def test_act_shapes_and_determinism():
  policy = DiffusionPolicy(PolicyConfig(**TINY, pred_horizon=8, action_horizon=4))
  params = PolicyParams(net=net_init(policy)(jax.random.key(0)),
                        normalizer=fit_normalizer(np.random.rand(10, 3), np.random.rand(10, 2)))
  obs = jnp.ones((2, 3))
  a = policy.act(params, obs, jax.random.key(1))
  assert a.shape == (4, 2) and a.dtype == jnp.float32
  np.testing.assert_array_equal(a, policy.act(params, obs, jax.random.key(1)))
  b = policy.act_batch(params, jnp.ones((5, 2, 3)), jax.random.key(1))
  assert b.shape == (5, 4, 2)
  with pytest.raises(ValueError, match="obs_history"):
    policy.act_batch(params, jnp.ones((5, 3, 3)), jax.random.key(1))


def test_windows_follow_reference_padding():
  # Episode of 5 steps, T_o 2, T_p 4, T_a 2: starts from -1 to 5 - 4 + 1 = 2.
  idx = window_indices(5, 2, 4, 2)
  np.testing.assert_array_equal(idx, [[0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 4]])
  obs = np.arange(2 * 6, dtype=float).reshape(2, 6, 1)
  act = -obs
  w = make_windows(obs, act, np.array([5, 3]), 2, 4, 2)
  assert w.obs.shape == (4 + 2, 2, 1) and w.actions.shape == (6, 4, 1)
  np.testing.assert_array_equal(w.obs[0, :, 0], [0, 0])
  np.testing.assert_array_equal(w.actions[-1, :, 0], -np.array([6, 7, 8, 8]))
  with pytest.raises(ValueError, match="length"):
    make_windows(obs, act, np.array([7, 3]), 2, 4, 2)
