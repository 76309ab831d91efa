"""Shared machinery of the MJX tasks: the floating parallel-jaw gripper and the env base class.

Every task is a table (the plane z = 0), the gripper above it, and a few objects made of boxes,
capsules and spheres (MJX's JAX backend has no box-cylinder collision). Contacts are explicit
``<pair>`` elements: every geom has contype = conaffinity = 0, so MJX allocates constraint rows
only for the pairs a task lists, which is what keeps a step cheap under ``vmap``.

The robot. A floating gripper whose body frame is the grip point (the centre of the finger
pads): slides on x, y, z and a hinge on yaw, each driven by a force-capped position servo, and
two finger slides with their own servos. Gravity is compensated on the robot, as a real arm's
controller would. An action is ``(dx, dy, dz, dyaw, grip)`` in [-1, 1]: the first four move the
pose target by ``action * scale`` (metres, radians) per control step, ``grip`` = -1 opens and +1
closes. The pose target is kept within ``target_lead`` of the measured pose, so a blocked
gripper does not wind up; the finger target moves at most ``finger_rate`` per control step,
because a finger servo that jumps tunnels through thin handles and ejects the object.

Physics (found on the square prototype): 5 ms steps, 10 per 20 Hz control step; Newton solver
with 10 iterations and 4 line-search iterations; pyramidal cones; implicitfast. 10 ms x 5
flipped the nut; CG and elliptic cones failed or were 3x slower.

The scripted experts (one per task file, ``EXPERT``; ``envs.get_expert`` finds them) are pure-JAX,
vmappable state machines over the env's named features: they read ``env_state.info['features']``
(object poses, relative positions, constants), never body ids, so one expert serves any config
override of its task. Each phase computes a pose target; the action is a proportional step toward
it, clipped to [-1, 1], plus Gaussian action noise (std in action units) and clipped again, as the
paper's noisy demonstrators. The phase-machine primitives they share are at the end of this file.

    expert = get_expert("square")
    expert_state = expert.init(env_state)
    expert_state, action = expert.step(expert_state, env_state, key, noise_std)
"""
from __future__ import annotations

import abc
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

# qpos / qvel layout of the robot: it is always the first body, so these indices are fixed.
GRIPPER_QPOS = slice(0, 4)  # x, y, z, yaw
FINGER_QPOS = slice(4, 6)  # left, right finger opening (metres from the centre line)

FINGER_HALF = (0.01, 0.006, 0.019)  # finger box half sizes (x along the pad, y thickness, z)
FINGER_Z = 0.011  # finger box centre above the grip point: the pad spans [-8 mm, +30 mm]
FINGER_GEOMS = ("finger_l", "finger_r")


def gripper_config() -> ml_collections.ConfigDict:
  """Returns the robot and physics fields that every task shares (a fresh ConfigDict)."""
  c = ml_collections.ConfigDict()
  # Timing: control at 1 / ctrl_dt, physics at 1 / sim_dt.
  c.ctrl_dt = 0.05
  c.sim_dt = 0.005
  # Newton solver sizes; line search is the main cost under vmap.
  c.solver_iterations = 10
  c.ls_iterations = 4
  # Action scale: metres (x, y, z) and radians (yaw) of target motion per control step at |a| = 1.
  c.pos_scale = 0.015
  c.yaw_scale = 0.15
  # The pose target stays within this distance (m, rad) of the measured pose (anti wind-up).
  c.target_lead = 0.02
  c.yaw_lead = 0.3
  # Servos: stiffness (N/m, N m/rad), damping and force caps. ~30 N on the arm and 20 N a finger.
  c.arm_kp = 2000.0
  c.arm_kv = 80.0
  c.arm_force = 30.0
  c.yaw_kp = 10.0
  c.yaw_kv = 0.45
  c.yaw_torque = 2.0
  c.finger_kp = 1000.0
  c.finger_kv = 20.0
  c.finger_force = 20.0
  # Finger targets: fully open and fully closed opening per finger (m); closed is below the joint
  # limit (0) so that a closed grasp squeezes with ~finger_kp * (width / 2 + 0.01) N.
  c.finger_open = 0.045
  c.finger_closed = -0.01
  # Largest change of the finger target per control step (m); see the module docstring.
  c.finger_rate = 0.01
  # Friction of the finger pads: sliding coefficient and torsional (m), see finger_pairs.
  c.finger_friction = 1.0
  c.finger_torsion = 0.02
  # Grasp contact softness (MuJoCo solref, solimp); see finger_pairs.
  c.finger_solref = (0.02, 1.0)
  c.finger_solimp = (0.99, 0.999, 0.001)
  # Initial gripper pose (x, y, z, yaw) and the half-width of its uniform noise (m, rad).
  c.init_pose = (0.0, 0.0, 0.15, 0.0)
  c.init_pos_noise = 0.01
  c.init_yaw_noise = 0.05
  # Workspace: lowest grip point (m; the pads reach 8 mm below it) and slide ranges.
  c.z_min = 0.009
  c.z_max = 0.4
  return c


