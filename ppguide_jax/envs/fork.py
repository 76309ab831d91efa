"""Fork: a physics-free positive control where one early choice decides the outcome.

A point starts near the origin and must reach the goal line x >= ``goal_x`` within the horizon.
When it first crosses x = ``fork_x`` the route is latched by the sign of y: route A (y > 0) or
route B (y <= 0); from then on y is held inside that route's corridor, so the choice cannot be
undone. Route A always gets through. Route B is blocked, with probability ``block_prob`` drawn at
reset and hidden from the observation, at x = ``block_x`` near its end: the point cannot pass,
whatever the policy does after the choice. So the success of a policy is

    P(success) = P(A) * 1 + P(B) * (1 - block_prob)        (given it reaches the goal in time)

and the ceiling, route A every time, is known. The scripted expert takes route A or B, a mode
drawn per episode at reset (``expert_route_b_prob``); demos keep the successful episodes, so the
demonstrations are a stated mix of both routes (``route_mix`` gives it).

Observation (2,): the point's (x, y). Action (2,): velocity in [-1, 1] per axis, times ``speed``
per step. ``metrics['route']``: 0 before the fork, +1 on A, -1 on B; ``info['fork_step']``: the
step at which the route latched (``episode_length + 1`` while not yet).

    env = make_env("fork")
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, jnp.array([1.0, 1.0]))
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from brax.envs.base import Env, State

from ppguide_jax.envs.base import Expert, ExpertState, init_expert

ROUTE_A = 1.0
ROUTE_B = -1.0


def default_config() -> ml_collections.ConfigDict:
  """Returns the fork task's default config (a fresh ConfigDict)."""
  c = ml_collections.ConfigDict()
  # Horizon in control steps; the expert needs about 24 (8 to the fork, 16 along a corridor).
  c.episode_length = 48
  # Default action-noise std (action units) of the scripted expert's demos.
  c.expert_noise_std = 0.0
  # Distance moved per step at |action| = 1 on each axis.
  c.speed = 0.05
  # Half-width of the uniform noise of the initial (x, y).
  c.init_noise = 0.02
  # The route latches when x first reaches fork_x; the goal is x >= goal_x.
  c.fork_x = 0.2
  c.goal_x = 1.0
  # Each route's corridor: |y| in [corridor_min, corridor_max] on its side once latched.
  c.corridor_min = 0.05
  c.corridor_max = 0.5
  # Route B's block: with probability block_prob (drawn at reset, not observed) x stops at block_x.
  c.block_prob = 0.7
  c.block_x = 0.85
  # The expert's mode: route B with this probability (drawn at reset), else route A; its lane is
  # at |y| = expert_lane. 0.77 makes the successful demos about half A, half B at block_prob 0.7.
  c.expert_route_b_prob = 0.77
  c.expert_lane = 0.3
  return c


def route_mix(c: ml_collections.ConfigDict) -> float:
  """The expected share of route-A episodes among the expert's successful demos."""
  a = 1.0 - c.expert_route_b_prob
  return a / (a + c.expert_route_b_prob * (1.0 - c.block_prob))


