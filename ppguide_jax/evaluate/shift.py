"""The measured shift of a guided method, and a control scaled to the same shift.

A guide's strength (w_sr, w_fr or a per-step x0 shift) says how hard each denoising step is
pushed, not how far the sampled chunk moves: that depends on how consistent the direction is over
the steps. The measured shift of a cell is the RMS difference (normalised action units) between
the chunk its first policy call samples and the chunk DP samples from the same reset state with
the same key, pooled over episodes and checkpoints: sqrt(mean over (C, E, T_p, A) of the squared
difference). ``make_first_call_shift`` computes it per episode; ``match_scale`` finds the factor of
a control's strength that gives the guide's measured shift.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.evaluate.evaluator import GuideItem
from ppguide_jax.rollout.episode import initial_carry, num_calls


def make_first_call_shift(env, policy: DiffusionPolicy, args: dict) -> Callable:
  """A jitted ``fn(params (C, ...), guide_params, keys (E, 2), z_idx, w_sr, w_fr, shift, rep_alt, mask (S,))
  -> (C, E) float32``: the RMS shift of each episode's first chunk from DP's (one cell for all E).

  ``args``: ``evaluate.policy_args`` of the method (its ``stochastic_steps`` and
  ``guidance_builder``). Episode keys as the evaluator's: ``key_reset, key_policy = split(key)``,
  the first call's key ``split(key_policy, L)[0]``, so the chunk is the one the episode executes.
  """
  c = policy.config
  horizon = int(env.episode_length)
  calls = num_calls(horizon, c.action_horizon)
  builder, m = args["guidance_builder"], args["stochastic_steps"]

  def one(params, guide_params, key_data, z_idx, w_sr, w_fr, shift, rep_alt, mask):
    key_reset, key_policy = jax.random.split(jax.random.wrap_key_data(key_data))
    carry = initial_carry(env, key_reset, obs_horizon=c.obs_horizon, horizon=horizon)
    key_call = jax.random.split(key_policy, calls)[0]
    cond = policy.cond_from_obs(params, carry.history[None])
    guidance = builder(GuideItem(guide_params, z_idx, w_sr, w_fr, shift, rep_alt, params.net))
    chunk = policy.sample_chunk(params, cond, key_call, guidance=guidance, guide_mask=mask, stochastic_steps=m)
    ref = policy.sample_chunk(params, cond, key_call, stochastic_steps=m)
    return jnp.sqrt(jnp.mean(jnp.square(chunk - ref)))

  over_keys = jax.vmap(one, in_axes=(None, None, 0) + (None,) * 6)
  return jax.jit(jax.vmap(over_keys, in_axes=(0,) + (None,) * 8))


def pooled_shift(per_episode: np.ndarray) -> float:
  """The pooled measured shift: sqrt(mean(rms_e ** 2)) over every (checkpoint, episode)."""
  return float(np.sqrt(np.mean(np.square(np.asarray(per_episode, np.float64)))))


def match_scale(measure: Callable[[float], float], target: float, *, rtol: float = 0.03,
                max_rounds: int = 8) -> tuple[float, float, int]:
  """The factor c of a control's strength whose measured shift ``measure(c)`` equals ``target``.

  Starts at c = 1 and rescales by target / measure(c) each round (exact when the shift is
  proportional to the strength, as it is for small steps), stopping once within ``rtol`` of the
  target. Returns (c, measure(c), rounds); the caller checks the final ratio (it may stay off the
  target when the shift saturates). ValueError when the target or a measurement is not positive.
  """
  if not target > 0:
    raise ValueError(f"the guide's measured shift must be > 0 to match, got {target}")
  scale, rounds = 1.0, 0
  got = float(measure(scale))
  while abs(got / target - 1.0) > rtol and rounds < max_rounds:
    if not got > 0:
      raise ValueError(f"the control's measured shift is {got} at scale {scale}: nothing to rescale")
    scale *= target / got
    got, rounds = float(measure(scale)), rounds + 1
  return scale, got, rounds
