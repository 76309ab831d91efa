"""The reverse-diffusion sampler: one ``lax.scan`` over denoising steps.

Guidance enters as a pure function ``guidance(cond, x_k, k) -> delta_eps`` whose output is
ADDED to the network's epsilon (``eps_hat = eps + delta_eps``; see
``ppguide_jax.guidance.steer.make_guidance`` for the sign convention), on the steps where the
per-step ``guide_mask`` is True. The mask is a traced array, so one compiled sampler serves
every guidance schedule; the guidance call sits under ``lax.cond``, so steps where the mask is
False run neither the classifier's forward nor its backward pass (as long as the mask is not
batched under ``vmap``: keep it shared across a vmapped grid).

Stochastic sampling (``stochastic_steps = M > 1``, ITPS-style, the "SS" methods): at every
denoising step with t > 0 the step is repeated M times; each of the first M - 1 inner steps
predicts (guided) epsilon, forms the scheduler's x_0 and re-noises it back to the same t with
fresh noise; the last inner step is the normal update to the next timestep.
"""
from __future__ import annotations

import functools
from typing import Callable, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax.diffusion import schedule as sched_lib
from ppguide_jax.diffusion.schedule import NoiseSchedule

SAMPLER_METHODS = ("ddpm", "ddim")
GUIDE_SCHEDULES = ("none", "constant", "alternating")


class EpsFn(Protocol):
  def __call__(self, params, x: jax.Array, t: jax.Array, cond: jax.Array) -> jax.Array:
    """x: (B, T_p, act_dim), t: (B,) int32, cond: (B, cond_dim) -> eps (B, T_p, act_dim)."""


GuidanceFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def make_guide_mask(kind: str, num_train_steps: int, num_inference_steps: int | None = None) -> np.ndarray:
  """Per-step guidance mask, in the order the sampler visits the timesteps.

  Args:
    kind: "none" (DP), "constant" (every step; PPGuide-CG) or "alternating" (every other
      visited step, counted from the last one, which is guided; PPGuide). With plain DDPM the
      visited steps are all timesteps, so "alternating" guides the even timesteps k = 0, 2, 4...
      (the paper's "even-numbered denoising steps"); with a strided DDIM subset it still guides
      every other visited step rather than every (even) strided timestep.
    num_train_steps, num_inference_steps: as in ``inference_timesteps``.

  Returns:
    (S,) bool numpy array.
  """
  if kind not in GUIDE_SCHEDULES:
    raise ValueError(f"unknown guidance schedule {kind!r}; expected one of {GUIDE_SCHEDULES}")
  timesteps, _ = sched_lib.inference_timesteps(num_train_steps, num_inference_steps)
  num_visits = timesteps.shape[0]
  if kind == "none":
    return np.zeros((num_visits,), bool)
  if kind == "constant":
    return np.ones((num_visits,), bool)
  return (num_visits - 1 - np.arange(num_visits)) % 2 == 0


@functools.partial(jax.jit, static_argnames=(
    "apply_fn", "action_shape", "method", "num_inference_steps", "stochastic_steps",
    "guidance", "clip_sample"))
