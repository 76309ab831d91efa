"""Trajectory bags: the instances of the closed-loop rollouts, padded and masked.

An instance is the (observation chunk, action chunk) pair of one policy call; a bag is one
episode's instances, padded to ``max_calls`` with a validity mask. Chunks are stored in the
policy's normalised space ([-1, 1]), which is the space the guide classifier and the sampler
work in.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Bags:
  """A batch of padded trajectory bags.

  Attributes:
    obs_chunks: (num_bags, max_calls, T_o, obs_dim) normalised observation history per call.
    act_chunks: (num_bags, max_calls, T_p, act_dim) normalised action chunk per call.
    mask: (num_bags, max_calls) bool, True for real instances, False for padding.
    success: (num_bags,) bool, the trajectory's binary success label.
  """
  obs_chunks: jax.Array
  act_chunks: jax.Array
  mask: jax.Array
  success: jax.Array

  @property
  def num_bags(self) -> int:
    return self.mask.shape[0]

  @property
  def max_calls(self) -> int:
    return self.mask.shape[1]


def check_bags(bags: Bags) -> None:
  """Raises ValueError naming the field when the arrays of ``bags`` disagree in shape."""
  n, l = bags.mask.shape
  if bags.obs_chunks.ndim != 4 or bags.obs_chunks.shape[:2] != (n, l):
    raise ValueError(f"Bags.obs_chunks has shape {bags.obs_chunks.shape}, expected ({n}, {l}, T_o, obs_dim)")
  if bags.act_chunks.ndim != 4 or bags.act_chunks.shape[:2] != (n, l):
    raise ValueError(f"Bags.act_chunks has shape {bags.act_chunks.shape}, expected ({n}, {l}, T_p, act_dim)")
  if bags.success.shape != (n,):
    raise ValueError(f"Bags.success has shape {bags.success.shape}, expected ({n},)")


def flatten_instances(bags: Bags) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Flattens bags to instances.

  Returns:
    obs: (num_bags * max_calls, T_o, obs_dim), act: (num_bags * max_calls, T_p, act_dim),
    mask: (num_bags * max_calls,).
  """
  n, l = bags.mask.shape
  obs = bags.obs_chunks.reshape((n * l,) + bags.obs_chunks.shape[2:])
  act = bags.act_chunks.reshape((n * l,) + bags.act_chunks.shape[2:])
  return obs, act, jnp.reshape(bags.mask, (n * l,))
