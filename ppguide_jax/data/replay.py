"""Per-step trajectories of finished episodes, rebuilt from their keys and executed actions.

``rollout`` returns trajectory bags (one instance per policy call), not every env step; videos
and robomimic-format files need every step's observation and MuJoCo state. An episode is
deterministic in its reset key and its actions, so it can be replayed open-loop: the reset key
of episode i is ``split(split(key, E)[i])[0]`` in both ``rollout`` and ``generate_demos``
(``episode_reset_keys``), and a rollout's executed actions are the unnormalised
``chunk[T_o - 1 : T_o - 1 + T_a]`` of each call's stored chunk (``executed_actions``).

Nothing in ``rollout/episode.py`` changes: the replay is a separate pure function (one ``lax.scan``
over the actions). Its states equal the rollout's up to floating-point differences between
two compilations of the same physics (tests/test_replay.py: within 1e-6 on a toy env, within
1e-4 in normalised units over 16 steps of MJX ``square``, on CPU).
"""
from __future__ import annotations

import functools
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from ppguide_jax.mil.bags import Bags
from ppguide_jax.data.demos import Demos
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams


@struct.dataclass
class Replay:
  """Every step of replayed episodes.

  Attributes:
    obs: (..., T + 1, obs_dim) observation after t actions (t = 0 is the reset observation).
    actions: (..., T, act_dim) the executed actions.
    success: (..., T + 1) bool, the env's sticky ``metrics['success']`` after t actions.
    qpos: (..., T + 1, nq) MuJoCo positions, or None when ``state.pipeline_state`` has none.
    qvel: (..., T + 1, nv) MuJoCo velocities, or None likewise.
    model_fields: per-episode ``mjx.Model`` fields of ``state.info['model_fields']`` (e.g. a
      fixture's randomised ``body_pos``, leading axes (...,)); {} when the env has none.
  """
  obs: jax.Array
  actions: jax.Array
  success: jax.Array
  qpos: Optional[jax.Array]
  qvel: Optional[jax.Array]
  model_fields: dict

  @property
  def num_steps(self) -> int:
    return self.actions.shape[-2]

  @property
  def length(self) -> jax.Array:
    """(...,) int32 steps until success inclusive, or T for an episode that never succeeded."""
    solved = self.success[..., 1:]
    first = jnp.argmax(solved, axis=-1) + 1
    return jnp.where(solved.any(axis=-1), first, self.num_steps).astype(jnp.int32)

  def to_demos(self) -> Demos:
    """The episodes as ``Demos`` (obs before each action; length and success as generate_demos')."""
    return Demos(obs=self.obs[..., :-1, :], actions=self.actions, length=self.length,
                 success=self.success[..., 1:].any(axis=-1))


def episode_reset_keys(key: jax.Array, num_episodes: int) -> jax.Array:
  """(E,) reset keys of the episodes of ``rollout(..., key, E)`` and ``generate_demos(..., key, E)``."""
  return jax.vmap(lambda k: jax.random.split(k)[0])(jax.random.split(key, num_episodes))


def _mujoco_field(pipeline_state: Any, name: str) -> Optional[jax.Array]:
  return getattr(pipeline_state, name, None) if pipeline_state is not None else None


def replay_episode(env: Env, reset_key: jax.Array, actions: jax.Array) -> Replay:
  """Replays one episode open-loop (pure; jit and vmap it freely).

  Args:
    env: a brax Env; qpos / qvel are collected when ``state.pipeline_state`` has them (MJX).
    reset_key: the episode's reset key (see ``episode_reset_keys``).
    actions: (T, act_dim) actions to execute.

  Returns:
    Replay with unbatched fields (obs (T + 1, obs_dim), qpos (T + 1, nq), ...).
  """
  if actions.ndim != 2 or actions.shape[-1] != env.action_size:
    raise ValueError(f"actions must be (T, {env.action_size}), got shape {actions.shape}")
  state = env.reset(reset_key)

  def record(s):
    return (s.obs, s.metrics["success"] > 0, _mujoco_field(s.pipeline_state, "qpos"),
            _mujoco_field(s.pipeline_state, "qvel"))

  def step(s, action):
    s = env.step(s, action)
    return s, record(s)

  _, trail = jax.lax.scan(step, state, actions)
  first = record(state)
  obs, success, qpos, qvel = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, trail)
  fields = dict(state.info.get("model_fields", {})) if isinstance(state.info, dict) else {}
  return Replay(obs=obs, actions=actions, success=success, qpos=qpos, qvel=qvel, model_fields=fields)