def gripper_xml(c: ml_collections.ConfigDict) -> str:
  """MJCF worldbody fragment of the robot; its joints come first in qpos (see GRIPPER_QPOS)."""
  fx, fy, fz = FINGER_HALF
  return f"""
    <body name="gripper" gravcomp="1">
      <joint name="grip_x" type="slide" axis="1 0 0"/>
      <joint name="grip_y" type="slide" axis="0 1 0"/>
      <joint name="grip_z" type="slide" axis="0 0 1" range="{c.z_min} {c.z_max}"/>
      <joint name="grip_yaw" type="hinge" axis="0 0 1" armature="0.005" limited="false"/>
      <geom name="palm" type="box" size="0.012 0.055 0.01" pos="0 0 0.04" mass="0.8" rgba="0.3 0.3 0.35 1"/>
      <site name="grip" pos="0 0 0" size="0.004" rgba="1 0 0 1"/>
      <body name="finger_l_body" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {c.finger_open}" armature="0.01"/>
        <geom name="finger_l" type="box" size="{fx} {fy} {fz}" pos="0 {fy} {FINGER_Z}" mass="0.1"
              rgba="0.8 0.8 0.8 1"/>
      </body>
      <body name="finger_r_body" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {c.finger_open}" armature="0.01"/>
        <geom name="finger_r" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} {FINGER_Z}" mass="0.1"
              rgba="0.8 0.8 0.8 1"/>
      </body>
    </body>"""


def gripper_actuator_xml(c: ml_collections.ConfigDict) -> str:
  """MJCF actuator fragment: ctrl = (x, y, z, yaw, finger_l, finger_r) position targets."""
  arm = f'kp="{c.arm_kp}" kv="{c.arm_kv}" forcerange="{-c.arm_force} {c.arm_force}"'
  finger = (f'kp="{c.finger_kp}" kv="{c.finger_kv}" forcerange="{-c.finger_force} {c.finger_force}"'
            f' ctrlrange="{c.finger_closed} {c.finger_open}"')
  return f"""
    <position name="act_x" joint="grip_x" {arm}/>
    <position name="act_y" joint="grip_y" {arm}/>
    <position name="act_z" joint="grip_z" {arm}/>
    <position name="act_yaw" joint="grip_yaw" kp="{c.yaw_kp}" kv="{c.yaw_kv}" forcerange="{-c.yaw_torque} {c.yaw_torque}"/>
    <position name="act_finger_l" joint="finger_l" {finger}/>
    <position name="act_finger_r" joint="finger_r" {finger}/>"""


def finger_pairs(geoms: Sequence[str], c: ml_collections.ConfigDict) -> str:
  """``<pair>`` elements between both fingers and each of ``geoms``.

  Grasp contacts are stiffer than MuJoCo's default and have torsional friction (condim 4):
  with the defaults a nut held by its handle creeps around the pad normal (soft friction) and
  hangs at 65 degrees after 10 s; with these it tilts by less than 4 degrees.
  """
  mu = c.finger_friction
  solref = " ".join(str(x) for x in c.finger_solref)
  solimp = " ".join(str(x) for x in c.finger_solimp)
  attrs = (f'condim="4" friction="{mu} {mu} {c.finger_torsion} 0.0001 0.0001" '
           f'solref="{solref}" solimp="{solimp}"')
  return "".join(f'<pair geom1="{f}" geom2="{g}" {attrs}/>' for f in FINGER_GEOMS for g in geoms)