class Fork(Env):
  """The two-route point task (see the module docstring)."""

  name = "fork"

  def __init__(self, config: ml_collections.ConfigDict):
    for field in ("speed", "block_x", "goal_x"):
      if not config[field] > 0:
        raise ValueError(f"fork config.{field} must be > 0, got {config[field]}")
    if not 0.0 <= config.block_prob <= 1.0 or not 0.0 <= config.expert_route_b_prob <= 1.0:
      raise ValueError("fork config.block_prob and expert_route_b_prob must lie in [0, 1]")
    if not config.fork_x < config.block_x < config.goal_x:
      raise ValueError(f"fork config needs fork_x < block_x < goal_x, got {config.fork_x}, "
                       f"{config.block_x}, {config.goal_x}")
    self._config = config

  @property
  def config(self) -> ml_collections.ConfigDict:
    return self._config

  @property
  def observation_size(self) -> int:
    return 2

  @property
  def action_size(self) -> int:
    return 2

  @property
  def episode_length(self) -> int:
    return int(self._config.episode_length)

  @property
  def backend(self) -> str:
    return "physics-free"

  def reset(self, rng: jax.Array) -> State:
    """Samples an initial state; ``obs`` (2,), ``metrics['success']`` and ``['route']`` ()."""
    c = self._config
    key_pos, key_block, key_mode = jax.random.split(rng, 3)
    pos = jax.random.uniform(key_pos, (2,), minval=-c.init_noise, maxval=c.init_noise)
    blocked = jax.random.bernoulli(key_block, c.block_prob)
    expert_route = jnp.where(jax.random.bernoulli(key_mode, c.expert_route_b_prob), ROUTE_B, ROUTE_A)
    info = {"steps": jnp.zeros((), jnp.int32), "blocked": blocked,
            "fork_step": jnp.full((), self.episode_length + 1, jnp.int32),
            "features": {"pos": pos, "expert_route": expert_route.astype(jnp.float32),
                         # (4,) constants the expert reads: fork_x, goal_x, lane |y|, speed.
                         "geometry": jnp.array([c.fork_x, c.goal_x, c.expert_lane, c.speed], jnp.float32)}}
    metrics = {"success": jnp.zeros(()), "route": jnp.zeros(())}
    return State(pipeline_state=None, obs=pos, reward=jnp.zeros(()), done=jnp.zeros(()), metrics=metrics,
                 info=info)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step; ``action`` (2,) is clipped to [-1, 1]. Success and route are sticky."""
    c = self._config
    route = state.metrics["route"]
    pos = state.obs + c.speed * jnp.clip(action, -1.0, 1.0)
    steps = state.info["steps"] + 1
    latch = (route == 0) & (pos[0] >= c.fork_x)
    route = jnp.where(latch, jnp.where(pos[1] > 0, ROUTE_A, ROUTE_B), route)
    fork_step = jnp.where(latch, steps, state.info["fork_step"])
    # Once latched, y stays in the route's corridor (the choice cannot be undone).
    side = jnp.where(route == 0, 1.0, route)
    y_in = side * jnp.clip(side * pos[1], c.corridor_min, c.corridor_max)
    y = jnp.where(route == 0, pos[1], y_in)
    x = jnp.clip(pos[0], -0.2, c.goal_x + 0.1)
    y = jnp.clip(y, -c.corridor_max, c.corridor_max)
    stop = (route == ROUTE_B) & state.info["blocked"]
    x = jnp.where(stop, jnp.minimum(x, c.block_x), x)
    pos = jnp.stack([x, y])
    success = jnp.maximum(state.metrics["success"], ((x >= c.goal_x) & (route != 0)).astype(jnp.float32))
    info = dict(state.info, steps=steps, fork_step=fork_step,
                features=dict(state.info["features"], pos=pos))
    return state.replace(obs=pos, reward=success, done=(steps >= self.episode_length).astype(jnp.float32),
                         metrics=dict(state.metrics, success=success, route=route), info=info)


def _expert_step(state: ExpertState, env_state: State, key: jax.Array, noise_std: jax.Array):
  """Heads for its mode's lane at the fork, then along the corridor to the goal: a proportional
  step toward the target, clipped to [-1, 1], plus Gaussian action noise (clipped again)."""
  f = env_state.info["features"]
  fork_x, goal_x, lane, speed = (f["geometry"][i] for i in range(4))
  pos, lane = f["pos"], f["expert_route"] * lane
  before = pos[0] < fork_x
  target = jnp.where(before, jnp.stack([fork_x + 2 * speed, lane]), jnp.stack([goal_x + speed, lane]))
  action = jnp.clip((target - pos) / speed, -1.0, 1.0)
  action = jnp.clip(action + noise_std * jax.random.normal(key, (2,)), -1.0, 1.0)
  return ExpertState(phase=before.astype(jnp.int32), phase_steps=state.phase_steps + 1), action


EXPERT = Expert(init=init_expert, step=_expert_step)


def decision_labels(obs_chunks: np.ndarray, mask: np.ndarray, config: ml_collections.ConfigDict,
                    obs_low: np.ndarray, obs_high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The task's ground truth for the guide: the route of each bag and the fork call of each bag.

  Args:
    obs_chunks: (N, L, T_o, 2) normalised observation chunks of the bags (min-max to [-1, 1]
      with ``obs_low`` / ``obs_high``, the policy normaliser's).
    mask: (N, L) valid calls.
    config: the env config (fork_x).
    obs_low, obs_high: (2,) the normaliser's raw range.

  Returns:
    route: (N,) +1 (A), -1 (B) or 0 (never reached the fork), from y at the last valid call;
    fork_call: (N, L) bool, the calls whose observation is still before the fork (x < fork_x) and
      whose executed actions may cross it: the calls where the route is chosen.
  """
  raw = (np.asarray(obs_chunks)[..., -1, :] + 1.0) / 2.0 * (obs_high - obs_low) + obs_low  # (N, L, 2)
  mask = np.asarray(mask, bool)
  last = np.maximum(mask.sum(1) - 1, 0)
  x_last, y_last = raw[np.arange(len(raw)), last, 0], raw[np.arange(len(raw)), last, 1]
  reached = x_last >= config.fork_x
  route = np.where(reached, np.where(y_last > 0, ROUTE_A, ROUTE_B), 0.0)
  fork_call = mask & (raw[..., 0] < config.fork_x)
  return route, fork_call


def decision_instance_labels(route: np.ndarray, fork_call: np.ndarray, success: np.ndarray,
                             mask: np.ndarray) -> np.ndarray:
  """The paper's three classes from the fork's ground truth instead of the MIL's attention.

  Args:
    route: (N,) +1 (A), -1 (B) or 0, and fork_call: (N, L) bool, from ``decision_labels``.
    success: (N,) bool bag outcomes.
    mask: (N, L) bool valid calls.

  Returns:
    (N, L) int32: SR (0) at the fork calls of route-A bags (the choice that always gets through),
    FR (1) at the fork calls of failed route-B bags, IR (2) at every other valid call, -1 on padding.
  """
  from ppguide_jax.mil.relabel import FR, IGNORE, IR, SR  # pylint: disable=import-outside-toplevel
  route, success, mask = np.asarray(route), np.asarray(success, bool), np.asarray(mask, bool)
  fork_call = np.asarray(fork_call, bool) & mask
  labels = np.full(mask.shape, IR, np.int32)
  labels[fork_call & (route == ROUTE_A)[:, None]] = SR
  labels[fork_call & ((route == ROUTE_B) & ~success)[:, None]] = FR
  labels[~mask] = IGNORE
  return labels
