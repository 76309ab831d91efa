"""Lane refill: a fixed pool of lanes runs many episodes; a lane that finishes takes the next one.

``rollout.make_episode`` vmapped over E episodes scans every episode to the full horizon: an
episode that succeeded at step 70 of 300 keeps its lane (physics and sampler) busy until the
end. Here K lanes (K static) run the E episodes (E static, the episodes themselves are data: an
(E,) array of keys) at the granularity of policy calls:

- every loop step, every lane makes one policy call and executes its T_a actions;
- a lane whose episode is done (success, or the horizon reached) after that call writes the
  episode's outcome into the per-episode outputs (a scatter by episode index) and loads the next
  pending episode: ``env.reset`` with that episode's own key;
- lanes left without an episode idle (reset every step, their results dropped) until all are done.

Each episode is computed exactly as ``make_episode`` computes it, with its helpers
(``rollout.initial_carry``, ``make_env_step``, ``make_policy_call``): ``key_reset, key_policy =
split(episode key)``, the policy key of call c is ``split(key_policy, L)[c]`` (L =
ceil(horizon / T_a) calls), the same observation history and the same success bookkeeping. Its
outcome therefore does not depend on the lane it ran in or when it started, as long as one
element of a batched computation depends neither on the batch size nor on the program around
it. On XLA:CPU neither holds to the last bit (YNNPACK's dots depend on the row count; the fusion
emitters compile MJX's step differently in the two loops): with the fixed evaluator run in
batches of ``num_lanes`` items and ``xla_cpu_use_fusion_emitters`` off, every episode is
bitwise the same (``tests/test_lanes.py`` has the measurements).

Step budget. Episodes are handed out in index order, and each takes at most L calls. A lane's
j-th episode (0-based) then starts at a step <= j * L, so by step j * L every lane has started
j + 1 episodes or the queue is empty: episode i starts by step floor(i / K) * L and ends by
(floor(i / K) + 1) * L. All E episodes are done after at most ``ceil(E / K) * L`` steps, the
fixed-batch cost; the ``lax.while_loop`` stops as soon as every lane is idle, which with
early successes is much sooner (about sum of episode calls / K, plus the tail of the last
episodes).

Typical use, a drop-in for the sweep's evaluator (same inputs and outputs)::

    fn = make_refill_evaluator(env, policy, horizon=env.episode_length, num_lanes=1024,
                               stochastic_steps=1, guidance_builder=builder)
    success = fn(params, guide_params, keys, z_idx, w_sr, w_fr, mask)  # (C, n)
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.mil.bags import Bags
from ppguide_jax.rollout.episode import (GuidanceBuilder, StepCarry, check_env_policy, initial_carry, make_env_step,
                                         make_policy_call, num_calls)

# build_call(params, guide_mask, guide_args) -> policy_call(carry: StepCarry, key_call) ->
# (carry, (obs_chunk (T_o, obs_dim), chunk (T_p, act_dim), valid ())): one lane's policy call and
# its T_a env steps, as ``rollout.make_policy_call`` makes it (unbatched; vmapped over the lanes).
CallBuilder = Callable[[Any, jax.Array, Any], Callable]


@struct.dataclass
class RefillResult:
  """Per-episode outcome of a lane-refill run (leading axes (..., E)).

  Attributes:
    success: (..., E) bool, succeeded within the horizon.
    success_step: (..., E) int32, env steps until success (horizon + 1 if never).
    calls: (..., E) int32, policy calls the episode used (1..L; 0 if it never finished, which
      the step budget rules out).
    lane: (..., E) int32, the lane that ran it.
    start: (..., E) int32, the loop step of its first call.
    steps: (...) int32, loop steps run (each is one policy call in every lane).
    bags: trajectory bags (E, L, ...) when recorded, else None. Instances after the episode's
      end are never computed: they are zero with mask False (``make_episode`` computes them and
      masks them out), so bags agree with ``make_episode``'s where the mask is True.
  """
  success: jax.Array
  success_step: jax.Array
  calls: jax.Array
  lane: jax.Array
  start: jax.Array
  steps: jax.Array
  bags: Optional[Bags] = None


@struct.dataclass
class _Lanes:
  """The lanes between two loop steps; every field has a leading (K,) axis."""
  episode: jax.Array  # (K,) int32, the episode in the lane; E when idle
  call: jax.Array  # (K,) int32, policy calls done in that episode
  key_policy: jax.Array  # (K,) typed keys, the episode's policy key
  carry: StepCarry  # env state, history (K, T_o, obs_dim), done, t, success_step


@struct.dataclass
class _Loop:
  lanes: _Lanes
  next_episode: jax.Array  # () int32, the first episode not yet handed out
  step: jax.Array  # () int32
  success_step: jax.Array  # (E,)
  calls: jax.Array  # (E,)
  lane: jax.Array  # (E,)
  start: jax.Array  # (E,)
  bags: Any  # (obs (E, L, T_o, obs_dim), act (E, L, T_p, act_dim), mask (E, L)) or None


def step_budget(num_episodes: int, num_lanes: int, calls_per_episode: int) -> int:
  """Loop steps that guarantee completion: ceil(E / K) * L (see the module docstring)."""
  return math.ceil(num_episodes / num_lanes) * calls_per_episode


def policy_call_builder(env: Env, policy: DiffusionPolicy, *, horizon: int, stochastic_steps: int = 1,
                        guidance_builder: Optional[GuidanceBuilder] = None,
                        score_builder: Optional[Callable[[Any], Callable]] = None,
                        num_candidates: int = 1) -> CallBuilder:
  """The diffusion policy's call exactly as ``make_episode`` makes it (a batch of one, vmapped)."""
  env_step = make_env_step(env, horizon=horizon)

  def build(params, guide_mask, guide_args):
    guidance = guidance_builder(guide_args) if guidance_builder is not None else None
    score_fn = score_builder(guide_args) if score_builder is not None else None
    return make_policy_call(policy, env_step, params, guidance=guidance, guide_mask=guide_mask,
                            stochastic_steps=stochastic_steps, score_fn=score_fn, num_candidates=num_candidates)

  return build


