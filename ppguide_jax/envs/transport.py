"""Transport: carry a rod over a barrier into a bin (a one-arm stand-in for robomimic Transport).

The rod starts on the left of a wall, at any yaw; the bin is on the right, with 1.5 cm of
clearance at the rod's ends, so the rod has to be turned to the bin's long axis on the way
(failures: the rod jammed on a bin wall, knocked against the barrier, or dropped).
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import ml_collections
from mujoco import mjx

from ppguide_jax.envs import base

BIN_WALLS = ("bin_px", "bin_nx", "bin_py", "bin_ny")


def default_config() -> ml_collections.ConfigDict:
  """Returns the transport task's default config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~65-90; robomimic's two-arm Transport: 700).
  c.episode_length = 250
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.1, 0.0, 0.15, 0.0)
  # Rod half sizes (m): length, width, height.
  c.rod_half = (0.05, 0.0125, 0.0125)
  c.rod_density = 800.0
  # Initial rod centre (m) and yaw (rad) ranges, left of the barrier.
  c.rod_x_range = (-0.22, -0.1)
  c.rod_y_range = (-0.1, 0.1)
  c.rod_yaw_range = (-3.14159, 3.14159)
  # Barrier: a wall along y at x = 0 (half thickness, half length, height; m).
  c.barrier = (0.01, 0.2, 0.08)
  # Bin: centre (x, y), interior half sizes (x, y), wall height and thickness (m).
  c.bin_pos = (0.16, 0.0)
  c.bin_inner = (0.065, 0.04)
  c.bin_wall_height = 0.05
  c.bin_wall = 0.01
  # Friction of the rod on the table, walls and barrier.
  c.friction = 0.6
  # Success: the rod's centre inside the bin's interior and below its rim, fingers opened at
  # least release_margin beyond the rod.
  c.release_margin = 0.003
  return c


class Transport(base.GripperEnv):
  """Rod over the barrier into the bin."""

  name = "transport"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "rod_pos", "rod_quat", "rod_rel", "rod_to_bin")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._rod = self._body("rod")
    self._rod_qadr = self._qadr("rod_free")

  def _objects_xml(self) -> str:
    c = self.config
    bt, bl, bh = c.barrier
    bx, by = c.bin_pos
    ix, iy = c.bin_inner
    w, h = c.bin_wall / 2, c.bin_wall_height / 2
    rx, ry, rz = c.rod_half
    walls = [
        ("bin_px", bx + ix + w, by, w, iy + 2 * w), ("bin_nx", bx - ix - w, by, w, iy + 2 * w),
        ("bin_py", bx, by + iy + w, ix, w), ("bin_ny", bx, by - iy - w, ix, w)]
    bin_xml = "".join(f'<geom name="{n}" type="box" size="{sx} {sy} {h}" pos="{x} {y} {h}" '
                      f'rgba="0.3 0.3 0.6 1"/>' for n, x, y, sx, sy in walls)
    return f"""
    <geom name="barrier" type="box" size="{bt} {bl} {bh / 2}" pos="0 0 {bh / 2}" rgba="0.5 0.5 0.5 1"/>
    {bin_xml}
    <body name="rod" pos="-0.15 0 {rz}">
      <freejoint name="rod_free"/>
      <geom name="rod" type="box" size="{rx} {ry} {rz}" density="{c.rod_density}" rgba="0.8 0.5 0.1 1"/>
    </body>"""

  def _contacts_xml(self) -> str:
    c = self.config
    return (base.pairs(["rod"], ["table", "barrier", *BIN_WALLS], c.friction)
            + base.finger_pairs(["rod", "barrier"], c))

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_x, key_y, key_yaw = jax.random.split(key, 3)
    pos = jnp.stack([base.uniform(key_x, c.rod_x_range), base.uniform(key_y, c.rod_y_range),
                     jnp.asarray(c.rod_half[2])])
    yaw = base.uniform(key_yaw, c.rod_yaw_range)
    a = self._rod_qadr
    return qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(base.yaw_quat(yaw))

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    pos = data.xpos[self._rod]
    bin_floor = jnp.array([c.bin_pos[0], c.bin_pos[1], 0.0])
    f.update(
        rod_pos=pos,  # (3,)
        rod_quat=data.xquat[self._rod],  # (4,)
        rod_yaw=base.yaw_of(data.xmat[self._rod]),  # () along the rod's length
        rod_rel=pos - f["eef_pos"],  # (3,)
        rod_half=jnp.asarray(c.rod_half[2], jnp.float32),  # () half height, constant
        rod_to_bin=pos - bin_floor,  # (3,)
        bin_floor=bin_floor,  # (3,) constant
        barrier_top=jnp.asarray(c.barrier[2], jnp.float32),  # () constant
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["rod_to_bin"]
    inside = (jnp.abs(d[0]) < c.bin_inner[0]) & (jnp.abs(d[1]) < c.bin_inner[1])
    below_rim = d[2] < c.bin_wall_height
    released = jnp.all(features["fingers"] > c.rod_half[1] + c.release_margin)
    return inside & below_rim & released
