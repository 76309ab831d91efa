"""Counterfactual branch rollouts: the same episode, another chunk at one call.

A *state* is (checkpoint, episode key, call index c) of a closed-loop rollout
(``rollout.make_episode``). A rollout with ``record_calls`` returns the episode's carry before
those calls; ``run_branches_at`` starts the branches from such carries, the bag's own state
exactly. Without one, rollouts being deterministic in their keys, the state is rebuilt by
replaying the episode's prefix (calls 0..c-1 from ``env.reset(key_reset)``), in one of two ways:
- re-sampling each prefix chunk with the episode's own keys, exactly as ``make_episode`` did;
- executing the bag's recorded ``act_chunks`` (``prefix_chunks``): no sampler in the prefix.
Both replay the same arithmetic as the rollout with the same keys; whether XLA compiles it to
the same bits depends on the program around it and on the CPU. On CPU (tests/test_branch.py): on
a toy env the branch program reproduces the rollout bags' ``obs_chunks[c]`` bit for bit from the
recorded chunks; re-sampling the prefix did too on the CI machine of 2026-12-15, and was within
2.3e-6 on an AMD EPYC (2026-12-17); on square, a program
of the prefix replay alone did too (at batch 2 and 7), but the branch program (and a replay
program that also returns the MJX state) differs from the bags in the last bits: ~1e-7 in
normalised observations, ~1e-7 still after 23 calls of an untrained policy with recorded chunks,
~1e-6 re-sampled (the sampler's float rounding adds to it). ``BranchResult.obs`` is the
replayed condition: compare it with the bag's ``obs_chunks[c]`` to bound each state's replay
error. No claim is made for GPU kernels (they choose algorithms by shape).

At the state, N candidate chunks are drawn from the policy (same observation history, sampler
keys ``fold_in(key_cand, n)``), each candidate's T_a actions are executed, and the episode goes
on to its horizon with a continuation controller (the unguided policy by default) under R
continuation seeds. The continuation's keys depend on r and the call index only, never on n:
candidates are compared under common random numbers. Success counts within the episode's
horizon measured from the episode start.

    fn = make_branch_fn(env, policy, horizon=300, num_candidates=8, num_continuations=4)
    res = fn(params, episode_key, 5, key)             # one state, unbatched: success (8, 4)
    res = run_branches(fn, params_stacked, episode_keys, calls, key, ckpt_index=ckpt,
                       prefix_chunks=bags.act_chunks[bag])   # S states: success (S, 8, 4)

All loops have static shapes, so one compiled program serves every call index: the prefix is a
``lax.scan`` over L - 1 calls frozen after call c; the candidate call and the continuation are
one ``lax.while_loop`` over calls that stops when every lane of the batch is done (under
``vmap`` finished lanes are frozen), with the candidate's actions substituted at call c.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from flax import struct

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams
from ppguide_jax.rollout.batching import even_batches
from ppguide_jax.rollout.episode import (StepCarry, check_env_policy, execute_actions, initial_carry, make_env_step,
                                         make_policy_call, num_calls)


@struct.dataclass
class BranchResult:
  """Outcomes of the branches of one state (leading axis S added by ``run_branches``).

  Attributes:
    success: (N, R) bool, candidate n then continuation r succeeded within the horizon.
    success_step: (N, R) int32, env steps from the episode start to success (horizon + 1 if never).
    cand_chunks: (N, T_p, act_dim) normalised candidate chunks.
    obs: (T_o, obs_dim) normalised observation history at the state (the policy's condition;
      equals the rollout bag's ``obs_chunks[c]``).
    valid: () bool, the episode was still running at the call (a bag's valid call).
    final_obs: (N, R, obs_dim) raw last observation of each branch (equal outcomes under common
      random numbers show here first).
  """
  success: jax.Array
  success_step: jax.Array
  cand_chunks: jax.Array
  obs: jax.Array
  valid: jax.Array
  final_obs: jax.Array


class Continuation(NamedTuple):
  """How a branch goes on after its candidate chunk, one policy call (T_a env steps) at a time.

  Attributes:
    init: ``init(params, env_state) -> ctrl_state``, called with the env state at the branch.
    begin: ``begin(params, ctrl_state, carry, key) -> (ctrl_state, plan)`` at the start of every
      call (the policy samples its chunk here; ``carry`` is a ``rollout.StepCarry``).
    act: ``act(params, ctrl_state, plan, carry, i, key) -> (ctrl_state, action (act_dim,) raw)``
      at step i of the call (the policy reads its plan, an expert acts closed loop).
  The candidate's call runs through the same loop with the candidate's actions substituted and
  the controller state left as it was at the branch, so the env step is compiled once.
  """
  init: Callable[[Any, Any], Any]
  begin: Callable[[Any, Any, StepCarry, jax.Array], tuple[Any, Any]]
  act: Callable[[Any, Any, Any, StepCarry, jax.Array, jax.Array], tuple[Any, jax.Array]]


def policy_continuation(policy: DiffusionPolicy, *, stochastic_steps: int = 1) -> Continuation:
  """The unguided diffusion policy, calling it as ``make_episode`` does (no controller state)."""
  mask = jnp.zeros((policy.config.num_sampling_steps,), bool)

  def begin(params, ctrl_state, carry, key):
    cond = policy.cond_from_obs(params, carry.history[None])
    chunk = policy.sample_chunk(params, cond, key, guide_mask=mask, stochastic_steps=stochastic_steps)
    return ctrl_state, policy.executed(params, chunk)[0]

  def act(params, ctrl_state, plan, carry, i, key):
    return ctrl_state, plan[i]

  return Continuation(init=lambda params, env_state: (), begin=begin, act=act)


def expert_continuation(expert, *, noise_std: float = 0.0,
                        init: Optional[Callable[[Any], Any]] = None) -> Continuation:
  """A scripted expert (``envs`` (each task's ``EXPERT``)) as the continuation, closed loop at every env step.

  Args:
    expert: an ``Expert`` (``get_expert(name)``).
    noise_std: the expert's action-noise std (its noise keys come from the call's key).
    init: ``init(env_state) -> ExpertState`` at the branch; default ``expert.init`` (phase 0).
  """
  noise = jnp.float32(noise_std)
  init_fn = expert.init if init is None else init

  def act(params, ctrl_state, plan, carry, i, key):
    return expert.step(ctrl_state, carry.state, key, noise)

  return Continuation(init=lambda params, env_state: init_fn(env_state),
                      begin=lambda params, ctrl_state, carry, key: (ctrl_state, ()), act=act)


class BranchFn(NamedTuple):
  """The pure branch functions of ``make_branch_fn``; calling it is ``branch``.

  Attributes:
    branch: ``branch(params, episode_key, call, key, prefix_chunks=None) -> BranchResult`` for
      one state: ``key_cand, key_cont = split(key)``; candidates use ``fold_in(key_cand, n)``;
      ``prefix_chunks`` (L, T_p, act_dim), the bag's ``act_chunks``, replays the recorded prefix.
    from_chunks: ``from_chunks(params, episode_key, call, cand_chunks (N, T_p, act_dim), key,
      prefix_chunks=None)`` executes given normalised candidates;
      ``from_chunks(p, e, c, branch(p, e, c, k).cand_chunks, k)`` equals ``branch(p, e, c, k)``.
    from_state: ``from_state(params, carry, call, cand_chunks, key_cont) -> BranchResult`` from a
      given ``StepCarry`` (e.g. one a scripted expert reached); ``call`` is the call index the
      carry is at (the continuation's keys and call budget count from it).
    at_state: ``at_state(params, carry, call, key) -> BranchResult``, ``branch`` after its replay:
      ``branch(p, e, c, k) == at_state(p, replay(p, e, c), c, k)``.
    replay: ``replay(params, episode_key, call, prefix_chunks=None) -> StepCarry``, the
      episode's state before call c.
    candidates: ``candidates(params, carry, key) -> (cand_chunks (N, T_p, act_dim), key_cont)``,
      the candidates ``at_state`` samples and the key its continuations fold r into.
    lane_init: ``lane_init(params, carry, cand_chunks) -> (obs (T_o, obs_dim), ctrl_state,
      cand_actions (N, T_a, act_dim))``: the condition, the continuation's state and the
      candidates' raw actions at the branch.
    lane_call: ``lane_call(params, ctrl_state, carry, j, call, actions, key_r) -> (ctrl_state,
      carry)``, call j of one branch (candidate ``actions`` (T_a, act_dim) raw at j == call):
      ``from_state``'s lanes repeat it from j = call while j < L and the carry is not done
      (``rollout.branch_lanes`` refills lanes with it).
    num_calls: L = ceil(horizon / T_a); valid call indices are 0..L-1.
    horizon, num_candidates, num_continuations: N and R, static.
  """
  branch: Callable[..., BranchResult]
  from_chunks: Callable[..., BranchResult]
  from_state: Callable[..., BranchResult]
  at_state: Callable[..., BranchResult]
  replay: Callable[..., StepCarry]
  candidates: Callable[..., tuple]
  lane_init: Callable[..., Any]
  lane_call: Callable[..., tuple]
  num_calls: int
  horizon: int
  num_candidates: int
  num_continuations: int

  def __call__(self, params, episode_key, call, key, prefix_chunks=None) -> BranchResult:
    return self.branch(params, episode_key, call, key, prefix_chunks)


def _check_positive(**values) -> None:
  for name, v in values.items():
    if not isinstance(v, (int, np.integer)) or v < 1:
      raise ValueError(f"{name} must be a positive integer, got {v!r}")


def _check_concrete_call(call, num_calls_: int, name: str = "call") -> None:
  """Range-checks a call index given as a Python or NumPy integer (traced ones pass through)."""
  if isinstance(call, (int, np.integer)) and not 0 <= int(call) < num_calls_:
    raise ValueError(f"{name}={int(call)} is beyond the episode: valid call indices are 0..{num_calls_ - 1} "
                     f"(L = ceil(horizon / T_a) = {num_calls_})")


class _Setup(NamedTuple):
  """What ``make_branch_fn`` fixes for all its functions (static)."""
  env: Env
  policy: DiffusionPolicy
  env_step: Callable  # ``rollout.make_env_step(env, horizon=horizon)``
  cont: Continuation
  horizon: int
  num_calls: int  # L = ceil(horizon / T_a)
  num_candidates: int  # N
  num_continuations: int  # R
  stochastic_steps: int
  no_guide: jax.Array  # (num_sampling_steps,) bool, all False


def _replay(s: _Setup, params: PolicyParams, episode_key: jax.Array, call,
            prefix_chunks: Optional[jax.Array] = None) -> StepCarry:
  """``BranchFn.replay``: the episode's state before call ``call``.

  The prefix re-samples each chunk with the episode's keys, or executes ``prefix_chunks`` (L, T_p,
  act_dim), the bag's normalised ``act_chunks``.
  """
  c, L = s.policy.config, s.num_calls
  _check_concrete_call(call, L)
  if prefix_chunks is not None and prefix_chunks.shape != (L, c.pred_horizon, c.act_dim):
    raise ValueError(f"prefix_chunks must be the bag's act_chunks (L={L}, T_p={c.pred_horizon}, "
                     f"act_dim={c.act_dim}), got {prefix_chunks.shape}")
  key_reset, key_policy = jax.random.split(episode_key)
  carry = initial_carry(s.env, key_reset, obs_horizon=c.obs_horizon, horizon=s.horizon)
  keys = jax.random.split(key_policy, L)[:L - 1]
  policy_call = make_policy_call(s.policy, s.env_step, params, guide_mask=s.no_guide,
                                 stochastic_steps=s.stochastic_steps)

  def body(cr, xs):
    j, k, chunk = xs
    if chunk is None:
      new, _ = policy_call(cr, k)
    else:
      new = execute_actions(s.env_step, cr, s.policy.executed(params, chunk))
    return jax.tree.map(lambda a, b: jnp.where(j < call, a, b), new, cr), None

  # A scan of static length L - 1, frozen after call c: on CPU a scan compiled alone replayed the
  # rollout bit for bit and a while_loop did not; one prefix call per state is small next to
  # the N x R branch lanes anyway.
  # Calls go on after success as in make_episode (the env keeps stepping), so no done test.
  stored = None if prefix_chunks is None else prefix_chunks[:L - 1]
  carry, _ = jax.lax.scan(body, carry, (jnp.arange(L - 1), keys, stored))
  return carry


def _check_chunks(s: _Setup, cand_chunks: jax.Array) -> None:
  c, N = s.policy.config, s.num_candidates
  if cand_chunks.shape != (N, c.pred_horizon, c.act_dim):
    raise ValueError(f"cand_chunks must be (num_candidates={N}, T_p={c.pred_horizon}, "
                     f"act_dim={c.act_dim}), got {cand_chunks.shape}")


def _lane_call(s: _Setup, params: PolicyParams, cs: Any, cr: StepCarry, j: jax.Array, call: jax.Array,
               actions: jax.Array, key_r: jax.Array) -> tuple[Any, StepCarry]:
  """Call ``j`` of one branch that left its state at call ``call``: the continuation's call (keys
  from ``fold_in(key_r, j)``), with the candidate's raw ``actions`` (T_a, act_dim) executed instead
  and the controller state ``cs`` kept when ``j == call``. Returns (controller state, carry)."""
  c, cont = s.policy.config, s.cont
  key_begin, key_steps = jax.random.split(jax.random.fold_in(key_r, j))
  is_cand = j == call
  cs_new, plan = cont.begin(params, cs, cr, key_begin)

  def step(y, xs):
    cs_i, cr_i = y
    i, k = xs
    cs_i, a = cont.act(params, cs_i, plan, cr_i, i, k)
    cr_i, _ = s.env_step(cr_i, jnp.where(is_cand, actions[i], a))
    return (cs_i, cr_i), None

  (cs_new, cr), _ = jax.lax.scan(step, (cs_new, cr),
                                 (jnp.arange(c.action_horizon), jax.random.split(key_steps, c.action_horizon)))
  return jax.tree.map(lambda old, new: jnp.where(is_cand, old, new), cs, cs_new), cr


def _continue_lane(s: _Setup, params: PolicyParams, carry: StepCarry, call: jax.Array, ctrl0: Any,
                   actions: jax.Array, key_r: jax.Array) -> StepCarry:
  """One branch from ``carry`` at call ``call`` (() int32): the candidate's ``actions`` (T_a,
  act_dim) raw at that call, then the continuation (controller state ``ctrl0``, keys from
  ``key_r``) call by call until the episode is done or L calls are reached; the final carry."""

  def body(x):
    j, cs, cr = x
    cs, cr = _lane_call(s, params, cs, cr, j, call, actions, key_r)
    return j + 1, cs, cr

  _, _, final = jax.lax.while_loop(lambda x: (x[0] < s.num_calls) & ~x[2].done, body, (call, ctrl0, carry))
  return final


def _lane_init(s: _Setup, params: PolicyParams, carry: StepCarry, cand_chunks: jax.Array) -> tuple:
  """``BranchFn.lane_init``: (the condition (T_o, obs_dim) at ``carry``, the continuation's state
  there, the candidates' raw actions (N, T_a, act_dim))."""
  c = s.policy.config
  cond = s.policy.cond_from_obs(params, carry.history[None])
  return (cond.reshape(c.obs_horizon, c.obs_dim), s.cont.init(params, carry.state),
          s.policy.executed(params, cand_chunks))


def _from_state(s: _Setup, params: PolicyParams, carry: StepCarry, call, cand_chunks: jax.Array,
                key_cont: jax.Array) -> BranchResult:
  """``BranchFn.from_state``: the N x R branches of ``cand_chunks`` (N, T_p, act_dim) from ``carry``."""
  _check_chunks(s, cand_chunks)
  _check_concrete_call(call, s.num_calls)
  call = jnp.asarray(call, jnp.int32)
  obs, ctrl0, cand_actions = _lane_init(s, params, carry, cand_chunks)

  def lane(actions: jax.Array, r: jax.Array):
    final = _continue_lane(s, params, carry, call, ctrl0, actions, jax.random.fold_in(key_cont, r))
    return final.success_step, final.history[-1]

  over_r = jax.vmap(lane, in_axes=(None, 0))
  success_step, final_obs = jax.vmap(over_r, in_axes=(0, None))(cand_actions, jnp.arange(s.num_continuations))
  return BranchResult(success=success_step <= s.horizon, success_step=success_step, cand_chunks=cand_chunks,
                      obs=obs, valid=~carry.done, final_obs=final_obs)


def _from_chunks(s: _Setup, params: PolicyParams, episode_key: jax.Array, call, cand_chunks: jax.Array,
                 key: jax.Array, prefix_chunks: Optional[jax.Array] = None) -> BranchResult:
  """``BranchFn.from_chunks``: the replayed state's branches of the given candidates."""
  _check_chunks(s, cand_chunks)
  _check_concrete_call(call, s.num_calls)
  _, key_cont = jax.random.split(key)
  return _from_state(s, params, _replay(s, params, episode_key, call, prefix_chunks), call, cand_chunks, key_cont)


def _candidates(s: _Setup, params: PolicyParams, carry: StepCarry, key: jax.Array) -> tuple[jax.Array, jax.Array]:
  """``BranchFn.candidates``: (the N candidates (N, T_p, act_dim) sampled at ``carry`` with
  ``fold_in(key_cand, n)``, the continuation key ``key_cont``), ``key_cand, key_cont = split(key)``."""
  key_cand, key_cont = jax.random.split(key)
  cond = s.policy.cond_from_obs(params, carry.history[None])
  keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key_cand, jnp.arange(s.num_candidates))
  chunks = jax.vmap(lambda k: s.policy.sample_chunk(params, cond, k, guide_mask=s.no_guide,
                                                    stochastic_steps=s.stochastic_steps)[0])(keys)
  return chunks, key_cont


def _at_state(s: _Setup, params: PolicyParams, carry: StepCarry, call, key: jax.Array) -> BranchResult:
  """``BranchFn.at_state``: N candidates (N, T_p, act_dim) sampled at ``carry``, then their branches."""
  chunks, key_cont = _candidates(s, params, carry, key)
  return _from_state(s, params, carry, call, chunks, key_cont)


def make_branch_fn(env: Env, policy: DiffusionPolicy, *, horizon: int, num_candidates: int,
                   num_continuations: int, continuation: Optional[Continuation] = None,
                   stochastic_steps: int = 1) -> BranchFn:
  """Builds the pure branch functions for one env, policy and horizon.

  Args:
    env: the brax Env the rollouts ran in (same config, e.g. ``make_env("square")``).
    policy: the DiffusionPolicy.
    horizon: env steps per episode, as in the rollouts (``env.episode_length`` there).
    num_candidates: N candidate chunks per state.
    num_continuations: R continuation seeds per candidate.
    continuation: after the candidate chunk; default ``policy_continuation(policy)``.
    stochastic_steps: the sampler's M for the re-sampled prefix, the candidates and the default
      continuation; a re-sampled prefix replays the rollouts only with the rollouts' value (1).

  Returns:
    A ``BranchFn`` (see there). Every function is unbatched and pure; vmap or ``run_branches``
    batch it over states.
  """
  _check_positive(horizon=horizon, num_candidates=num_candidates, num_continuations=num_continuations)
  check_env_policy(env, policy, horizon)
  c = policy.config
  L = num_calls(horizon, c.action_horizon)
  env_step = make_env_step(env, horizon=horizon)
  cont = policy_continuation(policy, stochastic_steps=stochastic_steps) if continuation is None else continuation
  s = _Setup(env=env, policy=policy, env_step=env_step, cont=cont, horizon=horizon, num_calls=L,
             num_candidates=num_candidates, num_continuations=num_continuations, stochastic_steps=stochastic_steps,
             no_guide=jnp.zeros((c.num_sampling_steps,), bool))

  def replay(params: PolicyParams, episode_key: jax.Array, call,
             prefix_chunks: Optional[jax.Array] = None) -> StepCarry:
    return _replay(s, params, episode_key, call, prefix_chunks)

  def from_state(params: PolicyParams, carry: StepCarry, call, cand_chunks: jax.Array,
                 key_cont: jax.Array) -> BranchResult:
    return _from_state(s, params, carry, call, cand_chunks, key_cont)

  def from_chunks(params: PolicyParams, episode_key: jax.Array, call, cand_chunks: jax.Array,
                  key: jax.Array, prefix_chunks: Optional[jax.Array] = None) -> BranchResult:
    return _from_chunks(s, params, episode_key, call, cand_chunks, key, prefix_chunks)

  def at_state(params: PolicyParams, carry: StepCarry, call, key: jax.Array) -> BranchResult:
    return _at_state(s, params, carry, call, key)

  def branch(params: PolicyParams, episode_key: jax.Array, call, key: jax.Array,
             prefix_chunks: Optional[jax.Array] = None) -> BranchResult:
    return _at_state(s, params, _replay(s, params, episode_key, call, prefix_chunks), call, key)

  def candidates(params: PolicyParams, carry: StepCarry, key: jax.Array) -> tuple:
    return _candidates(s, params, carry, key)

  def lane_call(params: PolicyParams, cs: Any, carry: StepCarry, j, call, actions: jax.Array,
                key_r: jax.Array) -> tuple:
    return _lane_call(s, params, cs, carry, j, call, actions, key_r)

  return BranchFn(branch=branch, from_chunks=from_chunks, from_state=from_state, at_state=at_state,
                  replay=replay, candidates=candidates, lane_init=lambda params, carry, chunks: _lane_init(s, params, carry, chunks),
                  lane_call=lane_call, num_calls=L, horizon=int(horizon), num_candidates=num_candidates,
                  num_continuations=num_continuations)


def _state_sharding():
  """(sharding of a leading state axis over the local devices, replicated sharding, device count)."""
  devices = jax.local_devices()
  mesh = jax.sharding.Mesh(np.asarray(devices), ("states",))
  spec = jax.sharding.PartitionSpec
  return (jax.sharding.NamedSharding(mesh, spec("states")), jax.sharding.NamedSharding(mesh, spec()),
          len(devices))


@functools.lru_cache(maxsize=16)
def _batched(branch_fn: BranchFn, start: str) -> Callable:
  """The jitted, vmapped branch of a chunk of states, each given by ``start``: "resample" (episode
  key data, call, key data), "prefix" (the same and the bag's chunks) or "state" (carry, call, key data)."""
  if start == "state":
    def at(params, carry, call, key_data):
      return branch_fn.at_state(params, carry, call, jax.random.wrap_key_data(key_data))
    return jax.jit(jax.vmap(at, in_axes=(None, 0, 0, 0)))

  def one(params, episode_key_data, call, key_data, prefix_chunks=None):
    return branch_fn.branch(params, jax.random.wrap_key_data(episode_key_data), call,
                            jax.random.wrap_key_data(key_data), prefix_chunks)
  return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0) + ((0,) if start == "prefix" else ())))


