"""Scripted experts: pure-JAX, vmappable state machines over the env's named features.

An expert reads ``env_state.info['features']`` (object poses, relative positions, constants),
never body ids, so one expert serves any config override of its task. Each phase computes a
pose target; the action is a proportional step toward it, clipped to [-1, 1], plus Gaussian
action noise (std in action units) and clipped again, as the paper's noisy demonstrators.

    expert = get_expert("square")
    expert_state = expert.init(env_state)
    expert_state, action = expert.step(expert_state, env_state, key, noise_std)
"""
from __future__ import annotations

import re
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from ppguide_jax.envs import base

OPEN = -1.0
CLOSE = 1.0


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


def _init(env_state: State) -> ExpertState:
  del env_state
  return ExpertState(phase=jnp.zeros((), jnp.int32), phase_steps=jnp.zeros((), jnp.int32))


def _pose_action(f, target_pos: jax.Array, target_yaw: jax.Array, grip: float | jax.Array,
                 gain: float = 1.0) -> jax.Array:
  """Proportional action toward a grip-point pose target; (5,) in [-1, 1]."""
  pos_scale, yaw_scale = f["action_scale"][0], f["action_scale"][1]
  dpos = (target_pos - f["eef_pos"]) / pos_scale
  dyaw = base.wrap_angle(target_yaw - f["eef_yaw"]) / yaw_scale
  a = jnp.concatenate([gain * dpos, jnp.atleast_1d(gain * dyaw), jnp.atleast_1d(jnp.asarray(grip, jnp.float32))])
  return jnp.clip(a, -1.0, 1.0)


def _add_noise(action: jax.Array, key: jax.Array, noise_std: jax.Array) -> jax.Array:
  noise = noise_std * jax.random.normal(key, action.shape)
  return jnp.clip(action + noise, -1.0, 1.0)


def _transition(state: ExpertState, phase: jax.Array) -> ExpertState:
  """Enters ``phase`` (resetting the step count when it changes)."""
  phase = jnp.asarray(phase, jnp.int32)
  steps = jnp.where(phase == state.phase, state.phase_steps + 1, 0)
  return ExpertState(phase=phase, phase_steps=steps)


def _select(phase: jax.Array, branches: list[tuple[jax.Array, jax.Array]]):
  """Picks the current phase's (action, next phase); every branch is computed, which is cheap."""
  actions = jnp.stack([a for a, _ in branches])
  nexts = jnp.stack([jnp.asarray(n, jnp.int32) for _, n in branches])
  idx = jnp.clip(phase, 0, len(branches) - 1)
  return actions[idx], nexts[idx]


def _stay_or(cond: jax.Array, phase: int, target: int | jax.Array) -> jax.Array:
  return jnp.where(cond, target, phase)


def _nearest_parallel_yaw(yaw: jax.Array, reference: jax.Array, period: float) -> jax.Array:
  """The angle equal to ``yaw`` modulo ``period`` that is nearest to ``reference``."""
  d = yaw - reference
  return reference + d - period * jnp.round(d / period)


# --- square ---------------------------------------------------------------------------------------

SQUARE_HOVER = 0.07  # grip height above the table while lining up on the handle (m)
SQUARE_CLEAR = 0.07  # grip height above the peg's top while carrying: the nut's bottom clears it (m)


