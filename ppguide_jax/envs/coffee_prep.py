"""Coffee Prep: put the mug on the machine's tray, lift the lid, insert the pod, close the lid
(after MimicGen CoffeePreparation, whose pod also starts in a drawer; here it is on the table).

The lid starts closed and overhangs the holder's front by a lip: it is opened by pushing the lip
up with the fingers. Four subtasks, the longest expert of the suite. D1 widens the placements.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State
from mujoco import mjx

from ppguide_jax.envs import base, coffee


def default_config() -> ml_collections.ConfigDict:
  """Returns the coffee_prep task's default (D0) config (a fresh ConfigDict)."""
  c = coffee.default_config()
  # Episode horizon in control steps (the expert needs ~200-250).
  c.episode_length = 500
  c.lid_init = 0.0
  c.lid_lip = 0.025
  c.pod_x_range = (-0.16, -0.08)
  c.pod_y_range = (0.03, 0.14)
  # Mug half sizes (m): width, height; initial centre and yaw ranges.
  c.mug_half = (0.022, 0.03)
  c.mug_density = 400.0
  c.mug_x_range = (-0.16, -0.06)
  c.mug_y_range = (-0.17, -0.07)
  c.mug_yaw_range = (-0.78, 0.78)
  # Tray: centre offset from the machine (m), half side, half thickness.
  c.tray_offset = (0.0, -0.13)
  c.tray_half = (0.035, 0.003)
  # Success: the mug's centre within mug_success_xy (m) of the tray's, standing on it.
  c.mug_success_xy = 0.02
  return c


def d1_config() -> ml_collections.ConfigDict:
  """Coffee Prep D1: wider pod and mug placements, any yaw."""
  c = default_config()
  c.pod_x_range = (-0.2, -0.06)
  c.pod_y_range = (0.02, 0.17)
  c.pod_yaw_range = (-3.14159, 3.14159)
  c.mug_x_range = (-0.2, -0.04)
  c.mug_y_range = (-0.2, -0.06)
  c.mug_yaw_range = (-3.14159, 3.14159)
  return c


class CoffeePrep(coffee.Coffee):
  """Mug to the tray, lid open, pod in, lid closed."""

  name = "coffee_prep"
  _obs_keys = coffee.Coffee._obs_keys + ("mug_pos", "mug_quat", "mug_rel", "mug_to_tray")

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__(config)
    self._mug = self._body("mug")
    self._mug_qadr = self._qadr("mug_free")
    self._tray = self._geom("tray")

  def _objects_xml(self) -> str:
    c = self.config
    mh = c.mug_half[1]
    ts, tz = c.tray_half
    ox, oy = c.tray_offset
    # The tray is a child of the machine, so it moves with it in the D2-style placements.
    machine = super()._objects_xml().replace(
        '<body name="lid"',
        f'<geom name="tray" type="box" size="{ts} {ts} {tz}" pos="{ox} {oy} {tz}" rgba="0.3 0.3 0.3 1"/>\n'
        '      <body name="lid"', 1)
    return machine + f"\n    {base.mug_xml((-0.1, -0.12, mh), c.mug_half, c.mug_density)}"

  def _contacts_xml(self) -> str:
    c = self.config
    return (super()._contacts_xml() + base.pairs(["mug"], ["table", "tray", "pod"], c.friction)
            + base.finger_pairs(["mug"], c))

  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    c = self.config
    key_pod, key_x, key_y, key_yaw = jax.random.split(key, 4)
    qpos = super()._reset_objects(key_pod, qpos)
    pos = jnp.stack([base.uniform(key_x, c.mug_x_range), base.uniform(key_y, c.mug_y_range),
                     jnp.asarray(c.mug_half[1])])
    yaw = base.uniform(key_yaw, c.mug_yaw_range)
    a = self._mug_qadr
    return qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(base.yaw_quat(yaw))

  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    c = self.config
    f = super()._features(data)
    pos = data.xpos[self._mug]
    tray_top = data.geom_xpos[self._tray] + jnp.array([0.0, 0.0, c.tray_half[1]])
    f.update(
        mug_pos=pos,  # (3,)
        mug_quat=data.xquat[self._mug],  # (4,)
        mug_yaw=base.yaw_of(data.xmat[self._mug]),  # ()
        mug_up=data.xmat[self._mug][2, 2],  # () cos of the mug's tilt
        mug_rel=pos - f["eef_pos"],  # (3,)
        mug_half=jnp.asarray(c.mug_half[1], jnp.float32),  # () half height, constant
        mug_to_tray=pos - tray_top,  # (3,)
        tray_top=tray_top,  # (3,) centre of the tray's top face
        lid_reach=jnp.asarray(2 * self._geometry()[3] - 0.012, jnp.float32),  # () hinge to lip
    )
    return f

  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    c = self.config
    d = features["mug_to_tray"]
    mug_ok = ((jnp.linalg.norm(d[:2]) < c.mug_success_xy) & (jnp.abs(d[2] - c.mug_half[1]) < 0.01)
              & (features["mug_up"] > 0.95))
    return mug_ok & super()._success(data, features)


