"""Re-ranking without gradients: sample N chunks, execute the one a scorer rates best.

The control that separates "the guide's signal is uninformative" from "the gradient step is the
problem": if the classifier ranks candidate chunks well (see ``ppguide_jax.analysis.branch_stats``), picking
its favourite of N policy samples should help even when gradient guidance cannot move the chunks.
With N = 1 the single candidate is drawn with the call's own key and batch shape, so re-ranking
with N = 1 is DP exactly (bitwise).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from ppguide_jax.guidance.steer import ClassifierApply
from ppguide_jax.mil.relabel import FR, SR

# score_fn(cond (N, cond_dim), chunks (N, T_p, act_dim)) -> (N,) scores, higher is better.
ScoreFn = Callable[[jax.Array, jax.Array], jax.Array]


def classifier_score(classifier_apply: ClassifierApply, classifier_params: Any, obs_shape: tuple[int, int]) -> ScoreFn:
  """Score log P(SR) - log P(FR) of a clean chunk (k = 0) under a guide classifier.

  Returns:
    ``score(cond (N, T_o * obs_dim), chunks (N, T_p, act_dim)) -> (N,)``.
  """
  obs_shape = tuple(int(d) for d in obs_shape)

  def score(cond, chunks):
    n = chunks.shape[0]
    logp = jax.nn.log_softmax(
        classifier_apply(classifier_params, cond.reshape((n,) + obs_shape), chunks, jnp.zeros((n,), jnp.int32)), -1)
    return logp[:, SR] - logp[:, FR]

  return score


def rerank_chunk(sample_fn: Callable[[jax.Array, jax.Array], jax.Array], score_fn: ScoreFn, cond: jax.Array,
                 key: jax.Array, num_candidates: int) -> jax.Array:
  """The best-scored of ``num_candidates`` chunks for one condition.

  Args:
    sample_fn: ``sample_fn(cond (N, cond_dim), key) -> chunks (N, T_p, act_dim)``, e.g. the
      policy's unguided sampler (one key for the whole batch, as the rollout samples).
    score_fn: ``score_fn(cond (N, cond_dim), chunks) -> (N,)``.
    cond: (1, cond_dim), the call's condition.
    key: the call's sampler key.
    num_candidates: N >= 1 (static).

  Returns:
    (1, T_p, act_dim) the chosen chunk (the first of the best-scored on ties).
  """
  if num_candidates < 1:
    raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
  if cond.ndim != 2 or cond.shape[0] != 1:
    raise ValueError(f"cond must be (1, cond_dim), got {cond.shape}")
  chunks = sample_fn(jnp.repeat(cond, num_candidates, axis=0), key)
  if num_candidates == 1:
    return chunks
  best = jnp.argmax(score_fn(jnp.repeat(cond, num_candidates, axis=0), chunks))
  return chunks[best][None]