def _gather(tree: Any, axes: Any, index: jax.Array) -> Any:
  """Leaves of ``tree`` whose ``axes`` entry is 0 indexed at ``index`` (K,); None leaves kept."""
  return jax.tree.map(lambda ax, sub: sub if ax is None else jax.tree.map(lambda x: x[index], sub),
                      axes, tree, is_leaf=lambda x: x is None)


def _lane_axes(axes: Any) -> Any:
  return jax.tree.map(lambda ax: None if ax is None else 0, axes, is_leaf=lambda x: x is None)


def _guide_axes(guide_axes: Any, guide_args: Any) -> Any:
  """``make_refill``'s ``guide_axes``, with None (all shared) spelled out over ``guide_args``."""
  if guide_axes is None:
    return jax.tree.map(lambda _: None, guide_args)
  return guide_axes


def _load(lanes: _Lanes, take: jax.Array, reset: jax.Array, episode: jax.Array, starts: tuple) -> _Lanes:
  """Lanes where ``reset``: a fresh start of ``episode`` (idle where not ``take``).

  Args:
    lanes: the K lanes.
    take, reset: (K,) bool; episode: (K,) int32, the episode each taking lane loads.
    starts: (carry (E, ...), key_policy (E,)), every episode's start.
  """
  carry_all, key_all = starts
  e = key_all.shape[0]
  row = jnp.clip(episode, 0, e - 1)
  carry, key_policy = jax.tree.map(lambda x: x[row], (carry_all, key_all))
  pick = lambda new, old: jax.tree.map(
      lambda a, b: jnp.where(reset.reshape(reset.shape + (1,) * (a.ndim - 1)), a, b), new, old)
  return _Lanes(episode=jnp.where(reset, jnp.where(take, episode, e), lanes.episode),
                call=jnp.where(reset, 0, lanes.call), key_policy=pick(key_policy, lanes.key_policy),
                carry=pick(carry, lanes.carry))


