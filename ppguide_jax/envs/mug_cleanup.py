"""Mug Cleanup: open the drawer, put the mug in it, close the drawer (MimicGen MugCleanup).

The drawer slides out of a fixed cabinet (its housing is drawn, not collided: the slide's range
does its job) and has a tab handle on its front. The mug is a box with a handle (drawn only).
Success: the mug inside the closed drawer, the gripper released. D1 widens the mug's placement.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base

DRAWER_WALLS = ("drawer_front", "drawer_back", "drawer_left", "drawer_right")


def default_config() -> ml_collections.ConfigDict:
  """Returns the mug_cleanup task's default (D0) config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~140-170).
  c.episode_length = 400
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.05, 0.0, 0.15, 0.0)
  # Cabinet (drawer closed) centre (x, y) (m); the drawer opens toward -x by up to drawer_travel.
  c.cabinet_pos = (0.12, 0.08)
  c.drawer_travel = 0.13
  # Drawer interior half sizes (x, y), wall height (m), slide damping (N s / m).
  c.drawer_inner = (0.06, 0.07)
  c.drawer_wall_height = 0.04
  c.drawer_damping = 5.0
  # Mug half sizes (m): width, height.
  c.mug_half = (0.022, 0.03)
  c.mug_density = 400.0
  # Initial mug centre (m) and yaw (rad) ranges.
  c.mug_x_range = (-0.14, -0.06)
  c.mug_y_range = (-0.14, -0.07)
  c.mug_yaw_range = (-0.78, 0.78)
  c.friction = 0.6
  # Success: the drawer open by less than drawer_closed (m), the gripper released.
  c.drawer_closed = 0.01
  c.release_margin = 0.003
  return c


def d1_config() -> ml_collections.ConfigDict:
  """Mug Cleanup D1: a wider mug placement, any yaw."""
  c = default_config()
  c.mug_x_range = (-0.18, -0.04)
  c.mug_y_range = (-0.18, -0.06)
  c.mug_yaw_range = (-3.14159, 3.14159)
  return c


FLOOR_Z = 0.014  # drawer floor centre height (its top is 4 mm higher)


class MugCleanup(base.GripperEnv):
  """Drawer open, mug in, drawer shut."""

  name = "mug_cleanup"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "mug_pos", "mug_quat", "mug_rel",
               "mug_to_drawer", "drawer_open", "handle_rel")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._mug = self._body("mug")
    self._mug_qadr = self._qadr("mug_free")
    self._drawer = self._body("drawer")
    self._drawer_qadr = self._qadr("drawer_slide")
    self._handle = self._geom("drawer_handle")

  def _objects_xml(self) -> str:
    c = self.config
    cx, cy = c.cabinet_pos
    ix, iy = c.drawer_inner
    w = 0.004
    hz = c.drawer_wall_height / 2
    wz = FLOOR_Z + w + hz
    walls = [("drawer_front", -ix - w, 0, w, iy + 2 * w), ("drawer_back", ix + w, 0, w, iy + 2 * w),
             ("drawer_left", 0, iy + w, ix, w), ("drawer_right", 0, -iy - w, ix, w)]
    walls_xml = "".join(f'<geom name="{n}" type="box" size="{sx} {sy} {hz}" pos="{x} {y} {wz}" '
                        f'rgba="0.55 0.4 0.25 1"/>' for n, x, y, sx, sy in walls)
    top = FLOOR_Z + w + 2 * hz + 0.035
    return f"""
    <body name="cabinet" pos="{cx} {cy} 0">
      <geom name="housing_top" type="box" size="{ix + 0.01} {iy + 0.02} 0.005" pos="0.005 0 {top}" rgba="0.4 0.3 0.2 0.5"/>
      <geom name="housing_left" type="box" size="{ix + 0.01} 0.005 {top / 2}" pos="0.005 {iy + 0.02} {top / 2}" rgba="0.4 0.3 0.2 0.5"/>
      <geom name="housing_right" type="box" size="{ix + 0.01} 0.005 {top / 2}" pos="0.005 {-iy - 0.02} {top / 2}" rgba="0.4 0.3 0.2 0.5"/>
      <body name="drawer">
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {c.drawer_travel}" damping="{c.drawer_damping}" armature="0.1"/>
        <geom name="drawer_floor" type="box" size="{ix + 2 * w} {iy + 2 * w} {w}" pos="0 0 {FLOOR_Z}" mass="0.2" rgba="0.55 0.4 0.25 1"/>
        {walls_xml}
        <geom name="drawer_handle" type="box" size="0.015 0.008 0.006" pos="{-ix - 2 * w - 0.015} 0 {wz + hz - 0.008}" mass="0.02" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
    {base.mug_xml((-0.1, -0.1, c.mug_half[1]), c.mug_half, c.mug_density)}"""

  def _contacts_xml(self) -> str:
    c = self.config
    return (base.pairs(["mug"], ["table", "drawer_floor", *DRAWER_WALLS], c.friction)
            + base.finger_pairs(["mug", "drawer_handle"], c))

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_x, key_y, key_yaw = jax.random.split(key, 3)
    pos = jnp.stack([base.uniform(key_x, c.mug_x_range), base.uniform(key_y, c.mug_y_range),
                     jnp.asarray(c.mug_half[1])])
    yaw = base.uniform(key_yaw, c.mug_yaw_range)
    a = self._mug_qadr
    return qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(base.yaw_quat(yaw))

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    pos = data.xpos[self._mug]
    drawer_floor = data.xpos[self._drawer] + jnp.array([0.0, 0.0, FLOOR_Z + 0.004])
    handle = data.geom_xpos[self._handle]
    f.update(
        mug_pos=pos,  # (3,)
        mug_quat=data.xquat[self._mug],  # (4,)
        mug_yaw=base.yaw_of(data.xmat[self._mug]),  # ()
        mug_rel=pos - f["eef_pos"],  # (3,)
        mug_half=jnp.asarray(c.mug_half[1], jnp.float32),  # () half height, constant
        mug_to_drawer=pos - drawer_floor,  # (3,)
        drawer_floor=drawer_floor,  # (3,) centre of the drawer's floor top
        drawer_open=data.qpos[self._drawer_qadr],  # () metres out
        drawer_travel=jnp.asarray(c.drawer_travel, jnp.float32),  # () constant
        wall_top=drawer_floor[2] + c.drawer_wall_height,  # ()
        handle_pos=handle,  # (3,)
        handle_rel=handle - f["eef_pos"],  # (3,)
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["mug_to_drawer"]
    inside = ((jnp.abs(d[0]) < c.drawer_inner[0]) & (jnp.abs(d[1]) < c.drawer_inner[1])
              & (d[2] < c.drawer_wall_height))
    closed = features["drawer_open"] < c.drawer_closed
    released = jnp.all(features["fingers"] > c.mug_half[0] + c.release_margin)
    return inside & closed & released


# --- scripted expert ------------------------------------------------------------------------------

DRAWER_PHASES = 5  # phases of _open_drawer (and 4 + idle of _close_drawer)


def _open_drawer(f, state: base.ExpertState, grasp_yaw: jax.Array, high: jax.Array):
  """Five phases from 0: grasp the tab handle (fingers across it), pull until the slide is nearly
  out, release and rise to ``high``; then 5. A lost handle starts over."""
  eef = f["eef_pos"]
  handle = f["handle_pos"]
  opened = f["drawer_open"]
  t = state.phase_steps
  xy_err = jnp.linalg.norm(handle[:2] - eef[:2])
  grasp_z = jnp.maximum(handle[2] + 0.002, 0.011)
  approach_z = jnp.where(xy_err > 0.02, jnp.maximum(handle[2] + 0.05, eef[2]), handle[2] + 0.05)
  lost = jnp.linalg.norm(f["handle_rel"]) > 0.03
  a0 = base.pose_action(f, jnp.stack([handle[0], handle[1], approach_z]), grasp_yaw, base.OPEN)
  n0 = base.stay_or((xy_err < 0.004) & (jnp.abs(eef[2] - approach_z) < 0.02)
                    & (jnp.abs(base.wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05), 0, 1)
  a1 = base.pose_action(f, jnp.stack([handle[0], handle[1], grasp_z]), grasp_yaw, base.OPEN)
  n1 = base.stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), 1, 2)
  a2 = base.pose_action(f, jnp.stack([handle[0], handle[1], grasp_z]), grasp_yaw, base.CLOSE)
  n2 = base.stay_or(t >= 5, 2, 3)
  pull = eef.at[0].add(-(f["drawer_travel"] - opened))
  a3 = base.pose_action(f, pull.at[2].set(grasp_z), grasp_yaw, base.CLOSE)
  n3 = jnp.where(lost, 0, base.stay_or(opened > f["drawer_travel"] - 0.01, 3, 4))
  a4 = base.pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 3, high, eef[2])]), grasp_yaw,
                        base.OPEN)
  n4 = base.stay_or(t > 8, 4, 5)
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4)]