def pairs(geoms1: Sequence[str], geoms2: Sequence[str], friction: float = 0.5) -> str:
  """``<pair>`` elements between every geom of ``geoms1`` and every geom of ``geoms2``."""
  fr = f' friction="{friction} {friction} 0.005 0.0001 0.0001"'
  return "".join(f'<pair geom1="{a}" geom2="{b}" condim="3"{fr}/>' for a in geoms1 for b in geoms2)


def walls_xml(names: Sequence[str], inner: Sequence[float], thickness: float, half_height: float,
              z: float, centre: Sequence[float] = (0, 0), attrs: str = "") -> str:
  """Four box walls of ``thickness`` around an interior of half sizes ``inner`` (x, y) centred at
  ``centre``, their centres at height ``z``; ``names`` in the order +x, -x, +y, -y. The x walls
  span the corners; ``attrs`` are extra geom attributes (rgba, density, ...)."""
  (cx, cy), (ix, iy) = centre, inner
  w = thickness / 2
  walls = [(names[0], cx + ix + w, cy, w, iy + 2 * w), (names[1], cx - ix - w, cy, w, iy + 2 * w),
           (names[2], cx, cy + iy + w, ix, w), (names[3], cx, cy - iy - w, ix, w)]
  return "".join(f'<geom name="{n}" type="box" size="{sx} {sy} {half_height}" pos="{x} {y} {z}" {attrs}/>'
                 for n, x, y, sx, sy in walls)


def free_body_xml(name: str, pos: Sequence[float], geoms: Sequence[str]) -> str:
  """MJCF of a worldbody-level body ``name`` with a free joint ``{name}_free``, starting at ``pos``
  (x, y, z), made of ``geoms`` (geom elements or fragments, one line each, in order)."""
  x, y, z = pos
  lines = "".join(f"\n      {g}" for g in geoms)
  return f'<body name="{name}" pos="{x} {y} {z}">\n      <freejoint name="{name}_free"/>{lines}\n    </body>'


def free_box_xml(name: str, pos: Sequence[float], half: Sequence[float], density: float,
                 rgba: str) -> str:
  """A free body of one box geom (also named ``name``) of half sizes ``half`` (x, y, z)."""
  hx, hy, hz = half
  geom = f'<geom name="{name}" type="box" size="{hx} {hy} {hz}" density="{density}" rgba="{rgba}"/>'
  return free_body_xml(name, pos, [geom])


def mug_xml(pos: Sequence[float], half: Sequence[float], density: float) -> str:
  """The free body "mug": a box of half width and half height ``half`` with a handle on its +x
  side (massless; no task collides it)."""
  mw, mh = half
  rgba = 'rgba="0.9 0.9 0.95 1"'
  return free_body_xml("mug", pos, [
      f'<geom name="mug" type="box" size="{mw} {mw} {mh}" density="{density}" {rgba}/>',
      f'<geom name="mug_handle" type="box" size="0.004 0.012 0.016" pos="{mw + 0.008} 0 0" density="0"'
      f' {rgba}/>'])


def scene_xml(name: str, c: ml_collections.ConfigDict, objects: str, contacts: str,
              equality: str = "") -> str:
  """A full MJCF scene: table plane, robot, the task's ``objects`` and explicit ``contacts``."""
  return f"""
<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.sim_dt}" integrator="implicitfast" solver="Newton" cone="pyramidal"
          iterations="{c.solver_iterations}" ls_iterations="{c.ls_iterations}"/>
  <default>
    <geom contype="0" conaffinity="0" condim="3"/>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" rgba="0.7 0.6 0.5 1"/>
    {gripper_xml(c)}
    {objects}
  </worldbody>
  <contact>{contacts}</contact>
  <equality>{equality}</equality>
  <actuator>{gripper_actuator_xml(c)}</actuator>
</mujoco>"""


