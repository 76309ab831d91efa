"""Transport: uncover the rod, clear the trash out of the target bin, carry the rod over the barrier
into it (a one-arm re-creation of robomimic Transport's three subtasks, without the handover).

Left of a barrier, the rod (robomimic's hammer) lies in a start container, four static walls
closed by a free lid: a flat plate resting on the walls' tops, with a bar handle on top. Right of
the barrier are the target bin, with a small trash cube in it, and a trash bin beside it (offset in
y). All bins and the container are bottomless wall boxes on the table. The fingers collide with the
rod, the trash cube, the lid (plate and handle) and the barrier; they pass through the static
walls. The rod cannot leave the container while the lid is on it (rod-lid contact), and the
fingers cannot reach through the lid.

The expert does the three subtasks one after another (robomimic's two arms work partly in
parallel): it lifts the lid off by its handle and puts it down on the table further left, turned
square; picks the trash cube out of the target bin and places it in the trash bin; then picks the
rod out of the container, carries it over the barrier (turning it to the target bin's long axis,
1.5 cm of clearance at its ends) and places it in the target bin. Before it crosses the barrier
empty-handed (to the trash, back to the rod) it rises above it. Success (sticky): the rod's centre
inside the target bin's interior and below its rim, the trash cube's centre inside the trash bin's
interior and below its rim, the fingers opened beyond both objects. Robomimic's success is the
same pair (hammer in the target bin, trash in the trash bin); the lid is not part of it there
either.

Robomimic's Transport is a two-arm task (one arm hands the hammer to the other over the
barrier, 700 steps); here one floating gripper does every subtask, ~270 control steps for the
noise-free expert.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base

CONTAINER_WALLS = ("box_px", "box_nx", "box_py", "box_ny")
BIN_WALLS = ("bin_px", "bin_nx", "bin_py", "bin_ny")
TRASH_BIN_WALLS = ("trash_bin_px", "trash_bin_nx", "trash_bin_py", "trash_bin_ny")
LID_GEOMS = ("lid", "lid_handle")


def default_config() -> ml_collections.ConfigDict:
  """Returns the transport task's default config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~260-270, up to ~350 at action noise 0.2;
  # robomimic's two-arm Transport: 700).
  c.episode_length = 500
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.1, 0.0, 0.15, 0.0)
  # Wall thickness of the container and both bins (m).
  c.wall = 0.01
  # Start container (left of the barrier): centre (x, y), interior half sizes (x, y), wall height (m).
  c.container_pos = (-0.15, 0.0)
  c.container_inner = (0.075, 0.04)
  c.container_wall_height = 0.04
  # Rod half sizes (m): length, width, height.
  c.rod_half = (0.05, 0.0125, 0.0125)
  c.rod_density = 800.0
  # Initial rod centre offset from the container's centre (m) and yaw (rad; 0 is along x): the
  # rod's corners stay >= 3 mm inside the walls over these ranges.
  c.rod_dx_range = (-0.015, 0.015)
  c.rod_dy_range = (-0.008, 0.008)
  c.rod_yaw_range = (-0.35, 0.35)
  # Lid: plate half sizes (x, y, thickness; it overhangs the container's walls by 1 cm), handle
  # half sizes (a bar along the lid's x on its top: length, width across the fingers, height),
  # density (kg / m^3).
  c.lid_half = (0.095, 0.06, 0.005)
  c.handle_half = (0.025, 0.008, 0.012)
  c.lid_density = 400.0
  # Initial lid offset from the container's centre (m) and yaw (rad); it rests on the walls.
  c.lid_dx_range = (-0.005, 0.005)
  c.lid_dy_range = (-0.005, 0.005)
  c.lid_yaw_range = (-0.05, 0.05)
  # Where the expert puts the lid down on the table, its centre (x, y) (m), turned to yaw 0; not
  # part of success. At any yaw the lid's corners stay >= 3 cm clear of the container's walls (at
  # -0.34 a lid turned by noise caught a wall's top with its corner and tipped out of the grasp).
  c.lid_place = (-0.38, 0.0)
  # Barrier: a wall along y at x = 0 (half thickness, half length, height; m).
  c.barrier = (0.01, 0.2, 0.08)
  # Target bin (right of the barrier): centre (x, y), interior half sizes (x, y), wall height (m).
  c.bin_pos = (0.16, 0.0)
  c.bin_inner = (0.065, 0.04)
  c.bin_wall_height = 0.05
  # Trash cube: half side (m), density; initial centre offset from the target bin's centre (m)
  # and yaw (rad; a quarter turn is a symmetry): its corners stay >= 4 mm inside the bin's walls.
  c.trash_half = 0.015
  c.trash_density = 500.0
  c.trash_dx_range = (-0.03, 0.03)
  c.trash_dy_range = (-0.015, 0.015)
  c.trash_yaw_range = (-0.785, 0.785)
  # Trash bin (right of the barrier, in front of the target bin): centre (x, y), interior half
  # sizes (x, y), wall height (m).
  c.trash_bin_pos = (0.16, -0.18)
  c.trash_bin_inner = (0.04, 0.04)
  c.trash_bin_wall_height = 0.05
  # Friction of the objects on the table, the walls, the lid and the barrier.
  c.friction = 0.6
  # Success: the rod's and the trash cube's centres inside their bins' interiors and below the
  # rims, fingers opened at least release_margin beyond the wider of the two objects.
  c.release_margin = 0.003
  return c