def _key_data(keys) -> np.ndarray:
  """(S, 2) uint32 key data from typed keys or key data."""
  if hasattr(keys, "dtype") and jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
    keys = jax.random.key_data(keys)
  return np.asarray(keys, np.uint32)


def _check_call_array(calls) -> np.ndarray:
  """``calls`` as a non-empty (S,) integer array, or ValueError."""
  calls = np.asarray(calls)
  if calls.ndim != 1 or calls.shape[0] == 0:
    raise ValueError(f"calls must be a non-empty (S,) array of call indices, got shape {calls.shape}")
  if not np.issubdtype(calls.dtype, np.integer):
    raise ValueError(f"calls must be integers, got dtype {calls.dtype}")
  return calls


def _check_call_range(branch_fn: BranchFn, calls: np.ndarray) -> None:
  """ValueError naming the first call index outside the episode's 0..L-1."""
  L = branch_fn.num_calls
  bad = np.flatnonzero((calls < 0) | (calls >= L))
  if bad.size:
    raise ValueError(f"calls[{bad[0]}]={calls[bad[0]]} is beyond the horizon: valid call indices are "
                     f"0..{L - 1} (horizon {branch_fn.horizon})")


def _check_states(branch_fn: BranchFn, calls, episode_keys, prefix_chunks, valid_length) -> tuple:
  """Validates ``run_branches``' per-state arguments against each other and the horizon.

  Returns:
    (calls (S,) ints, episode_keys (S, 2) uint32 key data, prefix_chunks (S, L, T_p, act_dim)
    float32 or None).
  """
  calls = _check_call_array(calls)
  episode_keys = _key_data(episode_keys)
  S = calls.shape[0]
  if episode_keys.shape != (S, 2):
    raise ValueError(f"episode_keys must be (S={S},) keys or (S, 2) key data, got {episode_keys.shape}")
  _check_call_range(branch_fn, calls)
  L = branch_fn.num_calls
  if prefix_chunks is not None:
    prefix_chunks = np.asarray(prefix_chunks, np.float32)
    if prefix_chunks.shape[:2] != (S, L) or prefix_chunks.ndim != 4:
      raise ValueError(f"prefix_chunks must be (S={S}, L={L}, T_p, act_dim), got {prefix_chunks.shape}")
  if valid_length is not None:
    valid_length = np.asarray(valid_length)
    if valid_length.shape != (S,):
      raise ValueError(f"valid_length must be (S={S},), got {valid_length.shape}")
    bad = np.flatnonzero(calls >= valid_length)
    if bad.size:
      raise ValueError(f"calls[{bad[0]}]={calls[bad[0]]} is beyond the bag's valid calls "
                       f"(valid_length {valid_length[bad[0]]})")
  return calls, episode_keys, prefix_chunks


