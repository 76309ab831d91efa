"""Performance-predictive guidance: guide-classifier gradients as an epsilon correction.

Sign convention. Under the epsilon parameterisation x_k = sqrt(abar_k) x_0 + sqrt(1-abar_k) eps
the score is grad log p(x_k) = -eps / sqrt(1 - abar_k), so moving a sample toward higher
log p(y | x_k) means SUBTRACTING the classifier gradient from eps (Dhariwal & Nichol 2021):

    delta_eps = -s_k * (w_sr * grad log P(SR | o, x_k) - w_fr * grad log P(FR | o, x_k)),
    eps_hat   = eps + delta_eps,

with s_k = sqrt(1 - abar_k) when ``scale_by_sigma`` else 1. This attracts toward SR and repels
from FR, the intent of PPGuide's eq. 6 (whose printed sign, read literally, would do the
opposite). The default ``scale_by_sigma=False`` keeps eq. 6's magnitudes, so the paper's
guidance strengths (0.25 to 0.35) mean the same thing here.

References:
  Dhariwal & Nichol, Diffusion Models Beat GANs on Image Synthesis, 2021, Algorithm 2.
  Wang et al., PPGuide: Steering Diffusion Policies with Performance Predictive Guidance, eq. 6.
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


def make_guidance(classifier_apply: ClassifierApply, classifier_params: Any,
                  w_sr: float | jax.Array, w_fr: float | jax.Array, *,
                  alphas_cumprod: Optional[jax.Array] = None,
                  obs_shape: tuple[int, int],
                  scale_by_sigma: bool = False) -> GuidanceFn:
  """Builds the pure guidance correction for the sampler.

  Args:
    classifier_apply: ``apply(params, obs (B, T_o, obs_dim), act (B, T_p, act_dim), k (B,))
      -> logits (B, 3)`` in the class order SR, FR, IR; e.g. ``GuideClassifier(...).apply``.
      It must treat samples independently (no batch statistics): the per-sample gradients
      are taken as the gradient of a sum over the batch.
    classifier_params: its parameters (one classifier, no leading N_z axis).
    w_sr: attraction strength toward SR; a scalar, may be traced (vmap a grid over it).
    w_fr: repulsion strength from FR; a scalar, may be traced.
    alphas_cumprod: (K,) alpha-bar of the noise schedule indexed by the training timestep k;
      required when ``scale_by_sigma``.
    obs_shape: (T_o, obs_dim), the shape ``cond`` rows are unflattened to.
    scale_by_sigma: multiply by sqrt(1 - abar_k) (the Dhariwal & Nichol form). Default False:
      PPGuide's eq. 6 applies the weights without it.

  Returns:
    ``guidance(cond, x_k, k) -> delta_eps`` where cond is (B, T_o * obs_dim) flattened
    normalised observations, x_k (B, T_p, act_dim) the noisy normalised action chunk, k a scalar
    int diffusion timestep (may be traced), and delta_eps (B, T_p, act_dim) is to be ADDED to the
    network's eps: delta_eps = -s_k * grad_x (w_sr log P(SR) - w_fr log P(FR)).
  """
  obs_shape = tuple(int(d) for d in obs_shape)
  if len(obs_shape) != 2:
    raise ValueError(f"obs_shape must be (T_o, obs_dim), got {obs_shape}")
  if scale_by_sigma:
    if alphas_cumprod is None:
      raise ValueError("alphas_cumprod is required when scale_by_sigma is True")
    alphas_cumprod = jnp.asarray(alphas_cumprod, jnp.float32)
    if alphas_cumprod.ndim != 1:
      raise ValueError(f"alphas_cumprod must be (K,), got shape {alphas_cumprod.shape}")
  for name, w in (("w_sr", w_sr), ("w_fr", w_fr)):
    if jnp.ndim(w) != 0:
      raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(w)}")
  obs_size = math.prod(obs_shape)

  def guidance(cond: jax.Array, x_k: jax.Array, k: jax.Array) -> jax.Array:
    if cond.ndim != 2 or cond.shape[-1] != obs_size:
      raise ValueError(f"cond must be (B, {obs_size}) for obs_shape {obs_shape}, got {cond.shape}")
    if x_k.ndim != 3 or x_k.shape[0] != cond.shape[0]:
      raise ValueError(f"x_k must be (B, T_p, act_dim) with B = {cond.shape[0]}, got {x_k.shape}")
    if jnp.ndim(k) != 0:
      raise ValueError(f"k must be a scalar timestep, got shape {jnp.shape(k)}")
    batch = x_k.shape[0]
    obs = cond.reshape((batch,) + obs_shape)
    steps = jnp.full((batch,), k, jnp.int32)

    def objective(x):
      logp = jax.nn.log_softmax(classifier_apply(classifier_params, obs, x, steps), axis=-1)
      # One gradient of the combined objective instead of two gradients of log P(SR), log P(FR).
      return jnp.sum(w_sr * logp[:, SR] - w_fr * logp[:, FR])

    grad = jax.grad(objective)(x_k)
    scale = jnp.sqrt(1.0 - alphas_cumprod[k]) if scale_by_sigma else 1.0
    return (-scale * grad).astype(x_k.dtype)

  return guidance
