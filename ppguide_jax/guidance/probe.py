"""How much does guidance move the sampled action chunks, and the guide classifier's belief?

A diagnostic for "guidance changes nothing": the same conditions and the same sampler noise are
sampled without guidance and with each (w_sr, w_fr) pair, and the guide classifier scores every
final (clean, k = 0) chunk. If the chunks barely move, or P(FR) does not fall, the guidance is too
weak (or its gradient too small) to change the episodes, whatever the success rates say.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams
from ppguide_jax.guidance.steer import ClassifierApply, make_guidance


@struct.dataclass
class GuidanceEffect:
  """Per weight pair w (W of them) and condition b (B of them).

  shift_rms: (W, B) RMS over (T_p, act_dim) of guided minus unguided chunk (normalised units,
    the policy's actions live in [-1, 1]).
  exec_shift_rms: (W, B) the same over the T_a executed steps only.
  base_probs: (B, 3) classifier P(SR, FR, IR) of the unguided chunks at k = 0.
  probs: (W, B, 3) the same for the guided chunks.
  spread_rms: (B,) RMS of the difference between two unguided chunks of the same condition from
    two sampler noises: the policy's own seed-to-seed spread, the unit a shift is worth comparing to.
  """
  shift_rms: jax.Array
  exec_shift_rms: jax.Array
  base_probs: jax.Array
  probs: jax.Array
  spread_rms: jax.Array


def guidance_effect(policy: DiffusionPolicy, params: PolicyParams, classifier_apply: ClassifierApply,
                    classifier_params: Any, cond: jax.Array, key: jax.Array, w_sr: jax.Array,
                    w_fr: jax.Array, guide_mask: jax.Array, *, scale_by_sigma: bool = False,
                    repulsion: str = "log_p", shift: jax.Array | None = None) -> GuidanceEffect:
  """Samples ``cond`` unguided and with each weight pair from the same noise.

  Args:
    policy, params: the diffusion policy and one checkpoint's parameters (no leading axis).
    classifier_apply: ``apply(params, obs (B, T_o, obs_dim), act (B, T_p, act_dim), k (B,)) ->
      logits (B, 3)`` (SR, FR, IR); classifier_params: one classifier's parameters.
    cond: (B, T_o * obs_dim) normalised flat conditions (e.g. the rollouts' obs_chunks).
    key: sampler key, shared by every variant so only the guidance differs.
    w_sr, w_fr: (W,) weight pairs.
    guide_mask: (S,) bool, the method's per-step mask (e.g. alternating for PPGuide).
    scale_by_sigma, repulsion: as in ``make_guidance``.
    shift: None (raw weights) or (W,) strengths in units of the x0 shift (``make_guidance``), the
      weights then giving only the direction.

  Returns:
    A GuidanceEffect (shapes in its docstring).
  """
  c = policy.config
  w_sr, w_fr = jnp.asarray(w_sr, jnp.float32), jnp.asarray(w_fr, jnp.float32)
  if w_sr.ndim != 1 or w_sr.shape != w_fr.shape:
    raise ValueError(f"w_sr and w_fr must be (W,) of one length, got {w_sr.shape} and {w_fr.shape}")
  shifts = jnp.zeros_like(w_fr) if shift is None else jnp.asarray(shift, jnp.float32)
  if shifts.shape != w_fr.shape:
    raise ValueError(f"shift must be (W,) like w_fr, got {shifts.shape}")
  if cond.ndim != 2 or cond.shape[1] != c.cond_dim:
    raise ValueError(f"cond must be (B, {c.cond_dim}), got {cond.shape}")
  batch = cond.shape[0]
  obs = cond.reshape(batch, c.obs_horizon, c.obs_dim)
  k0 = jnp.zeros((batch,), jnp.int32)
  start = c.obs_horizon - 1

  def probs_of(chunk):
    return jax.nn.softmax(classifier_apply(classifier_params, obs, chunk, k0), axis=-1)

  base = policy.sample_chunk(params, cond, key)
  other = policy.sample_chunk(params, cond, jax.random.fold_in(key, 1))
  spread = jnp.sqrt(jnp.mean((other - base) ** 2, axis=(1, 2)))

  def one(w):
    guidance = make_guidance(classifier_apply, classifier_params, w[0], w[1],
                             alphas_cumprod=policy.schedule.alphas_cumprod,
                             obs_shape=(c.obs_horizon, c.obs_dim), scale_by_sigma=scale_by_sigma,
                             repulsion=repulsion, shift=None if shift is None else w[2])
    chunk = policy.sample_chunk(params, cond, key, guidance=guidance, guide_mask=guide_mask)
    diff = chunk - base
    rms = jnp.sqrt(jnp.mean(diff ** 2, axis=(1, 2)))
    exec_rms = jnp.sqrt(jnp.mean(diff[:, start:start + c.action_horizon] ** 2, axis=(1, 2)))
    return rms, exec_rms, probs_of(chunk)

  moved, exec_moved, probs = jax.lax.map(one, jnp.stack([w_sr, w_fr, shifts], axis=1))
  return GuidanceEffect(shift_rms=moved, exec_shift_rms=exec_moved, base_probs=probs_of(base), probs=probs,
                        spread_rms=spread)