def _checkpoint_groups(params: PolicyParams, ckpt_index, calls: np.ndarray) -> list:
  """The states by checkpoint: [(checkpoint index, or None for shared params, state indices)], the
  indices of each group sorted by call index (stable). ``calls`` (S,); ``ckpt_index`` (S,) or None."""
  S = calls.shape[0]
  if ckpt_index is None:
    groups = [(None, np.arange(S))]
  else:
    ckpt_index = np.asarray(ckpt_index)
    num_ckpt = jax.tree.leaves(params)[0].shape[0]
    if ckpt_index.shape != (S,) or not np.issubdtype(ckpt_index.dtype, np.integer):
      raise ValueError(f"ckpt_index must be (S={S},) integers, got {ckpt_index.shape} {ckpt_index.dtype}")
    if ckpt_index.min() < 0 or ckpt_index.max() >= num_ckpt:
      raise ValueError(f"ckpt_index must be in [0, {num_ckpt}) (the params' checkpoint axis), got "
                       f"[{ckpt_index.min()}, {ckpt_index.max()}]")
    groups = [(int(ci), np.flatnonzero(ckpt_index == ci)) for ci in np.unique(ckpt_index)]
  # Batches of similar call indices: a vmapped while loop runs as long as its longest lane.
  return [(ci, idx[np.argsort(calls[idx], kind="stable")]) for ci, idx in groups]