def _square_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  eef = f["eef_pos"]
  handle = f["handle_pos"]
  nut = f["nut_pos"]
  peg = f["peg_top"]
  t = state.phase_steps
  carry_z = peg[2] + SQUARE_CLEAR
  # Grasp yaw: the fingers close across the handle, i.e. along the nut's y axis.
  grasp_yaw = _nearest_parallel_yaw(f["nut_yaw"], f["eef_yaw"], jnp.pi)
  # Carry yaw: turn the nut to the nearest multiple of 90 degrees, the peg's symmetry.
  align_err = f["nut_yaw"] - (jnp.pi / 2) * jnp.round(f["nut_yaw"] / (jnp.pi / 2))
  carry_yaw = f["eef_yaw"] - align_err
  grasp_z = jnp.maximum(handle[2] + 0.002, 0.01)
  hover_z = jnp.maximum(SQUARE_HOVER, handle[2] + 0.05)
  xy_err_handle = jnp.linalg.norm(handle[:2] - eef[:2])
  # Moving the grip point by (peg - nut) puts the hole over the peg whatever the grasp offset.
  over_peg = eef + jnp.concatenate([peg[:2] - nut[:2], jnp.zeros(1)])
  xy_err_peg = jnp.linalg.norm(peg[:2] - nut[:2])
  # The handle has left the fingers (dropped, or knocked away): start again from the approach.
  lost = (jnp.abs(f["handle_rel"][2]) > 0.025) | (jnp.linalg.norm(f["handle_rel"][:2]) > 0.045)

  approach_z = jnp.where(xy_err_handle > 0.02, jnp.maximum(hover_z, eef[2]), hover_z)
  approach = jnp.stack([handle[0], handle[1], approach_z])
  a0 = _pose_action(f, approach, grasp_yaw, OPEN)
  n0 = _stay_or((xy_err_handle < 0.004) & (jnp.abs(base.wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05)
                & (jnp.abs(eef[2] - hover_z) < 0.02), 0, 1)

  descend = jnp.stack([handle[0], handle[1], grasp_z])
  a1 = _pose_action(f, descend, grasp_yaw, OPEN)
  n1 = jnp.where(xy_err_handle > 0.01, 0, _stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), 1, 2))

  a2 = _pose_action(f, descend, grasp_yaw, CLOSE)
  n2 = _stay_or(t >= 5, 2, 3)

  lift = jnp.stack([eef[0], eef[1], carry_z])
  a3 = _pose_action(f, lift, carry_yaw, CLOSE)
  n3 = jnp.where(lost & (t > 3), 0, _stay_or(eef[2] > carry_z - 0.015, 3, 4))

  carry = over_peg.at[2].set(carry_z)
  a4 = _pose_action(f, carry, carry_yaw, CLOSE)
  n4 = jnp.where(lost, 0, _stay_or((xy_err_peg < 0.003) & (jnp.abs(align_err) < 0.05) & (t > 2), 4, 5))

  insert = over_peg.at[2].set(eef[2] - 0.01)
  a5 = _pose_action(f, insert, carry_yaw, CLOSE)
  # Stuck on the peg's top (misaligned): lift and line up again.
  n5 = jnp.where(nut[2] < f["nut_rest_z"] + 0.01, 6, jnp.where(lost, 0, _stay_or(t > 30, 5, 3)))

  a6 = _pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 4, carry_z, eef[2])]),
                    f["eef_yaw"], OPEN)
  n6 = jnp.asarray(6)

  action, nxt = _select(state.phase, [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4), (a5, n5),
                                      (a6, n6)])
  return _transition(state, nxt), _add_noise(action, key, noise_std)


# --- generic pick and place (stack, stack_three, ...) ------------------------------------------

PICK_PLACE_PHASES = 7


def _wrap_period(a: jax.Array, period: float) -> jax.Array:
  return a - period * jnp.round(a / period)


