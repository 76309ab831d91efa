"""Performance-predictive guidance: guide-classifier gradients as an epsilon correction.

Sign convention. Under the epsilon parameterisation x_k = sqrt(abar_k) x_0 + sqrt(1-abar_k) eps
the score is grad log p(x_k) = -eps / sqrt(1 - abar_k), so moving a sample toward higher
log p(y | x_k) means SUBTRACTING the classifier gradient from eps (Dhariwal & Nichol 2021):

    delta_eps = -s_k * grad_x J(x_k),      eps_hat = eps + delta_eps,

with the guidance objective

    J = w_sr * A(P(SR)) + w_fr * R(P(FR))

where the attraction A is ``log P(SR)`` (the paper's; ``attraction="log_p"``) or
``-log(1 - P(SR))`` (``"neg_log_not_p"``), and the repulsion R is ``-log P(FR)`` (the paper's;
``repulsion="log_p"``) or ``log(1 - P(FR))`` (``"log_not_p"``). grad log P(FR) vanishes as P(FR)
-> 1 (it is (1 - P(FR)) times the logit gradient), so the paper's repulsion is weakest exactly
on the states the classifier calls failing; grad log(1 - P(FR)) is P(FR) times it and does not
saturate there. This attracts toward SR and repels from FR, the intent of PPGuide's eq. 5 (whose
printed sign, read literally, would do the opposite).

Scale s_k. Default (``scale_by_sigma=False``, ``shift=0``): s_k = 1, eq. 5's magnitudes, so the
paper's guidance strengths (0.25 to 0.35) mean the same thing here. ``scale_by_sigma``: s_k =
sqrt(1 - abar_k) (the Dhariwal & Nichol form). Strength in units of the shift (``shift > 0``):
the gradient is normalised per sample to unit RMS and scaled so that the guided step moves the
predicted clean chunk x0_hat = (x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k) by exactly ``shift``
RMS (normalised action units, actions live in [-1, 1]): delta_eps = -shift * sqrt(abar_k / (1 -
abar_k)) * g / rms(g). Then w_sr and w_fr only set the direction (their ratio); ``shift`` is the
strength. On the last DDPM step (k = 0) the sample itself moves by ``shift``.

The classifier is applied to the noisy chunk x_k, as eqs. 3-5 of the paper take the gradient at
x_k; a "paper" classifier (trained on clean chunks, no step input) is then evaluated off its
training distribution at large k. ``make_x0_guidance`` instead scores the predicted clean chunk
x0_hat(x_k) and differentiates through the denoiser (universal guidance's forward guidance).

References:
  Dhariwal & Nichol, Diffusion Models Beat GANs on Image Synthesis, 2021, Algorithm 2.
  Bansal et al., Universal Guidance for Diffusion Models, 2023 (forward guidance on x0_hat).
  Wang et al., PPGuide: Steering Diffusion Policies with Performance Predictive Guidance, eqs. 3-5.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

from ppguide_jax.mil.relabel import FR, SR

# classifier_apply(params, obs (B, T_o, obs_dim), act (B, T_p, act_dim), k (B,) int32) -> (B, 3)
ClassifierApply = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]
GuidanceFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
# eps_fn(x (B, T_p, act_dim), k (B,) int32, cond (B, cond_dim)) -> eps (B, T_p, act_dim)
EpsFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

ATTRACTIONS = ("log_p", "neg_log_not_p")
REPULSIONS = ("log_p", "log_not_p")
_RMS_EPS = 1e-12


def _log1mexp(logp: jax.Array) -> jax.Array:
  """log(1 - exp(logp)) for logp <= 0, stable near 0 and near -inf."""
  logp = jnp.minimum(logp, -1e-7)
  near_zero = logp > -0.6931472
  # Each branch gets a safe input where it is not selected, so its gradient is finite and the
  # unselected branch contributes exactly 0 (no inf * 0 under jnp.where).
  a = jnp.log(-jnp.expm1(jnp.where(near_zero, logp, -1.0)))
  b = jnp.log1p(-jnp.exp(jnp.where(near_zero, -1.0, logp)))
  return jnp.where(near_zero, a, b)


def guidance_objective(logits: jax.Array, w_sr, w_fr, *, attraction: str = "log_p",
                       repulsion: str = "log_p") -> jax.Array:
  """Per-sample objective J that guidance ascends.

  Args:
    logits: (B, 3) classifier logits (SR, FR, IR).
    w_sr, w_fr: scalars (may be traced).
    attraction: "log_p" (J gets w_sr log P(SR)) or "neg_log_not_p" (-w_sr log(1 - P(SR))); or a
      bool scalar, True for "neg_log_not_p" (may be traced: one compile serves both).
    repulsion: "log_p" (J gets -w_fr log P(FR)) or "log_not_p" (+w_fr log(1 - P(FR))); or a bool
      scalar, True for "log_not_p" (may be traced).

  Returns:
    (B,) objective values.
  """
  alt_att = _alternative(attraction, ATTRACTIONS, "attraction")
  alt_rep = _alternative(repulsion, REPULSIONS, "repulsion")
  logp = jax.nn.log_softmax(logits, axis=-1)
  att = jnp.where(alt_att, -_log1mexp(logp[:, SR]), logp[:, SR])
  rep = jnp.where(alt_rep, _log1mexp(logp[:, FR]), -logp[:, FR])
  return w_sr * att + w_fr * rep


def _alternative(choice, names: tuple[str, str], field: str):
  """False for names[0] (the paper's term), True for names[1]; a bool array passes through."""
  if isinstance(choice, str):
    if choice not in names:
      raise ValueError(f"{field} must be one of {names}, got {choice!r}")
    return choice == names[1]
  if jnp.ndim(choice) != 0:
    raise ValueError(f"{field} must be a string or a bool scalar, got shape {jnp.shape(choice)}")
  return jnp.asarray(choice, bool)


def _check_common(obs_shape, w_sr, w_fr, shift, scale_by_sigma, alphas_cumprod):
  obs_shape = tuple(int(d) for d in obs_shape)
  if len(obs_shape) != 2:
    raise ValueError(f"obs_shape must be (T_o, obs_dim), got {obs_shape}")
  needs_abar = scale_by_sigma or shift is not None
  if needs_abar:
    if alphas_cumprod is None:
      raise ValueError("alphas_cumprod is required when scale_by_sigma is True or shift is given")
    alphas_cumprod = jnp.asarray(alphas_cumprod, jnp.float32)
    if alphas_cumprod.ndim != 1:
      raise ValueError(f"alphas_cumprod must be (K,), got shape {alphas_cumprod.shape}")
  for name, w in (("w_sr", w_sr), ("w_fr", w_fr), ("shift", 0.0 if shift is None else shift)):
    if jnp.ndim(w) != 0:
      raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(w)}")
  return obs_shape, alphas_cumprod


