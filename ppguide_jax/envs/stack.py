"""Stack: put the red cube A on the green cube B (robosuite Stack; MimicGen Stack D1).

The cubes are placed at random, apart, with random yaw. Success means A rests on B and the
gripper has let go of it (robosuite: "cubeA touching cubeB and not grasped"). D1 widens the
placement region. ``stack_three`` (a separate file) reuses this class with a third cube.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base

CUBE_NAMES = ("cube_a", "cube_b", "cube_c")
CUBE_RGBA = ("0.8 0.15 0.15 1", "0.15 0.7 0.15 1", "0.15 0.3 0.85 1")


def default_config() -> ml_collections.ConfigDict:
  """Returns the stack task's default (D0) config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~60-80).
  c.episode_length = 200
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (0.0, 0.0, 0.15, 0.0)
  # Cube half sizes (m): robosuite uses 2 cm (A) and 2.5 cm (B).
  c.cube_half = (0.02, 0.025)
  c.cube_density = 1000.0
  # Initial placement: each cube centre uniform in this square (m) around the origin, any yaw;
  # cubes at least min_separation apart (centres). D1 widens the square.
  c.placement_half = 0.08
  c.yaw_range = (-3.14159, 3.14159)
  c.min_separation = 0.08
  # Friction of the cubes on the table and on each other.
  c.table_friction = 0.8
  c.cube_friction = 0.8
  # Success: the upper cube's centre within this xy distance of the lower one's and within
  # success_z of resting on it, with both fingers opened at least release_margin beyond the cube.
  c.success_xy = 0.02
  c.success_z = 0.01
  c.release_margin = 0.003
  return c


def d1_config() -> ml_collections.ConfigDict:
  """Stack D1: the placement square doubled."""
  c = default_config()
  c.placement_half = 0.16
  return c


class Stack(base.GripperEnv):
  """Stack cubes: cube i + 1 goes on cube i's target in ``_stack_order`` (A on B, C on A)."""

  name = "stack"

  def __init__(self, config: ml_collections.ConfigDict):
    self._num_cubes = len(config.cube_half)
    if self._num_cubes not in (2, 3):
      raise ValueError(f"config.cube_half needs 2 or 3 sizes, got {config.cube_half}")
    self._cubes = CUBE_NAMES[:self._num_cubes]
    self._obs_keys = ("eef_pos", "eef_yaw_cs", "fingers") + tuple(
        f"{n}_{k}" for n in self._cubes for k in ("pos", "quat", "rel")) + tuple(
            f"{a}_on_{b}" for a, b in self._stack_pairs())
    super().__init__(config)
    self._cube_ids = [self._body(n) for n in self._cubes]
    self._cube_qadr = [self._qadr(f"{n}_free") for n in self._cubes]

  def _stack_pairs(self) -> Sequence[tuple[str, str]]:
    """(upper, lower) pairs of the goal tower: A on B, then C on A."""
    pairs = [("cube_a", "cube_b")]
    if self._num_cubes == 3:
      pairs.append(("cube_c", "cube_a"))
    return pairs

  def _objects_xml(self) -> str:
    c = self.config
    return "".join(f"\n    {base.free_box_xml(n, (0, 0, h), (h, h, h), c.cube_density, rgba)}"
                   for n, h, rgba in zip(self._cubes, c.cube_half, CUBE_RGBA))

  def _contacts_xml(self) -> str:
    c = self.config
    cubes = list(self._cubes)
    between = "".join(base.pairs([a], [b], c.cube_friction)
                      for i, a in enumerate(cubes) for b in cubes[i + 1:])
    return base.pairs(cubes, ["table"], c.table_friction) + between + base.finger_pairs(cubes, c)

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_xy, key_yaw = jax.random.split(key)
    xy = sample_separated(key_xy, self._num_cubes, c.placement_half, c.min_separation)
    yaws = jax.random.uniform(key_yaw, (self._num_cubes,), minval=c.yaw_range[0], maxval=c.yaw_range[1])
    for i, (adr, h) in enumerate(zip(self._cube_qadr, c.cube_half)):
      pos = jnp.concatenate([xy[i], jnp.array([h])])
      qpos = qpos.at[adr:adr + 3].set(pos).at[adr + 3:adr + 7].set(base.yaw_quat(yaws[i]))
    return qpos

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    for n, bid, h in zip(self._cubes, self._cube_ids, c.cube_half):
      pos = data.xpos[bid]
      f[f"{n}_pos"] = pos  # (3,)
      f[f"{n}_quat"] = data.xquat[bid]  # (4,)
      f[f"{n}_yaw"] = base.box_yaw(data.xmat[bid])  # () meaningful on any face
      f[f"{n}_rel"] = pos - f["eef_pos"]  # (3,)
      f[f"{n}_half"] = jnp.asarray(h, jnp.float32)  # () constant
    for a, b in self._stack_pairs():
      f[f"{a}_on_{b}"] = f[f"{a}_pos"] - f[f"{b}_pos"]  # (3,)
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    ok = jnp.asarray(True)
    for a, b in self._stack_pairs():
      d = features[f"{a}_on_{b}"]
      rest = features[f"{a}_half"] + features[f"{b}_half"]
      ok &= (jnp.linalg.norm(d[:2]) < c.success_xy) & (jnp.abs(d[2] - rest) < c.success_z)
    top = self._stack_pairs()[-1][0]
    released = jnp.all(features["fingers"] > features[f"{top}_half"] + c.release_margin)
    return ok & released


def sample_separated(key: jax.Array, num: int, half: float, min_sep: float,
                     tries: int = 16) -> jax.Array:
  """Uniform (num, 2) positions in [-half, half]^2, pairwise at least ``min_sep`` apart.

  Rejection sampling with a fixed number of tries (static shapes): the first valid candidate
  wins; if none is valid (only for cramped configs) the positions are spread on a line.
  """
  cand = jax.random.uniform(key, (tries, num, 2), minval=-half, maxval=half)
  d = jnp.linalg.norm(cand[:, :, None] - cand[:, None, :], axis=-1)
  d = d + jnp.eye(num) * 1e3
  valid = jnp.all(d >= min_sep, axis=(1, 2))
  fallback = jnp.stack([jnp.linspace(-half, half, num), jnp.zeros(num)], axis=-1)
  idx = jnp.argmax(valid)
  return jnp.where(valid[idx], cand[idx], fallback)


# --- scripted expert ------------------------------------------------------------------------------


def stack_onto(f, state: base.ExpertState, offset: int, upper: str, lower: str):
  """The pick and place (seven phases from ``offset``) of cube ``upper`` onto cube ``lower``,
  turned to ``lower``'s yaw modulo a quarter turn."""
  top = f[f"{lower}_pos"][2] + f[f"{lower}_half"]
  place = f[f"{lower}_pos"].at[2].set(top + f[f"{upper}_half"])
  carry_z = top + 2 * f[f"{upper}_half"] + 0.03
  return base.pick_place(f, state, offset, upper, place, f[f"{lower}_yaw"], carry_z, jnp.pi / 2)


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """A on B, then idle."""
  f = env_state.info["features"]
  branches = stack_onto(f, state, 0, "cube_a", "cube_b") + [base.idle(f, base.PICK_PLACE_PHASES)]
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