def apply_overrides(config: ml_collections.ConfigDict, overrides: Mapping[str, Any],
                    env_name: str) -> ml_collections.ConfigDict:
  """Returns a copy of ``config`` with ``overrides`` set; dotted keys reach nested fields.

  Raises:
    ValueError: naming the key, when a key is not a field of ``config``.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for key, value in overrides.items():
    node = config
    parts = key.split(".")
    for part in parts[:-1]:
      if part not in node or not isinstance(node[part], ml_collections.ConfigDict):
        raise ValueError(f"unknown config key {key!r} for env {env_name!r}")
      node = node[part]
    if parts[-1] not in node:
      raise ValueError(f"unknown config key {key!r} for env {env_name!r}; valid keys: "
                       f"{sorted(config.keys())}")
    node[parts[-1]] = value
  return config


def yaw_of(xmat: jax.Array) -> jax.Array:
  """Yaw (rotation about world z) of a (3, 3) rotation matrix, in (-pi, pi]."""
  return jnp.arctan2(xmat[1, 0], xmat[0, 0])


def box_yaw(xmat: jax.Array) -> jax.Array:
  """Yaw of a cube-like body, from whichever of its axes is most horizontal.

  A cube lying on any face has such an axis, so the yaw stays meaningful after it topples;
  the yaw of its x axis alone does not (it points up after a quarter turn).
  """
  axis = jnp.argmin(jnp.abs(xmat[2]))
  col = xmat[:, axis]
  return jnp.arctan2(col[1], col[0])


def wrap_angle(a: jax.Array) -> jax.Array:
  """Wraps angles to (-pi, pi]."""
  return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def yaw_quat(yaw: jax.Array) -> jax.Array:
  """Unit quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
  return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def uniform(key: jax.Array, lo_hi: Sequence[float]) -> jax.Array:
  """One uniform sample in the range ``(lo, hi)``."""
  return jax.random.uniform(key, (), minval=lo_hi[0], maxval=lo_hi[1])