class BatchStore(NamedTuple):
  """Where finished batches of a long branch run are kept, so an interrupted run resumes after them
  (the caller does the file I/O, e.g. ``pipeline/branches.py``). ``load(i, digest)`` returns batch
  i's arrays (a dict of BranchResult's fields) if it holds them under ``digest``, else None;
  ``save(i, digest, arrays)`` keeps them. The digest covers the batch's per-state arguments."""
  load: Callable[[int, str], Optional[dict]]
  save: Callable[[int, str, dict], None]


def _run_batches(fn: Callable, params: PolicyParams, work, per_state: tuple, size: int, sharded, replicated,
                num_states: int, store: Optional[BatchStore] = None, salt: str = "") -> BranchResult:
  """Runs ``fn`` (``_batched``) on each (checkpoint or None, state indices) batch of ``work``.

  Each batch is padded to ``size`` states with copies of its first; ``per_state`` holds the
  per-state arrays (or pytrees of them) with a leading (S,) axis, ``fn``'s arguments after the
  params. With ``store`` a batch it holds (same digest: ``salt``, the checkpoint, the per-state
  arguments) is taken from it and every batch run is saved to it. Returns the BranchResult of NumPy arrays (S, ...), the padding dropped.
  """
  out, last_ci, p = None, object(), None
  names = [f.name for f in dataclasses.fields(BranchResult)]
  for i, (ci, idx) in enumerate(work):
    padded = np.concatenate([idx, np.repeat(idx[:1], size - len(idx))])
    host = [jax.tree.map(lambda a: np.asarray(a)[padded], x) for x in per_state]
    digest = checkpoint.array_digest(jax.tree.leaves(host), prefix=f"{salt}|{ci!r}") if store is not None else ""
    kept = store.load(i, digest) if store is not None else None
    if kept is not None and all(k in kept for k in names):
      res = BranchResult(**{k: kept[k] for k in names})
    else:
      if ci != last_ci:
        p = jax.device_put(params if ci is None else jax.tree.map(lambda a: a[ci], params), replicated)
        last_ci = ci
      res = jax.device_get(fn(p, *[jax.device_put(h, sharded) for h in host]))
      if store is not None:
        store.save(i, digest, {k: getattr(res, k) for k in names})
    if out is None:
      out = jax.tree.map(lambda a: np.zeros((num_states,) + a.shape[1:], a.dtype), res)
    out = jax.tree.map(lambda o, a: _put(o, idx, np.asarray(a)[:len(idx)]), out, res)
  return out