def _pick_place(f, state: ExpertState, offset: int, obj: str, place_pos: jax.Array,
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
  grasp_yaw = _nearest_parallel_yaw(f[f"{obj}_yaw"], f["eef_yaw"], yaw_period)
  if place_yaw is None:
    align_err = jnp.zeros(())
  else:
    align_err = _wrap_period(f[f"{obj}_yaw"] - place_yaw, yaw_period)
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
  a0 = _pose_action(f, jnp.stack([pos[0], pos[1], approach_z]), grasp_yaw, OPEN)
  n0 = _stay_or((xy_err < 0.004) & (jnp.abs(base.wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05)
                & (jnp.abs(eef[2] - hover_z) < 0.02), o, o + 1)
  a1 = _pose_action(f, jnp.stack([pos[0], pos[1], grasp_z]), grasp_yaw, OPEN)
  n1 = jnp.where(xy_err > 0.01, o, _stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), o + 1, o + 2))
  a2 = _pose_action(f, jnp.stack([pos[0], pos[1], grasp_z]), grasp_yaw, CLOSE)
  n2 = _stay_or(t >= 5, o + 2, o + 3)
  a3 = _pose_action(f, jnp.stack([eef[0], eef[1], carry_z]), carry_yaw, CLOSE)
  n3 = jnp.where(lost & (t > 3), o, _stay_or(eef[2] > carry_z - 0.015, o + 3, o + 4))
  # Half gain while steering by the held object: the pose target integrates the action and the
  # object lags the servo, so gain 1 can ring around a millimetre tolerance (seen on the pod).
  a4 = _pose_action(f, jnp.stack([steer[0], steer[1], carry_z]), carry_yaw, CLOSE, gain=0.5)
  n4 = jnp.where(lost, o, _stay_or((place_err < place_tol) & (jnp.abs(align_err) < 0.05) & (t > 2),
                                   o + 4, o + 5))
  # Lower at most lower_rate a step; the object stops on its support, which ends the phase.
  lower_z = eef[2] + jnp.clip(place_pos[2] - pos[2], -lower_rate, 0.0)
  a5 = _pose_action(f, jnp.stack([steer[0], steer[1], lower_z]), carry_yaw, CLOSE, gain=0.5)
  n5 = jnp.where(lost, o, _stay_or((pos[2] - place_pos[2] < 0.004) | (t > 30), o + 5, o + 6))
  a6 = _pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 4, hover_z + 0.02, eef[2])]),
                    f["eef_yaw"], OPEN)
  placed = (place_err < placed_xy) & (jnp.abs(pos[2] - place_pos[2]) < 0.01)
  n6 = _stay_or(t > 8, o + 6, jnp.where(placed, o + 7, o))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4), (a5, n5), (a6, n6)]


def _idle(f, phase: int):
  """Hold still with the gripper open: the last phase of every expert."""
  return (_pose_action(f, f["eef_pos"], f["eef_yaw"], OPEN), jnp.asarray(phase))


def _stack_onto(f, state: ExpertState, offset: int, upper: str, lower: str):
  top = f[f"{lower}_pos"][2] + f[f"{lower}_half"]
  place = f[f"{lower}_pos"].at[2].set(top + f[f"{upper}_half"])
  carry_z = top + 2 * f[f"{upper}_half"] + 0.03
  return _pick_place(f, state, offset, upper, place, f[f"{lower}_yaw"], carry_z, jnp.pi / 2)


def _stack_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  branches = _stack_onto(f, state, 0, "cube_a", "cube_b") + [_idle(f, PICK_PLACE_PHASES)]
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


def _stack_three_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  branches = (_stack_onto(f, state, 0, "cube_a", "cube_b")
              + _stack_onto(f, state, PICK_PLACE_PHASES, "cube_c", "cube_a")
              + [_idle(f, 2 * PICK_PLACE_PHASES)])
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


TRANSPORT_TRANSIT = 0.05  # grip height above the barrier's top when crossing it (m)


def _rise(f, o: int, z: jax.Array):
  """One phase at ``o``: straight up (gripper open) to height ``z``, then ``o + 1``."""
  eef = f["eef_pos"]
  a = _pose_action(f, jnp.stack([eef[0], eef[1], z]), f["eef_yaw"], OPEN)
  return (a, _stay_or(eef[2] > z - 0.01, o, o + 1))


