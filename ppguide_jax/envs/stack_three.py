"""Stack Three: A on B, then C on A (MimicGen StackThree; D1 widens the placement region).

The same machinery as ``stack`` with a third (blue) cube; success needs the whole tower and the
gripper released from the top cube.
"""
from __future__ import annotations

import ml_collections

from ppguide_jax.envs import stack


def default_config() -> ml_collections.ConfigDict:
  """Returns the stack_three task's default (D0) config (a fresh ConfigDict)."""
  c = stack.default_config()
  # Episode horizon in control steps (the expert needs ~130-170).
  c.episode_length = 300
  # Cube half sizes (m): A, B, C.
  c.cube_half = (0.02, 0.025, 0.02)
  c.placement_half = 0.1
  return c


def d1_config() -> ml_collections.ConfigDict:
  """Stack Three D1: a wider placement square."""
  c = default_config()
  c.placement_half = 0.16
  return c


class StackThree(stack.Stack):
  """Three-cube tower."""

  name = "stack_three"
