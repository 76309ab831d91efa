"""Open-loop replay of rollouts and demos: same keys and actions give the same steps."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from flax import struct

from ppguide_jax.data.demos import generate_demos
from ppguide_jax.data.replay import (Replay, episode_reset_keys, executed_actions, replay_episodes,
                                     replay_rollout)
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer
from ppguide_jax.envs.base import Expert
from ppguide_jax.rollout import rollout

from helpers.random_policy import net_init, random_policy

HORIZON = 12


@struct.dataclass
class _Physics:
  qpos: jax.Array
  qvel: jax.Array


class Slide(Env):
  """A point whose velocity follows the action; success once x > 0.05. MJX-like qpos / qvel."""
  observation_size = 4
  action_size = 2
  backend = "toy"

  def reset(self, rng):
    qpos = jax.random.uniform(rng, (2,), minval=-0.05, maxval=0.05)
    ps = _Physics(qpos=qpos, qvel=jnp.zeros(2))
    return State(pipeline_state=ps, obs=jnp.concatenate([ps.qpos, ps.qvel]), reward=jnp.zeros(()),
                 done=jnp.zeros(()), metrics={"success": jnp.zeros(())}, info={})

  def step(self, state, action):
    qvel = 0.02 * jnp.clip(action, -1, 1)
    ps = _Physics(qpos=state.pipeline_state.qpos + qvel, qvel=qvel)
    success = jnp.maximum(state.metrics["success"], (ps.qpos[0] > 0.05).astype(jnp.float32))
    return state.replace(pipeline_state=ps, obs=jnp.concatenate([ps.qpos, ps.qvel]), reward=success,
                         metrics={"success": success})


@pytest.fixture(scope="module")
def setup():
  env = Slide()
  cfg = PolicyConfig(obs_dim=4, act_dim=2, obs_horizon=2, pred_horizon=8, action_horizon=4, down_dims=(8,),
                     n_groups=4, kernel_size=3, diffusion_step_embed_dim=8, num_train_steps=2)
  policy = DiffusionPolicy(cfg)
  norm = fit_normalizer(np.array([[-0.05] * 4, [0.05] * 4]), np.array([[-1.0] * 2, [1.0] * 2]))
  params = PolicyParams(net=net_init(policy)(jax.random.key(0)), normalizer=norm)
  key = jax.random.key(3)
  res = jax.jit(lambda p, k: rollout(env, policy, p, k, 6, horizon=HORIZON))(params, key)
  return env, policy, params, key, res


def test_replay_rebuilds_the_rollout(setup):
  env, policy, params, key, res = setup
  rep = replay_rollout(env, policy, params, key, 6, res.bags, horizon=HORIZON)
  c = policy.config
  assert rep.obs.shape == (6, HORIZON + 1, 4) and rep.actions.shape == (6, HORIZON, 2)
  assert rep.qpos.shape == (6, HORIZON + 1, 2) and rep.qvel.shape == (6, HORIZON + 1, 2)
  # Every call's observation history, rebuilt from the replayed steps, is the one the policy saw.
  calls = res.bags.obs_chunks.shape[1]
  steps = np.clip(np.arange(calls)[:, None] * c.action_horizon - c.obs_horizon + 1 + np.arange(c.obs_horizon),
                  0, None)
  history = params.normalizer.normalize_obs(rep.obs[:, steps])  # (E, calls, T_o, obs_dim)
  np.testing.assert_allclose(history, res.bags.obs_chunks, atol=1e-6)
  np.testing.assert_array_equal(rep.success[:, -1], res.success)
  won = np.asarray(res.success)
  np.testing.assert_array_equal(np.asarray(rep.length)[won], np.asarray(res.success_step)[won])
  assert 0 < won.sum() < 6, "the test wants both outcomes"
  demos = rep.to_demos()
  assert demos.obs.shape == (6, HORIZON, 4)
  np.testing.assert_array_equal(demos.success, res.success)
  # A subset of episodes replays the same.
  part = replay_rollout(env, policy, params, key, 6, res.bags, horizon=HORIZON, episodes=[4, 1])
  np.testing.assert_array_equal(part.obs, rep.obs[np.array([4, 1])])


def test_executed_actions_are_the_chunks_middle(setup):
  _, policy, params, _, res = setup
  c = policy.config
  acts = executed_actions(policy, params, res.bags.act_chunks, HORIZON)
  assert acts.shape == (6, HORIZON, 2)
  first = params.normalizer.unnormalize_act(res.bags.act_chunks[:, 0, c.obs_horizon - 1:c.obs_horizon - 1 + c.action_horizon])
  np.testing.assert_allclose(acts[:, :c.action_horizon], first, rtol=1e-6)
  with pytest.raises(ValueError, match="cover fewer"):
    executed_actions(policy, params, res.bags.act_chunks[:, :1], HORIZON)


def test_replay_rebuilds_generated_demos():
  env = Slide()
  expert = Expert(init=lambda s: jnp.zeros(()),
                  step=lambda es, s, k, noise: (es, jnp.clip(jnp.array([0.6, 0.0]) + noise * jax.random.normal(k, (2,)), -1, 1)))
  key = jax.random.key(5)
  demos = generate_demos(env, expert, key, 4, 0.5, horizon=10)
  rep = replay_episodes(env, episode_reset_keys(key, 4), demos.actions)
  assert isinstance(rep, Replay)
  np.testing.assert_allclose(rep.obs[:, :-1], demos.obs, atol=1e-7)
  back = rep.to_demos()
  np.testing.assert_array_equal(back.length, demos.length)
  np.testing.assert_array_equal(back.success, demos.success)
  with pytest.raises(ValueError, match="actions must be"):
    replay_episodes(env, episode_reset_keys(key, 3), demos.actions)


@pytest.mark.slow
def test_replay_rebuilds_an_mjx_rollout():
  """The same on the MJX `square` task (two compiles of MJX physics: slow on CPU)."""
  from ppguide_jax import make_env
  env = make_env("square", episode_length=16)
  cfg = PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size, pred_horizon=8, action_horizon=4,
                     down_dims=(8,), n_groups=4, kernel_size=3, diffusion_step_embed_dim=8, num_train_steps=2)
  policy, (params,) = random_policy(cfg)
  key = jax.random.key(1)
  res = jax.jit(lambda p, k: rollout(env, policy, p, k, 2))(params, key)
  rep = replay_rollout(env, policy, params, key, 2, res.bags)
  steps = np.clip(np.arange(4)[:, None] * 4 - 1 + np.arange(2), 0, None)
  history = params.normalizer.normalize_obs(rep.obs[:, steps])
  np.testing.assert_allclose(history, res.bags.obs_chunks, atol=1e-4)
  assert rep.qpos.shape == (2, 17, env.mj_model.nq)