def _transport_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  # Phases: 0-6 lid, 7 rise, 8-14 trash, 15 rise, 16-22 rod, 23 idle. A failed grasp or placement
  # retries that object's pick and place, not the rise before it.
  f = env_state.info["features"]
  up = jnp.array([0.0, 0.0, 1.0])
  transit_z = f["barrier_top"] + TRANSPORT_TRANSIT
  # Lid: by its handle (as the kitchen's pot), to its put-down spot on the table, turned square
  # (yaw 0 modulo a half turn) on the way; the plate's bottom clears the container's walls by 3 cm.
  handle_dz = f["handle_pos"][2] - f["lid_pos"][2]
  lid_place = f["lid_goal"] + (f["handle_pos"] - f["lid_pos"])
  lid_carry = f["container_top"] + f["lid_goal"][2] + handle_dz + 0.03
  branches = _pick_place(f, state, 0, "handle", lid_place, jnp.zeros(()), lid_carry, jnp.pi,
                         grasp_dz=0.002, place_tol=0.005, placed_xy=0.03)
  o = PICK_PLACE_PHASES
  # Trash: over the barrier, out of the target bin into the trash bin (anywhere inside counts).
  branches.append(_rise(f, o, transit_z))
  o += 1
  trash_place = f["trash_floor"] + up * f["trash_half"]
  trash_carry = f["bin_top"] + 2 * f["trash_half"] + 0.03
  branches += _pick_place(f, state, o, "trash", trash_place, None, trash_carry, jnp.pi / 2,
                          place_tol=0.005, placed_xy=f["trash_bin_inner"] - f["trash_half"])
  o += PICK_PLACE_PHASES
  # Rod: back over the barrier, out of the container, over the barrier into the target bin.
  branches.append(_rise(f, o, transit_z))
  o += 1
  rod_place = f["bin_floor"] + up * f["rod_half"]
  rod_carry = f["barrier_top"] + f["rod_half"] + 0.04
  # The bin's long axis is world x; the rod is symmetric under half a turn.
  branches += _pick_place(f, state, o, "rod", rod_place, jnp.zeros(()), rod_carry, jnp.pi)
  o += PICK_PLACE_PHASES
  action, nxt = _select(state.phase, branches + [_idle(f, o)])
  return _transition(state, nxt), _add_noise(action, key, noise_std)


def _pod_into_holder(f, state: ExpertState, offset: int):
  place = f["holder_floor"] + jnp.array([0.0, 0.0, 1.0]) * f["pod_half"]
  # The holder leaves 3.5 mm around the pod: line up finer and go down slower than for a stack.
  # Grasp 5 mm above the pod's centre so that the pads stay above the holder's rim.
  return _pick_place(f, state, offset, "pod", place, jnp.zeros(()), f["hinge_pos"][2] + 0.03,
                     jnp.pi / 2, grasp_dz=0.005, place_tol=0.0015, lower_rate=0.006)


LID_PHASES = 5


def _close_lid(f, state: ExpertState, o: int, repick: int):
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
  a0 = _pose_action(f, jnp.stack([eef[0], eef[1], high]), yaw, CLOSE)
  n0 = jnp.where(~in_holder & (t > 2), repick, _stay_or(eef[2] > high - 0.01, o, o + 1))
  a1 = _pose_action(f, behind, yaw, CLOSE)
  n1 = _stay_or(jnp.linalg.norm(behind[:2] - eef[:2]) < 0.005, o + 1, o + 2)
  a2 = _pose_action(f, behind.at[2].set(low), yaw, CLOSE)
  n2 = _stay_or(eef[2] < low + 0.005, o + 2, o + 3)
  a3 = _pose_action(f, jnp.stack([hinge[0] - 0.05, hinge[1], low]), yaw, CLOSE)
  n3 = _stay_or((f["lid_angle"] < 0.3) | (t > 25), o + 3, o + 4)
  a4 = _pose_action(f, jnp.stack([eef[0], eef[1], high]), yaw, CLOSE)
  n4 = jnp.where((t > 10) & (f["lid_angle"] > 0.2), o, _stay_or(t > 10, o + 4, o + 5))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4)]