def run_branches(branch_fn: BranchFn, params: PolicyParams, episode_keys, calls, key: jax.Array, *,
                 ckpt_index=None, prefix_chunks=None, valid_length=None, batch: int = 256,
                 desc: Optional[str] = None, store: Optional[BatchStore] = None) -> BranchResult:
  """Runs the branches of S states: vmapped batches of states, sharded over the local devices.

  Params per state: with ``ckpt_index`` the states are grouped by checkpoint on the host and each
  group runs with its checkpoint's params shared by the whole batch (gathering a U-Net per state
  inside the vmap would copy its weights S times and turn every matmul into a batched one). All
  batches have one size (``even_batches`` of the largest group, a multiple of the device count),
  so one program is compiled; short batches are padded with copies of their first state, whose
  results are dropped. State s uses the branch key ``fold_in(key, s)`` whatever the batching.

  Args:
    branch_fn: from ``make_branch_fn``.
    params: PolicyParams; with ``ckpt_index``, stacked with a leading checkpoint axis C.
    episode_keys: (S,) typed keys or (S, 2) uint32 key data: the episodes' rollout keys (the
      rollouts stage's episode i is ``split(fold_in(key(seed), 2), n)[i]`` for every checkpoint).
    calls: (S,) int call index of each state, in [0, L).
    key: PRNG key of the branches.
    ckpt_index: (S,) int index into params' checkpoint axis, or None for shared params.
    prefix_chunks: optional (S, L, T_p, act_dim) the states' bag ``act_chunks`` (normalised): the
      prefix executes the rollout's recorded chunks instead of sampling them again (see
      ``make_branch_fn``); None re-samples them from the episode keys.
    valid_length: optional (S,) number of valid calls of each state's bag (``mask.sum(-1)``);
      a call at or past it raises.
    batch: at most this many states per compiled call (a batch of states; the config's
      ``branches.chunk``).
    desc: a tqdm progress-bar label, or None for no bar.
    store: optional BatchStore: each finished batch is kept there, and a batch it already holds
      with the same per-state arguments is taken from it instead of run (an interrupted run resumes).

  Returns:
    BranchResult of NumPy arrays with a leading state axis S, in the order of ``calls``.
  """
  calls, episode_keys, prefix_chunks = _check_states(branch_fn, calls, episode_keys, prefix_chunks, valid_length)
  start = "resample" if prefix_chunks is None else "prefix"
  return _run_states(branch_fn, start, params, calls, key, ckpt_index, batch, desc,
                     (episode_keys,), () if prefix_chunks is None else (prefix_chunks,), store)


