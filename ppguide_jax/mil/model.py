"""Gated-attention multiple-instance learning over padded, masked trajectory bags.

A bag is one episode; its instances are the (observation chunk, action chunk) pairs of the
policy calls. The model encodes every instance, scores it with gated attention, pools the
embeddings with the attention weights (softmax over the bag's valid instances only) and
classifies the pooled vector into success / failure.

References:
  Ilse, Tomczak & Welling, Attention-based Deep Multiple Instance Learning, ICML 2018
  (AMLab-Amsterdam/AttentionDeepMIL, ``GatedAttention``: h 500, attention hidden 128).
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def masked_softmax(scores: jax.Array, mask: jax.Array) -> jax.Array:
  """Softmax over the last axis restricted to ``mask``; exactly 0 on masked entries.

  A row with no valid entry gets all zeros (not NaN), and masked scores never reach the
  exponential, so neither their values nor their gradients can leak into the result.

  Args:
    scores: (..., L) real scores.
    mask: (..., L) bool.

  Returns:
    (..., L) weights summing to 1 over the valid entries of each row (0 for an empty row).
  """
  safe = jnp.where(mask, scores, 0.0)
  row_max = jnp.max(jnp.where(mask, scores, -jnp.inf), axis=-1, keepdims=True)
  # An all-masked row has max -inf; any finite shift works there since every term is zeroed.
  row_max = jax.lax.stop_gradient(jnp.where(jnp.isfinite(row_max), row_max, 0.0))
  e = jnp.where(mask, jnp.exp(safe - row_max), 0.0)
  denom = jnp.sum(e, axis=-1, keepdims=True)
  return e / jnp.where(denom > 0, denom, 1.0)


class GatedAttentionMIL(nn.Module):
  """Gated-attention MIL classifier, batched over padded bags.

  Instance encoder: MLP (ReLU) on concat(flatten(obs chunk), flatten(action chunk)).
  Attention score: ``w^T (tanh(V h) * sigmoid(U h))``; softmax over valid instances;
  pooled ``z = sum_t a_t h_t``; bag logit ``g(z)`` (one linear layer, as in the reference).

  Attributes:
    encoder_dims: widths of the instance-encoder MLP; the last one is the embedding size h
      (reference 500). Empty means the raw concatenated features are the embedding.
    attention_dim: hidden size of the V and U branches (reference 128).
  """
  encoder_dims: Sequence[int] = (500,)
  attention_dim: int = 128

  @nn.compact
  def __call__(self, obs_chunks: jax.Array, act_chunks: jax.Array,
               mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Scores a batch of bags.

    Args:
      obs_chunks: (N, L, T_o, obs_dim) normalised observation chunks.
      act_chunks: (N, L, T_p, act_dim) normalised action chunks.
      mask: (N, L) bool, True for real instances.

    Returns:
      logits: (N,) success logit per bag.
      attention: (N, L) attention weights, summing to 1 over each bag's valid instances and 0
        on padding (all 0 for a bag without valid instances).
    """
    if mask.ndim != 2:
      raise ValueError(f"mask must be (N, L), got shape {mask.shape}")
    n, l = mask.shape
    if obs_chunks.ndim != 4 or obs_chunks.shape[:2] != (n, l):
      raise ValueError(f"obs_chunks has shape {obs_chunks.shape}, expected ({n}, {l}, T_o, obs_dim)")
    if act_chunks.ndim != 4 or act_chunks.shape[:2] != (n, l):
      raise ValueError(f"act_chunks has shape {act_chunks.shape}, expected ({n}, {l}, T_p, act_dim)")
    mask = mask.astype(bool)
    x = jnp.concatenate([obs_chunks.reshape(n, l, -1), act_chunks.reshape(n, l, -1)], axis=-1)
    # Zero the padding before the encoder so that whatever the padded slots hold (even NaN)
    # cannot reach the parameter gradients through 0 * NaN.
    h = jnp.where(mask[..., None], x, 0.0)
    for i, width in enumerate(self.encoder_dims):
      h = nn.relu(nn.Dense(width, name=f"encoder_{i}")(h))
    gate_v = jnp.tanh(nn.Dense(self.attention_dim, name="attention_V")(h))
    gate_u = nn.sigmoid(nn.Dense(self.attention_dim, name="attention_U")(h))
    scores = nn.Dense(1, name="attention_w")(gate_v * gate_u)[..., 0]
    attention = masked_softmax(scores, mask)
    pooled = jnp.einsum("nl,nld->nd", attention, h)
    logits = nn.Dense(1, name="classifier")(pooled)[..., 0]
    return logits, attention
