"""Runs rollouts through api.run_items, sharded over all local devices, and saves the
per-item results; tests/test_sharding.py compares 1 and 4 host devices.

    python tests/helpers/sharded_rollout.py OUT.npz {toy,square}

toy (physics-free, fast): the sweep's own evaluator, fixed batch and lane refill with one lane
pool per device (``api.make_evaluator(num_lanes=8, num_groups=devices)``), on guided
items; also each item's summed action chunks (a continuous check). square: MJX's square task
(a real physics compile), the summed action chunks of make_episode.
"""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from ppguide_jax import config as config_lib  # noqa: E402
from ppguide_jax import make_env  # noqa: E402
from ppguide_jax.pipeline import api  # noqa: E402
from ppguide_jax.diffusion.policy import PolicyConfig  # noqa: E402
from ppguide_jax.diffusion.sampler import make_guide_mask  # noqa: E402
from ppguide_jax.rollout import make_episode  # noqa: E402
from random_policy import random_policy  # noqa: E402


def chunk_sums(env, cfg, n, horizon, chunk):
  policy, (params,) = random_policy(cfg)
  stacked = jax.tree.map(lambda x: jnp.stack([x, 1.01 * x]), params)
  episode = make_episode(env, policy, horizon=horizon)

  def one(p, guide_params, key_data, z_idx, w_sr, w_fr, mask):
    res = episode(p, jax.random.wrap_key_data(key_data), mask, None)
    return jnp.sum(res.bags.act_chunks) + w_sr * z_idx

  fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, None)),
                        in_axes=(0, None, None, None, None, None, None)))
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(3), n)))
  return policy, stacked, api.run_items(
      fn, stacked, None, jnp.zeros((cfg.num_train_steps,), bool), keys, np.arange(n, dtype=np.int32),
      np.full((n,), 0.5, np.float32), np.zeros((n,), np.float32), max_items=chunk, desc="items")


def main(out, mode):
  ndev = jax.local_device_count()
  n = 8
  if mode == "square":
    env = make_env("square", episode_length=8)
    cfg = PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size, pred_horizon=8, action_horizon=4,
                       down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_steps=4)
    _, _, sums = chunk_sums(env, cfg, n, horizon=8, chunk=4)
    np.savez(out, sums=sums)
  else:
    from toy_env import H, Toy
    env = Toy()
    cfg = PolicyConfig(obs_dim=3, act_dim=2, pred_horizon=4, action_horizon=2, down_dims=(8, 16),
                       diffusion_step_embed_dim=8, num_train_steps=4)
    # 8 items per call: 2 rows per device on 4 devices, whose dots XLA:CPU computes as it does 8 rows
    # (a single row takes another path; see tests/test_lanes.py), and 2 lanes per device pool.
    policy, params, sums = chunk_sums(env, cfg, n, horizon=H, chunk=8)
    sweep_cfg = config_lib.base_config("square", "ci")
    model = api.guide_config(sweep_cfg).model()
    init = lambda k: model.init(k, jnp.zeros((1, cfg.obs_horizon, cfg.obs_dim)),
                                jnp.zeros((1, cfg.pred_horizon, cfg.act_dim)), jnp.zeros((1,), jnp.int32))
    guides = jax.vmap(init)(jax.random.split(jax.random.key(99), 2))
    rng = np.random.default_rng(1)
    keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(5), n)))
    z_idx = rng.integers(0, 2, n).astype(np.int32)
    w_sr, w_fr = (rng.uniform(0, 0.5, n).astype(np.float32) for _ in range(2))
    mask = jnp.asarray(make_guide_mask("alternating", cfg.num_train_steps))
    fixed = api.make_evaluator(sweep_cfg, env, policy, 1)
    refill = api.make_evaluator(sweep_cfg, env, policy, 1, num_lanes=8, num_groups=ndev)
    run = lambda fn: api.run_items(fn, params, guides, mask, keys, z_idx, w_sr, w_fr, 8, "eval")
    np.savez(out, sums=sums, fixed=run(fixed), refill=run(refill))
  print("devices", ndev)


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "toy")
