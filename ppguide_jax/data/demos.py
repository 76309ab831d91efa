"""Expert demonstrations: generation (one jitted vmap over episodes of one lax.scan over steps),
filtering, the paper's subset, and atomic npz storage.

Episodes always run the full horizon (static shapes); ``length`` marks where the task was first
solved, and the steps after it are real continuation data (the expert idles with the gripper
open), not padding.
"""
from __future__ import annotations

import functools
import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from flax import struct

from ppguide_jax import checkpoint
from ppguide_jax.envs.base import Expert
from ppguide_jax.rollout import even_batches


@struct.dataclass
class Demos:
  """A batch of expert episodes.

  Attributes:
    obs: (N, H, obs_dim) observation before each action.
    actions: (N, H, act_dim) the actions actually executed (noise included, clipped to [-1, 1]).
    length: (N,) int32, steps until success inclusive, or H for an episode that never succeeded.
    success: (N,) bool.
  """
  obs: jax.Array
  actions: jax.Array
  length: jax.Array
  success: jax.Array

  @property
  def num_episodes(self) -> int:
    return self.obs.shape[0]

  @property
  def horizon(self) -> int:
    return self.obs.shape[1]


def expert_episode(env: Env, expert: Expert, horizon: int) -> Callable[[jax.Array, jax.Array], Demos]:
  """One episode of the scripted expert, unbatched: ``episode(key, noise_std) -> Demos`` with obs
  (H, obs_dim), actions (H, act_dim), length () and success (); ``generate_demos`` vmaps it.

  Jitted alone (no vmap) it traces and compiles faster on CPU, for a check of a few episodes.
  """

  def episode(key, noise_std):
    key_reset, key_run = jax.random.split(key)
    env_state = env.reset(key_reset)
    expert_state = expert.init(env_state)

    def body(carry, _):
      env_state, expert_state, key = carry
      key, key_act = jax.random.split(key)
      expert_state, action = expert.step(expert_state, env_state, key_act, noise_std)
      next_state = env.step(env_state, action)
      return (next_state, expert_state, key), (env_state.obs, action, next_state.metrics["success"])

    _, (obs, actions, success) = jax.lax.scan(body, (env_state, expert_state, key_run), None,
                                              length=horizon)
    solved = success > 0
    length = jnp.where(solved.any(), jnp.argmax(solved) + 1, horizon).astype(jnp.int32)
    return Demos(obs=obs, actions=actions, length=length, success=solved.any())

  return episode


@functools.lru_cache(maxsize=16)
def _make_generate(env: Env, expert: Expert, horizon: int):
  """One compiled generator per (env, expert, horizon); noise_std is traced, so levels share it."""
  return jax.jit(jax.vmap(expert_episode(env, expert, horizon), in_axes=(0, None)))


def generate_demos(env: Env, expert: Expert, key: jax.Array, num_episodes: int,
                   noise_std: float | jax.Array, horizon: Optional[int] = None,
                   batch_size: int = 0, on_batch: Optional[Callable[[int, int], None]] = None) -> Demos:
  """Rolls out the scripted expert from ``num_episodes`` random initial states.

  Args:
    env: an env of ``ppguide_jax.envs`` (brax Env interface; ``episode_length`` used by default).
    expert: its scripted expert, from ``get_expert``.
    key: PRNG key; episode i uses ``split(key, num_episodes)[i]`` for its reset and its noise.
    num_episodes: N.
    noise_std: std of the Gaussian action noise, in action units.
    horizon: H, control steps per episode; defaults to ``env.episode_length``.
    batch_size: at most this many episodes per compiled call, in equal batches (0 = all in
      one). On CPU, jaxlib 0.10's batched LAPACK Cholesky (MJX's Newton solver) was seen to
      deadlock at 100+ parallel kitchen episodes; smaller batches avoid it.
    on_batch: called as ``on_batch(episodes_done, num_episodes)`` after each batch has finished
      (progress for a caller; the episodes do not depend on it).

  Returns:
    Demos with obs (N, H, obs_dim), actions (N, H, act_dim), length (N,), success (N,).
  """
  horizon = int(env.episode_length if horizon is None else horizon)
  keys = jax.random.split(key, num_episodes)
  fn = _make_generate(env, expert, horizon)
  noise = jnp.asarray(noise_std, jnp.float32)
  size, n_pad = even_batches(num_episodes, batch_size)
  def done(part, count):
    if on_batch is not None:
      jax.block_until_ready(part)
      on_batch(min(count, num_episodes), num_episodes)
    return part

  if size == num_episodes:
    demos = done(fn(keys, noise), num_episodes)
  else:
    padded = jnp.concatenate([keys, jnp.repeat(keys[:1], n_pad - num_episodes, axis=0)])
    parts = [done(fn(padded[s:s + size], noise), s + size) for s in range(0, n_pad, size)]
    demos = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:num_episodes], *parts)
  assert demos.obs.shape == (num_episodes, horizon, env.observation_size), demos.obs.shape
  return demos


def keep_successful(demos: Demos) -> Demos:
  """The successful episodes only (a host-side filter: the result's N depends on the data)."""
  idx = np.flatnonzero(np.asarray(demos.success))
  return jax.tree_util.tree_map(lambda x: x[idx], demos)


def subset(demos: Demos, fraction: float, key: jax.Array) -> Demos:
  """A random ``fraction`` of the episodes (the paper trains on 10%), at least one episode.

  Args:
    demos: N episodes.
    fraction: in (0, 1].
    key: PRNG key of the draw (without replacement).

  Returns:
    Demos with max(1, round(fraction * N)) episodes.
  """
  if not 0.0 < fraction <= 1.0:
    raise ValueError(f"fraction must be in (0, 1], got {fraction}")
  n = demos.num_episodes
  if n == 0:
    raise ValueError("cannot take a subset of zero episodes")
  k = max(1, int(round(fraction * n)))
  idx = jnp.sort(jax.random.permutation(key, n)[:k])
  return jax.tree_util.tree_map(lambda x: x[idx], demos)


_FIELDS = ("obs", "actions", "length", "success")


def save_demos(path: str | os.PathLike, demos: Demos) -> None:
  """Writes ``demos`` to ``path`` (npz) atomically: a temp file in the same folder, then os.replace."""
  checkpoint.save_arrays(os.fspath(path), {k: getattr(demos, k) for k in _FIELDS})


def load_demos(path: str | os.PathLike) -> Demos:
  """Reads demos written by ``save_demos``.

  Raises:
    FileNotFoundError: naming the file, when it does not exist.
    ValueError: naming the file, when it is not a readable demos npz.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"demos file not found: {path}")
  try:
    arrays = checkpoint.load_arrays(path)
  except checkpoint.CheckpointError as e:
    raise ValueError(f"corrupt or unreadable demos file {path}: {e}") from e
  missing = [k for k in _FIELDS if k not in arrays]
  if missing:
    raise ValueError(f"corrupt or unreadable demos file {path}: missing arrays {missing}")
  arrays = {k: arrays[k] for k in _FIELDS}
  n, h = arrays["obs"].shape[:2]
  if (arrays["actions"].shape[:2] != (n, h) or arrays["length"].shape != (n,)
      or arrays["success"].shape != (n,)):
    raise ValueError(f"corrupt demos file {path}: inconsistent shapes "
                     f"{ {k: v.shape for k, v in arrays.items()} }")
  return Demos(obs=jnp.asarray(arrays["obs"]), actions=jnp.asarray(arrays["actions"]),
               length=jnp.asarray(arrays["length"], jnp.int32),
               success=jnp.asarray(arrays["success"], bool))
