"""Kitchen: turn the stove on, pot on the stove, bread in the pot, pot to the serving region, stove
off (MimicGen Kitchen, itself after the BUDS kitchen of robosuite-task-zoo).

The stove is a fixed plate; its switch is a knob (a vertical capsule) on a slide beside it, on
when pushed toward +x to the end of its travel, off when pushed back (damping only, so it stays
where it is left). The pot is an open box with a bar handle (a capsule) off its -x wall, grasped
and carried by the handle; the bread is a capsule (a roll). The serving region is a mat drawn on
the table, not collided. The expert's sequence is MimicGen's: switch on, pot onto the stove,
bread into the pot, pot to the serving region, switch off.

Success (sticky), at the end state: the bread in the pot, the pot resting in the serving region,
the stove off; and, at some earlier step, the bread was in the pot while the pot sat on the lit
stove (``state.info['cooked']``, a latch updated every step). MimicGen asks only that the stove
has been on; the latch also rules out skipping the stove. The latch is not in the observation
(it is memory, not state; robosuite's observation has no such flag either). D1 widens the pot's
and the bread's placements and draws any yaw.
"""
from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base

POT_WALLS = ("pot_px", "pot_nx", "pot_py", "pot_ny")


def default_config() -> ml_collections.ConfigDict:
  """Returns the kitchen task's default (D0) config (a fresh ConfigDict)."""
  c = base.gripper_config()
  # Episode horizon in control steps (the expert needs ~250-290, up to ~390 at action noise 0.2).
  c.episode_length = 500
  # Default action-noise std (action units) for scripted-expert demos.
  c.expert_noise_std = 0.0
  c.init_pose = (-0.05, 0.0, 0.15, 0.0)
  # Stove plate: centre (x, y), half side and half height (m).
  c.stove_pos = (0.12, 0.06)
  c.stove_half = (0.05, 0.01)
  # Switch: knob position at "off" (x, y), slide travel toward +x, damping (N s / m); knob
  # capsule radius and half length (m). On beyond switch_on, off below switch_off (m of travel).
  c.switch_pos = (0.13, 0.18)
  c.switch_travel = 0.04
  c.switch_damping = 2.0
  c.knob_size = (0.01, 0.01)
  c.switch_on = 0.03
  c.switch_off = 0.01
  # Pot: interior half side, wall thickness, height, floor half thickness (m); handle: a
  # capsule along the pot's x, radius and half length (m); density (kg / m^3).
  c.pot_inner = 0.04
  c.pot_wall = 0.004
  c.pot_height = 0.045
  c.pot_floor = 0.004
  c.handle_size = (0.007, 0.016)
  c.pot_density = 500.0
  # Bread: capsule radius and half length of its axis (m), density.
  c.bread_size = (0.012, 0.018)
  c.bread_density = 300.0
  # Initial pot / bread centre (m) and yaw (rad) ranges; the handle points along the pot's -x.
  c.pot_x_range = (-0.15, -0.09)
  c.pot_y_range = (0.07, 0.13)
  c.pot_yaw_range = (-0.5, 0.5)
  c.bread_x_range = (-0.15, -0.08)
  c.bread_y_range = (-0.14, -0.06)
  c.bread_yaw_range = (-0.78, 0.78)
  # Serving region: centre (x, y) and half side of the mat (m).
  c.serving_pos = (0.12, -0.12)
  c.serving_half = 0.06
  c.friction = 0.6
  # Success: the pot's centre within serving_xy of the mat's (each axis) and within rest_z of
  # resting on the table; "on the stove": within stove_xy of the plate's centre, resting on it.
  c.serving_xy = 0.05
  c.stove_xy = 0.03
  c.rest_z = 0.01
  return c


def d1_config() -> ml_collections.ConfigDict:
  """Kitchen D1: wider pot and bread placements, any yaw."""
  c = default_config()
  c.pot_x_range = (-0.19, -0.05)
  c.pot_y_range = (0.05, 0.18)
  c.pot_yaw_range = (-3.14159, 3.14159)
  c.bread_x_range = (-0.2, -0.04)
  c.bread_y_range = (-0.2, -0.05)
  c.bread_yaw_range = (-3.14159, 3.14159)
  return c


