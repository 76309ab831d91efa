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
  # Each epoch's mean loss, kept as it comes so that a resumed run (which restarts at its last
  # resume save and recomputes the epochs after it, identically) still writes the whole curve.
  partial = os.path.join(out, "losses.partial.npz")
  losses = _load_losses(partial)

  def log_loss(epoch: int, loss: float) -> None:
    losses[int(epoch)] = float(loss)
    checkpoint.save_arrays(partial, {"epoch": np.asarray(sorted(losses), np.int32),
                                     "loss": np.asarray([losses[e] for e in sorted(losses)], np.float32)})

  key = stage_key(cfg, "policy")
  epochs = train_policy(policy, windows, train_config(cfg), out, key, log_fn=log_loss)
  curve = np.asarray([losses[e] for e in sorted(losses)], np.float32)
  checkpoint.save_arrays(os.path.join(out, "losses.npz"), {"loss": curve})
  if os.path.exists(partial):
    os.remove(partial)
  return {"epochs": epochs, "num_windows": int(windows.size),
          "final_loss": float(curve[-1]) if curve.size else float("nan")}


def _load_losses(path: str) -> dict[int, float]:
  if not os.path.exists(path):
    return {}
  try:
    r = checkpoint.load_arrays(path)
  except checkpoint.CheckpointError:  # cut mid-write: the curve restarts (the training does not)
    return {}
  return {int(e): float(l) for e, l in zip(r["epoch"], r["loss"])}


def about(cfg: RunConfig, env) -> str:
  t = cfg.train
  return (f"trains the diffusion policy (U-Net {tuple(cfg.policy.down_dims)}), {t.num_epochs} epochs, "
          f"checkpoints at epochs {tuple(t.checkpoint_epochs)}; resumes from its last save")
