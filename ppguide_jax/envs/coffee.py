"""Coffee: put the pod in the machine's holder, then close the hinged lid (MimicGen Coffee).

The machine is a pedestal with a shallow square cup (the holder, 3.5 mm of clearance around the
pod) and a lid on a hinge behind it, which starts open past vertical, resting on its stop. The
lid can only close flat over a pod that sits fully in the holder (the pod props it open
otherwise). D2 places the machine at random as well (MimicGen's D2 widens the initial states of
both objects).
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base

HOLDER_WALLS = ("holder_px", "holder_nx", "holder_py", "holder_ny")


def default_config() -> ml_collections.ConfigDict:
  """Returns the coffee task's default (D0) config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~110-130).
  c.episode_length = 300
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.05, 0.0, 0.15, 0.0)
  # Pod half sizes (m): a 3.2 cm square, 4 cm tall box.
  c.pod_half = (0.016, 0.02)
  c.pod_density = 600.0
  # Initial pod centre (m) and yaw (rad) ranges.
  c.pod_x_range = (-0.16, -0.08)
  c.pod_y_range = (-0.12, 0.12)
  c.pod_yaw_range = (-0.78, 0.78)
  # Machine centre (x, y) ranges (m); D0 keeps it fixed.
  c.machine_x_range = (0.12, 0.12)
  c.machine_y_range = (0.0, 0.0)
  # Pedestal height, holder interior half side, wall thickness and rim height above the floor (m).
  c.pedestal_height = 0.06
  c.holder_inner = 0.0195
  c.holder_wall = 0.006
  c.holder_depth = 0.015
  # Lid: the open stop (rad; 0 is closed), the initial angle, hinge damping (N m s / rad), and
  # how far it overhangs the holder's front (m; a lip to lift it by).
  c.lid_open = 1.75
  c.lid_init = 1.75
  c.lid_damping = 0.002
  c.lid_lip = 0.0
  c.friction = 0.6
  # Success: pod centred within success_xy (m) and fully down in the holder; lid below lid_closed rad.
  c.success_xy = 0.008
  c.lid_closed = 0.05
  return c


def d2_config() -> ml_collections.ConfigDict:
  """Coffee D2: wider pod placement and a randomly placed machine."""
  c = default_config()
  c.pod_x_range = (-0.2, -0.06)
  c.pod_y_range = (-0.16, 0.16)
  c.pod_yaw_range = (-3.14159, 3.14159)
  c.machine_x_range = (0.08, 0.16)
  c.machine_y_range = (-0.1, 0.1)
  return c


