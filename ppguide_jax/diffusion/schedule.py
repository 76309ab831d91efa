"""DDPM noise schedules and the DDPM / DDIM update rules (epsilon prediction).

The numbers follow the definitions of Diffusers' ``DDPMScheduler`` (``variance_type=
"fixed_small"``, ``clip_sample=True``, ``prediction_type="epsilon"``) and ``DDIMScheduler``
(``set_alpha_to_one=True``, ``steps_offset=0``, "leading" timestep spacing), which is what the
Diffusion Policy reference uses. Everything here is a pure function of arrays.

References:
  Ho et al., Denoising Diffusion Probabilistic Models, 2020.
  Nichol & Dhariwal, Improved Denoising Diffusion Probabilistic Models, 2021 (cosine schedule).
  Song et al., Denoising Diffusion Implicit Models, 2021.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

SCHEDULE_KINDS = ("squaredcos_cap_v2", "linear")


@struct.dataclass
class NoiseSchedule:
  """Forward-process coefficients of a discrete diffusion.

  Attributes:
    betas: (num_steps,) beta_t.
    alphas: (num_steps,) 1 - beta_t.
    alphas_cumprod: (num_steps,) prod_{s<=t} alpha_s (written alpha-bar_t).
  """
  betas: jax.Array
  alphas: jax.Array
  alphas_cumprod: jax.Array

  @property
  def num_steps(self) -> int:
    return self.betas.shape[0]


def _cosine_betas(num_steps: int, max_beta: float = 0.999) -> np.ndarray:
  def alpha_bar(t):
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  return np.array([
      min(1.0 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
      for i in range(num_steps)
  ])


def make_schedule(kind: str = "squaredcos_cap_v2", num_steps: int = 100,
                  beta_start: float = 1e-4, beta_end: float = 0.02) -> NoiseSchedule:
  """Builds a noise schedule.

  Args:
    kind: "squaredcos_cap_v2" (cosine alpha-bar, betas capped at 0.999; the default, as in
      Diffusion Policy) or "linear" (betas evenly spaced from beta_start to beta_end).
    num_steps: number of training diffusion steps N.
    beta_start, beta_end: only used by "linear".

  Returns:
    A NoiseSchedule with float32 arrays of shape (num_steps,).
  """
  if kind not in SCHEDULE_KINDS:
    raise ValueError(f"unknown noise schedule {kind!r}; expected one of {SCHEDULE_KINDS}")
  if not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
    raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}")
  if kind == "linear":
    if not 0.0 < beta_start <= beta_end < 1.0:
      raise ValueError(f"linear schedule needs 0 < beta_start <= beta_end < 1, got "
                       f"beta_start={beta_start}, beta_end={beta_end}")
    betas = np.linspace(beta_start, beta_end, num_steps, dtype=np.float64)
  else:
    betas = _cosine_betas(int(num_steps))
  alphas = 1.0 - betas
  alphas_cumprod = np.cumprod(alphas)
  return NoiseSchedule(betas=jnp.asarray(betas, jnp.float32), alphas=jnp.asarray(alphas, jnp.float32),
                       alphas_cumprod=jnp.asarray(alphas_cumprod, jnp.float32))


def inference_timesteps(num_train_steps: int, num_inference_steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
  """The denoising timesteps, in the order they are visited ("leading" spacing).

  Args:
    num_train_steps: N of the schedule.
    num_inference_steps: S <= N; None means S = N (plain DDPM).

  Returns:
    (timesteps, prev_timesteps), numpy int32 arrays of shape (S,), descending; the last
    prev_timestep is negative, meaning "alpha-bar = 1" (the clean sample).
  """
  s = num_train_steps if num_inference_steps is None else int(num_inference_steps)
  if not 1 <= s <= num_train_steps:
    raise ValueError(f"num_inference_steps must be in [1, {num_train_steps}], got {num_inference_steps}")
  ratio = num_train_steps // s
  timesteps = (np.arange(s) * ratio).round()[::-1].astype(np.int32)
  return timesteps, (timesteps - ratio).astype(np.int32)


def _alpha_bar(schedule: NoiseSchedule, t: jax.Array) -> jax.Array:
  # Negative t stands for the clean end of the chain (Diffusers' set_alpha_to_one / `one`).
  return jnp.where(t >= 0, schedule.alphas_cumprod[jnp.maximum(t, 0)], 1.0)


def predict_x0(schedule: NoiseSchedule, x_t: jax.Array, eps: jax.Array, t: jax.Array,
               clip_sample: bool = True) -> jax.Array:
  """x_0 implied by epsilon: (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t), optionally clipped to [-1, 1].

  Shapes: x_t, eps (..., T_p, act_dim); t a scalar int.
  """
  abar = _alpha_bar(schedule, t)
  x0 = (x_t - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar)
  return jnp.clip(x0, -1.0, 1.0) if clip_sample else x0


def add_noise(schedule: NoiseSchedule, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
  """Forward process q(x_t | x_0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.

  ``t`` is a scalar or broadcastable against the leading axis of ``x0`` (shape (B,)).
  """
  abar = _alpha_bar(schedule, jnp.asarray(t))
  abar = jnp.reshape(abar, abar.shape + (1,) * (x0.ndim - abar.ndim))
  return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def ddpm_step(schedule: NoiseSchedule, x_t: jax.Array, eps: jax.Array, t: jax.Array,
              t_prev: jax.Array, noise: jax.Array, clip_sample: bool = True) -> jax.Array:
  """One DDPM posterior step x_t -> x_{t_prev} with the ``fixed_small`` variance.

  mean = sqrt(abar_prev) beta'_t / (1 - abar_t) x0 + sqrt(alpha'_t) (1 - abar_prev) / (1 - abar_t) x_t,
  var  = (1 - abar_prev) / (1 - abar_t) beta'_t, with alpha'_t = abar_t / abar_prev, beta'_t = 1 - alpha'_t,
  and no noise added on the final step (t == 0).

  Args:
    schedule: the NoiseSchedule.
    x_t: (..., T_p, act_dim) current sample.
    eps: same shape, predicted noise.
    t, t_prev: scalar ints; t_prev < 0 means the clean end.
    noise: same shape as x_t, standard normal.
    clip_sample: clip the predicted x0 to [-1, 1].

  Returns:
    x_{t_prev}, the shape of x_t.
  """
  abar_t = _alpha_bar(schedule, t)
  abar_prev = _alpha_bar(schedule, t_prev)
  alpha_t = abar_t / abar_prev
  beta_t = 1.0 - alpha_t
  x0 = predict_x0(schedule, x_t, eps, t, clip_sample)
  mean = (jnp.sqrt(abar_prev) * beta_t / (1.0 - abar_t)) * x0 + (
      jnp.sqrt(alpha_t) * (1.0 - abar_prev) / (1.0 - abar_t)) * x_t
  var = jnp.maximum((1.0 - abar_prev) / (1.0 - abar_t) * beta_t, 1e-20)
  return mean + jnp.where(t > 0, jnp.sqrt(var), 0.0) * noise


def ddim_step(schedule: NoiseSchedule, x_t: jax.Array, eps: jax.Array, t: jax.Array,
              t_prev: jax.Array, noise: jax.Array, eta: float | jax.Array = 0.0,
              clip_sample: bool = True, use_clipped_model_output: bool = False) -> jax.Array:
  """One DDIM step x_t -> x_{t_prev} (deterministic for eta = 0).

  sigma = eta sqrt((1 - abar_prev) / (1 - abar_t) (1 - abar_t / abar_prev));
  x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - sigma^2) eps' + sigma noise. eps' is the
  network's eps (Diffusers' default ``use_clipped_model_output=False``, which Diffusion Policy's
  DDIM uses), or with ``use_clipped_model_output=True`` eps re-derived from the clipped x0.

  Shapes as in ``ddpm_step``; eta is a scalar (may be traced).
  """
  abar_t = _alpha_bar(schedule, t)
  abar_prev = _alpha_bar(schedule, t_prev)
  x0 = predict_x0(schedule, x_t, eps, t, clip_sample)
  if clip_sample and use_clipped_model_output:
    eps = (x_t - jnp.sqrt(abar_t) * x0) / jnp.sqrt(1.0 - abar_t)
  var = (1.0 - abar_prev) / (1.0 - abar_t) * (1.0 - abar_t / abar_prev)
  sigma = eta * jnp.sqrt(var)
  direction = jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma ** 2, 0.0)) * eps
  return jnp.sqrt(abar_prev) * x0 + direction + sigma * noise