class Kitchen(base.GripperEnv):
  """Stove on, pot on it, bread in the pot, pot served, stove off."""

  name = "kitchen"
  _obs_keys = ("eef_pos", "eef_yaw_cs", "fingers", "pot_pos", "pot_quat", "handle_rel", "bread_pos",
               "bread_quat", "bread_rel", "bread_to_pot", "pot_to_stove", "pot_to_serving",
               "knob_rel", "switch")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._pot = self._body("pot")
    self._pot_qadr = self._qadr("pot_free")
    self._handle = self._geom("pot_handle")
    self._bread = self._body("bread")
    self._bread_qadr = self._qadr("bread_free")
    self._knob = self._body("knob")
    self._switch_qadr = self._qadr("switch_slide")

  def _handle_z(self) -> float:
    """Height of the handle's centre above the pot's origin (the floor's centre), just under the rim."""
    c = self.config
    return c.pot_height - c.pot_floor - c.handle_size[0] - 0.002

  def _objects_xml(self) -> str:
    c = self.config
    sx, sy = c.stove_pos
    s, sh = c.stove_half
    kx, ky = c.switch_pos
    kr, kh = c.knob_size
    a, t, fh = c.pot_inner, c.pot_wall, c.pot_floor
    outer = a + t
    hz = (c.pot_height - 2 * fh) / 2
    wz = fh + hz
    walls_xml = base.walls_xml(POT_WALLS, (a, a), t, hz, wz,
                               attrs=f'density="{c.pot_density}" rgba="0.5 0.5 0.55 1"')
    hr, hl = c.handle_size
    br, bl = c.bread_size
    pot = base.free_body_xml("pot", (-0.12, 0.1, fh), [
        f'<geom name="pot_floor" type="box" size="{outer} {outer} {fh}" density="{c.pot_density}"'
        ' rgba="0.5 0.5 0.55 1"/>',
        walls_xml,
        f'<geom name="pot_handle" type="capsule" size="{hr} {hl}" pos="{-outer - hl - hr} 0 {self._handle_z()}"'
        f' euler="0 1.5707963 0" density="{c.pot_density}" rgba="0.2 0.2 0.2 1"/>'])
    bread = base.free_body_xml("bread", (-0.12, -0.1, br), [
        f'<geom name="bread" type="capsule" size="{br} {bl}" euler="0 1.5707963 0" density="{c.bread_density}"'
        ' rgba="0.85 0.6 0.3 1"/>'])
    return f"""
    <geom name="stove" type="box" size="{s} {s} {sh}" pos="{sx} {sy} {sh}" rgba="0.15 0.15 0.15 1"/>
    <geom name="burner" type="box" size="{0.6 * s} {0.6 * s} 0.0005" pos="{sx} {sy} {2 * sh}" rgba="0.8 0.2 0.1 1"/>
    <geom name="switch_track" type="box" size="{c.switch_travel / 2 + kr} {kr} 0.002" pos="{kx + c.switch_travel / 2} {ky} 0.002" rgba="0.3 0.3 0.3 1"/>
    <geom name="serving" type="box" size="{c.serving_half} {c.serving_half} 0.0005" pos="{c.serving_pos[0]} {c.serving_pos[1]} 0.0005" rgba="0.3 0.6 0.3 1"/>
    <body name="knob" pos="{kx} {ky} {kh + kr}">
      <joint name="switch_slide" type="slide" axis="1 0 0" range="0 {c.switch_travel}" damping="{c.switch_damping}" armature="0.05"/>
      <geom name="knob" type="capsule" size="{kr} {kh}" mass="0.02" rgba="0.9 0.1 0.1 1"/>
    </body>
    {pot}
    {bread}"""

  def _contacts_xml(self) -> str:
    c = self.config
    return (base.pairs(["pot_floor"], ["table", "stove"], c.friction)
            + base.pairs(["bread"], ["table", "stove", "pot_floor", *POT_WALLS], c.friction)
            + base.finger_pairs(["bread", "pot_handle", "knob"], c))

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    keys = jax.random.split(key, 6)
    pot = jnp.stack([base.uniform(keys[0], c.pot_x_range), base.uniform(keys[1], c.pot_y_range),
                     jnp.asarray(c.pot_floor)])
    bread = jnp.stack([base.uniform(keys[3], c.bread_x_range), base.uniform(keys[4], c.bread_y_range),
                       jnp.asarray(c.bread_size[0])])
    a, b = self._pot_qadr, self._bread_qadr
    qpos = qpos.at[a:a + 3].set(pot).at[a + 3:a + 7].set(
        base.yaw_quat(base.uniform(keys[2], c.pot_yaw_range)))
    qpos = qpos.at[b:b + 3].set(bread).at[b + 3:b + 7].set(
        base.yaw_quat(base.uniform(keys[5], c.bread_yaw_range)))
    return qpos.at[self._switch_qadr].set(0.0)

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = self._robot_features(data)
    pot = data.xpos[self._pot]
    rot = data.xmat[self._pot]
    handle = data.geom_xpos[self._handle]
    bread = data.xpos[self._bread]
    knob = data.xpos[self._knob]
    switch = data.qpos[self._switch_qadr]
    pot_yaw = base.yaw_of(rot)
    floor_top = pot + rot[:, 2] * c.pot_floor
    stove_rest = jnp.array([c.stove_pos[0], c.stove_pos[1], 2 * c.stove_half[1] + c.pot_floor])
    serving_rest = jnp.array([c.serving_pos[0], c.serving_pos[1], c.pot_floor])
    f.update(
        pot_pos=pot,  # (3,) centre of the pot's floor
        pot_quat=data.xquat[self._pot],  # (4,)
        pot_yaw=pot_yaw,  # () the handle points along pot_yaw + pi
        pot_floor_top=floor_top,  # (3,) centre of the floor's top face
        pot_depth=jnp.asarray(c.pot_height - c.pot_floor, jnp.float32),  # () rim above the origin, constant
        pot_inner=jnp.asarray(c.pot_inner, jnp.float32),  # () interior half side, constant
        bread_in_pot_frame=rot.T @ (bread - pot),  # (3,)
        handle_pos=handle,  # (3,)
        handle_rel=handle - f["eef_pos"],  # (3,)
        handle_yaw=pot_yaw,  # () the handle's long axis (grasped across)
        handle_half=jnp.asarray(c.handle_size[0], jnp.float32),  # () radius, constant
        bread_pos=bread,  # (3,)
        bread_quat=data.xquat[self._bread],  # (4,)
        bread_yaw=base.yaw_of(data.xmat[self._bread]),  # () the roll's axis
        bread_rel=bread - f["eef_pos"],  # (3,)
        bread_half=jnp.asarray(c.bread_size[0], jnp.float32),  # () radius, constant
        bread_to_pot=bread - floor_top,  # (3,)
        stove_rest=stove_rest,  # (3,) the pot's centre resting on the stove, constant
        serving_rest=serving_rest,  # (3,) the pot's centre resting on the mat's centre, constant
        pot_to_stove=pot - stove_rest,  # (3,)
        pot_to_serving=pot - serving_rest,  # (3,)
        knob_pos=knob,  # (3,)
        knob_rel=knob - f["eef_pos"],  # (3,)
        switch=switch,  # () metres of travel, 0 off
        switch_travel=jnp.asarray(c.switch_travel, jnp.float32),  # () constant
        stove_on=switch > c.switch_on,  # () bool
        stove_off=switch < c.switch_off,  # () bool
    )
    return f

  def _bread_in_pot(self, f: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = f["bread_in_pot_frame"]
    return ((jnp.abs(d[0]) < c.pot_inner) & (jnp.abs(d[1]) < c.pot_inner) & (d[2] > 0.0)
            & (d[2] < c.pot_height - c.pot_floor))

  def _cooking(self, f: Mapping[str, jax.Array]) -> jax.Array:
    """Scalar bool: the bread is in the pot, the pot on the stove, the stove on."""
    c = self.config
    d = f["pot_to_stove"]
    on_stove = jnp.all(jnp.abs(d[:2]) < c.stove_xy) & (jnp.abs(d[2]) < c.rest_z)
    return self._bread_in_pot(f) & on_stove & f["stove_on"]

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    """The end-state part of success (the cooking latch is applied in reset and step)."""
    c = self.config
    d = features["pot_to_serving"]
    served = jnp.all(jnp.abs(d[:2]) < c.serving_xy) & (jnp.abs(d[2]) < c.rest_z)
    return self._bread_in_pot(features) & served & features["stove_off"]

  def _init_info(self, data: mjx.Data, info: dict[str, Any]) -> dict[str, Any]:
    info["cooked"] = self._cooking(info["features"])  # () bool latch, see the module docstring
    return info

  def reset(self, rng: jax.Array) -> State:
    """Samples an initial state; see GripperEnv.reset (``info['cooked']``: () bool)."""
    state = super().reset(rng)
    success = (self._success(state.pipeline_state, state.info["features"])
               & state.info["cooked"]).astype(jnp.float32)
    return state.replace(reward=success, metrics=dict(state.metrics, success=success))

  def step(self, state: State, action: jax.Array) -> State:
    """GripperEnv.step, then the cooking latch: ``success`` needs ``info['cooked']`` as well."""
    nxt = super().step(state, action)
    f = nxt.info["features"]
    cooked = state.info["cooked"] | self._cooking(f)
    now = (self._success(nxt.pipeline_state, f) & cooked).astype(jnp.float32)
    success = jnp.maximum(state.metrics["success"], now)
    return nxt.replace(reward=success, metrics=dict(nxt.metrics, success=success),
                       info=dict(nxt.info, cooked=cooked))


# --- scripted expert ------------------------------------------------------------------------------

EXPERT_HOVER = 0.09  # grip height of the closed-finger paddle travelling to the switch (m)
SWITCH_PHASES = 4  # phases of _push_switch


def _push_switch(f, state: base.ExpertState, o: int, turn_on: bool):
  """Four phases from ``o``: above the knob's -x (on) or +x (off) side with the fingers shut,
  down, push the knob to the end of its slide, back off and up; then ``o + 4``, or ``o`` again
  if the switch did not stay on (off)."""
  eef = f["eef_pos"]
  knob = f["knob_pos"]
  q = f["switch"]
  t = state.phase_steps
  side = -1.0 if turn_on else 1.0
  yaw = f["eef_yaw"] - base.wrap_period(f["eef_yaw"], jnp.pi / 2)  # nearest quarter turn
  pre = knob + jnp.array([side * 0.035, 0.0, 0.0])
  xy_err = jnp.linalg.norm(pre[:2] - eef[:2])
  travel_z = jnp.where(xy_err > 0.01, jnp.maximum(EXPERT_HOVER, eef[2]), EXPERT_HOVER)
  a0 = base.pose_action(f, pre.at[2].set(travel_z), yaw, base.CLOSE)
  n0 = base.stay_or((xy_err < 0.005) & jnp.all(f["fingers"] < 0.01), o, o + 1)
  a1 = base.pose_action(f, pre, yaw, base.CLOSE)
  n1 = jnp.where(xy_err > 0.01, o,
                 base.stay_or((jnp.abs(eef[2] - knob[2]) < 0.004) | (t > 25), o + 1, o + 2))
  if turn_on:
    remaining, done, ok = f["switch_travel"] - q, q > f["switch_travel"] - 0.004, f["stove_on"]
  else:
    remaining, done, ok = q, q < 0.004, f["stove_off"]
  push = jnp.stack([eef[0] - side * (remaining + 0.01), knob[1], knob[2]])
  a2 = base.pose_action(f, push, yaw, base.CLOSE)
  n2 = base.stay_or(done | (t > 30), o + 2, o + 3)
  back = jnp.stack([eef[0] + side * 0.03, eef[1], jnp.where(t > 3, EXPERT_HOVER, eef[2])])
  a3 = base.pose_action(f, back, yaw, base.CLOSE)
  n3 = base.stay_or(t > 8, o + 3, jnp.where(ok, o + 4, o))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3)]