def _initial_lanes(starts: tuple, lane_ids: jax.Array, e_valid: jax.Array) -> _Lanes:
  """Episodes 0..K-1 (K <= E) in lanes 0..K-1, idle where beyond ``e_valid``.

  Args:
    starts: (carry (E, ...), key_policy (E,)), every episode's start.
    lane_ids: (K,) int32, 0..K-1.
    e_valid: () int32, the episodes that run.
  """
  carry_all, key_all = starts
  e, k = key_all.shape[0], lane_ids.shape[0]
  carry0, key0 = jax.tree.map(lambda x: x[:k], (carry_all, key_all))
  return _Lanes(episode=jnp.where(lane_ids < e_valid, lane_ids, e), call=jnp.zeros((k,), jnp.int32),
                key_policy=key0, carry=carry0)


def _empty_bags(rec: Any, num_episodes: int, calls: int) -> tuple:
  """Zero bags (obs (E, L, T_o, obs_dim), act (E, L, T_p, act_dim), mask (E, L) False) shaped like
  one lane step's record ``rec`` ((K, T_o, obs_dim), (K, T_p, act_dim), ...; shapes suffice)."""
  e = num_episodes
  return (jnp.zeros((e, calls) + rec[0].shape[1:], rec[0].dtype),
          jnp.zeros((e, calls) + rec[1].shape[1:], rec[1].dtype), jnp.zeros((e, calls), bool))


def _initial_loop(lanes0: _Lanes, bags0: Any, num_episodes: int, e_valid: jax.Array, horizon: int) -> _Loop:
  """The loop before its first step: lanes ``lanes0`` (K,) started at step 0, the E per-episode
  outputs empty (success_step horizon + 1, calls 0, lane and start -1 where not started)."""
  e, k = num_episodes, lanes0.episode.shape[0]
  started = jnp.arange(e) < jnp.minimum(k, e_valid)
  return _Loop(lanes=lanes0, next_episode=jnp.minimum(jnp.int32(k), e_valid), step=jnp.int32(0),
               success_step=jnp.full((e,), horizon + 1, jnp.int32), calls=jnp.zeros((e,), jnp.int32),
               lane=jnp.where(started, jnp.arange(e), -1).astype(jnp.int32),
               start=jnp.where(started, 0, -1).astype(jnp.int32), bags=bags0)


def _record_bags(bags: tuple, rec: Any, active: jax.Array, lanes: _Lanes) -> tuple:
  """Writes the K lanes' call records into their episodes' bags (E, L, ...) at each lane's call.

  Args:
    bags: (obs (E, L, T_o, obs_dim), act (E, L, T_p, act_dim), mask (E, L)).
    rec: (obs_chunk (K, T_o, obs_dim), chunk (K, T_p, act_dim), ...), the step's records.
    active: (K,) bool, lanes with an episode (idle lanes' records are dropped).
    lanes: the lanes before the step (their episode and call index).
  """
  obs, act_, mask = bags
  row = jnp.where(active, lanes.episode, obs.shape[0])  # out of range: dropped
  return (obs.at[row, lanes.call].set(rec[0], mode="drop"),
          act_.at[row, lanes.call].set(rec[1], mode="drop"),
          mask.at[row, lanes.call].set(True, mode="drop"))