class Coffee(base.GripperEnv):
  """Pod into the holder, then close the lid."""

  name = "coffee"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "pod_pos", "pod_quat", "pod_rel",
               "pod_to_holder", "lid_cs", "hinge_rel")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._pod = self._body("pod")
    self._pod_qadr = self._qadr("pod_free")
    self._machine = self._body("machine")
    self._lid_qadr = self._qadr("lid_hinge")
    self._lid = self._body("lid")

  def _geometry(self):
    c = self.config
    a, t = c.holder_inner, c.holder_wall
    # The hinge sits behind the holder, just above a fully inserted pod's top.
    hinge = (a + t + 0.004, 0.0, c.pedestal_height + 2 * c.pod_half[1] + 0.004)
    plate_half = a + t + 0.004 + c.lid_lip / 2  # along x; across (y) it is a + t + 0.004
    return a, t, hinge, plate_half

  def _objects_xml(self) -> str:
    c = self.config
    a, t, hinge, plate = self._geometry()
    ph = c.pedestal_height
    dz = c.holder_depth / 2
    walls_xml = base.walls_xml(HOLDER_WALLS, (a, a), t, dz, ph + dz, attrs='rgba="0.25 0.25 0.25 1"')
    post_h = hinge[2] / 2
    rx, rz = c.pod_half
    return f"""
    <body name="machine" pos="{c.machine_x_range[0]} {c.machine_y_range[0]} 0">
      <geom name="pedestal" type="box" size="{a + t} {a + t} {ph / 2}" pos="0 0 {ph / 2}" rgba="0.2 0.2 0.2 1"/>
      {walls_xml}
      <geom name="post" type="box" size="0.006 {a + t} {post_h}" pos="{hinge[0] + 0.008} 0 {post_h}" rgba="0.2 0.2 0.2 1"/>
      <body name="lid" pos="{hinge[0]} {hinge[1]} {hinge[2]}">
        <joint name="lid_hinge" type="hinge" axis="0 1 0" range="0 {c.lid_open}" damping="{c.lid_damping}" armature="0.0005"/>
        <geom name="lid" type="box" size="{plate} {a + t + 0.004} 0.004" pos="{-plate} 0 0.004" density="500" rgba="0.6 0.1 0.1 1"/>
      </body>
    </body>
    {base.free_box_xml("pod", (-0.1, 0, rz), (rx, rx, rz), c.pod_density, "0.6 0.4 0.2 1")}"""

  def _contacts_xml(self) -> str:
    c = self.config
    return (base.pairs(["pod"], ["table", "pedestal", *HOLDER_WALLS, "lid"], c.friction)
            + base.finger_pairs(["pod", "lid"], c))

  def _sample_model_fields(self, key: jax.Array) -> dict[str, jax.Array]:
    c = self.config
    if c.machine_x_range[0] == c.machine_x_range[1] and c.machine_y_range[0] == c.machine_y_range[1]:
      return {}
    key_x, key_y = jax.random.split(key)
    pos = jnp.stack([base.uniform(key_x, c.machine_x_range), base.uniform(key_y, c.machine_y_range),
                     jnp.zeros(())])
    body_pos = jnp.asarray(self.mj_model.body_pos, jnp.float32).at[self._machine].set(pos)
    return {"body_pos": body_pos}

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_x, key_y, key_yaw = jax.random.split(key, 3)
    pos = jnp.stack([base.uniform(key_x, c.pod_x_range), base.uniform(key_y, c.pod_y_range),
                     jnp.asarray(c.pod_half[1])])
    yaw = base.uniform(key_yaw, c.pod_yaw_range)
    a = self._pod_qadr
    qpos = qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(base.yaw_quat(yaw))
    return qpos.at[self._lid_qadr].set(c.lid_init)

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    pos = data.xpos[self._pod]
    machine = data.xpos[self._machine]
    holder_floor = machine + jnp.array([0.0, 0.0, c.pedestal_height])
    hinge = data.xpos[self._lid]
    lid = data.qpos[self._lid_qadr]
    f.update(
        pod_pos=pos,  # (3,)
        pod_quat=data.xquat[self._pod],  # (4,)
        pod_yaw=base.yaw_of(data.xmat[self._pod]),  # ()
        pod_rel=pos - f["eef_pos"],  # (3,)
        pod_half=jnp.asarray(c.pod_half[1], jnp.float32),  # () half height, constant
        pod_to_holder=pos - holder_floor,  # (3,)
        holder_floor=holder_floor,  # (3,) centre of the holder's floor
        lid_angle=lid,  # () 0 closed
        lid_cs=jnp.stack([jnp.cos(lid), jnp.sin(lid)]),  # (2,)
        hinge_pos=hinge,  # (3,)
        hinge_rel=hinge - f["eef_pos"],  # (3,)
        lid_length=jnp.asarray(2 * self._geometry()[3], jnp.float32),  # () constant
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["pod_to_holder"]
    in_holder = (jnp.linalg.norm(d[:2]) < c.success_xy) & (d[2] < c.pod_half[1] + 0.004)
    return in_holder & (features["lid_angle"] < c.lid_closed)


# --- scripted expert ------------------------------------------------------------------------------

LID_PHASES = 5  # phases of close_lid


def pod_into_holder(f, state: base.ExpertState, offset: int):
  """The pick and place (seven phases from ``offset``) of the pod into the holder."""
  place = f["holder_floor"] + jnp.array([0.0, 0.0, 1.0]) * f["pod_half"]
  # The holder leaves 3.5 mm around the pod: line up finer and go down slower than for a stack.
  # Grasp 5 mm above the pod's centre so that the pads stay above the holder's rim.
  return base.pick_place(f, state, offset, "pod", place, jnp.zeros(()), f["hinge_pos"][2] + 0.03,
                         jnp.pi / 2, grasp_dz=0.005, place_tol=0.0015, lower_rate=0.006)


def close_lid(f, state: base.ExpertState, o: int, repick: int):
  """Five phases from ``o``: rise above the lid, go behind it, come down and push it past
  vertical (gravity shuts it), back off; then ``o + 5``. Fingers closed make a compact paddle.
  A pod that missed the holder sends the expert to ``repick``; a lid still open, back to ``o``."""
  eef = f["eef_pos"]
  hinge = f["hinge_pos"]
  t = state.phase_steps
  p2h = f["pod_to_holder"]
  in_holder = (jnp.linalg.norm(p2h[:2]) < 0.006) & (p2h[2] < f["pod_half"] + 0.006)
  high = hinge[2] + f["lid_length"] + 0.03
  behind = jnp.stack([hinge[0] + 0.035, hinge[1], high])
  low = hinge[2] + 0.035
  yaw = f["eef_yaw"]
  a0 = base.pose_action(f, jnp.stack([eef[0], eef[1], high]), yaw, base.CLOSE)
  n0 = jnp.where(~in_holder & (t > 2), repick, base.stay_or(eef[2] > high - 0.01, o, o + 1))
  a1 = base.pose_action(f, behind, yaw, base.CLOSE)
  n1 = base.stay_or(jnp.linalg.norm(behind[:2] - eef[:2]) < 0.005, o + 1, o + 2)
  a2 = base.pose_action(f, behind.at[2].set(low), yaw, base.CLOSE)
  n2 = base.stay_or(eef[2] < low + 0.005, o + 2, o + 3)
  a3 = base.pose_action(f, jnp.stack([hinge[0] - 0.05, hinge[1], low]), yaw, base.CLOSE)
  n3 = base.stay_or((f["lid_angle"] < 0.3) | (t > 25), o + 3, o + 4)
  a4 = base.pose_action(f, jnp.stack([eef[0], eef[1], high]), yaw, base.CLOSE)
  n4 = jnp.where((t > 10) & (f["lid_angle"] > 0.2), o, base.stay_or(t > 10, o + 4, o + 5))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4)]


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Pod into the holder, close the lid, idle."""
  f = env_state.info["features"]
  o = base.PICK_PLACE_PHASES
  branches = (pod_into_holder(f, state, 0) + close_lid(f, state, o, 0)
              + [base.idle(f, o + LID_PHASES)])
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
