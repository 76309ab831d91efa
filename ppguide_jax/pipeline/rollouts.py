"""Stage rollouts: the early checkpoints' closed-loop episodes as trajectory bags with a label."""
from __future__ import annotations

import os

import jax
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.data.bags import Bags
from ppguide_jax.pipeline.adapters import log
from ppguide_jax.pipeline.policy import load_policy_series
from ppguide_jax.rollout import rollout


def stage_rollouts(cfg, env, policy, policy_dir: str, out: str) -> dict:
  epochs = tuple(cfg.rollouts.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  key = jax.random.fold_in(jax.random.key(cfg.seed), 2)
  fn = jax.jit(lambda p, k: rollout(env, policy, p, k, n, stacked_params=True))
  log(f"[rollouts] {len(epochs)} checkpoints x {n} episodes x {env.episode_length} steps")
  res = jax.device_get(fn(params, key))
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


def load_bags(rollouts_dir: str, skip_calls: int = 0) -> Bags:
  """The rollouts' bags; with ``skip_calls`` > 0 the first calls of each bag are masked out.

  Why skip: on square the MIL put ~0.9 of every successful bag's attention on call 0, whose
  observation history is the initial observation repeated T_o times, so every SR label marked an
  initial state (results/square/h100_partial_2026-12-14). A bag keeps at least its last call.
  """
  a = checkpoint.load_arrays(os.path.join(rollouts_dir, "bags.npz"))
  mask = a["mask"].astype(bool)
  if skip_calls > 0:
    length = mask.sum(axis=1, keepdims=True)
    calls = np.arange(mask.shape[1])[None, :]
    mask = mask & (calls >= np.minimum(skip_calls, length - 1))
  return Bags(obs_chunks=a["obs_chunks"], act_chunks=a["act_chunks"], mask=mask,
              success=a["success"].astype(bool))


def about(cfg, env) -> str:
  epochs = tuple(cfg.rollouts.epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  return (f"closed-loop rollouts of checkpoints {epochs}: {len(epochs)} x {n} = {len(epochs) * n} episodes "
          f"x {env.episode_length} steps, in one compiled call")
