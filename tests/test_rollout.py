"""Closed-loop chunked rollouts of a tiny policy in `square`: shapes, masks, determinism, vmaps."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import make_env
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer
from ppguide_jax.rollout import num_calls, rollout

from helpers.random_policy import net_init, random_policy, tiny_config

HORIZON = 20


def tiny_policy(env, n):
  """A tiny random-weight policy for ``env`` and n parameter sets (seeds 0..n-1), one normaliser."""
  return random_policy(tiny_config(env.observation_size, env.action_size), n)


@pytest.fixture(scope="module")
def setup():
  env = make_env("square", episode_length=HORIZON)
  policy, params = tiny_policy(env, 2)
  stacked = jax.tree.map(lambda *x: jnp.stack(x), *params)
  fn = jax.jit(lambda p, k: rollout(env, policy, p, k, 3, stacked_params=True))
  return env, policy, params, stacked, fn


def test_rollout_shapes_and_determinism(setup):
  env, policy, params, stacked, fn = setup
  res = fn(stacked, jax.random.key(0))
  c = policy.config
  calls = num_calls(HORIZON, c.action_horizon)
  assert res.success.shape == (2, 3) and res.success_step.shape == (2, 3)
  assert res.bags.obs_chunks.shape == (2, 3, calls, c.obs_horizon, c.obs_dim)
  assert res.bags.act_chunks.shape == (2, 3, calls, c.pred_horizon, c.act_dim)
  assert res.bags.mask.shape == (2, 3, calls)
  assert np.all(np.isfinite(res.bags.act_chunks))
  # A random policy fails: every call is valid and success_step says "never".
  assert not res.success.any() and res.bags.mask.all()
  assert (res.success_step == HORIZON + 1).all()
  again = fn(stacked, jax.random.key(0))
  np.testing.assert_array_equal(res.bags.act_chunks, again.bags.act_chunks)
  # Checkpoints are independent along their axis: swapping them swaps the results.
  swapped = fn(jax.tree.map(lambda x: x[::-1], stacked), jax.random.key(0))
  np.testing.assert_allclose(swapped.bags.act_chunks[0], res.bags.act_chunks[1], atol=1e-5)
  assert not np.allclose(res.bags.act_chunks[0], res.bags.act_chunks[1])
  # The first call's observation history repeats the initial observation (T_o copies).
  o = res.bags.obs_chunks[0, :, 0]
  np.testing.assert_allclose(o[:, 0], o[:, 1])


def test_episode_mask_after_success():
  """An env that succeeds at step 6 masks every call after the one that reached it."""
  from brax.envs.base import Env, State

  class Toy(Env):
    observation_size = 2
    action_size = 1
    backend = "toy"
    def reset(self, rng):
      return State(pipeline_state=None, obs=jnp.zeros(2), reward=jnp.zeros(()), done=jnp.zeros(()),
                   metrics={"success": jnp.zeros(())}, info={"t": jnp.zeros((), jnp.int32)})
    def step(self, state, action):
      t = state.info["t"] + 1
      return state.replace(obs=jnp.array([t, 0.0], jnp.float32), info={"t": t},
                           metrics={"success": (t >= 6).astype(jnp.float32)})

  cfg = PolicyConfig(obs_dim=2, act_dim=1, pred_horizon=4, action_horizon=2, down_dims=(8,),
                     diffusion_step_embed_dim=8, num_train_steps=2)
  policy = DiffusionPolicy(cfg)
  params = PolicyParams(net=net_init(policy)(jax.random.key(0)),
                        normalizer=fit_normalizer(np.array([[0.0, 0], [10, 1]]), np.array([[-1.0], [1.0]])))
  res = rollout(Toy(), policy, params, jax.random.key(1), 2, horizon=12)
  np.testing.assert_array_equal(res.success, [True, True])
  np.testing.assert_array_equal(res.success_step, [6, 6])
  # Calls at steps 0, 2, 4 are valid; the call at step 6 starts after success.
  np.testing.assert_array_equal(res.bags.mask[0], [True, True, True, False, False, False])
  # Observation history: (T_o = 2) last observations, normalised; call 1 saw steps 1 and 2.
  raw = (res.bags.obs_chunks[0, 1, :, 0] - params.normalizer.obs_offset[0]) / params.normalizer.obs_scale[0]
  np.testing.assert_allclose(raw, [1.0, 2.0], atol=1e-5)


@pytest.fixture(scope="module")
def toy_rerank():
  """Re-ranking is the sampler's business, not MJX's: the physics-free toy of tests/helpers, whose
  success step depends on the executed actions, with a tiny random policy (one compile each, seconds);
  the plain rollout is run once for both tests."""
  from ppguide_jax.rollout import make_episode
  from helpers.toy_env import H, Toy
  env = Toy()
  policy, (p,) = tiny_policy(env, 1)
  keys = jax.random.split(jax.random.key(3), 8)
  mask = jnp.zeros((policy.config.num_sampling_steps,), bool)
  run = lambda ep: jax.jit(jax.vmap(lambda k: ep(p, k, mask, None)))(keys)
  return env, policy, H, run, run(make_episode(env, policy, horizon=H))


# A scorer that prefers chunks with a large first action coordinate.
_SCORE_BUILDER = lambda args: (lambda cond, chunks: chunks[:, :, 0].mean(axis=1))


def test_rerank_with_one_candidate_is_the_plain_rollout(toy_rerank):
  from ppguide_jax.rollout import make_episode
  env, policy, horizon, run, base = toy_rerank
  one = run(make_episode(env, policy, horizon=horizon, score_builder=_SCORE_BUILDER, num_candidates=1))
  np.testing.assert_array_equal(np.asarray(one.bags.act_chunks), np.asarray(base.bags.act_chunks))
  np.testing.assert_array_equal(np.asarray(one.success_step), np.asarray(base.success_step))


def test_rerank_with_more_candidates_picks_the_best_scored(toy_rerank):
  from ppguide_jax.rollout import make_episode
  env, policy, horizon, run, base = toy_rerank
  four = run(make_episode(env, policy, horizon=horizon, score_builder=_SCORE_BUILDER, num_candidates=4))
  # At the first call (same state for both) the chosen chunk scores at least as high as DP's,
  # and higher somewhere (else the test could not tell re-ranking from no re-ranking). Where DP's
  # own sample (candidate 0) wins, it was computed in a batch of 4: equal up to float32's last bits
  # (1.2e-7 seen here), hence the 1e-6.
  first = lambda r: np.asarray(r.bags.act_chunks)[:, 0, :, 0].mean(-1)
  assert np.all(first(four) >= first(base) - 1e-6) and np.any(first(four) > first(base) + 1e-3)
  assert not np.array_equal(np.asarray(four.bags.act_chunks), np.asarray(base.bags.act_chunks))


@pytest.mark.slow  # ~37 s on 2 cores; its user, experiments.control, is tested with -m slow too
def test_call_shift_is_the_executed_chunks_distance_from_the_unguided_one(toy_rerank):
  """``measure_shift``: DP's shift is 0 at every call; a guided episode's first-call shift is the RMS
  difference of its first chunk from DP's (same state, same key), later calls' shifts are measured
  from the guided episode's own states; DP's outputs equal those of the same episode unmeasured."""
  from ppguide_jax.rollout import make_episode
  env, policy, horizon, run, base = toy_rerank
  rms = lambda a, b: np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2, axis=(-2, -1)))
  dp = run(make_episode(env, policy, horizon=horizon, measure_shift=True))
  assert base.call_shift is None and dp.call_shift.shape == base.bags.mask.shape
  np.testing.assert_array_equal(np.asarray(dp.call_shift), 0.0)
  np.testing.assert_array_equal(np.asarray(dp.bags.act_chunks), np.asarray(base.bags.act_chunks))
  # A constant push on eps at every denoising step.
  keys = jax.random.split(jax.random.key(3), 8)
  on = jnp.ones((policy.config.num_sampling_steps,), bool)
  (p,) = random_policy(tiny_config(env.observation_size, env.action_size), 1)[1]
  push = lambda args: (lambda cond, x, k: jnp.full_like(x, 0.3))
  measured = jax.jit(jax.vmap(lambda k: make_episode(
      env, policy, horizon=horizon, guidance_builder=push, measure_shift=True)(p, k, on, None)))(keys)
  shift = np.asarray(measured.call_shift)
  first = rms(measured.bags.act_chunks[:, 0], base.bags.act_chunks[:, 0])
  np.testing.assert_allclose(shift[:, 0], first, rtol=1e-5, atol=1e-7)
  assert np.all(first > 1e-3)
  # Re-ranking 4 samples: its first-call shift is the chosen chunk's distance from DP's.
  four = run(make_episode(env, policy, horizon=horizon, score_builder=_SCORE_BUILDER, num_candidates=4,
                          measure_shift=True))
  np.testing.assert_allclose(np.asarray(four.call_shift)[:, 0],
                             rms(four.bags.act_chunks[:, 0], base.bags.act_chunks[:, 0]), rtol=1e-5, atol=1e-6)
