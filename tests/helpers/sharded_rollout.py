"""Runs a small square rollout through pipeline.run_items (sharded over all local devices) and
saves per-item action-chunk sums; tests/test_sharding.py compares 1 and 4 host devices."""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import make_env, pipeline
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer
from ppguide_jax.rollout import make_episode


def main(out):
  env = make_env("square", episode_length=8)
  cfg = PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size, pred_horizon=8, action_horizon=4,
                     down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_steps=4)
  policy = DiffusionPolicy(cfg)
  rng = np.random.default_rng(0)
  norm = fit_normalizer(rng.normal(size=(50, cfg.obs_dim)), rng.uniform(-1, 1, size=(50, cfg.act_dim)))
  params = PolicyParams(net=policy.init(jax.random.key(0)), normalizer=norm)
  stacked = jax.tree.map(lambda x: jnp.stack([x, 1.01 * x]), params)
  episode = make_episode(env, policy, horizon=8)

  def one(p, guide_params, key_data, z_idx, w_sr, w_fr, mask):
    res = episode(p, jax.random.wrap_key_data(key_data), mask, None)
    return jnp.sum(res.bags.act_chunks) + w_sr * z_idx

  fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, None)),
                        in_axes=(0, None, None, None, None, None, None)))
  n = 8
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(3), n)))
  out_arr = pipeline.run_items(fn, stacked, None, jnp.zeros((4,), bool), keys, np.arange(n, dtype=np.int32),
                               np.full((n,), 0.5, np.float32), np.zeros((n,), np.float32), chunk=4, desc="items")
  np.save(out, out_arr)
  print("devices", jax.local_device_count())


if __name__ == "__main__":
  main(sys.argv[1])
