"""Relabelling instances as success-relevant, failure-relevant or irrelevant.

Within each bag the attention weights are standardised over the bag's valid instances
(z-score, population standard deviation, ddof = 0); an instance is relevant when its z-score
is strictly above the threshold tau. Relevant instances of successful bags are SR, of failed
bags FR; every other valid instance is IR; padding is IGNORE (-1).

Note: with ddof = 0 the largest z-score a bag of n valid instances can reach is sqrt(n - 1), so
a bag with n <= 1 + tau**2 valid instances never yields a relevant instance.

Rules (``RULES``): "paper" is the rule above. "reachable" (a variant for short bags) caps each
bag's threshold at a fraction of the largest z-score the bag can reach,
tau_b = min(tau, fraction * sqrt(n_b - 1)): a long bag (n_b >= 1 + (tau / fraction)**2) is
labelled exactly as by the paper's rule, and a short one labels its instances whose attention
stands out by the same fraction of what its length allows (any bag of two or more non-flat
instances can then yield a label).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SR = 0
FR = 1
IR = 2
IGNORE = -1
NUM_CLASSES = 3
CLASS_NAMES = ("SR", "FR", "IR")

# A bag whose attention spread is below this fraction of its mean is treated as flat
# (std = 0): float32 rounding of equal weights (e.g. 1/3 each) must not make relevant instances.
_FLAT_RTOL = 1e-5



RULES = ("paper", "reachable")
REFERENCE_Z = 2.0  # the threshold whose classifier one-line summaries name (the paper's default)


def nearest_z_index(z_grid, z: float) -> int:
  """Index of the ``z_grid`` value closest to ``z`` (the first of ties)."""
  return int(np.argmin(np.abs(np.asarray(z_grid, np.float64) - float(z))))


def attention_zscore(attention: jax.Array, mask: jax.Array) -> jax.Array:
  """Z-score of attention within each bag over its valid instances.

  Args:
    attention: (N, L) attention weights.
    mask: (N, L) bool.

  Returns:
    (N, L) z-scores; 0 on padding and for bags whose valid attention is constant (or that have
    fewer than 2 valid instances).
  """
  mask = jnp.asarray(mask, bool)
  attention = jnp.asarray(attention, jnp.float32)
  count = jnp.maximum(jnp.sum(mask, axis=-1, keepdims=True), 1)
  mean = jnp.sum(jnp.where(mask, attention, 0.0), axis=-1, keepdims=True) / count
  dev = jnp.where(mask, attention - mean, 0.0)
  std = jnp.sqrt(jnp.sum(dev * dev, axis=-1, keepdims=True) / count)
  flat = std <= _FLAT_RTOL * jnp.abs(mean) + jnp.finfo(jnp.float32).tiny
  return jnp.where(mask & ~flat, dev / jnp.where(flat, 1.0, std), 0.0)


def thresholds(mask: jax.Array, z, rule: str = "paper", fraction: float = 0.9) -> jax.Array:
  """(N_z, N, 1) per-bag thresholds of ``rule`` (see the module docstring) for the z grid ``z``."""
  if rule not in RULES:
    raise ValueError(f"relabel rule must be one of {RULES}, got {rule!r}")
  if not 0.0 < float(fraction) < 1.0:
    raise ValueError(f"the reachable fraction must be in (0, 1), got {fraction}")
  taus = jnp.reshape(jnp.asarray(z, jnp.float32), (-1, 1, 1))
  if rule == "paper":
    return jnp.broadcast_to(taus, (taus.shape[0], jnp.shape(mask)[0], 1))
  n = jnp.sum(jnp.asarray(mask, bool), axis=-1, keepdims=True).astype(jnp.float32)
  reachable = jnp.sqrt(jnp.maximum(n - 1.0, 0.0))
  return jnp.minimum(taus, float(fraction) * reachable[None])


def relabel(attention: jax.Array, mask: jax.Array, success: jax.Array,
            z: float | jax.Array, rule: str = "paper", fraction: float = 0.9) -> jax.Array:
  """SR / FR / IR labels from MIL attention, for one threshold or a grid of thresholds.

  Args:
    attention: (N, L) attention weights from the MIL model.
    mask: (N, L) bool, True for real instances.
    success: (N,) bool bag labels.
    z: z-score threshold tau, a scalar or a (N_z,) array (may be traced).
    rule, fraction: "paper" (default), or "reachable" with the threshold capped per bag at
      ``fraction`` of its largest reachable z-score (module docstring).

  Returns:
    int32 labels, (N, L) for a scalar z or (N_z, N, L) for a 1-D z: SR (0) for a relevant
    instance of a successful bag, FR (1) for a relevant instance of a failed bag, IR (2) for the
    other valid instances, IGNORE (-1) for padding. Relevant means zscore > tau (strict).
  """
  attention = jnp.asarray(attention)
  mask = jnp.asarray(mask, bool)
  success = jnp.asarray(success, bool)
  z = jnp.asarray(z, jnp.float32)
  if attention.ndim != 2:
    raise ValueError(f"attention must be (N, L), got shape {attention.shape}")
  if mask.shape != attention.shape:
    raise ValueError(f"mask has shape {mask.shape}, expected attention's shape {attention.shape}")
  if success.shape != attention.shape[:1]:
    raise ValueError(f"success has shape {success.shape}, expected ({attention.shape[0]},)")
  if z.ndim > 1:
    raise ValueError(f"z must be a scalar or a 1-D grid of thresholds, got shape {z.shape}")
  zscore = attention_zscore(attention, mask)
  relevant = (zscore[None] > thresholds(mask, z, rule, fraction)) & mask[None]
  relevant_label = jnp.where(success[:, None], SR, FR)
  labels = jnp.where(relevant, relevant_label[None], IR)
  labels = jnp.where(mask[None], labels, IGNORE).astype(jnp.int32)
  return labels[0] if z.ndim == 0 else labels


def too_short_to_label(mask: jax.Array, z, rule: str = "paper", fraction: float = 0.9) -> jax.Array:
  """Bags too short to yield any relevant instance at each threshold, whatever their attention.

  A bag of n valid instances reaches a z-score of at most sqrt(n - 1) (ddof = 0), so at threshold
  tau (relevant: z-score > tau) a bag with n <= 1 + tau**2 can never be SR or FR under the paper's
  rule; under "reachable" (threshold at most ``fraction`` < 1 of that maximum) only a bag of one
  instance (n <= 1) can never be labelled.

  Args:
    mask: (N, L) bool.
    z: a scalar or a (N_z,) array of thresholds.
    rule, fraction: as ``relabel``.

  Returns:
    bool, (N,) for a scalar z or (N_z, N): True where the bag is too short.
  """
  n = jnp.sum(jnp.asarray(mask, bool), axis=-1).astype(jnp.float32)
  z = jnp.asarray(z, jnp.float32)
  # The largest z-score of a bag is sqrt(n - 1), reached when one instance stands out alone.
  short = jnp.sqrt(jnp.maximum(n[None] - 1.0, 0.0)) <= thresholds(mask, z, rule, fraction)[..., 0]
  return short[0] if z.ndim == 0 else short


def class_counts(labels: jax.Array, mask: jax.Array) -> jax.Array:
  """Number of valid instances per class.

  Args:
    labels: (..., N, L) int labels from ``relabel`` (any leading axes, e.g. N_z).
    mask: (N, L) bool (broadcast against labels).

  Returns:
    (..., 3) int32 counts in the order SR, FR, IR.
  """
  labels = jnp.asarray(labels)
  mask = jnp.asarray(mask, bool)
  if labels.ndim < 2 or labels.shape[-2:] != mask.shape[-2:]:
    raise ValueError(f"labels has shape {labels.shape}, expected (..., {mask.shape[-2:]})")
  valid = mask & (labels >= 0)
  onehot = (labels[..., None] == jnp.arange(NUM_CLASSES)) & valid[..., None]
  return jnp.sum(onehot, axis=(-3, -2), dtype=jnp.int32)