def _pot_to(f, state: base.ExpertState, o: int, pot_goal: jax.Array):
  """Pick and place (seven phases from ``o``) of the pot by its handle, until the pot's centre is
  at ``pot_goal``: the handle's goal is the pot's plus the handle's current offset."""
  place = pot_goal + (f["handle_pos"] - f["pot_pos"])
  # The pot's bottom clears the stove by 3 cm while carried.
  carry_z = f["stove_rest"][2] + (f["handle_pos"][2] - f["pot_pos"][2]) + 0.03
  return base.pick_place(f, state, o, "handle", place, None, carry_z, jnp.pi, place_tol=0.005)


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """MimicGen's sequence: switch on, pot onto the stove, bread into the pot, pot to the serving
  region, switch off, idle."""
  f = env_state.info["features"]
  branches = _push_switch(f, state, 0, turn_on=True)
  o = SWITCH_PHASES
  branches += _pot_to(f, state, o, f["stove_rest"])
  o += base.PICK_PLACE_PHASES
  bread_place = f["pot_floor_top"] + jnp.array([0.0, 0.0, 1.0]) * f["bread_half"]
  # Carry height from the stove, not the pot's rim: a roll wedged in the pot lifts the pot with it,
  # and a target that follows the rim would then climb to the ceiling. The roll may roll on the
  # pot's floor after the release: anywhere on it counts as placed.
  carry_z = f["stove_rest"][2] + f["pot_depth"] + f["bread_half"] + 0.03
  branches += base.pick_place(f, state, o, "bread", bread_place, None, carry_z, jnp.pi,
                              placed_xy=f["pot_inner"])
  o += base.PICK_PLACE_PHASES
  branches += _pot_to(f, state, o, f["serving_rest"])
  o += base.PICK_PLACE_PHASES
  branches += _push_switch(f, state, o, turn_on=False) + [base.idle(f, o + SWITCH_PHASES)]
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