class GripperEnv(Env):
  """Base class of the tasks: gripper control, physics substeps, sticky success.

  A subclass sets ``name`` and implements ``_objects_xml``, ``_contacts_xml``,
  ``_reset_objects``, ``_features`` and ``_success``; ``_obs_keys`` names the features that
  make the observation, in order. Experts read ``state.info['features']``, so they need no
  body ids and follow config overrides.
  """

  name: str = "gripper"
  _obs_keys: tuple[str, ...] = ()

  def __init__(self, config: ml_collections.ConfigDict):
    self._config = config
    self._n_substeps = int(round(config.ctrl_dt / config.sim_dt))
    if abs(self._n_substeps * config.sim_dt - config.ctrl_dt) > 1e-9:
      raise ValueError(f"ctrl_dt {config.ctrl_dt} is not a multiple of sim_dt {config.sim_dt}")
    self.xml = scene_xml(self.name, config, self._objects_xml(), self._contacts_xml(),
                         self._equality_xml())
    self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
    self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
    self._obs_size = None
    self._feature_shapes = None

  # --- task hooks -------------------------------------------------------------------------------

  @abc.abstractmethod
  def _objects_xml(self) -> str:
    """MJCF bodies of the task (after the robot in the worldbody)."""

  @abc.abstractmethod
  def _contacts_xml(self) -> str:
    """The ``<pair>`` elements of the task."""

  def _equality_xml(self) -> str:
    return ""

  @abc.abstractmethod
  def _reset_objects(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
    """Returns ``qpos`` with the objects' initial state sampled (the robot's is set already)."""

  @abc.abstractmethod
  def _features(self, data: mjx.Data) -> dict[str, jax.Array]:
    """Named task quantities (object poses, relative positions, constants) from ``data``."""

  @abc.abstractmethod
  def _success(self, data: mjx.Data, features: Mapping[str, jax.Array]) -> jax.Array:
    """Scalar bool: the task is solved in this state."""

  def _post_control(self, data: mjx.Data, info: dict[str, Any], grip: jax.Array,
                    finger_target: jax.Array, model: mjx.Model
                    ) -> tuple[mjx.Data, dict[str, Any], mjx.Model]:
    """Hook run before the physics substeps (the weld grasp uses it); returns the model to step."""
    return data, info, model

  def _sample_model_fields(self, key: jax.Array) -> dict[str, jax.Array]:
    """Per-episode values of mjx.Model fields (e.g. ``body_pos`` of a fixture placed at random).

    They ride in ``state.info['model_fields']`` and replace the model's fields at every step,
    so that fixed bodies can be randomised without batching the model by hand.
    """
    del key
    return {}

  def _model(self, info: Mapping[str, Any]) -> mjx.Model:
    fields = info["model_fields"]
    return self.mjx_model.replace(**fields) if fields else self.mjx_model

  # --- brax Env ---------------------------------------------------------------------------------

  @property
  def config(self) -> ml_collections.ConfigDict:
    return self._config

  @property
  def dt(self) -> float:
    return self._config.ctrl_dt

  @property
  def episode_length(self) -> int:
    return int(self._config.episode_length)

  @property
  def action_size(self) -> int:
    return 5

  @property
  def feature_shapes(self) -> dict[str, jax.ShapeDtypeStruct]:
    """The shapes and dtypes of ``state.info['features']``, from a bare mjx.Data: tracing ``reset``
    for them (an mjx.forward) cost 1-2.5 s per env and process, this 0.01 s (square, 2-core CPU)."""
    if self._feature_shapes is None:
      self._feature_shapes = jax.eval_shape(lambda: self._features(mjx.make_data(self.mjx_model)))
    return self._feature_shapes

  @property
  def observation_size(self) -> int:
    if self._obs_size is None:
      self._obs_size = int(jax.eval_shape(self._obs, self.feature_shapes).shape[-1])
    return self._obs_size

  @property
  def backend(self) -> str:
    return "mjx"

  def reset(self, rng: jax.Array) -> State:
    """Samples an initial state.

    Args:
      rng: a PRNG key.

    Returns:
      The State; ``obs``: (observation_size,), ``metrics['success']``: () float.
    """
    c = self._config
    key_pos, key_yaw, key_obj, key_model = jax.random.split(rng, 4)
    model_fields = self._sample_model_fields(key_model)
    model = self.mjx_model.replace(**model_fields) if model_fields else self.mjx_model
    pose0 = jnp.asarray(c.init_pose, dtype=jnp.float32)
    noise_pos = jax.random.uniform(key_pos, (3,), minval=-c.init_pos_noise, maxval=c.init_pos_noise)
    noise_yaw = jax.random.uniform(key_yaw, (1,), minval=-c.init_yaw_noise, maxval=c.init_yaw_noise)
    pose = pose0 + jnp.concatenate([noise_pos, noise_yaw])
    qpos = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)
    qpos = qpos.at[GRIPPER_QPOS].set(pose).at[FINGER_QPOS].set(c.finger_open)
    qpos = self._reset_objects(key_obj, qpos)
    ctrl = jnp.concatenate([pose, jnp.full((2,), c.finger_open)])
    data = mjx.make_data(model).replace(qpos=qpos, ctrl=ctrl)
    data = mjx.forward(model, data)
    features = self._features(data)
    info = {
        "target": pose,  # (4,) pose target of the servos
        "finger_target": jnp.asarray(c.finger_open, jnp.float32),  # () per-finger target
        "steps": jnp.zeros((), jnp.int32),
        "features": features,
        "model_fields": model_fields,
    }
    info = self._init_info(data, info)
    success = self._success(data, features).astype(jnp.float32)
    return State(pipeline_state=data, obs=self._obs(features), reward=success,
                 done=jnp.zeros(()), metrics={"success": success, "unstable": jnp.zeros(())},
                 info=info)

  def _init_info(self, data: mjx.Data, info: dict[str, Any]) -> dict[str, Any]:
    return info

  def step(self, state: State, action: jax.Array) -> State:
    """Applies one control step.

    Args:
      state: the current State.
      action: (5,) ``(dx, dy, dz, dyaw, grip)``, clipped to [-1, 1].

    Returns:
      The next State; ``metrics['success']`` is sticky; ``metrics['unstable']`` is 1 (sticky)
      once the physics diverged, which freezes the state; ``done`` is 1 from ``episode_length`` on.
    """
    c = self._config
    action = jnp.clip(action, -1.0, 1.0)
    data = state.pipeline_state
    info = dict(state.info)
    pose = data.qpos[GRIPPER_QPOS]
    scale = jnp.array([c.pos_scale, c.pos_scale, c.pos_scale, c.yaw_scale])
    lead = jnp.array([c.target_lead, c.target_lead, c.target_lead, c.yaw_lead])
    target = jnp.clip(info["target"] + action[:4] * scale, pose - lead, pose + lead)
    target = target.at[2].set(jnp.clip(target[2], c.z_min, c.z_max))
    grip = action[4]
    finger_goal = c.finger_open + (c.finger_closed - c.finger_open) * (grip + 1.0) / 2.0
    finger_target = info["finger_target"] + jnp.clip(
        finger_goal - info["finger_target"], -c.finger_rate, c.finger_rate)
    ctrl = jnp.concatenate([target, jnp.stack([finger_target, finger_target])])
    data = data.replace(ctrl=ctrl)
    data, info, model = self._post_control(data, info, grip, finger_target, self._model(info))

    def substep(d, _):
      return mjx.step(model, d), None

    new_data, _ = jax.lax.scan(substep, data, None, length=self._n_substeps)
    # A diverged solve (rare, from violent contact under wild actions) freezes the episode at its
    # last finite state instead of spreading NaN into demos, rollouts and training batches.
    finite = jnp.isfinite(new_data.qpos).all() & jnp.isfinite(new_data.qvel).all()
    data = jax.tree_util.tree_map(lambda new, old: jnp.where(finite, new, old), new_data, data)
    features = self._features(data)
    success = jnp.maximum(state.metrics["success"], self._success(data, features).astype(jnp.float32))
    steps = info["steps"] + 1
    info.update(target=target, finger_target=finger_target, steps=steps, features=features)
    done = (steps >= c.episode_length).astype(jnp.float32)
    unstable = jnp.maximum(state.metrics["unstable"], 1.0 - finite.astype(jnp.float32))
    metrics = dict(state.metrics, success=success, unstable=unstable)
    return state.replace(pipeline_state=data, obs=self._obs(features), reward=success, done=done,
                         metrics=metrics, info=info)

  def _obs(self, features: Mapping[str, jax.Array]) -> jax.Array:
    return jnp.concatenate([jnp.atleast_1d(features[k]) for k in self._obs_keys]).astype(jnp.float32)

  # --- helpers for subclasses ----------------------------------------------------------------------

  def _body(self, name: str) -> int:
    return mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)

  def _geom(self, name: str) -> int:
    return mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)

  def _qadr(self, joint: str) -> int:
    jid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    return int(self.mj_model.jnt_qposadr[jid])

  def _robot_features(self, data: mjx.Data) -> dict[str, jax.Array]:
    pose = data.qpos[GRIPPER_QPOS]
    return {
        "eef_pos": pose[:3],  # (3,) grip point
        "eef_yaw": pose[3],  # () unwrapped yaw
        "eef_yaw_cs": jnp.stack([jnp.cos(pose[3]), jnp.sin(pose[3])]),  # (2,) for the observation
        "fingers": data.qpos[FINGER_QPOS],  # (2,) opening of each finger
        # (2,) metres and radians per step at |action| = 1, for the experts' gains.
        "action_scale": jnp.array([self._config.pos_scale, self._config.yaw_scale], jnp.float32),
    }


