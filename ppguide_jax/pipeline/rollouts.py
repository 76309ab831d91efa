"""Stage rollouts: the early checkpoints' closed-loop episodes as trajectory bags with a label.

With the branches stage on, the rollouts also record the exact simulator state (the episode's
``StepCarry``) before each call the branches may start from (``recorded_calls``), in ``states.npz``,
so that a branch starts from the bag's own state rather than from a replay of its prefix.
"""
from __future__ import annotations

import os
import time

import jax
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.pipeline.adapters import log, stage_key
from ppguide_jax.pipeline.artifacts import load_policy_series, save_states, saved_state_calls
from ppguide_jax.rollout import num_calls, rollout
from ppguide_jax.sections import RunConfig


def branch_calls(cfg, env, policy) -> tuple[int, ...]:
  """The calls the branches may start from: ``branches.calls`` within the episode, or every call
  when the branches choose states by position."""
  L = num_calls(env.episode_length, policy.config.action_horizon)
  calls = tuple(int(c) for c in cfg.branches.calls)
  return tuple(sorted({c for c in calls if c < L})) if calls else tuple(range(L))


def branches_a_rollouts_checkpoint(cfg) -> bool:
  """Whether ``branches.epoch`` is one of ``rollouts.epochs`` (else the branches stage rolls its
  checkpoint out itself)."""
  return int(cfg.branches.epoch) in tuple(int(e) for e in cfg.rollouts.epochs)


def recorded_calls(cfg, env, policy) -> tuple[int, ...]:
  """The calls whose carries the rollouts record: ``branch_calls`` when the branches stage is on and
  branches a checkpoint of the rollouts; none otherwise."""
  if not cfg.branches.enabled or not branches_a_rollouts_checkpoint(cfg):
    return ()
  return branch_calls(cfg, env, policy)


def stale(cfg: RunConfig, env, policy, folder: str) -> str | None:
  """Why finished rollouts must run again: the branches need states they did not record (rollouts
  finished before the branches were enabled or their calls changed). Their bags come out the same."""
  need = set(recorded_calls(cfg, env, policy)) - set(saved_state_calls(folder))
  return f"the branches start from states at calls {sorted(need)}, which were not recorded" if need else None


class _Progress:
  """The rollouts' progress callback: a line at most every ``every`` seconds, with an ETA."""

  def __init__(self, num_calls_: int, every: float = 10.0):
    self.num_calls, self.every = num_calls_, every
    self.start()

  def start(self) -> None:
    self.t0 = self.last = time.time()

  def __call__(self, call) -> None:
    now, done = time.time(), int(call) + 1
    if now - self.last >= self.every and done < self.num_calls:
      self.last = now
      eta = (now - self.t0) / done * (self.num_calls - done)
      log(f"[rollouts] policy call {done}/{self.num_calls} of every episode ({now - self.t0:.0f} s, about "
          f"{eta:.0f} s left)")


def stage_rollouts(cfg: RunConfig, env, policy, policy_dir: str, out: str) -> dict:
  epochs = tuple(cfg.rollouts.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  key = stage_key(cfg, "rollouts")
  record = recorded_calls(cfg, env, policy)
  progress = _Progress(num_calls(env.episode_length, policy.config.action_horizon))
  fn = jax.jit(lambda p, k: rollout(env, policy, p, k, n, stacked_params=True, record_calls=record,
                                    progress=progress))
  log(f"[rollouts] {len(epochs)} checkpoints x {n} episodes x {env.episode_length} steps: compiling ...")
  start = time.time()
  compiled = fn.lower(params, key).compile()  # the executable a call of fn would compile
  log(f"[rollouts] compiled in {time.time() - start:.0f} s; running them in one call (a line every few seconds)")
  progress.start()
  res = jax.device_get(compiled(params, key))
  bags = res.bags
  flat = lambda x: np.asarray(x).reshape((x.shape[0] * x.shape[1],) + x.shape[2:])  # MJX has empty leaves
  arrays = {"obs_chunks": flat(bags.obs_chunks), "act_chunks": flat(bags.act_chunks), "mask": flat(bags.mask),
            "success": flat(bags.success), "epoch": np.repeat(np.asarray(epochs), n),
            "success_step": flat(res.success_step)}
  for name in ("obs_chunks", "act_chunks"):
    if not np.all(np.isfinite(arrays[name])):
      raise FloatingPointError(f"rollouts produced NaN/inf in {name}")
  checkpoint.save_arrays(os.path.join(out, "bags.npz"), arrays)
  if record:
    save_states(os.path.join(out, "states.npz"), record, jax.tree.map(flat, res.states))
  rates = np.asarray(res.success).mean(axis=1)
  return {"success_rate": float(rates.mean()), "success_by_epoch": dict(zip(map(str, epochs), rates.tolist())),
          "num_bags": int(arrays["mask"].shape[0])}


def about(cfg: RunConfig, env) -> str:
  epochs = tuple(cfg.rollouts.epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  return (f"closed-loop rollouts of checkpoints {epochs}: {len(epochs)} x {n} = {len(epochs) * n} episodes "
          f"x {env.episode_length} steps, in one compiled call")