def _advance(loop: _Loop, lanes: _Lanes, active: jax.Array, bags: Any, starts: tuple, lane_ids: jax.Array,
             e_valid: jax.Array) -> _Loop:
  """After a step's calls: finished episodes write their outcome, their lanes take the next ones.

  Args:
    loop: the loop before the step (its per-episode outputs are (E,)).
    lanes: the K lanes after the step (carry updated, call counted).
    active: (K,) bool, the lanes that had an episode during the step.
    bags: the bags with the step recorded (or None).
    starts: (carry (E, ...), key_policy (E,)), every episode's start.
    lane_ids: (K,) int32, 0..K-1.
    e_valid: () int32, the episodes that run.
  """
  e = loop.success_step.shape[0]
  carry = lanes.carry
  finished = active & carry.done
  row = jnp.where(finished, lanes.episode, e)
  out_step = loop.success_step.at[row].set(carry.success_step, mode="drop")
  out_calls = loop.calls.at[row].set(lanes.call, mode="drop")
  # The finished lanes, in lane order, take the next pending episodes.
  rank = jnp.cumsum(finished.astype(jnp.int32)) - 1
  episode = loop.next_episode + rank
  take = finished & (episode < e_valid)
  lanes = _load(lanes, take, finished | ~active, episode, starts)
  new_row = jnp.where(take, episode, e)
  out_lane = loop.lane.at[new_row].set(lane_ids, mode="drop")
  out_start = loop.start.at[new_row].set(loop.step + 1, mode="drop")
  next_episode = jnp.minimum(loop.next_episode + jnp.sum(finished.astype(jnp.int32)), e_valid)
  return _Loop(lanes=lanes, next_episode=next_episode, step=loop.step + 1, success_step=out_step,
               calls=out_calls, lane=out_lane, start=out_start, bags=bags)


def _refill_result(loop: _Loop, horizon: int) -> RefillResult:
  """The finished loop's per-episode outputs (E,) as a RefillResult (bags where recorded)."""
  success = loop.success_step <= horizon
  bags = None
  if loop.bags is not None:
    obs, act_, mask = loop.bags
    bags = Bags(obs_chunks=obs, act_chunks=act_, mask=mask, success=success)
  return RefillResult(success=success, success_step=loop.success_step, calls=loop.calls, lane=loop.lane,
                      start=loop.start, steps=loop.step, bags=bags)


def make_refill(env: Env, build_call: CallBuilder, *, horizon: int, obs_horizon: int, action_horizon: int,
                num_lanes: int, guide_axes: Any = None, record_bags: bool = False) -> Callable:
  """Builds the pure lane-refill run of E episodes (E is the length of the key array).

  Args:
    env: a brax Env.
    build_call: the lanes' policy call (``policy_call_builder(...)`` for a DiffusionPolicy; any
      ``CallBuilder``, e.g. a scripted controller), vmapped over the lanes.
    horizon: env steps per episode.
    obs_horizon, action_horizon: T_o and T_a of the policy.
    num_lanes: K, lanes run in parallel (capped at E).
    guide_axes: a prefix of ``guide_args`` like ``vmap``'s ``in_axes``: 0 for leaves with a
      leading per-episode (E,) axis (each lane gets its episode's row), None for shared leaves.
      None (default): guide_args is shared by all episodes.
    record_bags: also return the trajectory bags (E, L, ...).

  Returns:
    ``run(params, keys (E,) typed keys, guide_mask (S,), guide_args, num_valid=None) ->
    RefillResult`` with (E,) leaves. ``num_valid`` (a traced () int, default E): only episodes
    0..num_valid-1 run; the rest (padding of a fixed-shape call) are never started, cost no
    loop steps and read as not successful with calls 0, lane and start -1.
  """
  if horizon < 1:
    raise ValueError(f"horizon must be >= 1, got {horizon}")
  if num_lanes < 1:
    raise ValueError(f"num_lanes must be >= 1, got {num_lanes}")
  calls = num_calls(horizon, action_horizon)

  def start(key):
    key_reset, key_policy = jax.random.split(key)
    return initial_carry(env, key_reset, obs_horizon=obs_horizon, horizon=horizon), key_policy

  def lane_call(params, guide_mask, lane_args, carry, key_policy, call):
    key_call = jax.random.split(key_policy, calls)[call]
    return build_call(params, guide_mask, lane_args)(carry, key_call)

  def run(params, keys: jax.Array, guide_mask: jax.Array, guide_args: Any = None,
          num_valid: Optional[jax.Array] = None) -> RefillResult:
    e = keys.shape[0]
    k = min(num_lanes, e)
    e_valid = jnp.int32(e) if num_valid is None else jnp.clip(jnp.asarray(num_valid, jnp.int32), 0, e)
    budget = step_budget(e, k, calls)
    axes = _guide_axes(guide_axes, guide_args)
    vmapped = jax.vmap(lane_call, in_axes=(None, None, _lane_axes(axes), 0, 0, 0))
    over_lanes = lambda lanes, lane_args: vmapped(params, guide_mask, lane_args, lanes.carry, lanes.key_policy,
                                                  lanes.call)
    lane_ids = jnp.arange(k, dtype=jnp.int32)
    # Every episode's start (env.reset and its observation history), computed once for all E
    # episodes: a lane that takes an episode gathers its row, so no loop step runs env.reset.
    starts = jax.vmap(start)(keys)
    lanes0 = _initial_lanes(starts, lane_ids, e_valid)
    bags0 = None
    if record_bags:
      _, rec = jax.eval_shape(lambda: over_lanes(lanes0, _gather(guide_args, axes, lane_ids)))
      bags0 = _empty_bags(rec, e, calls)

    def body(loop: _Loop) -> _Loop:
      lanes = loop.lanes
      active = lanes.episode < e
      carry, rec = over_lanes(lanes, _gather(guide_args, axes, jnp.clip(lanes.episode, 0, e - 1)))
      bags = _record_bags(loop.bags, rec, active, lanes) if record_bags else loop.bags
      return _advance(loop, lanes.replace(carry=carry, call=lanes.call + 1), active, bags, starts, lane_ids, e_valid)

    loop = jax.lax.while_loop(lambda loop: (loop.step < budget) & jnp.any(loop.lanes.episode < e), body,
                              _initial_loop(lanes0, bags0, e, e_valid, horizon))
    return _refill_result(loop, horizon)

  return run