def _open_lid(f, state: ExpertState, o: int):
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
  a0 = _pose_action(f, front.at[2].set(front_z), yaw, CLOSE)
  n0 = _stay_or((xy_err < 0.005) & (jnp.abs(eef[2] - under_z) < 0.005), o, o + 1)
  under = jnp.stack([hinge[0] - r, hinge[1], under_z])
  a1 = _pose_action(f, under, yaw, CLOSE)
  n1 = _stay_or(jnp.abs(eef[0] - under[0]) < 0.004, o + 1, o + 2)
  # Aim the finger tops a little ahead of the lid's current angle on its arc.
  phi = jnp.clip(f["lid_angle"] + 0.3, 0.0, 1.9)
  arc = hinge + jnp.stack([-r * jnp.cos(phi), 0.0, r * jnp.sin(phi) - 0.03])
  a2 = _pose_action(f, arc, yaw, CLOSE)
  n2 = jnp.where(t > 40, o, _stay_or(f["lid_angle"] > 1.65, o + 2, o + 3))
  a3 = _pose_action(f, jnp.stack([eef[0] - 0.06, eef[1], eef[2] + 0.02]), yaw, CLOSE)
  n3 = _stay_or(t > 5, o + 3, o + 4)
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3)]


def _coffee_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  o = PICK_PLACE_PHASES
  branches = (_pod_into_holder(f, state, 0) + _close_lid(f, state, o, 0)
              + [_idle(f, o + LID_PHASES)])
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


def _coffee_prep_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  tray = f["tray_top"]
  mug_place = tray + jnp.array([0.0, 0.0, 1.0]) * f["mug_half"]
  branches = _pick_place(f, state, 0, "mug", mug_place, None, tray[2] + 2 * f["mug_half"] + 0.03,
                         jnp.pi / 2)
  o = PICK_PLACE_PHASES
  branches += _open_lid(f, state, o)
  o_pod = o + 4
  branches += _pod_into_holder(f, state, o_pod)
  o_lid = o_pod + PICK_PLACE_PHASES
  branches += _close_lid(f, state, o_lid, o_pod) + [_idle(f, o_lid + LID_PHASES)]
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