def run_branches_at(branch_fn: BranchFn, params: PolicyParams, states: StepCarry, calls, key: jax.Array, *,
                    ckpt_index=None, batch: int = 256, desc: Optional[str] = None,
                    store: Optional[BatchStore] = None, lanes: int = 0) -> BranchResult:
  """``run_branches`` from given states: no prefix replay, each branch starts from ``states``.

  Args:
    states: StepCarry with leaves (S, ...): each state's carry before its call, e.g. a rollout's
      ``RolloutResult.states`` (``record_calls``) gathered per state. The branched state is then
      the recorded one exactly, whatever XLA makes of another program's physics.
    calls: (S,) the call index each carry was recorded before.
    The other arguments and the keys are ``run_branches``': state s uses ``fold_in(key, s)``,
    split into candidate and continuation keys as ``BranchFn.at_state`` does, so a state whose
    replay is exact gives the same branches either way.
    store: a BatchStore: finished batches are kept there and a rerun takes them back (resume).
    lanes: 0 runs each batch as one vmapped while loop (it lasts as long as the batch's longest
      branch); K > 0 runs the batch's S x N x R branches on K refilled lanes
      (``rollout.branch_lanes``: a finished branch's lane takes the next one). The outcomes agree
      up to XLA's rounding in the other program; stored batches of one are not taken by the other.
  """
  calls = _check_call_array(calls)
  _check_call_range(branch_fn, calls)
  lead = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(states)}
  if lead != {calls.size}:
    raise ValueError(f"states must have a leading axis S={calls.size} (one carry per call), got {sorted(lead, key=str)}")
  if not isinstance(lanes, (int, np.integer)) or lanes < 0:
    raise ValueError(f"lanes must be a non-negative integer (0: no lane refill), got {lanes!r}")
  return _run_states(branch_fn, "state", params, calls, key, ckpt_index, batch, desc, (states,), (), store,
                     lanes=int(lanes))