# --- scripted experts: types and phase-machine primitives -----------------------------------------

OPEN = -1.0
CLOSE = 1.0
PICK_PLACE_PHASES = 7  # phases of one pick_place


@struct.dataclass
class ExpertState:
  """State of a phase machine.

  Attributes:
    phase: () int32, index of the current phase.
    phase_steps: () int32, control steps spent in the current phase (for waits and timeouts).
  """
  phase: jax.Array
  phase_steps: jax.Array


class Expert(NamedTuple):
  """A scripted expert as a pair of pure functions."""
  init: Callable[[State], ExpertState]
  step: Callable[[ExpertState, State, jax.Array, jax.Array], tuple[ExpertState, jax.Array]]


def init_expert(env_state: State) -> ExpertState:
  """Phase 0, no steps spent: every expert's ``init``."""
  del env_state
  return ExpertState(phase=jnp.zeros((), jnp.int32), phase_steps=jnp.zeros((), jnp.int32))


def pose_action(f, target_pos: jax.Array, target_yaw: jax.Array, grip: float | jax.Array,
                gain: float = 1.0) -> jax.Array:
  """Proportional action toward a grip-point pose target; (5,) in [-1, 1]."""
  pos_scale, yaw_scale = f["action_scale"][0], f["action_scale"][1]
  dpos = (target_pos - f["eef_pos"]) / pos_scale
  dyaw = wrap_angle(target_yaw - f["eef_yaw"]) / yaw_scale
  a = jnp.concatenate([gain * dpos, jnp.atleast_1d(gain * dyaw), jnp.atleast_1d(jnp.asarray(grip, jnp.float32))])
  return jnp.clip(a, -1.0, 1.0)