class Transport(base.GripperEnv):
  """Lid off the container, trash into the trash bin, rod over the barrier into the target bin."""

  name = "transport"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "rod_pos", "rod_quat", "rod_rel", "rod_to_bin",
               "lid_pos", "lid_quat", "handle_rel", "trash_pos", "trash_quat", "trash_rel",
               "trash_to_bin")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._rod = self._body("rod")
    self._rod_qadr = self._qadr("rod_free")
    self._lid = self._body("lid")
    self._lid_qadr = self._qadr("lid_free")
    self._handle = self._geom("lid_handle")
    self._trash = self._body("trash")
    self._trash_qadr = self._qadr("trash_free")

  def _lid_rest_z(self) -> float:
    """Height of the lid's centre while it rests on the container."""
    return self.config.container_wall_height + self.config.lid_half[2]

  def _objects_xml(self) -> str:
    c = self.config
    bt, bl, bh = c.barrier
    rx, ry, rz = c.rod_half
    lx, ly, lz = c.lid_half
    hx, hy, hz = c.handle_half
    s = c.trash_half
    def walls(names, centre, inner, height, rgba):
      return base.walls_xml(names, inner, c.wall, height / 2, height / 2, centre, f'rgba="{rgba}"')
    container = walls(CONTAINER_WALLS, c.container_pos, c.container_inner, c.container_wall_height,
                      "0.45 0.35 0.25 1")
    target = walls(BIN_WALLS, c.bin_pos, c.bin_inner, c.bin_wall_height, "0.3 0.3 0.6 1")
    trash_bin = walls(TRASH_BIN_WALLS, c.trash_bin_pos, c.trash_bin_inner, c.trash_bin_wall_height,
                      "0.3 0.5 0.3 1")
    cx, cy = c.container_pos
    bx, by = c.bin_pos
    rod = base.free_box_xml("rod", (cx, cy, rz), (rx, ry, rz), c.rod_density, "0.8 0.5 0.1 1")
    lid = base.free_body_xml("lid", (cx, cy, self._lid_rest_z()), [
        f'<geom name="lid" type="box" size="{lx} {ly} {lz}" density="{c.lid_density}" rgba="0.55 0.45 0.35 1"/>',
        f'<geom name="lid_handle" type="box" size="{hx} {hy} {hz}" pos="0 0 {lz + hz}" density="{c.lid_density}"'
        '\n            rgba="0.2 0.2 0.2 1"/>'])
    trash = base.free_box_xml("trash", (bx, by, s), (s, s, s), c.trash_density, "0.2 0.6 0.2 1")
    return f"""
    <geom name="barrier" type="box" size="{bt} {bl} {bh / 2}" pos="0 0 {bh / 2}" rgba="0.5 0.5 0.5 1"/>
    {container}
    {target}
    {trash_bin}
    {rod}
    {lid}
    {trash}"""

  def _contacts_xml(self) -> str:
    c = self.config
    # 35 pairs (140 contact slots): a step costs ~4x a 10-pair task's on CPU, ~110 env steps/s at
    # batch 32 on 2 cores.
    rod = ["table", "barrier", "lid", *CONTAINER_WALLS, *BIN_WALLS]
    return (base.pairs(["rod"], rod, c.friction)
            + base.pairs(["lid"], ["table", *CONTAINER_WALLS], c.friction)
            + base.pairs(["trash"], ["table", *BIN_WALLS, *TRASH_BIN_WALLS], c.friction)
            + base.finger_pairs(["rod", "trash", *LID_GEOMS, "barrier"], c))

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    keys = jax.random.split(key, 9)
    cx, cy = c.container_pos
    bx, by = c.bin_pos
    rod = jnp.stack([cx + base.uniform(keys[0], c.rod_dx_range),
                     cy + base.uniform(keys[1], c.rod_dy_range), jnp.asarray(c.rod_half[2])])
    lid = jnp.stack([cx + base.uniform(keys[3], c.lid_dx_range),
                     cy + base.uniform(keys[4], c.lid_dy_range), jnp.asarray(self._lid_rest_z())])
    trash = jnp.stack([bx + base.uniform(keys[6], c.trash_dx_range),
                       by + base.uniform(keys[7], c.trash_dy_range), jnp.asarray(c.trash_half)])
    for adr, pos, k, rng in ((self._rod_qadr, rod, keys[2], c.rod_yaw_range),
                             (self._lid_qadr, lid, keys[5], c.lid_yaw_range),
                             (self._trash_qadr, trash, keys[8], c.trash_yaw_range)):
      quat = base.yaw_quat(base.uniform(k, rng))
      qpos = qpos.at[adr:adr + 3].set(pos).at[adr + 3:adr + 7].set(quat)
    return qpos

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    rod = data.xpos[self._rod]
    lid = data.xpos[self._lid]
    handle = data.geom_xpos[self._handle]
    trash = data.xpos[self._trash]
    lid_yaw = base.yaw_of(data.xmat[self._lid])
    bin_floor = jnp.array([c.bin_pos[0], c.bin_pos[1], 0.0])
    trash_floor = jnp.array([c.trash_bin_pos[0], c.trash_bin_pos[1], 0.0])
    f.update(
        rod_pos=rod,  # (3,)
        rod_quat=data.xquat[self._rod],  # (4,)
        rod_yaw=base.yaw_of(data.xmat[self._rod]),  # () along the rod's length
        rod_rel=rod - f["eef_pos"],  # (3,)
        rod_half=jnp.asarray(c.rod_half[2], jnp.float32),  # () half height, constant
        rod_to_bin=rod - bin_floor,  # (3,)
        lid_pos=lid,  # (3,) centre of the plate
        lid_quat=data.xquat[self._lid],  # (4,)
        handle_pos=handle,  # (3,)
        handle_rel=handle - f["eef_pos"],  # (3,)
        handle_yaw=lid_yaw,  # () the handle's long axis (grasped across)
        handle_half=jnp.asarray(c.handle_half[2], jnp.float32),  # () half height, constant
        # (3,) constant: the lid's centre resting on the table at its put-down spot (the expert's).
        lid_goal=jnp.array([c.lid_place[0], c.lid_place[1], c.lid_half[2]], jnp.float32),
        container_top=jnp.asarray(c.container_wall_height, jnp.float32),  # () constant
        trash_pos=trash,  # (3,)
        trash_quat=data.xquat[self._trash],  # (4,)
        trash_yaw=base.box_yaw(data.xmat[self._trash]),  # () meaningful on any face
        trash_rel=trash - f["eef_pos"],  # (3,)
        trash_half=jnp.asarray(c.trash_half, jnp.float32),  # () constant
        trash_to_bin=trash - trash_floor,  # (3,)
        bin_floor=bin_floor,  # (3,) constant
        bin_top=jnp.asarray(c.bin_wall_height, jnp.float32),  # () constant
        trash_floor=trash_floor,  # (3,) constant
        # () constant: the trash bin's smaller interior half size.
        trash_bin_inner=jnp.asarray(min(c.trash_bin_inner), jnp.float32),
        barrier_top=jnp.asarray(c.barrier[2], jnp.float32),  # () constant
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["rod_to_bin"]
    rod_in = ((jnp.abs(d[0]) < c.bin_inner[0]) & (jnp.abs(d[1]) < c.bin_inner[1])
              & (d[2] < c.bin_wall_height))
    e = features["trash_to_bin"]
    trash_in = ((jnp.abs(e[0]) < c.trash_bin_inner[0]) & (jnp.abs(e[1]) < c.trash_bin_inner[1])
                & (e[2] < c.trash_bin_wall_height))
    released = jnp.all(features["fingers"] > max(c.rod_half[1], c.trash_half) + c.release_margin)
    return rod_in & trash_in & released


# --- scripted expert ------------------------------------------------------------------------------

EXPERT_TRANSIT = 0.05  # grip height above the barrier's top when crossing it (m)


def _rise(f, o: int, z: jax.Array):
  """One phase at ``o``: straight up (gripper open) to height ``z``, then ``o + 1``."""
  eef = f["eef_pos"]
  a = base.pose_action(f, jnp.stack([eef[0], eef[1], z]), f["eef_yaw"], base.OPEN)
  return (a, base.stay_or(eef[2] > z - 0.01, o, o + 1))


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Phases: 0-6 lid, 7 rise, 8-14 trash, 15 rise, 16-22 rod, 23 idle. A failed grasp or
  placement retries that object's pick and place, not the rise before it."""
  f = env_state.info["features"]
  up = jnp.array([0.0, 0.0, 1.0])
  transit_z = f["barrier_top"] + EXPERT_TRANSIT
  # Lid: by its handle (as the kitchen's pot), to its put-down spot on the table, turned square
  # (yaw 0 modulo a half turn) on the way; the plate's bottom clears the container's walls by 3 cm.
  handle_dz = f["handle_pos"][2] - f["lid_pos"][2]
  lid_place = f["lid_goal"] + (f["handle_pos"] - f["lid_pos"])
  lid_carry = f["container_top"] + f["lid_goal"][2] + handle_dz + 0.03
  branches = base.pick_place(f, state, 0, "handle", lid_place, jnp.zeros(()), lid_carry, jnp.pi,
                             grasp_dz=0.002, place_tol=0.005, placed_xy=0.03)
  o = base.PICK_PLACE_PHASES
  # Trash: over the barrier, out of the target bin into the trash bin (anywhere inside counts).
  branches.append(_rise(f, o, transit_z))
  o += 1
  trash_place = f["trash_floor"] + up * f["trash_half"]
  trash_carry = f["bin_top"] + 2 * f["trash_half"] + 0.03
  branches += base.pick_place(f, state, o, "trash", trash_place, None, trash_carry, jnp.pi / 2,
                              place_tol=0.005, placed_xy=f["trash_bin_inner"] - f["trash_half"])
  o += base.PICK_PLACE_PHASES
  # Rod: back over the barrier, out of the container, over the barrier into the target bin.
  branches.append(_rise(f, o, transit_z))
  o += 1
  rod_place = f["bin_floor"] + up * f["rod_half"]
  rod_carry = f["barrier_top"] + f["rod_half"] + 0.04
  # The bin's long axis is world x; the rod is symmetric under half a turn.
  branches += base.pick_place(f, state, o, "rod", rod_place, jnp.zeros(()), rod_carry, jnp.pi)
  o += base.PICK_PLACE_PHASES
  return base.step_phases(state, branches + [base.idle(f, o)], key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