# --- scripted expert ------------------------------------------------------------------------------

OPEN_LID_PHASES = 4  # phases of _open_lid


def _open_lid(f, state: base.ExpertState, o: int):
  """Four phases from ``o``: come down in front of the lid's lip, slide the closed fingers under
  it, push it up along its arc (tracking the measured angle) until past vertical, back off."""
  eef = f["eef_pos"]
  hinge = f["hinge_pos"]
  t = state.phase_steps
  yaw = f["eef_yaw"]
  r = f["lid_reach"]
  under_z = hinge[2] - 0.034  # finger tops 4 mm below the closed lid
  front = jnp.stack([hinge[0] - f["lid_length"] - 0.025, hinge[1], under_z])
  xy_err = jnp.linalg.norm(front[:2] - eef[:2])
  front_z = jnp.where(xy_err > 0.02, jnp.maximum(under_z, eef[2]), under_z)
  a0 = base.pose_action(f, front.at[2].set(front_z), yaw, base.CLOSE)
  n0 = base.stay_or((xy_err < 0.005) & (jnp.abs(eef[2] - under_z) < 0.005), o, o + 1)
  under = jnp.stack([hinge[0] - r, hinge[1], under_z])
  a1 = base.pose_action(f, under, yaw, base.CLOSE)
  n1 = base.stay_or(jnp.abs(eef[0] - under[0]) < 0.004, o + 1, o + 2)
  # Aim the finger tops a little ahead of the lid's current angle on its arc.
  phi = jnp.clip(f["lid_angle"] + 0.3, 0.0, 1.9)
  arc = hinge + jnp.stack([-r * jnp.cos(phi), 0.0, r * jnp.sin(phi) - 0.03])
  a2 = base.pose_action(f, arc, yaw, base.CLOSE)
  n2 = jnp.where(t > 40, o, base.stay_or(f["lid_angle"] > 1.65, o + 2, o + 3))
  a3 = base.pose_action(f, jnp.stack([eef[0] - 0.06, eef[1], eef[2] + 0.02]), yaw, base.CLOSE)
  n3 = base.stay_or(t > 5, o + 3, o + 4)
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3)]


def _expert_step(state: base.ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Mug onto the tray, open the lid, pod into the holder, close the lid (a missed pod is picked
  again), idle."""
  f = env_state.info["features"]
  tray = f["tray_top"]
  mug_place = tray + jnp.array([0.0, 0.0, 1.0]) * f["mug_half"]
  branches = base.pick_place(f, state, 0, "mug", mug_place, None, tray[2] + 2 * f["mug_half"] + 0.03,
                             jnp.pi / 2)
  o = base.PICK_PLACE_PHASES
  branches += _open_lid(f, state, o)
  o_pod = o + OPEN_LID_PHASES
  branches += coffee.pod_into_holder(f, state, o_pod)
  o_lid = o_pod + base.PICK_PLACE_PHASES
  branches += coffee.close_lid(f, state, o_lid, o_pod) + [base.idle(f, o_lid + coffee.LID_PHASES)]
  return base.step_phases(state, branches, key, noise_std)


EXPERT = base.Expert(init=base.init_expert, step=_expert_step)
