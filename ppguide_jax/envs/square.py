"""Square: put a square nut with a handle over a square peg (robosuite NutAssemblySquare).

The nut is four wall boxes around a 45.5 mm hole plus a handle box along the nut's +x axis; the
peg is a fixed 32 mm box, so the nut must be centred within +-6.75 mm to go down. The typical
failure is the nut stuck on top of the peg after a misaligned descent. The nut touches the table
through ten small spheres (the ring's corners and the handle's tip) instead of box faces: one
contact each instead of four.
"""
from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base


def default_config() -> ml_collections.ConfigDict:
  """Returns the square task's default config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (robomimic: 400; the expert needs ~60-80, ~180 at noise 0.3).
  c.episode_length = 300
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.05, 0.0, 0.15, 0.0)
  # Peg: centre (x, y) on the table, half side and height (m). robosuite: 32 mm box.
  c.peg_pos = (0.15, 0.10)
  c.peg_half = 0.016
  c.peg_height = 0.10
  # Nut: side of the square hole (robosuite: 45.5 mm), wall thickness, height; handle size.
  c.hole = 0.0455
  c.wall = 0.012
  c.nut_height = 0.02
  c.handle_length = 0.06
  c.handle_width = 0.02
  c.nut_density = 1000.0
  # Initial nut pose: uniform ranges of the centre (m) and yaw (rad); robosuite draws any yaw.
  c.nut_x_range = (-0.13, -0.09)
  c.nut_y_range = (0.05, 0.17)
  c.nut_yaw_range = (-3.14159, 3.14159)
  # Friction of the nut on the peg and on the table.
  c.peg_friction = 0.3
  c.table_friction = 0.5
  # Success: nut centre within this xy distance of the peg axis (each axis) and within
  # success_height of resting on the table (i.e. slid down the peg).
  c.success_xy = 0.012
  c.success_height = 0.02
  # Grasp model: "friction" (finger contacts only) or "weld" (an equality constraint is switched
  # on while the closed fingers hold the handle; more robust at high action noise).
  c.grasp = "friction"
  return c


def bimodal_config() -> ml_collections.ConfigDict:
  """square_bimodal: the square task whose scripted expert has two strategies, drawn per episode.

  Mode A is square's expert. Mode B (probability ``expert_mode_b_prob``) carries the nut without
  turning it to the peg's quarter turn, puts the hole ``expert_mode_b_offset`` m off the peg's axis
  (in a direction drawn at reset) and does not retry when the nut sticks on the peg's top: it lets
  go. The mode and the offset direction live in the state's info (``expert_mode``: +1 A, -1 B; also
  ``metrics['expert_mode']``) and are not observed. ``expert_mode_b_prob = 0`` gives mode-A demos
  only (the ceiling's demonstrations); the physics is square's either way.
  """
  c = default_config()
  # Mode B's aim off the axis (m): the aligned hole clears the peg by 6.75 mm a side, an unturned
  # one by less. Measured at demonstration noise 0.1 (200 episodes, 2026-12-21): mode A 107/107,
  # mode B 61/93 at 5 mm, 44/93 at 6.5 mm, 86/93 with no offset (turning alone rarely matters).
  c.expert_mode_b_offset = 0.0065
  # 0.68 makes the successful episodes about half mode A, half mode B (0.32 x 1.0 = 0.68 x 0.47).
  c.expert_mode_b_prob = 0.68
  return c


class Square(base.GripperEnv):
  """The square nut-on-peg task."""

  name = "square"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "nut_pos", "nut_quat", "handle_rel",
               "nut_to_peg")

  def __init__(self, config: ml_collections.ConfigDict):
    if config.grasp not in ("friction", "weld"):
      raise ValueError(f"config.grasp must be 'friction' or 'weld', got {config.grasp!r}")
    super().__init__(config)
    self._nut = self._body("nut")
    self._gripper = self._body("gripper")
    self._handle = self._geom("handle")
    self._nut_qadr = self._qadr("nut_free")

  def _objects_xml(self) -> str:
    c = self.config
    h = c.hole / 2
    t = c.wall
    hz = c.nut_height / 2
    px, py = c.peg_pos
    hl = c.handle_length / 2
    hw = c.handle_width / 2
    r = 0.004  # radius of the table-contact spheres
    outer = h + t
    # Feet at the eight corners of the ring and the two ends of the handle tip, so that the
    # nut rests on the table whichever way it lands.
    spots = [(sx * (outer - r), sy * (outer - r), sz * (hz - r))
             for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    spots += [(outer + 2 * hl - r, 0.0, sz * (hz - r)) for sz in (1, -1)]
    feet = "".join(f'<geom name="nut_foot{i}" type="sphere" size="{r}" pos="{x} {y} {z}" density="0"/>'
                   for i, (x, y, z) in enumerate(spots))
    nut = base.free_body_xml("nut", (0, 0, hz), [
        f'<geom name="nut_wall_px" type="box" size="{t / 2} {outer} {hz}" pos="{h + t / 2} 0 0"'
        f' density="{c.nut_density}" rgba="0.6 0.4 0.2 1"/>',
        f'<geom name="nut_wall_nx" type="box" size="{t / 2} {outer} {hz}" pos="{-h - t / 2} 0 0"'
        f' density="{c.nut_density}" rgba="0.6 0.4 0.2 1"/>',
        f'<geom name="nut_wall_py" type="box" size="{h} {t / 2} {hz}" pos="0 {h + t / 2} 0"'
        f' density="{c.nut_density}" rgba="0.6 0.4 0.2 1"/>',
        f'<geom name="nut_wall_ny" type="box" size="{h} {t / 2} {hz}" pos="0 {-h - t / 2} 0"'
        f' density="{c.nut_density}" rgba="0.6 0.4 0.2 1"/>',
        f'<geom name="handle" type="box" size="{hl} {hw} {hz}" pos="{outer + hl} 0 0"'
        f' density="{c.nut_density}" rgba="0.7 0.5 0.2 1"/>',
        feet])
    return f"""
    <geom name="peg" type="box" size="{c.peg_half} {c.peg_half} {c.peg_height / 2}"
          pos="{px} {py} {c.peg_height / 2}" rgba="0.4 0.4 0.45 1"/>
    {nut}"""

  def _contacts_xml(self) -> str:
    c = self.config
    walls = ["nut_wall_px", "nut_wall_nx", "nut_wall_py", "nut_wall_ny"]
    feet = [f"nut_foot{i}" for i in range(10)]
    return (base.pairs(walls, ["peg"], c.peg_friction)
            + base.pairs(feet, ["table"], c.table_friction)
            + base.finger_pairs(["handle"], c))

  def _equality_xml(self) -> str:
    if self.config.grasp != "weld":
      return ""
    # The relative pose (eq_data) is set per episode at the moment of the grasp.
    return '<weld name="grasp" body1="gripper" body2="nut" active="false" solref="0.01 1"/>'

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_x, key_y, key_yaw = jax.random.split(key, 3)
    x = base.uniform(key_x, c.nut_x_range)
    y = base.uniform(key_y, c.nut_y_range)
    yaw = base.uniform(key_yaw, c.nut_yaw_range)
    pos = jnp.stack([x, y, jnp.asarray(c.nut_height / 2)])
    a = self._nut_qadr
    return qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(base.yaw_quat(yaw))

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    nut_pos = data.xpos[self._nut]
    handle_pos = data.geom_xpos[self._handle]
    peg_top = jnp.array([c.peg_pos[0], c.peg_pos[1], c.peg_height])
    f.update(
        nut_pos=nut_pos,  # (3,) centre of the hole
        nut_quat=data.xquat[self._nut],  # (4,) w, x, y, z
        nut_yaw=base.yaw_of(data.xmat[self._nut]),  # () the handle points along this yaw
        nut_up=data.xmat[self._nut][2, 2],  # () cos of the nut's tilt
        handle_pos=handle_pos,  # (3,) handle centre
        handle_rel=handle_pos - f["eef_pos"],  # (3,)
        nut_to_peg=nut_pos - peg_top,  # (3,)
        peg_top=peg_top,  # (3,) constant
        nut_rest_z=jnp.asarray(c.nut_height / 2, jnp.float32),  # () nut height resting on the table
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["nut_to_peg"]
    on_peg = jnp.all(jnp.abs(d[:2]) < c.success_xy)
    down = features["nut_pos"][2] < c.nut_height / 2 + c.success_height
    return on_peg & down

  # --- weld grasp ---------------------------------------------------------------------------------

  def _init_info(self, data: mjx.Data, info: dict[str, Any]) -> dict[str, Any]:
    if self.config.grasp == "weld":
      info["eq_data"] = jnp.asarray(self.mjx_model.eq_data, jnp.float32)  # (1, mjNEQDATA)
    return info

  def _post_control(self, data, info, grip, finger_target, model):
    if self.config.grasp != "weld":
      return data, info, model
    c = self.config
    f = info["features"]
    yaw = f["eef_yaw"]
    rel = f["handle_rel"]
    # Handle centre in the gripper frame: between the pads, and the pads squeezing it.
    local_x = jnp.cos(yaw) * rel[0] + jnp.sin(yaw) * rel[1]
    local_y = -jnp.sin(yaw) * rel[0] + jnp.cos(yaw) * rel[1]
    hw = c.handle_width / 2
    between = ((jnp.abs(local_x) < c.handle_length / 2) & (jnp.abs(local_y) < 0.006)
               & (jnp.abs(rel[2]) < 0.02))
    squeezing = jnp.all(jnp.abs(f["fingers"] - hw) < 0.004) & (finger_target < hw - 0.002)
    active = data.eq_active[0]
    grab = (grip > 0) & between & squeezing & ~active
    release = grip <= 0
    # Relative pose at the grab: the nut origin in the gripper frame, and q_grip^-1 * q_nut.
    g = self._gripper
    anchor = data.xmat[g].T @ (data.xpos[self._nut] - data.xpos[g])
    relquat = _quat_mul(_quat_inv(data.xquat[g]), data.xquat[self._nut])
    # Layout of a weld's eq_data: anchor on body2 (3), anchor on body1 (3), relative quat (4),
    # torque scale (1); any further entries are kept from the model.
    new_eq = info["eq_data"].at[0, :11].set(jnp.concatenate([jnp.zeros(3), anchor, relquat, jnp.ones(1)]))
    eq_data = jnp.where(grab, new_eq, info["eq_data"])
    active = (active | grab) & ~release
    data = data.replace(eq_active=data.eq_active.at[0].set(active))
    info["eq_data"] = eq_data
    return data, info, model.replace(eq_data=eq_data)


class SquareBimodal(Square):
  """square with a second expert strategy (``bimodal_config``); the env itself is square's."""

  name = "square_bimodal"

  def reset(self, rng: jax.Array) -> State:
    state = super().reset(rng)
    key_mode, key_dir = jax.random.split(jax.random.fold_in(rng, 0x6D6F6465))
    mode = jnp.where(jax.random.bernoulli(key_mode, self.config.expert_mode_b_prob), -1.0, 1.0)
    angle = jax.random.uniform(key_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    offset = self.config.expert_mode_b_offset * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    info = dict(state.info, expert_mode=mode, expert_offset=offset.astype(jnp.float32))
    return state.replace(info=info, metrics=dict(state.metrics, expert_mode=mode))


def _quat_inv(q: jax.Array) -> jax.Array:
  return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return jnp.array([
      w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
  ])


# --- scripted expert ------------------------------------------------------------------------------

EXPERT_HOVER = 0.07  # grip height above the table while lining up on the handle (m)
EXPERT_CLEAR = 0.07  # grip height above the peg's top while carrying: the nut's bottom clears it (m)


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Grasp the handle across, lift, carry the hole over the peg (turned to a quarter turn), lower
  it down the peg, release; a lost handle or a nut stuck on the peg's top starts over."""
  f = env_state.info["features"]
  eef = f["eef_pos"]
  handle = f["handle_pos"]
  nut = f["nut_pos"]
  peg = f["peg_top"]
  t = state.phase_steps
  carry_z = peg[2] + EXPERT_CLEAR
  # Grasp yaw: the fingers close across the handle, i.e. along the nut's y axis.
  grasp_yaw = base.nearest_parallel_yaw(f["nut_yaw"], f["eef_yaw"], jnp.pi)
  # Carry yaw: turn the nut to the nearest multiple of 90 degrees, the peg's symmetry. The
  # square_bimodal expert's mode B keeps the yaw it has, aims off the axis and never retries.
  # (square's own expert traces the same program as before: the mode is a Python-level branch.)
  bimodal = "expert_mode" in env_state.info
  mode_b = env_state.info["expert_mode"] < 0 if bimodal else None
  align_err = f["nut_yaw"] - (jnp.pi / 2) * jnp.round(f["nut_yaw"] / (jnp.pi / 2))
  if bimodal:
    align_err = jnp.where(mode_b, 0.0, align_err)
  carry_yaw = f["eef_yaw"] - align_err
  grasp_z = jnp.maximum(handle[2] + 0.002, 0.01)
  hover_z = jnp.maximum(EXPERT_HOVER, handle[2] + 0.05)
  xy_err_handle = jnp.linalg.norm(handle[:2] - eef[:2])
  # Moving the grip point by (peg - nut) puts the hole over the peg whatever the grasp offset.
  aim = peg[:2] + jnp.where(mode_b, env_state.info["expert_offset"], 0.0) if bimodal else peg[:2]
  over_peg = eef + jnp.concatenate([aim - nut[:2], jnp.zeros(1)])
  xy_err_peg = jnp.linalg.norm(aim - nut[:2])
  # The handle has left the fingers (dropped, or knocked away): start again from the approach.
  lost = (jnp.abs(f["handle_rel"][2]) > 0.025) | (jnp.linalg.norm(f["handle_rel"][:2]) > 0.045)

  approach_z = jnp.where(xy_err_handle > 0.02, jnp.maximum(hover_z, eef[2]), hover_z)
  approach = jnp.stack([handle[0], handle[1], approach_z])
  a0 = base.pose_action(f, approach, grasp_yaw, base.OPEN)
  n0 = base.stay_or((xy_err_handle < 0.004) & (jnp.abs(base.wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05)
                    & (jnp.abs(eef[2] - hover_z) < 0.02), 0, 1)

  descend = jnp.stack([handle[0], handle[1], grasp_z])
  a1 = base.pose_action(f, descend, grasp_yaw, base.OPEN)
  n1 = jnp.where(xy_err_handle > 0.01, 0,
                 base.stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), 1, 2))

  a2 = base.pose_action(f, descend, grasp_yaw, base.CLOSE)
  n2 = base.stay_or(t >= 5, 2, 3)

  lift = jnp.stack([eef[0], eef[1], carry_z])
  a3 = base.pose_action(f, lift, carry_yaw, base.CLOSE)
  n3 = jnp.where(lost & (t > 3), 0, base.stay_or(eef[2] > carry_z - 0.015, 3, 4))

  carry = over_peg.at[2].set(carry_z)
  a4 = base.pose_action(f, carry, carry_yaw, base.CLOSE)
  n4 = jnp.where(lost, 0, base.stay_or((xy_err_peg < 0.003) & (jnp.abs(align_err) < 0.05) & (t > 2), 4, 5))

  insert = over_peg.at[2].set(eef[2] - 0.01)
  a5 = base.pose_action(f, insert, carry_yaw, base.CLOSE)
  # Stuck on the peg's top (misaligned): lift and line up again.
  n5 = jnp.where(nut[2] < f["nut_rest_z"] + 0.01, 6,
                 jnp.where(lost, 0, base.stay_or(t > 30, 5, jnp.where(mode_b, 6, 3) if bimodal else 3)))

  a6 = base.pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 4, carry_z, eef[2])]),
                        f["eef_yaw"], base.OPEN)
  n6 = jnp.asarray(6)

  branches = [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4), (a5, n5), (a6, n6)]
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