def _run_states(branch_fn: BranchFn, start: str, params, calls: np.ndarray, key, ckpt_index, batch: int, desc,
                before: tuple, after: tuple, store: Optional[BatchStore] = None, lanes: int = 0) -> BranchResult:
  """The batched, sharded run of ``_batched(branch_fn, start)`` (or, from states with ``lanes``,
  the lane refill's) on S states; per-state arguments ``before`` + (calls, branch keys) + ``after``."""
  S = calls.shape[0]
  groups = _checkpoint_groups(params, ckpt_index, calls)
  state_keys = np.asarray(jax.random.key_data(
      jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(S))), np.uint32)
  sharded, replicated, ndev = _state_sharding()
  size, _ = even_batches(max(len(idx) for _, idx in groups), batch, ndev)
  work = [(ci, idx[s:s + size]) for ci, idx in groups for s in range(0, len(idx), size)]
  if desc is not None:
    from tqdm.auto import tqdm
    work = tqdm(work, desc=desc, unit="batch", leave=False)
  per_state = before + (calls.astype(np.int32), state_keys) + after
  # What the digest of a stored batch adds to its per-state arguments: how the branches run.
  salt = (f"{start}|L={branch_fn.num_calls}|H={branch_fn.horizon}|N={branch_fn.num_candidates}"
          f"|R={branch_fn.num_continuations}")
  fn = _batched(branch_fn, start)
  if lanes:
    from ppguide_jax.rollout.branch_lanes import batched_refill  # it imports this module
    fn, salt = batched_refill(branch_fn, lanes), salt + f"|lanes={lanes}"
  return _run_batches(fn, params, work, per_state, size, sharded, replicated, S, store, salt)


