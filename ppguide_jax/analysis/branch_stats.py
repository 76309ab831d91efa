"""Diagnostics from branch outcomes: does the action matter, does a score rank actions, and where
the guide's gradient points.

Inputs are ``branch.BranchResult`` fields: ``success`` (S, N, R) for S states, N candidate chunks
and R continuation seeds. All functions are pure (NumPy / JAX) and take their PRNG key.
"""
from __future__ import annotations

import functools
import itertools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppguide_jax.mil.relabel import CLASS_NAMES, FR, SR


def _check_success(success) -> np.ndarray:
  success = np.asarray(success)
  if success.ndim != 3 or 0 in success.shape:
    raise ValueError(f"success must be (S, N, R) with S, N, R >= 1, got shape {success.shape}")
  return success.astype(bool)


def _check_count(name: str, value) -> None:
  if not isinstance(value, (int, np.integer)) or value < 1:
    raise ValueError(f"{name} must be a positive integer, got {value!r}")


@struct.dataclass
class ActionRelevance:
  """Whether the candidate chunk changes the outcome beyond the continuation noise.

  Attributes:
    p_value: (S,) within-state permutation p-value, (1 + #{perm >= observed}) / (1 + P).
    share: () share of states with p_value < alpha. At most alpha in expectation under no action
      effect, and often far less: a state whose outcomes are all equal (always or never solved)
      has p = 1 under every permutation, so compare with ``null_share``, not with alpha.
    null_share: () mean ``share`` over within-state shuffles of the same outcomes (the share this
      data gives when the action has no effect, its all-equal states included); NaN when not drawn.
    null_share_max: () the largest share over those shuffles.
    global_p: () permutation p-value of the sum over states of the statistic, each state's
      outcomes shuffled within the state (one test: does the action matter anywhere?).
    spread: (S,) max - min of the candidates' success rates.
    excess_variance: (S,) variance of the candidates' success rates across candidates (ddof 1)
      minus its binomial expectation under one common rate, p(1 - p) / R with p(1 - p) estimated
      unbiasedly from the state's N * R outcomes: 0 in expectation under no action effect.
    rate: (S, N) success rate of each candidate over the R continuations.
  """
  p_value: jax.Array
  share: jax.Array
  null_share: jax.Array
  null_share_max: jax.Array
  global_p: jax.Array
  spread: jax.Array
  excess_variance: jax.Array
  rate: jax.Array


@functools.partial(jax.jit, static_argnums=(2,))
def _permutation_stats(success: jax.Array, key: jax.Array, num_permutations: int):
  """(S, N, R) outcomes -> observed (S,) and permuted (S, P) statistics, shuffled within states."""
  S, N, R = success.shape
  # sum_n k_n^2 orders permutations as the variance of the candidate means does (the total is
  # fixed), and in integers, so ties between equal arrangements are exact.
  stat = lambda x: jnp.sum(jnp.sum(x.reshape(N, R), axis=-1) ** 2)
  flat = success.reshape(S, N * R).astype(jnp.int32)

  def one_state(x, k):
    keys = jax.random.split(k, num_permutations)
    return stat(x), jax.vmap(lambda kk: stat(jax.random.permutation(kk, x)))(keys)

  return jax.vmap(one_state)(flat, jax.random.split(key, S))


def _p_values(observed, perm):
  return (1 + jnp.sum(perm >= observed[:, None], axis=1)) / (1 + perm.shape[1])


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _null_shares(success: jax.Array, key: jax.Array, num_permutations: int, num_shuffles: int, alpha: float):
  """(K,) share of states with p < alpha after shuffling each state's outcomes (no action effect)."""
  S, N, R = success.shape

  def one(k):
    k_shuffle, k_perm = jax.random.split(k)
    flat = success.reshape(S, N * R)
    shuffled = jax.vmap(jax.random.permutation)(jax.random.split(k_shuffle, S), flat).reshape(S, N, R)
    obs, perm = _permutation_stats(shuffled, k_perm, num_permutations)
    return jnp.mean(_p_values(obs, perm) < alpha)

  return jax.lax.map(one, jax.random.split(key, num_shuffles))