@functools.lru_cache(maxsize=16)
def _replay_fn(env: Env):
  return jax.jit(jax.vmap(functools.partial(replay_episode, env)))


def replay_episodes(env: Env, reset_keys: jax.Array, actions: jax.Array) -> Replay:
  """Jitted, vmapped ``replay_episode``: reset_keys (E,), actions (E, T, act_dim) -> Replay (E, ...)."""
  if actions.ndim != 3 or actions.shape[0] != reset_keys.shape[0]:
    raise ValueError(f"actions must be (E, T, act_dim) with E = {reset_keys.shape[0]}, got {actions.shape}")
  return _replay_fn(env)(reset_keys, jnp.asarray(actions, jnp.float32))


def executed_actions(policy: DiffusionPolicy, params: PolicyParams, act_chunks: jax.Array,
                     horizon: int) -> jax.Array:
  """The env actions a rollout executed, from its bags' normalised chunks.

  Args:
    policy: the rollout's DiffusionPolicy.
    params: its PolicyParams for ONE checkpoint (index a stacked series first).
    act_chunks: (..., L, T_p, act_dim) ``Bags.act_chunks`` (every call, padding included: the
      env kept stepping after success, and the replay follows it).
    horizon: the rollout's env steps per episode.

  Returns:
    (..., horizon, act_dim) raw actions.
  """
  c = policy.config
  if act_chunks.shape[-2:] != (c.pred_horizon, c.act_dim):
    raise ValueError(f"act_chunks must be (..., L, {c.pred_horizon}, {c.act_dim}), got {act_chunks.shape}")
  calls = act_chunks.shape[-3]
  if calls * c.action_horizon < horizon:
    raise ValueError(f"{calls} calls of T_a={c.action_horizon} cover fewer than horizon={horizon} steps")
  executed = policy.executed(params, act_chunks)  # (..., L, T_a, act_dim)
  flat = executed.reshape(executed.shape[:-3] + (calls * c.action_horizon, c.act_dim))
  return flat[..., :horizon, :]


def replay_rollout(env: Env, policy: DiffusionPolicy, params: PolicyParams, key: jax.Array,
                   num_episodes: int, bags: Bags, *, horizon: Optional[int] = None,
                   episodes: Optional[Sequence[int]] = None) -> Replay:
  """Replays episodes of ``rollout(env, policy, params, key, num_episodes, horizon=horizon)``.

  Args:
    env, policy, params, key, num_episodes, horizon: the rollout's arguments (one checkpoint:
      for ``stacked_params``, pass that checkpoint's params and its ``bags[c]``).
    bags: the rollout's Bags, leading axis (E,).
    episodes: which episode indices to replay (default all).

  Returns:
    Replay with leading axis len(episodes).
  """
  horizon = int(env.episode_length if horizon is None else horizon)
  if bags.mask.shape[0] != num_episodes:
    raise ValueError(f"bags hold {bags.mask.shape[0]} episodes, expected num_episodes={num_episodes}")
  idx = jnp.arange(num_episodes) if episodes is None else jnp.asarray(list(episodes), jnp.int32)
  keys = episode_reset_keys(key, num_episodes)[idx]
  actions = executed_actions(policy, params, jnp.asarray(bags.act_chunks)[idx], horizon)
  return replay_episodes(env, keys, actions)