def add_noise(action: jax.Array, key: jax.Array, noise_std: jax.Array) -> jax.Array:
  """``action`` plus Gaussian noise of std ``noise_std``, clipped to [-1, 1]."""
  noise = noise_std * jax.random.normal(key, action.shape)
  return jnp.clip(action + noise, -1.0, 1.0)


def transition(state: ExpertState, phase: jax.Array) -> ExpertState:
  """Enters ``phase`` (resetting the step count when it changes)."""
  phase = jnp.asarray(phase, jnp.int32)
  steps = jnp.where(phase == state.phase, state.phase_steps + 1, 0)
  return ExpertState(phase=phase, phase_steps=steps)


def select(phase: jax.Array, branches: list[tuple[jax.Array, jax.Array]]):
  """Picks the current phase's (action, next phase); every branch is computed, which is cheap."""
  actions = jnp.stack([a for a, _ in branches])
  nexts = jnp.stack([jnp.asarray(n, jnp.int32) for _, n in branches])
  idx = jnp.clip(phase, 0, len(branches) - 1)
  return actions[idx], nexts[idx]


def step_phases(state: ExpertState, branches: list[tuple[jax.Array, jax.Array]], key: jax.Array,
                noise_std: jax.Array) -> tuple[ExpertState, jax.Array]:
  """The end of every expert's step: the current phase's branch, its transition and noisy action.

  Args:
    state: the expert's state.
    branches: one (action (5,), next phase ()) per phase, in phase order.
    key: a PRNG key for the action noise.
    noise_std: () std of the action noise (action units).

  Returns:
    The next ExpertState and the (5,) action in [-1, 1].
  """
  action, nxt = select(state.phase, branches)
  return transition(state, nxt), add_noise(action, key, noise_std)


def stay_or(cond: jax.Array, phase: int, target: int | jax.Array) -> jax.Array:
  """``target`` where ``cond`` holds, else ``phase`` (stay)."""
  return jnp.where(cond, target, phase)


def nearest_parallel_yaw(yaw: jax.Array, reference: jax.Array, period: float) -> jax.Array:
  """The angle equal to ``yaw`` modulo ``period`` that is nearest to ``reference``."""
  d = yaw - reference
  return reference + d - period * jnp.round(d / period)


def wrap_period(a: jax.Array, period: float) -> jax.Array:
  """Wraps ``a`` to [-period / 2, period / 2]."""
  return a - period * jnp.round(a / period)


def idle(f, phase: int):
  """Hold still with the gripper open: the last phase of every expert."""
  return (pose_action(f, f["eef_pos"], f["eef_yaw"], OPEN), jnp.asarray(phase))