def action_relevance(success, key: jax.Array, num_permutations: int = 1000, alpha: float = 0.05,
                     num_shuffles: int = 20) -> ActionRelevance:
  """Within-state permutation test of an action effect on branch success.

  Statistic: the variance across candidates of their success means. Null: the state's N * R
  outcomes are exchangeable across candidates (shuffled within the state). Vectorised over
  states and permutations (memory ~ S * num_permutations * N * R int32). The share of relevant
  states is read against ``null_share``, the share the same outcomes give after a within-state
  shuffle (no action effect by construction), not against alpha; ``global_p`` tests all states
  at once.

  Args:
    success: (S, N, R) bool branch outcomes.
    key: PRNG key of the permutations.
    num_permutations: P.
    alpha: the level of ``share``.
    num_shuffles: K within-state shuffles for ``null_share`` (0: not drawn, NaN).

  Returns:
    ActionRelevance (see there).
  """
  success = _check_success(success)
  _check_count("num_permutations", num_permutations)
  if not isinstance(num_shuffles, (int, np.integer)) or num_shuffles < 0:
    raise ValueError(f"num_shuffles must be a non-negative integer, got {num_shuffles!r}")
  S, N, R = success.shape
  key_perm, key_null = jax.random.split(key)
  observed, perm = _permutation_stats(jnp.asarray(success), key_perm, int(num_permutations))
  p = _p_values(observed, perm)
  global_p = (1 + jnp.sum(perm.sum(0) >= observed.sum())) / (1 + num_permutations)
  if num_shuffles:
    null = _null_shares(jnp.asarray(success), key_null, int(num_permutations), int(num_shuffles), float(alpha))
    null_share, null_max = jnp.mean(null), jnp.max(null)
  else:
    null_share = null_max = jnp.float32(jnp.nan)
  rate = jnp.asarray(success.mean(-1), jnp.float32)
  pooled = rate.mean(-1)
  nr = N * R
  if N > 1 and nr > 1:
    between = jnp.var(rate, axis=-1, ddof=1)
    expected = pooled * (1 - pooled) * nr / (nr - 1) / R
    excess = between - expected
  else:
    excess = jnp.full((S,), jnp.nan, jnp.float32)
  return ActionRelevance(p_value=p, share=jnp.mean(p < alpha), null_share=null_share, null_share_max=null_max,
                         global_p=global_p, spread=rate.max(-1) - rate.min(-1),
                         excess_variance=excess, rate=rate)


@struct.dataclass
class WithinStateAUC:
  """Pooled within-state AUC of a score against branch success.

  Attributes:
    auc: () share of informative pairs (same state, y_i > y_j) with s_i > s_j, ties 1/2; NaN
      without informative pairs.
    lo, hi: () bootstrap 95% interval (states resampled with replacement among informative ones).
    num_states: () number of states with at least one informative pair.
    num_pairs: () number of informative pairs.
    state_pairs: (S,) informative pairs per state.
    state_wins: (S,) correctly ordered pairs per state (ties 1/2); state_wins / state_pairs is
      the state's own AUC, and sums over any group of states give the group's pooled AUC.
  """
  auc: np.ndarray
  lo: np.ndarray
  hi: np.ndarray
  num_states: np.ndarray
  num_pairs: np.ndarray
  state_pairs: np.ndarray
  state_wins: np.ndarray