def _put(out: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
  out[idx] = values
  return out


@struct.dataclass
class StateSelection:
  """States chosen along the rollouts' bags (NumPy arrays of length S).

  Attributes:
    bag: (S,) int bag index.
    call: (S,) int call index within the bag (a valid call).
    position: (S,) float, the relative position along the bag's valid calls that chose the call.
    success: (S,) bool, the bag's outcome.
  """
  bag: np.ndarray
  call: np.ndarray
  position: np.ndarray
  success: np.ndarray


def _spread_pairs(bags: np.ndarray, slots, pick, rng: np.random.Generator) -> list:
  """Unique (bag, call, slot) triples of one outcome class, each bag used once per pass.

  In pass p the k-th bag (shuffled) takes slot (k + p + shift) mod P, so every pass spreads its
  states evenly over the slots; ``pick(bag, slot)`` is the slot's call in that bag, or None when
  the bag has no such call.
  """
  order = rng.permutation(bags)
  shift = int(rng.integers(len(slots)))
  seen, out = set(), []
  for p in range(len(slots)):
    for k, b in enumerate(order):
      slot = slots[(k + p + shift) % len(slots)]
      call = pick(b, slot)
      if call is not None and (b, call) not in seen:
        seen.add((b, call))
        out.append((int(b), call, float(slot)))
  return out


def _class_pairs(bags: np.ndarray, valid: list, positions: np.ndarray, rng: np.random.Generator) -> list:
  """(bag, call, position) at relative positions of each bag's valid calls."""
  def pick(b, pos):
    v = valid[b]
    return int(v[min(int(np.floor(pos * len(v))), len(v) - 1)])
  return _spread_pairs(bags, positions, pick, rng)


def _call_pairs(bags: np.ndarray, valid: list, calls: np.ndarray, rng: np.random.Generator) -> list:
  """(bag, call, call) at absolute call indices, for the calls valid in the bag."""
  valid_calls = {int(b): set(valid[b].tolist()) for b in bags}  # once per bag, not once per (pass, bag)
  return _spread_pairs(bags, calls, lambda b, c: int(c) if int(c) in valid_calls[int(b)] else None, rng)


def select_states(bags_success, mask, num_states: int, key, *,
                  positions: Sequence[float] = tuple(np.linspace(0.1, 0.9, 9)),
                  calls: Sequence[int] = ()) -> StateSelection:
  """A seeded host-side choice of S (bag, call) states spread along the episodes.

  Each state's call is at a relative position of its bag's valid calls (call =
  valid_calls[floor(position * num_valid)]); the states are split half and half between
  successful and failed bags where both exist (the rest from the other class when one runs out
  of distinct (bag, call) pairs), each bag used once before any is used twice.

  Args:
    bags_success: (B,) bool bag outcomes.
    mask: (B, L) bool valid calls of each bag.
    num_states: S.
    key: a jax PRNG key or an int seed.
    positions: relative positions in [0, 1).
    calls: absolute call indices (e.g. the calls before the expert's task is done: decision
      states); when given, ``positions`` is not used, a state's call is one of these among its
      bag's valid calls, and ``StateSelection.position`` holds the call index.

  Returns:
    StateSelection sorted by (bag, call).
  """
  success = np.asarray(bags_success, bool)
  mask = np.asarray(mask, bool)
  if not isinstance(num_states, (int, np.integer)) or num_states < 1:
    raise ValueError(f"num_states must be a positive integer, got {num_states!r}")
  if mask.ndim != 2 or success.shape != (mask.shape[0],):
    raise ValueError(f"mask must be (B, L) and bags_success (B,), got {mask.shape} and {success.shape}")
  by_call = len(calls) > 0
  positions = np.asarray(calls if by_call else positions, np.float64)
  if by_call and (positions.ndim != 1 or positions.min() < 0 or np.any(positions != np.round(positions))):
    raise ValueError(f"calls must be a list of call indices >= 0, got {tuple(calls)}")
  if not by_call and (positions.ndim != 1 or positions.size == 0 or positions.min() < 0 or positions.max() >= 1):
    raise ValueError(f"positions must be a non-empty list of relative positions in [0, 1), got {positions}")
  if isinstance(key, (int, np.integer)):
    rng = np.random.default_rng(int(key))
  else:
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
  valid = [np.flatnonzero(m) for m in mask]
  usable = np.array([len(v) > 0 for v in valid], bool)
  pick = _call_pairs if by_call else _class_pairs
  pools = [pick(np.flatnonzero(usable & (success == cls)), valid, positions, rng) for cls in (True, False)]
  capacity = len(pools[0]) + len(pools[1])
  if num_states > capacity:
    raise ValueError(f"num_states={num_states} exceeds the {capacity} distinct (bag, call) states the bags "
                     f"give at {len(positions)} {'calls' if by_call else 'positions'}")
  want = [num_states // 2, num_states - num_states // 2] if pools[0] and pools[1] else \
         [num_states if pools[0] else 0, num_states if pools[1] else 0]
  # A class short of pairs hands its remainder to the other one.
  for a, b in ((0, 1), (1, 0)):
    if want[a] > len(pools[a]):
      want[b] += want[a] - len(pools[a])
      want[a] = len(pools[a])
  chosen = sorted(pools[0][:want[0]] + pools[1][:want[1]])
  bag = np.array([t[0] for t in chosen], np.int64)
  return StateSelection(bag=bag, call=np.array([t[1] for t in chosen], np.int64),
                        position=np.array([t[2] for t in chosen], np.float64), success=success[bag])
