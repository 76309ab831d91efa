"""guidance_effect: zero weights change nothing; FR repulsion moves chunks and lowers P(FR)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import pipeline
from ppguide_jax.diffusion.policy import PolicyConfig
from ppguide_jax.diffusion.sampler import make_guide_mask
from ppguide_jax.guidance.probe import guidance_effect
from ppguide_jax.mil.relabel import FR, SR

from helpers.random_policy import random_policy

OBS, ACT = 3, 2


def fr_when_negative(params, obs, act, k):
  """A toy guide classifier: SR if the chunk's mean action is positive, FR if negative."""
  del obs, k
  m = params["scale"] * jnp.mean(act, axis=(1, 2))
  return jnp.stack([m, -m, jnp.zeros_like(m)], axis=-1)


@pytest.fixture(scope="module")
def setup():
  cfg = PolicyConfig(obs_dim=OBS, act_dim=ACT, pred_horizon=8, action_horizon=4, down_dims=(8, 16),
                     diffusion_step_embed_dim=8, num_train_steps=10)
  policy, (params,) = random_policy(cfg)
  cond = jax.random.normal(jax.random.key(1), (64, cfg.cond_dim))
  return policy, params, cond


def run(setup, w_sr, w_fr, mask_kind="constant"):
  policy, params, cond = setup
  mask = jnp.asarray(make_guide_mask(mask_kind, policy.config.num_train_steps))
  fn = jax.jit(lambda a, b: guidance_effect(policy, params, fr_when_negative, {"scale": jnp.float32(4.0)},
                                            cond, jax.random.key(2), a, b, mask))
  return jax.device_get(fn(jnp.asarray(w_sr, jnp.float32), jnp.asarray(w_fr, jnp.float32)))


def test_shapes_and_zero_weight_is_exactly_unguided(setup):
  eff = run(setup, [0.0, 0.1], [0.0, 1.0])
  b = setup[2].shape[0]
  assert eff.shift_rms.shape == (2, b) and eff.exec_shift_rms.shape == (2, b)
  assert eff.base_probs.shape == (b, 3) and eff.probs.shape == (2, b, 3)
  assert np.all(eff.shift_rms[0] == 0.0) and np.all(eff.exec_shift_rms[0] == 0.0)
  np.testing.assert_array_equal(eff.probs[0], eff.base_probs)
  assert np.all(eff.shift_rms[1] > 0)


def test_repulsion_from_fr_moves_chunks_and_lowers_p_fr(setup):
  eff = run(setup, [0.0, 0.0, 0.0], [0.1, 1.0, 10.0], "alternating")
  shift = eff.shift_rms.mean(1)
  p_fr = eff.probs[:, :, FR].mean(1)
  assert shift[0] < shift[1] < shift[2], shift
  assert eff.base_probs[:, FR].mean() - p_fr[2] > 0.1, (eff.base_probs[:, FR].mean(), p_fr)
  assert np.all(np.diff(p_fr) < 0), p_fr
  assert eff.probs[2, :, SR].mean() > eff.base_probs[:, SR].mean()


def test_bad_weights_raise(setup):
  with pytest.raises(ValueError, match="w_sr and w_fr"):
    run(setup, [0.0, 1.0], [1.0])


def test_until_must_name_a_stage():
  with pytest.raises(ValueError, match="until must be one of"):
    pipeline.run(None, "/nonexistent", until="evaluate")