def _mug_cleanup_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  eef = f["eef_pos"]
  handle = f["handle_pos"]
  opened = f["drawer_open"]
  t = state.phase_steps
  high = f["wall_top"] + 2 * f["mug_half"] + 0.03
  # Open: grasp the tab handle (fingers across it), pull until the slide is nearly out.
  grasp_yaw = _nearest_parallel_yaw(jnp.zeros(()), f["eef_yaw"], jnp.pi)
  xy_err = jnp.linalg.norm(handle[:2] - eef[:2])
  grasp_z = jnp.maximum(handle[2] + 0.002, 0.011)
  approach_z = jnp.where(xy_err > 0.02, jnp.maximum(handle[2] + 0.05, eef[2]), handle[2] + 0.05)
  lost = jnp.linalg.norm(f["handle_rel"]) > 0.03
  a0 = _pose_action(f, jnp.stack([handle[0], handle[1], approach_z]), grasp_yaw, OPEN)
  n0 = _stay_or((xy_err < 0.004) & (jnp.abs(eef[2] - approach_z) < 0.02)
                & (jnp.abs(base.wrap_angle(grasp_yaw - f["eef_yaw"])) < 0.05), 0, 1)
  a1 = _pose_action(f, jnp.stack([handle[0], handle[1], grasp_z]), grasp_yaw, OPEN)
  n1 = _stay_or((jnp.abs(eef[2] - grasp_z) < 0.003) | (t > 20), 1, 2)
  a2 = _pose_action(f, jnp.stack([handle[0], handle[1], grasp_z]), grasp_yaw, CLOSE)
  n2 = _stay_or(t >= 5, 2, 3)
  pull = eef.at[0].add(-(f["drawer_travel"] - opened))
  a3 = _pose_action(f, pull.at[2].set(grasp_z), grasp_yaw, CLOSE)
  n3 = jnp.where(lost, 0, _stay_or(opened > f["drawer_travel"] - 0.01, 3, 4))
  a4 = _pose_action(f, jnp.stack([eef[0], eef[1], jnp.where(t > 3, high, eef[2])]), grasp_yaw, OPEN)
  n4 = _stay_or(t > 8, 4, 5)
  o = 5
  place = f["drawer_floor"] + jnp.array([0.0, 0.0, 1.0]) * f["mug_half"]
  branches = [(a0, n0), (a1, n1), (a2, n2), (a3, n3), (a4, n4)]
  branches += _pick_place(f, state, o, "mug", place, jnp.zeros(()), f["wall_top"] + f["mug_half"] + 0.03,
                          jnp.pi / 2)
  # Close: come down in front of the handle with the fingers shut and push the drawer home.
  o2 = o + PICK_PLACE_PHASES
  front = jnp.stack([handle[0] - 0.035, handle[1], high])
  a12 = _pose_action(f, front, grasp_yaw, CLOSE)
  n12 = _stay_or(jnp.linalg.norm(front[:2] - eef[:2]) < 0.005, o2, o2 + 1)
  a13 = _pose_action(f, front.at[2].set(handle[2]), grasp_yaw, CLOSE)
  n13 = _stay_or(jnp.abs(eef[2] - handle[2]) < 0.004, o2 + 1, o2 + 2)
  a14 = _pose_action(f, jnp.stack([eef[0] + opened + 0.01, handle[1], handle[2]]), grasp_yaw, CLOSE)
  n14 = _stay_or((opened < 0.004) | (t > 30), o2 + 2, o2 + 3)
  a15 = _pose_action(f, jnp.stack([eef[0] - 0.03, eef[1], high]), grasp_yaw, OPEN)
  n15 = _stay_or(t > 6, o2 + 3, o2 + 4)
  branches += [(a12, n12), (a13, n13), (a14, n14), (a15, n15), _idle(f, o2 + 4)]
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


# --- kitchen ---------------------------------------------------------------------------------------

KITCHEN_HOVER = 0.09  # grip height of the closed-finger paddle travelling to the switch (m)
SWITCH_PHASES = 4


def _push_switch(f, state: ExpertState, o: int, turn_on: bool):
  """Four phases from ``o``: above the knob's -x (on) or +x (off) side with the fingers shut,
  down, push the knob to the end of its slide, back off and up; then ``o + 4``, or ``o`` again
  if the switch did not stay on (off)."""
  eef = f["eef_pos"]
  knob = f["knob_pos"]
  q = f["switch"]
  t = state.phase_steps
  side = -1.0 if turn_on else 1.0
  yaw = f["eef_yaw"] - _wrap_period(f["eef_yaw"], jnp.pi / 2)  # nearest quarter turn
  pre = knob + jnp.array([side * 0.035, 0.0, 0.0])
  xy_err = jnp.linalg.norm(pre[:2] - eef[:2])
  travel_z = jnp.where(xy_err > 0.01, jnp.maximum(KITCHEN_HOVER, eef[2]), KITCHEN_HOVER)
  a0 = _pose_action(f, pre.at[2].set(travel_z), yaw, CLOSE)
  n0 = _stay_or((xy_err < 0.005) & jnp.all(f["fingers"] < 0.01), o, o + 1)
  a1 = _pose_action(f, pre, yaw, CLOSE)
  n1 = jnp.where(xy_err > 0.01, o, _stay_or((jnp.abs(eef[2] - knob[2]) < 0.004) | (t > 25), o + 1, o + 2))
  if turn_on:
    remaining, done, ok = f["switch_travel"] - q, q > f["switch_travel"] - 0.004, f["stove_on"]
  else:
    remaining, done, ok = q, q < 0.004, f["stove_off"]
  push = jnp.stack([eef[0] - side * (remaining + 0.01), knob[1], knob[2]])
  a2 = _pose_action(f, push, yaw, CLOSE)
  n2 = _stay_or(done | (t > 30), o + 2, o + 3)
  back = jnp.stack([eef[0] + side * 0.03, eef[1], jnp.where(t > 3, KITCHEN_HOVER, eef[2])])
  a3 = _pose_action(f, back, yaw, CLOSE)
  n3 = _stay_or(t > 8, o + 3, jnp.where(ok, o + 4, o))
  return [(a0, n0), (a1, n1), (a2, n2), (a3, n3)]