def _close_drawer(f, state: base.ExpertState, o: int, grasp_yaw: jax.Array, high: jax.Array):
  """Four phases from ``o`` and the idle one: come down in front of the handle with the fingers
  shut, push the drawer home, back off and up, idle."""
  eef = f["eef_pos"]
  handle = f["handle_pos"]
  opened = f["drawer_open"]
  t = state.phase_steps
  front = jnp.stack([handle[0] - 0.035, handle[1], high])
  a0 = base.pose_action(f, front, grasp_yaw, base.CLOSE)
  n0 = base.stay_or(jnp.linalg.norm(front[:2] - eef[:2]) < 0.005, o, o + 1)
  a1 = base.pose_action(f, front.at[2].set(handle[2]), grasp_yaw, base.CLOSE)
  n1 = base.stay_or(jnp.abs(eef[2] - handle[2]) < 0.004, o + 1, o + 2)
  a2 = base.pose_action(f, jnp.stack([eef[0] + opened + 0.01, handle[1], handle[2]]), grasp_yaw,
                        base.CLOSE)
  n2 = base.stay_or((opened < 0.004) | (t > 30), o + 2, o + 3)
  a3 = base.pose_action(f, jnp.stack([eef[0] - 0.03, eef[1], high]), grasp_yaw, base.OPEN)
  n3 = base.stay_or(t > 6, o + 3, o + 4)
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), base.idle(f, o + 4)]


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Open the drawer, mug into it, close it, idle."""
  f = env_state.info["features"]
  high = f["wall_top"] + 2 * f["mug_half"] + 0.03
  grasp_yaw = base.nearest_parallel_yaw(jnp.zeros(()), f["eef_yaw"], jnp.pi)
  branches = _open_drawer(f, state, grasp_yaw, high)
  o = DRAWER_PHASES
  place = f["drawer_floor"] + jnp.array([0.0, 0.0, 1.0]) * f["mug_half"]
  branches += base.pick_place(f, state, o, "mug", place, jnp.zeros(()),
                              f["wall_top"] + f["mug_half"] + 0.03, jnp.pi / 2)
  branches += _close_drawer(f, state, o + base.PICK_PLACE_PHASES, grasp_yaw, high)
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
