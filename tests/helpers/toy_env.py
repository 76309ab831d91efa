"""A physics-free brax Env for tests whose subject is the evaluator, not MJX (tests/test_lanes.py,
tests/helpers/sharded_rollout.py): episodes end at different calls, or never."""
import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

H = 12  # toy horizon: 6 calls of T_a = 2
S_MAX = 2.5  # the toy succeeds early once its actions' running sum passes this


class Toy(Env):
  """obs = (t, running sum of action[0], thr); succeeds at t >= thr (drawn at reset) or sum > S_MAX.

  The reset key sets thr in [2, H + 6), so episodes end at different calls or never; the sum
  makes the success step depend on the sampled actions too.
  """
  observation_size = 3
  action_size = 2
  episode_length = H

  @property
  def backend(self):
    return "toy"

  def reset(self, rng):
    thr = jax.random.randint(rng, (), 2, H + 6).astype(jnp.float32)
    return State(pipeline_state=None, obs=jnp.stack([0.0, 0.0, thr]), reward=jnp.zeros(()), done=jnp.zeros(()),
                 metrics={"success": jnp.zeros(())}, info={"t": jnp.zeros((), jnp.int32)})

  def step(self, state, action):
    t = state.info["t"] + 1
    obs = jnp.stack([t.astype(jnp.float32), state.obs[1] + action[0], state.obs[2]])
    success = (t >= obs[2]) | (obs[1] > S_MAX)
    return state.replace(obs=obs, info={"t": t}, metrics={"success": jnp.maximum(state.metrics["success"], success)})