def _pot_to(f, state: ExpertState, o: int, pot_goal: jax.Array):
  """Pick and place (seven phases from ``o``) of the pot by its handle, until the pot's centre is
  at ``pot_goal``: the handle's goal is the pot's plus the handle's current offset."""
  place = pot_goal + (f["handle_pos"] - f["pot_pos"])
  # The pot's bottom clears the stove by 3 cm while carried.
  carry_z = f["stove_rest"][2] + (f["handle_pos"][2] - f["pot_pos"][2]) + 0.03
  return _pick_place(f, state, o, "handle", place, None, carry_z, jnp.pi, place_tol=0.005)


def _kitchen_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  f = env_state.info["features"]
  branches = _push_switch(f, state, 0, turn_on=True)
  o = SWITCH_PHASES
  branches += _pot_to(f, state, o, f["stove_rest"])
  o += PICK_PLACE_PHASES
  bread_place = f["pot_floor_top"] + jnp.array([0.0, 0.0, 1.0]) * f["bread_half"]
  # Carry height from the stove, not the pot's rim: a roll wedged in the pot lifts the pot with it,
  # and a target that follows the rim would then climb to the ceiling. The roll may roll on the
  # pot's floor after the release: anywhere on it counts as placed.
  carry_z = f["stove_rest"][2] + f["pot_depth"] + f["bread_half"] + 0.03
  branches += _pick_place(f, state, o, "bread", bread_place, None, carry_z, jnp.pi,
                          placed_xy=f["pot_inner"])
  o += PICK_PLACE_PHASES
  branches += _pot_to(f, state, o, f["serving_rest"])
  o += PICK_PLACE_PHASES
  branches += _push_switch(f, state, o, turn_on=False) + [_idle(f, o + SWITCH_PHASES)]
  action, nxt = _select(state.phase, branches)
  return _transition(state, nxt), _add_noise(action, key, noise_std)


_EXPERTS: dict[str, Expert] = {
    "square": Expert(init=_init, step=_square_step),
    "stack": Expert(init=_init, step=_stack_step),
    "stack_three": Expert(init=_init, step=_stack_three_step),
    "transport": Expert(init=_init, step=_transport_step),
    "coffee": Expert(init=_init, step=_coffee_step),
    "coffee_prep": Expert(init=_init, step=_coffee_prep_step),
    "mug_cleanup": Expert(init=_init, step=_mug_cleanup_step),
    "kitchen": Expert(init=_init, step=_kitchen_step),
}


def list_experts() -> list[str]:
  """Names of the tasks that have a scripted expert."""
  return sorted(list(_EXPERTS) + ["fork"])


def get_expert(name: str) -> Expert:
  """Returns the scripted expert of task ``name`` (variants like ``stack_d1`` share their task's).

  Raises:
    ValueError: listing the valid names, for an unknown task.
  """
  task = re.sub(r"_d\d+$", "", name)
  if task == "fork":  # the physics-free control keeps its expert beside its env
    from ppguide_jax.envs.fork import EXPERT
    return EXPERT
  if task not in _EXPERTS:
    raise ValueError(f"no expert for task {name!r}; valid names: {list_experts()}")
  return _EXPERTS[task]
