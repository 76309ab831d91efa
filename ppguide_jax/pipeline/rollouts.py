"""Stage rollouts: the early checkpoints' closed-loop episodes as trajectory bags with a label."""
from __future__ import annotations

import os
import time

import jax
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.pipeline.adapters import log, stage_key
from ppguide_jax.pipeline.artifacts import load_policy_series
from ppguide_jax.rollout import rollout


def stage_rollouts(cfg, env, policy, policy_dir: str, out: str) -> dict:
  epochs = tuple(cfg.rollouts.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  key = stage_key(cfg, "rollouts")
  fn = jax.jit(lambda p, k: rollout(env, policy, p, k, n, stacked_params=True))
  log(f"[rollouts] {len(epochs)} checkpoints x {n} episodes x {env.episode_length} steps: compiling ...")
  start = time.time()
  compiled = fn.lower(params, key).compile()  # the executable a call of fn would compile
  log(f"[rollouts] compiled in {time.time() - start:.0f} s; running them in one call (no progress until it "
      "returns)")
  res = jax.device_get(compiled(params, key))
  bags = res.bags
  flat = lambda x: np.asarray(x).reshape((-1,) + x.shape[2:])
  arrays = {"obs_chunks": flat(bags.obs_chunks), "act_chunks": flat(bags.act_chunks), "mask": flat(bags.mask),
            "success": flat(bags.success), "epoch": np.repeat(np.asarray(epochs), n),
            "success_step": flat(res.success_step)}
  for name in ("obs_chunks", "act_chunks"):
    if not np.all(np.isfinite(arrays[name])):
      raise FloatingPointError(f"rollouts produced NaN/inf in {name}")
  checkpoint.save_arrays(os.path.join(out, "bags.npz"), arrays)
  rates = np.asarray(res.success).mean(axis=1)
  return {"success_rate": float(rates.mean()), "success_by_epoch": dict(zip(map(str, epochs), rates.tolist())),
          "num_bags": int(arrays["mask"].shape[0])}


def about(cfg, env) -> str:
  epochs = tuple(cfg.rollouts.epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  return (f"closed-loop rollouts of checkpoints {epochs}: {len(epochs)} x {n} = {len(epochs) * n} episodes "
          f"x {env.episode_length} steps, in one compiled call")