def _unflatten(cond, x_k, k, obs_shape):
  """Checks a guidance call's shapes; returns obs (B, T_o, obs_dim) and steps (B,) int32."""
  obs_size = math.prod(obs_shape)
  if cond.ndim != 2 or cond.shape[-1] != obs_size:
    raise ValueError(f"cond must be (B, {obs_size}) for obs_shape {obs_shape}, got {cond.shape}")
  if x_k.ndim != 3 or x_k.shape[0] != cond.shape[0]:
    raise ValueError(f"x_k must be (B, T_p, act_dim) with B = {cond.shape[0]}, got {x_k.shape}")
  if jnp.ndim(k) != 0:
    raise ValueError(f"k must be a scalar timestep, got shape {jnp.shape(k)}")
  batch = x_k.shape[0]
  return cond.reshape((batch,) + obs_shape), jnp.full((batch,), k, jnp.int32)


def _scale(grad, k, *, shift, scale_by_sigma, alphas_cumprod):
  """delta_eps from the ascent gradient g of J w.r.t. x_k (see the module docstring)."""
  scale = jnp.sqrt(1.0 - alphas_cumprod[k]) if scale_by_sigma else 1.0
  if shift is None:
    return -scale * grad
  abar = alphas_cumprod[k]
  rms = jnp.sqrt(jnp.mean(grad ** 2, axis=(1, 2), keepdims=True))
  unit = grad / jnp.maximum(rms, _RMS_EPS)
  return jnp.where(shift > 0, -shift * jnp.sqrt(abar / (1.0 - abar)) * unit, -scale * grad)


