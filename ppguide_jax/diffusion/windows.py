"""Windowed (T_o observations, T_p actions) training samples from variable-length episodes.

Padding follows Diffusion Policy's ``SequenceSampler`` with ``pad_before = T_o - 1`` and
``pad_after = T_a - 1``: windows may start up to T_o - 1 steps before the episode and end up to
T_a - 1 steps after it, and out-of-range steps repeat the first / last step of the episode.
"""
from __future__ import annotations

import numpy as np
from flax import struct
import jax


@struct.dataclass
class Windows:
  """Training samples.

  Attributes:
    obs: (M, T_o, obs_dim) raw observation histories.
    actions: (M, T_p, act_dim) raw action targets.
  """
  obs: jax.Array
  actions: jax.Array

  @property
  def size(self) -> int:
    return self.obs.shape[0]


def window_indices(length: int, obs_horizon: int, pred_horizon: int, action_horizon: int) -> np.ndarray:
  """(num_windows, T_p) time indices into one episode of ``length`` steps, edge-clamped."""
  if length < 1:
    raise ValueError(f"episode length must be >= 1, got {length}")
  starts = np.arange(-(obs_horizon - 1), length - pred_horizon + (action_horizon - 1) + 1)
  if starts.size == 0:  # episode shorter than the window even with padding: one clamped window
    starts = np.array([-(obs_horizon - 1)])
  return np.clip(starts[:, None] + np.arange(pred_horizon)[None, :], 0, length - 1)


def make_windows(obs: np.ndarray, actions: np.ndarray, length: np.ndarray, obs_horizon: int,
                 pred_horizon: int, action_horizon: int) -> Windows:
  """Builds every training window of every episode.

  Args:
    obs: (N, H, obs_dim) episodes, padded to H.
    actions: (N, H, act_dim).
    length: (N,) valid steps of each episode (1 <= length <= H).
    obs_horizon, pred_horizon, action_horizon: T_o, T_p, T_a.

  Returns:
    Windows with obs (M, T_o, obs_dim) and actions (M, T_p, act_dim) as numpy arrays.
  """
  obs, actions, length = np.asarray(obs), np.asarray(actions), np.asarray(length)
  if obs.ndim != 3 or actions.ndim != 3 or obs.shape[:2] != actions.shape[:2]:
    raise ValueError(f"make_windows: obs {obs.shape} and actions {actions.shape} must be (N, H, dim) "
                     "with the same N and H")
  if length.shape != obs.shape[:1] or np.any(length < 1) or np.any(length > obs.shape[1]):
    raise ValueError(f"make_windows: length must be (N,) = ({obs.shape[0]},) with values in "
                     f"[1, {obs.shape[1]}], got shape {length.shape}")
  obs_w, act_w = [], []
  for ep in range(obs.shape[0]):
    idx = window_indices(int(length[ep]), obs_horizon, pred_horizon, action_horizon)
    obs_w.append(obs[ep][idx[:, :obs_horizon]])
    act_w.append(actions[ep][idx])
  return Windows(obs=np.concatenate(obs_w).astype(np.float32),
                 actions=np.concatenate(act_w).astype(np.float32))