def sample(apply_fn: EpsFn, params, cond: jax.Array, key: jax.Array, schedule: NoiseSchedule, *,
           action_shape: tuple[int, int], method: str = "ddpm",
           num_inference_steps: Optional[int] = None, eta: float | jax.Array = 0.0,
           stochastic_steps: int = 1, guidance: Optional[GuidanceFn] = None,
           guide_mask: Optional[jax.Array] = None, clip_sample: bool = True) -> jax.Array:
  """Draws action chunks by reverse diffusion from N(0, I).

  Args:
    apply_fn: epsilon network, ``apply_fn(params, x (B,T_p,A), t (B,) int32, cond (B,C))``.
    params: its parameters.
    cond: (B, cond_dim) global conditioning (the flattened, normalised T_o observations).
    key: PRNG key.
    schedule: the training NoiseSchedule.
    action_shape: (T_p, act_dim).
    method: "ddpm" or "ddim".
    num_inference_steps: S, strided subset of the N training steps; None means N.
    eta: DDIM noise scale (0 = deterministic); ignored by DDPM. May be traced.
    stochastic_steps: M inner steps per denoising step (1 = plain sampling).
    guidance: optional ``(cond, x_k, k) -> delta_eps`` added to eps on guided steps.
    guide_mask: (S,) bool, on which visited steps guidance applies; None = all steps when
      guidance is given. May be traced (one compile for every schedule).
    clip_sample: clip predicted x0 to [-1, 1].

  Returns:
    (B, T_p, act_dim) samples in the normalised action space.
  """
  if method not in SAMPLER_METHODS:
    raise ValueError(f"unknown sampler method {method!r}; expected one of {SAMPLER_METHODS}")
  if stochastic_steps < 1:
    raise ValueError(f"stochastic_steps must be >= 1, got {stochastic_steps}")
  if cond.ndim != 2:
    raise ValueError(f"cond must be (batch, cond_dim), got shape {cond.shape}")
  timesteps, prev_timesteps = sched_lib.inference_timesteps(schedule.num_steps, num_inference_steps)
  num_visits = timesteps.shape[0]
  if guide_mask is None:
    guide_mask = jnp.ones((num_visits,), bool) if guidance is not None else jnp.zeros((num_visits,), bool)
  guide_mask = jnp.asarray(guide_mask)
  if guide_mask.shape != (num_visits,):
    raise ValueError(f"guide_mask must have shape ({num_visits},), one entry per denoising step, "
                     f"got {guide_mask.shape}")
  batch = cond.shape[0]
  x_shape = (batch,) + tuple(action_shape)

  def eps_fn(x, t, use_guide):
    eps = apply_fn(params, x, jnp.full((batch,), t, jnp.int32), cond)
    if guidance is None:
      return eps
    return jax.lax.cond(use_guide, lambda: eps + guidance(cond, x, t), lambda: eps)

  def update(x, eps, t, t_prev, noise):
    if method == "ddpm":
      return sched_lib.ddpm_step(schedule, x, eps, t, t_prev, noise, clip_sample)
    return sched_lib.ddim_step(schedule, x, eps, t, t_prev, noise, eta, clip_sample)

  def renoise(x, key_renoise, t, use_guide):
    eps = eps_fn(x, t, use_guide)
    x0 = sched_lib.predict_x0(schedule, x, eps, t, clip_sample)
    return sched_lib.add_noise(schedule, x0, jax.random.normal(key_renoise, x_shape), t)

  def step(carry, xs, inner: int):
    x, key = carry
    t, t_prev, use_guide = xs
    key, key_inner, key_noise = jax.random.split(key, 3)
    if inner > 1:
      x = jax.lax.fori_loop(
          0, inner - 1,
          lambda m, x: renoise(x, jax.random.fold_in(key_inner, m), t, use_guide), x)
    x = update(x, eps_fn(x, t, use_guide), t, t_prev, jax.random.normal(key_noise, x_shape))
    return (x, key), None

  key, key_init = jax.random.split(key)
  x = jax.random.normal(key_init, x_shape)
  xs = (jnp.asarray(timesteps), jnp.asarray(prev_timesteps), guide_mask)
  # The final step (t = 0 for DDPM) is never repeated: re-noising to t = 0 would be a no-op
  # in expectation and ITPS applies its inner loop only for t > 0.
  head = jax.tree.map(lambda a: a[:-1], xs)
  tail = jax.tree.map(lambda a: a[-1], xs)
  (x, key), _ = jax.lax.scan(functools.partial(step, inner=stochastic_steps), (x, key), head)
  (x, key), _ = step((x, key), tail, inner=1)
  return x
