"""Stack Three: A on B, then C on A (MimicGen StackThree; D1 widens the placement region).

The same machinery as ``stack`` with a third (blue) cube; success needs the whole tower and the
gripper released from the top cube.
"""
from __future__ import annotations

import jax
import ml_collections
from brax.envs.base import State

from ppguide_jax.envs import base, stack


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


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """A on B, C on A, then idle."""
  f = env_state.info["features"]
  branches = (stack.stack_onto(f, state, 0, "cube_a", "cube_b")
              + stack.stack_onto(f, state, base.PICK_PLACE_PHASES, "cube_c", "cube_a")
              + [base.idle(f, 2 * base.PICK_PLACE_PHASES)])
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
