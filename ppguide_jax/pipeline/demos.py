"""Stage demos: scripted-expert demonstrations; the base policy trains on a seeded subset."""
from __future__ import annotations

import os

import jax
import numpy as np

from ppguide_jax import envs
from ppguide_jax.data import demos as demos_lib


def stage_demos(cfg, env, out: str) -> dict:
  expert = envs.get_expert(cfg.task)
  key = jax.random.fold_in(jax.random.key(cfg.seed), 0)
  key_gen, key_subset = jax.random.split(key)
  demos = demos_lib.generate_demos(env, expert, key_gen, cfg.demos.num_episodes, cfg.demos.noise_std,
                                   batch_size=cfg.demos.batch_size)
  ok = demos_lib.keep_successful(demos)
  if ok.obs.shape[0] == 0:
    raise RuntimeError(f"the {cfg.task} expert succeeded in 0 of {cfg.demos.num_episodes} demos at "
                       f"noise_std={cfg.demos.noise_std}; lower config.demos.noise_std")
  train = demos_lib.subset(ok, cfg.demos.fraction, key_subset)
  demos_lib.save_demos(os.path.join(out, "all.npz"), demos)
  demos_lib.save_demos(os.path.join(out, "train.npz"), train)
  return {"expert_success": float(np.mean(np.asarray(demos.success))), "num_successful": int(ok.obs.shape[0]),
          "num_train_demos": int(train.obs.shape[0]), "mean_length": float(np.mean(np.asarray(train.length)))}


def about(cfg, env) -> str:
  return (f"scripted-expert demonstrations, {cfg.demos.num_episodes} episodes of up to {env.episode_length} steps "
          f"(the policy trains on {cfg.demos.fraction:g} of the successful ones)")