def make_policy_refill(env: Env, policy: DiffusionPolicy, *, horizon: int, num_lanes: int,
                       stochastic_steps: int = 1, guidance_builder: Optional[GuidanceBuilder] = None,
                       score_builder: Optional[Callable[[Any], Callable]] = None, num_candidates: int = 1,
                       guide_axes: Any = None, record_bags: bool = False) -> Callable:
  """``make_refill`` for a DiffusionPolicy: ``run(params, keys (E,), guide_mask (S,), guide_args)``.

  The policy arguments are ``make_episode``'s (guidance, re-ranking); guide_axes and record_bags
  are ``make_refill``'s.
  """
  c = policy.config
  check_env_policy(env, policy, horizon)
  build = policy_call_builder(env, policy, horizon=horizon, stochastic_steps=stochastic_steps,
                              guidance_builder=guidance_builder, score_builder=score_builder,
                              num_candidates=num_candidates)
  return make_refill(env, build, horizon=horizon, obs_horizon=c.obs_horizon, action_horizon=c.action_horizon,
                     num_lanes=num_lanes, guide_axes=guide_axes, record_bags=record_bags)


def make_refill_evaluator(env: Env, policy: DiffusionPolicy, *, horizon: int, num_lanes: int,
                          stochastic_steps: int = 1, guidance_builder: Optional[GuidanceBuilder] = None,
                          score_builder: Optional[Callable[[Any], Callable]] = None, num_candidates: int = 1,
                          num_groups: int = 1, num_item_args: int = 3, with_net: bool = False,
                          return_result: bool = False) -> Callable:
  """The sweep evaluator's interface with lane refill (``evaluate.make_evaluator(num_lanes=K)``, which
  ``pipeline.api.make_evaluator`` builds from the config, is this function with the sweep's
  guidance arguments).

  Args:
    env, policy, horizon, stochastic_steps, score_builder, num_candidates: as ``rollout.make_episode``.
    num_lanes: K, lanes per checkpoint (all groups together); capped at the item count.
    guidance_builder: ``builder(guide_args) -> guidance`` of one item, with ``guide_args =
      (guide_params, *item_args[, net_params])``: by default (guide_params, z_idx, w_sr, w_fr),
      as ``evaluate.policy_args`` builds it.
    num_groups: independent lane pools, each running n / num_groups consecutive items on K /
      num_groups lanes (both must divide): one per device when the items are sharded over
      devices, so no lane reads another device's items.
    num_item_args: how many per-item (n,) arguments follow the keys (3: z_idx, w_sr, w_fr).
    with_net: append the checkpoint's U-Net parameters ``params.net`` to ``guide_args`` (x0
      guidance differentiates through the denoiser).
    return_result: return the whole ``RefillResult`` (leaves (C, n); ``steps`` (C, num_groups))
      instead of only the success array.

  Returns:
    jitted ``fn(params (C, ...), guide_params (N_z, ...), keys (n, 2) uint32 raw key data,
    *item_args (n,) each, mask (S,), num_valid=None) -> success (C, n) bool``, item i's outcome
    being that of ``make_episode`` with key i and guide args (guide_params, item_args[:][i]...)
    (see the module docstring). ``num_valid`` (a () int, default n): items from it on (the
    padding of a fixed-shape call) are never run and read as not successful.
  """
  if num_groups < 1 or num_lanes % num_groups:
    raise ValueError(f"num_lanes={num_lanes} must be a positive multiple of num_groups={num_groups}")
  axes = (None,) + (0,) * num_item_args + ((None,) if with_net else ())
  run = make_policy_refill(env, policy, horizon=horizon, num_lanes=num_lanes // num_groups,
                           stochastic_steps=stochastic_steps, guidance_builder=guidance_builder,
                           score_builder=score_builder, num_candidates=num_candidates, guide_axes=axes)

  def one_checkpoint(params, guide_params, key_data, item_args, mask, num_valid):
    n = key_data.shape[0]
    net = (params.net,) if with_net else ()
    if num_groups == 1:  # no group axis at all: the same batched ops as the fixed-batch evaluator
      res = run(params, jax.random.wrap_key_data(key_data), mask, (guide_params, *item_args, *net), num_valid)
      return res.replace(steps=res.steps[None])
    if n % num_groups:
      raise ValueError(f"{n} items do not split into num_groups={num_groups} equal groups")
    per = n // num_groups
    group = lambda x: x.reshape((num_groups, per) + x.shape[1:])
    valid = jnp.clip(jnp.asarray(n if num_valid is None else num_valid, jnp.int32) - per * jnp.arange(num_groups),
                     0, per)
    res = jax.vmap(run, in_axes=(None, 0, None, axes, 0))(
        params, jax.random.wrap_key_data(group(key_data)), mask,
        (guide_params, *(group(x) for x in item_args), *net), valid)
    return jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]) if x.ndim >= 2 else x, res)

  over_ckpts = jax.vmap(one_checkpoint, in_axes=(0, None, None, None, None, None))

  @jax.jit
  def fn(params, guide_params, key_data, *rest, num_valid=None):
    if len(rest) != num_item_args + 1:
      raise TypeError(f"expected {num_item_args} per-item arguments and the mask after the keys, got {len(rest)} "
                      "arguments")
    res = over_ckpts(params, guide_params, key_data, tuple(rest[:-1]), rest[-1], num_valid)
    return res if return_result else res.success

  return fn


def refill_rollout(env: Env, policy: DiffusionPolicy, params, key: jax.Array, num_episodes: int, *,
                   num_lanes: int, horizon: Optional[int] = None, stochastic_steps: int = 1,
                   guidance_builder: Optional[GuidanceBuilder] = None, guide_args: Any = None,
                   guide_mask: Optional[jax.Array] = None, stacked_params: bool = False,
                   record_bags: bool = True) -> RefillResult:
  """``rollout.rollout`` with lane refill: episode i gets ``split(key, num_episodes)[i]``.

  Returns a RefillResult with leading axes (E,) or (C, E) (bags where recorded; see
  ``RefillResult``).
  """
  horizon = int(env.episode_length if horizon is None else horizon)
  if guide_mask is None:
    guide_mask = jnp.zeros((policy.config.num_sampling_steps,), bool)
  run = make_policy_refill(env, policy, horizon=horizon, num_lanes=num_lanes, stochastic_steps=stochastic_steps,
                           guidance_builder=guidance_builder, record_bags=record_bags)
  keys = jax.random.split(key, num_episodes)
  if stacked_params:
    run = jax.vmap(run, in_axes=(0, None, None, None))
  return run(params, keys, guide_mask, guide_args)