def within_state_auc(scores, success, key: jax.Array, num_bootstrap: int = 2000) -> WithinStateAUC:
  """Does a score rank the candidates of a state by their branch success?

  Over all pairs (i, j) of candidates of the same state with y_i > y_j (y = success rate over
  the R continuations), the share with s_i > s_j, ties in s counting 1/2. States whose
  candidates all have the same y contribute no pairs. Perfect scorer 1, reversed 0, random 0.5.

  Args:
    scores: (S, N) finite score per candidate (e.g. log P(SR) - log P(FR) at k = 0).
    success: (S, N, R) bool branch outcomes.
    key: PRNG key of the bootstrap.
    num_bootstrap: bootstrap resamples of the states.

  Returns:
    WithinStateAUC (see there), NumPy values.
  """
  success = _check_success(success)
  _check_count("num_bootstrap", num_bootstrap)
  scores = np.asarray(scores, np.float64)
  if scores.shape != success.shape[:2]:
    raise ValueError(f"scores must be (S, N) = {success.shape[:2]}, got {scores.shape}")
  if not np.all(np.isfinite(scores)):
    raise ValueError("scores contain NaN or inf")
  k = success.sum(-1)  # integer counts: exact comparisons of the rates
  ordered = k[:, :, None] > k[:, None, :]
  credit = np.where(scores[:, :, None] > scores[:, None, :], 1.0,
                    np.where(scores[:, :, None] == scores[:, None, :], 0.5, 0.0))
  pairs = ordered.sum((1, 2))
  wins = (ordered * credit).sum((1, 2))
  informative = np.flatnonzero(pairs > 0)
  total = pairs.sum()
  nan = np.float64(np.nan)
  if total == 0:
    return WithinStateAUC(auc=nan, lo=nan, hi=nan, num_states=np.int64(0), num_pairs=np.int64(0),
                          state_pairs=pairs, state_wins=wins)
  idx = np.asarray(jax.random.randint(key, (num_bootstrap, informative.size), 0, informative.size))
  boot = wins[informative][idx].sum(1) / pairs[informative][idx].sum(1)
  lo, hi = np.percentile(boot, [2.5, 97.5])
  return WithinStateAUC(auc=np.float64(wins.sum() / total), lo=np.float64(lo), hi=np.float64(hi),
                        num_states=np.int64(informative.size), num_pairs=np.int64(total),
                        state_pairs=pairs, state_wins=wins)


@struct.dataclass
class SelectionHeadroom:
  """How much choosing among a state's candidates could add, and where the outcome's variance is.

  Attributes:
    gain: () split-half oracle gain: per state, the candidate with the highest success on one half
      of the continuation seeds, scored on the other half, minus the mean candidate on that half;
      averaged over the splits and the states; 0 in expectation when the action does not matter.
      A LOWER bound of what a perfect re-ranker of these N samples adds per decision: its picks
      are scored without bias, but chosen on R/2 noisy seeds, so they are not always the best.
    gain_same_seeds: () the same oracle picking and scoring on all R seeds: an UPPER bound in
      expectation of the perfect re-ranker's gain (the max of noisy means is biased up; > 0 even
      without an action effect). The true per-decision headroom lies between the two. Both are
      per decision: a re-ranker choosing at every call can add up such gains over the calls.
    lo, hi: () bootstrap 95% interval of ``gain`` (states resampled).
    state_gain: (S,) the per-state gain.
    var_total, var_states, var_candidates, var_noise: () variance of the 0/1 outcome, of the
      state means, of the candidate means around their state's, and of the outcomes around their
      candidate's (population variances; var_total = the sum of the three).
    var_candidates_null: () the expected between-candidate variance under no action effect,
      var_noise / (R - 1) x (N - 1) / N (both population variances: a candidate mean over R
      outcomes of variance s2 varies by s2 / R, var_noise estimates s2 (R - 1) / R, and N means
      spread around their own average by (N - 1) / N of their variance).
  """
  gain: np.ndarray
  gain_same_seeds: np.ndarray
  lo: np.ndarray
  hi: np.ndarray
  state_gain: np.ndarray
  var_total: np.ndarray
  var_states: np.ndarray
  var_candidates: np.ndarray
  var_noise: np.ndarray
  var_candidates_null: np.ndarray


