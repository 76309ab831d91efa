"""Stage policy: trains the diffusion policy, saving an orbax series of checkpoints (resumable)."""
from __future__ import annotations

import os

import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.data import demos as demos_lib
from ppguide_jax.diffusion.windows import make_windows
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.diffusion.train import train_policy
from ppguide_jax.pipeline.adapters import stage_key, train_config
from ppguide_jax.sections import RunConfig


def stage_policy(cfg: RunConfig, policy: DiffusionPolicy, demos_dir: str, out: str) -> dict:
  train = demos_lib.load_demos(os.path.join(demos_dir, "train.npz"))
  c = policy.config
  windows = make_windows(train.obs, train.actions, train.length, c.obs_horizon, c.pred_horizon, c.action_horizon)
  losses = []
  key = stage_key(cfg, "policy")
  epochs = train_policy(policy, windows, train_config(cfg), out, key, log_fn=lambda e, l: losses.append(l))
  checkpoint.save_arrays(os.path.join(out, "losses.npz"), {"loss": np.asarray(losses, np.float32)})
  return {"epochs": epochs, "num_windows": int(windows.size),
          "final_loss": float(losses[-1]) if losses else float("nan")}


def about(cfg: RunConfig, env) -> str:
  t = cfg.train
  return (f"trains the diffusion policy (U-Net {tuple(cfg.policy.down_dims)}), {t.num_epochs} epochs, "
          f"checkpoints at epochs {tuple(t.checkpoint_epochs)}; resumes from its last save")