def pick_place(f, state: ExpertState, offset: int, obj: str, place_pos: jax.Array,
               place_yaw: jax.Array | None, carry_z: jax.Array, yaw_period: float,
               grasp_dz: float = 0.0, place_tol: float = 0.003, lower_rate: float = 0.01,
               placed_xy: float | jax.Array = 0.015):
  """The seven phases (from ``offset``) that move object ``obj`` until its centre is at ``place_pos``.

  approach above it, descend, close, lift to ``carry_z``, carry (the object's centre over the
  goal, its yaw aligned with ``place_yaw`` modulo ``yaw_period`` if given), lower until it stops,
  release and back off; then phase ``offset + 7`` if the object stayed at its goal, else back
  to ``offset`` (it toppled or slid off more than ``placed_xy``). Losing the object also sends it
  back to ``offset``.
  Positions are steered by the object's error, not the gripper's, so a grasp that is off centre
  or has slipped still places correctly.
  """
  eef = f["eef_pos"]
  pos = f[f"{obj}_pos"]
  rel = f[f"{obj}_rel"]
  half = f[f"{obj}_half"]
  t = state.phase_steps
  o = offset
  grasp_yaw = nearest_parallel_yaw(f[f"{obj}_yaw"], f["eef_yaw"], yaw_period)
  if place_yaw is None:
    align_err = jnp.zeros(())
  else:
    align_err = wrap_period(f[f"{obj}_yaw"] - place_yaw, yaw_period)
  carry_yaw = f["eef_yaw"] - align_err
  grasp_z = jnp.maximum(pos[2] + grasp_dz, 0.011)
  hover_z = pos[2] + half + 0.05
  xy_err = jnp.linalg.norm(pos[:2] - eef[:2])
  lost = (jnp.abs(rel[2] + grasp_dz) > 0.03) | (jnp.linalg.norm(rel[:2]) > 0.03)
  steer = eef + (place_pos - pos)  # grip-point target that brings the object to place_pos
  place_err = jnp.linalg.norm(place_pos[:2] - pos[:2])

  # Travel at the current height (never lower) until above the object, so that the fingers do
  # not sweep through a tower or a wall on the way.
  approach_z = jnp.where(xy_err > 0.02, jnp.maximum(hover_z, eef[2]), hover_z)
  a0 = pose_action(f, jnp.stack([pos[0], pos[1], approach_z]), grasp_yaw, OPEN)
  n0 = stay_or((xy_err < 0.004) & (jnp.abs(wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05)
               & (jnp.abs(eef[2] - hover_z) < 0.02), o, o + 1)
  a1 = pose_action(f, jnp.stack([pos[0], pos[1], grasp_z]), grasp_yaw, OPEN)
  n1 = jnp.where(xy_err > 0.01, o, stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), o + 1, o + 2))
  a2 = pose_action(f, jnp.stack([pos[0], pos[1], grasp_z]), grasp_yaw, CLOSE)
  n2 = stay_or(t >= 5, o + 2, o + 3)
  a3 = pose_action(f, jnp.stack([eef[0], eef[1], carry_z]), carry_yaw, CLOSE)
  n3 = jnp.where(lost & (t > 3), o, stay_or(eef[2] > carry_z - 0.015, o + 3, o + 4))
  # Half gain while steering by the held object: the pose target integrates the action and the
  # object lags the servo, so gain 1 can ring around a millimetre tolerance (seen on the pod).
  a4 = pose_action(f, jnp.stack([steer[0], steer[1], carry_z]), carry_yaw, CLOSE, gain=0.5)
  n4 = jnp.where(lost, o, stay_or((place_err < place_tol) & (jnp.abs(align_err) < 0.05) & (t > 2),
                                  o + 4, o + 5))
  # Lower at most lower_rate a step; the object stops on its support, which ends the phase.
  lower_z = eef[2] + jnp.clip(place_pos[2] - pos[2], -lower_rate, 0.0)
  a5 = pose_action(f, jnp.stack([steer[0], steer[1], lower_z]), carry_yaw, CLOSE, gain=0.5)
  n5 = jnp.where(lost, o, stay_or((pos[2] - place_pos[2] < 0.004) | (t > 30), o + 5, o + 6))
  a6 = pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 4, hover_z + 0.02, eef[2])]),
                   f["eef_yaw"], OPEN)
  placed = (place_err < placed_xy) & (jnp.abs(pos[2] - place_pos[2]) < 0.01)
  n6 = stay_or(t > 8, o + 6, jnp.where(placed, o + 7, o))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4), (a5, n5), (a6, n6)]