def selection_headroom(success, key: jax.Array, num_bootstrap: int = 2000) -> SelectionHeadroom:
  """The ceiling of re-ranking a state's candidates, from their branch outcomes.

  Args:
    success: (S, N, R) bool branch outcomes, R >= 2 (the split needs two halves).
    key: PRNG key of the bootstrap (candidates tied on the picking half count by their mean).
    num_bootstrap: bootstrap resamples of the states.

  Returns:
    SelectionHeadroom (see there), NumPy values.
  """
  success = _check_success(success)
  _check_count("num_bootstrap", num_bootstrap)
  S, N, R = success.shape
  if R < 2:
    raise ValueError(f"selection_headroom needs at least 2 continuations, got R={R}")
  y = success.astype(np.float64)
  gains = []
  for pick in itertools.combinations(range(R), R // 2):
    rest = [r for r in range(R) if r not in pick]
    picked = y[:, :, list(pick)].mean(-1)
    best = picked == picked.max(1, keepdims=True)  # ties: the mean over the tied (a uniform tie break's expectation)
    scored = y[:, :, rest].mean(-1)
    gains.append((scored * best).sum(1) / best.sum(1) - scored.mean(1))
  state_gain = np.mean(gains, 0)
  idx = np.asarray(jax.random.randint(key, (num_bootstrap, S), 0, S))
  lo, hi = np.percentile(state_gain[idx].mean(1), [2.5, 97.5])
  m_state, m_cand = y.mean((1, 2)), y.mean(2)
  var_noise = (y - m_cand[..., None]).var()
  same = (m_cand.max(1) - m_cand.mean(1)).mean()
  return SelectionHeadroom(gain=np.float64(state_gain.mean()), gain_same_seeds=np.float64(same),
                           lo=np.float64(lo), hi=np.float64(hi),
                           state_gain=state_gain, var_total=np.float64(y.var()), var_states=np.float64(m_state.var()),
                           var_candidates=np.float64((m_cand - m_state[:, None]).var()),
                           var_noise=np.float64(var_noise),
                           var_candidates_null=np.float64(var_noise / (R - 1) * (N - 1) / N))


def gradient_anatomy(logit_fn: Callable[[jax.Array, jax.Array], jax.Array], obs, act, labels) -> dict:
  """RMS of grad log P(SR) and grad log P(FR) w.r.t. the action and the observation, per label.

  Args:
    logit_fn: ``logit_fn(obs (M, T_o, D), act (M, T_p, A)) -> (M, 3)`` logits in (SR, FR, IR)
      order, each row a function of its own instance only (e.g. a guide classifier at k = 0).
    obs: (M, T_o, D) normalised observation chunks.
    act: (M, T_p, A) normalised action chunks.
    labels: (M,) int labels SR / FR / IR (other values, e.g. IGNORE, are left out).

  Returns:
    ``{class: {"count": n, "p_sr": mean P(SR), "p_fr": mean P(FR),
    "grad_log_p_sr": {"act": rms, "obs": rms}, "grad_log_p_fr": {"act": rms, "obs": rms}}}``
    for class in ("SR", "FR", "IR", "all"); RMS is over every element of every instance of the
    class (so action and observation figures compare per element); NaN for an empty class.
  """
  obs = jnp.asarray(obs, jnp.float32)
  act = jnp.asarray(act, jnp.float32)
  labels = np.asarray(labels)
  if obs.ndim != 3 or act.ndim != 3 or obs.shape[0] != act.shape[0] or labels.shape != (obs.shape[0],):
    raise ValueError(f"obs (M, T_o, D), act (M, T_p, A) and labels (M,) must agree, got {obs.shape}, "
                     f"{act.shape}, {labels.shape}")

  def log_p(o, a):
    logits = logit_fn(o, a)
    if logits.shape != (o.shape[0], 3):
      raise ValueError(f"logit_fn must return (M, 3) logits, got {logits.shape}")
    return jax.nn.log_softmax(logits, axis=-1)

  @jax.jit
  def grads(o, a):
    lp = log_p(o, a)
    g_sr = jax.grad(lambda o, a: log_p(o, a)[:, SR].sum(), argnums=(0, 1))(o, a)
    g_fr = jax.grad(lambda o, a: log_p(o, a)[:, FR].sum(), argnums=(0, 1))(o, a)
    return jnp.exp(lp), g_sr, g_fr

  probs, (g_sr_o, g_sr_a), (g_fr_o, g_fr_a) = jax.device_get(grads(obs, act))
  rms = lambda g, sel: float(np.sqrt(np.mean(np.square(g[sel])))) if sel.any() else float("nan")
  mean = lambda x, sel: float(np.mean(x[sel])) if sel.any() else float("nan")
  out = {}
  for name, sel in [(n, labels == i) for i, n in enumerate(CLASS_NAMES)] + [("all", np.isin(labels, [0, 1, 2]))]:
    out[name] = {"count": int(sel.sum()), "p_sr": mean(probs[:, SR], sel), "p_fr": mean(probs[:, FR], sel),
                 "grad_log_p_sr": {"act": rms(g_sr_a, sel), "obs": rms(g_sr_o, sel)},
                 "grad_log_p_fr": {"act": rms(g_fr_a, sel), "obs": rms(g_fr_o, sel)}}
  return out