def make_guidance(classifier_apply: ClassifierApply, classifier_params: Any,
                  w_sr: float | jax.Array, w_fr: float | jax.Array, *,
                  alphas_cumprod: Optional[jax.Array] = None,
                  obs_shape: tuple[int, int],
                  scale_by_sigma: bool = False,
                  attraction: str = "log_p", repulsion: str = "log_p",
                  shift: Optional[float | jax.Array] = None) -> GuidanceFn:
  """Builds the pure guidance correction for the sampler (gradient of J at x_k).

  Args:
    classifier_apply: ``apply(params, obs (B, T_o, obs_dim), act (B, T_p, act_dim), k (B,))
      -> logits (B, 3)`` in the class order SR, FR, IR; e.g. ``GuideClassifier(...).apply``.
      It must treat samples independently (no batch statistics): the per-sample gradients
      are taken as the gradient of a sum over the batch. A classifier without a step input
      ignores k and is applied to the noisy x_k as it is (the paper's eqs. 3-5).
    classifier_params: its parameters (one classifier, no leading N_z axis).
    w_sr: attraction strength toward SR; a scalar, may be traced (vmap a grid over it).
    w_fr: repulsion strength from FR; a scalar, may be traced.
    alphas_cumprod: (K,) alpha-bar of the noise schedule indexed by the training timestep k;
      required when ``scale_by_sigma`` or ``shift`` is given.
    obs_shape: (T_o, obs_dim), the shape ``cond`` rows are unflattened to.
    scale_by_sigma: multiply by sqrt(1 - abar_k) (the Dhariwal & Nichol form). Default False:
      PPGuide's eq. 5 applies the weights without it. Ignored when ``shift`` is given.
    attraction, repulsion: the objective's terms (see ``guidance_objective``).
    shift: None (raw gradient) or a scalar (may be traced): where > 0, the RMS change of the
      predicted clean chunk per guided step (see the module docstring); where <= 0 the raw
      gradient as with None, so one compile serves both forms.

  Returns:
    ``guidance(cond, x_k, k) -> delta_eps`` where cond is (B, T_o * obs_dim) flattened
    normalised observations, x_k (B, T_p, act_dim) the noisy normalised action chunk, k a scalar
    int diffusion timestep (may be traced), and delta_eps (B, T_p, act_dim) is to be ADDED to the
    network's eps.
  """
  obs_shape, alphas_cumprod = _check_common(obs_shape, w_sr, w_fr, shift, scale_by_sigma, alphas_cumprod)
  guidance_objective(jnp.zeros((1, 3)), 0.0, 0.0, attraction=attraction, repulsion=repulsion)  # validates

  def guidance(cond: jax.Array, x_k: jax.Array, k: jax.Array) -> jax.Array:
    obs, steps = _unflatten(cond, x_k, k, obs_shape)

    def objective(x):
      logits = classifier_apply(classifier_params, obs, x, steps)
      return jnp.sum(guidance_objective(logits, w_sr, w_fr, attraction=attraction, repulsion=repulsion))

    grad = jax.grad(objective)(x_k)
    return _scale(grad, k, shift=shift, scale_by_sigma=scale_by_sigma,
                  alphas_cumprod=alphas_cumprod).astype(x_k.dtype)

  return guidance


def make_x0_guidance(classifier_apply: ClassifierApply, classifier_params: Any,
                     w_sr: float | jax.Array, w_fr: float | jax.Array, *, eps_fn: EpsFn,
                     alphas_cumprod: jax.Array, obs_shape: tuple[int, int],
                     attraction: str = "log_p", repulsion: str = "log_p",
                     shift: Optional[float | jax.Array] = None) -> GuidanceFn:
  """x0 guidance: the classifier scores the predicted clean chunk, differentiated back to x_k.

  J(x_k) = objective(classifier(obs, x0_hat(x_k), k = 0)), x0_hat(x_k) = (x_k - sqrt(1 - abar_k)
  eps_fn(x_k, k, cond)) / sqrt(abar_k) (not clipped, so the gradient does not vanish outside
  [-1, 1]); its gradient passes through the denoiser (one more forward and a backward pass of
  the epsilon network per guided step). delta_eps = -sqrt(1 - abar_k) grad J (universal
  guidance's forward form) or, with ``shift``, the normalised form of ``make_guidance``. A
  classifier that ignores the action gives exactly zero correction.

  Args:
    classifier_apply, classifier_params, w_sr, w_fr, obs_shape, attraction, repulsion, shift:
      as in ``make_guidance``; the classifier is queried with k = 0 (clean chunks).
    eps_fn: ``eps_fn(x (B, T_p, act_dim), k (B,) int32, cond (B, cond_dim)) -> eps``, the
      policy's epsilon network with its parameters bound.
    alphas_cumprod: (K,) alpha-bar of the schedule.

  Returns:
    ``guidance(cond, x_k, k) -> delta_eps`` as ``make_guidance``.
  """
  obs_shape, alphas_cumprod = _check_common(obs_shape, w_sr, w_fr, shift, True, alphas_cumprod)
  guidance_objective(jnp.zeros((1, 3)), 0.0, 0.0, attraction=attraction, repulsion=repulsion)

  def guidance(cond: jax.Array, x_k: jax.Array, k: jax.Array) -> jax.Array:
    obs, steps = _unflatten(cond, x_k, k, obs_shape)
    abar = alphas_cumprod[k]

    def objective(x):
      x0 = (x - jnp.sqrt(1.0 - abar) * eps_fn(x, steps, cond)) / jnp.sqrt(abar)
      logits = classifier_apply(classifier_params, obs, x0, jnp.zeros_like(steps))
      return jnp.sum(guidance_objective(logits, w_sr, w_fr, attraction=attraction, repulsion=repulsion))

    grad = jax.grad(objective)(x_k)
    return _scale(grad, k, shift=shift, scale_by_sigma=True, alphas_cumprod=alphas_cumprod).astype(x_k.dtype)

  return guidance
