"""Closed-loop, action-chunked rollouts of a diffusion policy in a brax ``Env``.

Every T_a env steps the policy samples a T_p chunk from the last T_o observations (the first
observation repeated at the start, as in Diffusion Policy) and the env executes
``chunk[T_o-1 : T_o-1+T_a]``. One ``lax.scan`` runs over policy calls with an inner scan over
the executed steps. Episodes stop counting at success: later steps and calls are masked out.
Each episode returns its success flag, the step of success and its trajectory bag (the
normalised (obs chunk, action chunk) of each call with a validity mask).

The same episode index gets the same key whatever the policy or guidance, so different methods
are compared on the same initial states and the same sampling noise (paired evaluation).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from ppguide_jax.mil.bags import Bags
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams

# guidance_builder(guide_args) -> guidance(cond, x_k, k) -> delta_eps, or None for no guidance.
GuidanceBuilder = Callable[[Any], Optional[Callable]]


@struct.dataclass
class RolloutResult:
  """Per-episode outcome.

  Attributes:
    success: (..., E) bool, succeeded within the horizon.
    success_step: (..., E) int32, number of env steps until success (horizon + 1 if never).
    bags: the trajectory bags, leading axes (..., E).
    metrics: the env's ``state.metrics`` at the horizon, leaves (..., E) (e.g. the fork task's
      ``route``: the decision an episode took, beside its success).
    states: with ``record_calls`` (K calls), the ``StepCarry`` before each of those calls, leaves
      (..., E, K, ...): the exact simulator state a branch can start from (``branch.run_branches_at``);
      None otherwise.
    call_shift: with ``measure_shift``, (..., E, L) float32: at every call, the RMS difference
      (normalised action units) between the executed chunk and the unguided chunk the same policy
      samples from the same state with the same key (DP's chunk there); 0 for DP itself. Only the
      calls where ``bags.mask`` is True were executed. None otherwise.
  """
  success: jax.Array
  success_step: jax.Array
  bags: Bags
  metrics: Any = None
  states: Any = None
  call_shift: Any = None


def num_calls(horizon: int, action_horizon: int) -> int:
  """Policy calls per episode: ceil(horizon / T_a)."""
  return math.ceil(horizon / action_horizon)


@struct.dataclass
class StepCarry:
  """The state of one episode between env steps (the carry of ``make_episode``'s scans).

  Attributes:
    state: the brax env State.
    history: (T_o, obs_dim) raw observations, oldest first.
    done: () bool, the episode has succeeded or reached the horizon.
    t: () int32, env steps executed since the reset.
    success_step: () int32, the step of success (horizon + 1 while not yet).
  """
  state: Any
  history: jax.Array
  done: jax.Array
  t: jax.Array
  success_step: jax.Array


def initial_carry(env: Env, key_reset: jax.Array, *, obs_horizon: int, horizon: int) -> StepCarry:
  """The carry after ``env.reset(key_reset)``: the first observation repeated T_o times."""
  state = env.reset(key_reset)
  history = jnp.repeat(state.obs[None], obs_horizon, axis=0)
  return StepCarry(state=state, history=history, done=jnp.zeros((), bool), t=jnp.zeros((), jnp.int32),
                   success_step=jnp.full((), horizon + 1, jnp.int32))


def make_env_step(env: Env, *, horizon: int) -> Callable[[StepCarry, jax.Array], tuple[StepCarry, None]]:
  """``env_step(carry, action (act_dim,) raw) -> (carry, None)``, a scan body with success masking.

  Steps after success or past the horizon still run (static shapes) but change neither ``done``
  nor ``success_step``.
  """
  def env_step(carry: StepCarry, action: jax.Array) -> tuple[StepCarry, None]:
    state = env.step(carry.state, action)
    t = carry.t + 1
    history = jnp.concatenate([carry.history[1:], state.obs[None]], axis=0)
    newly = (state.metrics["success"] > 0) & ~carry.done & (t <= horizon)
    success_step = jnp.where(newly, t, carry.success_step)
    done = carry.done | newly | (t >= horizon)
    return StepCarry(state=state, history=history, done=done, t=t, success_step=success_step), None

  return env_step


def execute_actions(env_step: Callable, carry: StepCarry, actions: jax.Array) -> StepCarry:
  """Runs ``actions`` (T, act_dim) raw through ``env_step`` (one ``lax.scan``)."""
  carry, _ = jax.lax.scan(env_step, carry, actions)
  return carry


def make_policy_call(policy: DiffusionPolicy, env_step: Callable, params: PolicyParams, *,
                     guidance: Optional[Callable] = None, guide_mask: Optional[jax.Array] = None,
                     stochastic_steps: int = 1, score_fn: Optional[Callable] = None,
                     num_candidates: int = 1) -> Callable:
  """``policy_call(carry, key_call) -> (carry, (obs_chunk, chunk, valid))``, one policy call.

  Samples a chunk from the carry's observation history and executes its T_a actions. With
  ``score_fn`` (``score(cond (N, cond_dim), chunks (N, T_p, act_dim)) -> (N,)``) the call samples
  ``num_candidates`` chunks and executes the best-scored (``guidance.rerank``; N = 1 is the plain
  call exactly).
  obs_chunk: (T_o, obs_dim) normalised condition; chunk: (T_p, act_dim) normalised; valid: ()
  bool, the episode was not done before the call.
  """
  c = policy.config

  def sample(cond, key_call):
    return policy.sample_chunk(params, cond, key_call, guidance=guidance, guide_mask=guide_mask,
                               stochastic_steps=stochastic_steps)

  def policy_call(carry: StepCarry, key_call: jax.Array):
    valid = ~carry.done
    cond = policy.cond_from_obs(params, carry.history[None])
    if score_fn is None:
      chunk = sample(cond, key_call)
    else:
      from ppguide_jax.guidance.rerank import rerank_chunk
      chunk = rerank_chunk(sample, score_fn, cond, key_call, num_candidates)
    carry = execute_actions(env_step, carry, policy.executed(params, chunk)[0])
    obs_chunk = cond.reshape(c.obs_horizon, c.obs_dim)
    return carry, (obs_chunk, chunk[0], valid)

  return policy_call


def check_env_policy(env: Env, policy: DiffusionPolicy, horizon: int) -> None:
  """Raises ValueError when the horizon is < 1 or the policy's sizes do not match the env's."""
  c = policy.config
  if horizon < 1:
    raise ValueError(f"horizon must be >= 1, got {horizon}")
  if env.observation_size != c.obs_dim or env.action_size != c.act_dim:
    raise ValueError(f"policy is for obs_dim={c.obs_dim}, act_dim={c.act_dim} but the env has "
                     f"observation_size={env.observation_size}, action_size={env.action_size}")


def make_episode(env: Env, policy: DiffusionPolicy, *, horizon: int, stochastic_steps: int = 1,
                 guidance_builder: Optional[GuidanceBuilder] = None,
                 score_builder: Optional[Callable[[Any], Callable]] = None, num_candidates: int = 1,
                 record_calls: Sequence[int] = (), progress: Optional[Callable[[int], None]] = None,
                 measure_shift: bool = False) -> Callable:
  """Builds the pure single-episode function.

  Returns:
    ``episode(params, key, guide_mask, guide_args) -> RolloutResult`` with unbatched outputs
    (success (), success_step (), bags with leading axis max_calls dropped into (L, ...)).
    ``guide_mask`` is the sampler's (S,) per-step mask; ``guide_args`` goes to
    ``guidance_builder`` (e.g. classifier params and the weights w_sr, w_fr) and to
    ``score_builder`` (re-ranking: ``score_builder(guide_args) -> score_fn`` and ``num_candidates``
    static; see ``make_policy_call``).
    The episode is a function of its key: ``key_reset, key_policy = split(key)``, call c uses
    ``split(key_policy, L)[c]`` (``branch.py`` replays a prefix from these keys).
    ``record_calls`` (static call indices in [0, L)): ``RolloutResult.states`` holds the carry
    before each of them, taken from the same scan (the other outputs are unchanged).
    ``progress``: a host function called with the call index c after every call (a
    ``jax.debug.callback`` of the scan's unbatched counter: once per call, however many episodes
    and checkpoints are vmapped), for a progress line of a long compiled rollout.
    ``measure_shift``: also sample the unguided chunk at every call (same state, same key; one
    more sampler pass per call, never executed) and return the executed chunk's RMS difference
    from it in ``RolloutResult.call_shift`` (the other outputs are unchanged).
  """
  c = policy.config
  check_env_policy(env, policy, horizon)
  calls = num_calls(horizon, c.action_horizon)
  env_step = make_env_step(env, horizon=horizon)
  record = tuple(int(i) for i in record_calls)
  if any(not 0 <= i < calls for i in record):
    raise ValueError(f"record_calls {record} must lie in 0..{calls - 1} (L = ceil(horizon / T_a) = {calls})")

  def episode(params: PolicyParams, key: jax.Array, guide_mask: jax.Array, guide_args: Any) -> RolloutResult:
    key_reset, key_policy = jax.random.split(key)
    init = initial_carry(env, key_reset, obs_horizon=c.obs_horizon, horizon=horizon)
    guidance = guidance_builder(guide_args) if guidance_builder is not None else None
    score_fn = score_builder(guide_args) if score_builder is not None else None
    policy_call = make_policy_call(policy, env_step, params, guidance=guidance, guide_mask=guide_mask,
                                   stochastic_steps=stochastic_steps, score_fn=score_fn,
                                   num_candidates=num_candidates)

    def shift_from_unguided(key_call, obs_chunk, chunk):
      # obs_chunk is the call's own normalised condition, reshaped: the same state, the same key.
      ref = policy.sample_chunk(params, obs_chunk.reshape(1, -1), key_call, stochastic_steps=stochastic_steps)[0]
      return jnp.sqrt(jnp.mean(jnp.square(chunk - ref)))

    def body(carry, xs):
      i, key_call = xs
      new, out = policy_call(carry, key_call)
      if progress is not None:
        jax.debug.callback(progress, i)
      shift = shift_from_unguided(key_call, out[0], out[1]) if measure_shift else None
      return new, (out, carry if record else None, shift)

    final, ((obs_chunks, act_chunks, mask), before, shifts) = jax.lax.scan(
        body, init, (jnp.arange(calls), jax.random.split(key_policy, calls)))
    success = final.success_step <= horizon
    states = jax.tree.map(lambda x: x[jnp.asarray(record)], before) if record else None
    return RolloutResult(success=success, success_step=final.success_step,
                         bags=Bags(obs_chunks=obs_chunks, act_chunks=act_chunks, mask=mask, success=success),
                         metrics=final.state.metrics, states=states, call_shift=shifts)

  return episode


def rollout(env: Env, policy: DiffusionPolicy, params: PolicyParams, key: jax.Array, num_episodes: int, *,
            horizon: Optional[int] = None, stochastic_steps: int = 1,
            guidance_builder: Optional[GuidanceBuilder] = None, guide_args: Any = None,
            guide_mask: Optional[jax.Array] = None, stacked_params: bool = False,
            record_calls: Sequence[int] = (), progress: Optional[Callable[[int], None]] = None) -> RolloutResult:
  """Runs ``num_episodes`` episodes in parallel (vmap over seeds), optionally over checkpoints.

  Args:
    env: a brax Env (e.g. ``make_env("square")``).
    policy: the DiffusionPolicy.
    params: PolicyParams; with ``stacked_params`` every leaf has a leading checkpoint axis C.
    key: PRNG key; episode i uses ``split(key, num_episodes)[i]`` for every checkpoint.
    num_episodes: E.
    horizon: env steps per episode (default ``env.episode_length``).
    stochastic_steps: M of stochastic sampling (1 = off).
    guidance_builder, guide_args: see ``make_episode``; guide_args is shared by all episodes.
    guide_mask: (S,) per-denoising-step guidance mask; default all False (no guidance).
    stacked_params: vmap over a leading checkpoint axis of ``params``.
    record_calls: static call indices whose pre-call carries go to ``RolloutResult.states``.
    progress: a host function called with each call index as the episodes pass it (``make_episode``).

  Returns:
    RolloutResult with leading axes (E,) or (C, E); bags have (…, L, T_o, obs_dim) and
    (…, L, T_p, act_dim) chunks, L = ceil(horizon / T_a).
  """
  horizon = int(env.episode_length if horizon is None else horizon)
  if guide_mask is None:
    guide_mask = jnp.zeros((policy.config.num_sampling_steps,), bool)
  episode = make_episode(env, policy, horizon=horizon, stochastic_steps=stochastic_steps,
                         guidance_builder=guidance_builder, record_calls=record_calls, progress=progress)
  keys = jax.random.split(key, num_episodes)
  over_seeds = jax.vmap(episode, in_axes=(None, 0, None, None))
  if stacked_params:
    over_seeds = jax.vmap(over_seeds, in_axes=(0, None, None, None))
  return over_seeds(params, keys, guide_mask, guide_args)


def jit_rollout(env: Env, policy: DiffusionPolicy, num_episodes: int, **static) -> Callable:
  """A jitted ``fn(params, key, guide_mask=None, guide_args=None) -> RolloutResult`` (see ``rollout``)."""
  def fn(params, key, guide_mask=None, guide_args=None):
    return rollout(env, policy, params, key, num_episodes, guide_mask=guide_mask, guide_args=guide_args, **static)
  return jax.jit(fn)
