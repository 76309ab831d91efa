"""The report's statistics against independent oracles (scipy, or a definition that is not the
code's own formula), at small and large n, and the coverage of their intervals on simulated data
whose truth is known."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from ppguide_jax.analysis import branch_stats, stats
from ppguide_jax.report import wilson_interval


@pytest.mark.parametrize("k,n", [(0, 10), (5, 10), (37, 50), (999, 1000), (58_012, 100_000)])
def test_wilson_matches_scipy(k, n):
  ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
  lo, hi = wilson_interval(k, n)
  assert lo == pytest.approx(ci.low, abs=1e-6) and hi == pytest.approx(ci.high, abs=1e-6)


@pytest.mark.parametrize("n", [30, 5000])
def test_paired_difference_interval_matches_scipy_sem(n):
  rng = np.random.default_rng(n)
  base, other = rng.random(n) < 0.55, rng.random(n) < 0.6
  r = stats.paired_difference(base, other)
  d = other.astype(float) - base.astype(float)
  half = scipy.stats.norm.ppf(0.975) * scipy.stats.sem(d)
  assert r["diff"] == pytest.approx(d.mean()) and r["ci_high"] - r["diff"] == pytest.approx(half, rel=1e-5)
  assert r["diff"] - r["ci_low"] == pytest.approx(half, rel=1e-5)


def test_paired_interval_covers_the_true_difference_95_percent():
  """Simulated pairs with P(other better) 0.15, P(worse) 0.10: the truth is +0.05."""
  rng = np.random.default_rng(1)
  n, hits = 400, 0
  for _ in range(1000):
    u = rng.random(n)
    base = np.where(u < 0.15, False, np.where(u < 0.25, True, rng.random(n) < 0.5))
    other = np.where(u < 0.15, True, np.where(u < 0.25, False, base))
    r = stats.paired_difference(base, other)
    hits += r["ci_low"] <= 0.05 <= r["ci_high"]
  assert 0.93 <= hits / 1000 <= 0.97, hits / 1000


def _holm_step_down_rejects(p, alpha):
  """Holm (1979) as a procedure: reject in order of p while p_(k) <= alpha / (m - k + 1)."""
  order, m, rejected = np.argsort(p), len(p), set()
  for k, i in enumerate(order):
    if p[i] > alpha / (m - k):
      break
    rejected.add(int(i))
  return rejected


def test_holm_adjusted_p_reproduces_the_step_down_procedure():
  rng = np.random.default_rng(2)
  for _ in range(300):
    p = rng.uniform(0, 0.2, size=rng.integers(1, 8)) ** rng.uniform(1, 3)
    adj = np.asarray(stats.holm(p))
    for alpha in (0.01, 0.05, 0.1):
      assert {i for i in range(len(p)) if adj[i] <= alpha} == _holm_step_down_rejects(p, alpha)


def test_within_state_auc_matches_mann_whitney():
  """With one continuation the pairs of a state are (success, failure): its AUC is U / (n1 n0),
  and the pooled AUC is the sum of the states' U over the sum of their n1 n0."""
  rng = np.random.default_rng(3)
  S, N = 40, 8
  success = rng.random((S, N, 1)) < 0.5
  scores = np.round(success[..., 0] * 0.5 + rng.normal(size=(S, N)), 1)  # rounding makes ties
  u_sum = pairs = 0.0
  for s in range(S):
    y = success[s, :, 0]
    if y.all() or not y.any():
      continue
    u_sum += scipy.stats.mannwhitneyu(scores[s, y], scores[s, ~y]).statistic
    pairs += y.sum() * (~y).sum()
  r = branch_stats.within_state_auc(scores, success, jax.random.key(0), num_bootstrap=10)
  assert float(r.auc) == pytest.approx(u_sum / pairs, abs=1e-12) and int(r.num_pairs) == pairs


def test_within_state_auc_interval_matches_scipy_bootstrap_and_covers_the_truth():
  rng = np.random.default_rng(4)

  def draw(S):
    success = rng.random((S, 8, 4)) < rng.uniform(0.2, 0.8, (S, 1, 1))
    return success.mean(-1) + rng.normal(scale=0.5, size=(S, 8)), success

  scores, success = draw(60)
  r = branch_stats.within_state_auc(scores, success, jax.random.key(1), num_bootstrap=4000)
  wins, pairs = r.state_wins[r.state_pairs > 0], r.state_pairs[r.state_pairs > 0]
  ref = scipy.stats.bootstrap((np.arange(wins.size),), lambda i: wins[i].sum() / pairs[i].sum(),
                              n_resamples=4000, method="percentile", random_state=0).confidence_interval
  assert float(r.lo) == pytest.approx(ref.low, abs=0.01) and float(r.hi) == pytest.approx(ref.high, abs=0.01)
  big_scores, big_success = draw(20000)  # the truth: the pooled AUC of a very large draw
  truth = float(branch_stats.within_state_auc(big_scores, big_success, jax.random.key(2), num_bootstrap=2).auc)
  hits = 0
  for i in range(200):
    s, y = draw(40)
    ri = branch_stats.within_state_auc(s, y, jax.random.key(10 + i), num_bootstrap=500)
    hits += float(ri.lo) <= truth <= float(ri.hi)
  assert 0.88 <= hits / 200 <= 0.99, hits / 200


def test_action_relevance_p_matches_scipy_permutation_test():
  """One state, 6 candidates x 8 continuations: the within-state permutation p of the variance of
  the candidates' means equals scipy's permutation test of the same statistic (Monte Carlo)."""
  rng = np.random.default_rng(5)
  rates = np.array([0.2, 0.3, 0.5, 0.5, 0.6, 0.7])
  state = rng.random((6, 8)) < rates[:, None]
  r = branch_stats.action_relevance(state[None], jax.random.key(3), num_permutations=20000, num_shuffles=0)
  ref = scipy.stats.permutation_test([row.astype(float) for row in state],
                                     lambda *xs: np.var([x.mean() for x in xs]), permutation_type="independent",
                                     n_resamples=20000, alternative="greater", random_state=0).pvalue
  assert 0.005 < ref < 0.5  # a case between the extremes
  assert float(r.p_value[0]) == pytest.approx(ref, abs=0.015)


def test_clustered_wilson_known_answers_and_coverage():
  """The pooled success interval: Wilson at the seeds' effective sample size. One checkpoint gives
  the plain Wilson interval at E - 1; no success at all gives Wilson(0, E), not a point; on two
  correlated checkpoints with a known rate it covers about 95% of draws (a Wald interval on the
  per-seed means would collapse to a point whenever every seed agrees)."""
  from ppguide_jax.analysis.stats import clustered_wilson
  from ppguide_jax.report import wilson_interval
  rng = np.random.default_rng(0)
  one = (rng.uniform(size=300) < 0.3).astype(float)
  np.testing.assert_allclose(clustered_wilson(one), wilson_interval(one.sum() * 299 / 300, 299), atol=1e-12)
  lo, hi = clustered_wilson(np.zeros(32))
  assert lo == 0.0 and hi == pytest.approx(wilson_interval(0, 32)[1]) and hi > 0.09
  lo1, hi1 = clustered_wilson(np.ones(32))
  assert hi1 == 1.0 and lo1 == pytest.approx(wilson_interval(32, 32)[0])
  # Coverage: a seed's latent difficulty sets both checkpoints' chances (correlation about 0.6).
  p_true, hits, draws = 0.3, 0, 2000
  for _ in range(draws):
    u = rng.uniform(size=200) < 0.3
    q = np.where(u, 0.9, (p_true - 0.3 * 0.9) / 0.7)  # easy seeds 0.9, hard ones 0.043: mean 0.3
    y = rng.uniform(size=(2, 200)) < q
    lo, hi = clustered_wilson(y.mean(0))
    hits += lo <= p_true <= hi
  assert 0.93 <= hits / draws <= 0.97, hits / draws


def test_input_checks_smallest_valid_inputs_and_equal_seeds():
  # Two paired episodes and two seeds are enough; one is not.
  r = stats.paired_difference(np.array([False, True]), np.array([True, True]))
  assert r["n"] == 2 and r["diff"] == 0.5 and r["n_better"] == 1 and r["n_worse"] == 0
  with pytest.raises(ValueError, match="at least 2"):
    stats.paired_difference(np.array([True]), np.array([False]))
  assert stats.clustered_wilson(np.array([0.0, 1.0]))[0] >= 0.0
  assert stats.clustered_difference(np.array([[0, 1]], bool), np.array([[1, 1]], bool))["n"] == 2
  with pytest.raises(ValueError, match="at least 2 paired seeds"):
    stats.clustered_difference(np.array([[True]]), np.array([[False]]))
  with pytest.raises(ValueError, match="E >= 2"):
    stats.clustered_wilson(np.array([0.5]))
  with pytest.raises(ValueError, match="pooled outcomes must be two"):
    stats.clustered_difference(np.zeros((1, 3), bool), np.zeros((1, 4), bool))
  with pytest.raises(ValueError, match="paired outcomes must be two"):
    stats.paired_difference(np.zeros(3, bool), np.zeros(4, bool))
  # Every seed with the same mean strictly inside (0, 1): no spread, so n_eff = E.
  np.testing.assert_allclose(stats.clustered_wilson(np.full(10, 0.5)), wilson_interval(5, 10), atol=1e-12)


def test_expected_mde_by_hand_and_against_episodes_for_mde():
  z = scipy.stats.norm.ppf(0.975) + scipy.stats.norm.ppf(0.8)
  assert stats.expected_mde(300) == pytest.approx(z * np.sqrt(1 / 3) / np.sqrt(300), rel=1e-5)
  assert stats.expected_mde(50, discordance=0.2) == pytest.approx(z * np.sqrt(0.2) / np.sqrt(50), rel=1e-5)
  n = stats.episodes_for_mde(0.05, discordance=0.25)
  assert n == int(np.ceil((z * 0.5 / 0.05) ** 2))
  assert stats.expected_mde(n, 0.25) <= 0.05 < stats.expected_mde(n - 1, 0.25)
  for target, discordance in ((0.0, 0.3), (1.0, 0.3), (0.05, 0.0), (0.05, 1.5)):
    with pytest.raises(ValueError, match="need 0 < target < 1"):
      stats.episodes_for_mde(target, discordance)
  assert stats.episodes_for_mde(0.05, discordance=1.0) > 0


def test_action_relevance_excess_variance_and_spread_by_hand():
  """The between-candidate variance above continuation noise, by hand: state 0 has candidate rates
  (1, 0) over R = 2 (pooled 1/2: variance 1/2 against 1/4 * 4/3 / 2 = 1/6, excess 1/3), state 1
  rates (1/2, 1/2) (variance 0, excess -1/6); spread = max - min of the rates. A single candidate
  has no between-candidate variance (NaN)."""
  success = np.array([[[1, 1], [0, 0]], [[1, 0], [0, 1]]], bool)
  r = branch_stats.action_relevance(success, jax.random.key(0), num_permutations=50, num_shuffles=0)
  np.testing.assert_allclose(np.asarray(r.excess_variance), [1 / 3, -1 / 6], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(r.rate), [[1.0, 0.0], [0.5, 0.5]])
  np.testing.assert_allclose(np.asarray(r.spread), [1.0, 0.0])
  assert np.isnan(float(r.null_share)) and np.isnan(float(r.null_share_max))
  one = branch_stats.action_relevance(success[:, :1], jax.random.key(0), num_permutations=50, num_shuffles=0)
  assert np.all(np.isnan(np.asarray(one.excess_variance)))


def test_branch_statistics_at_their_smallest_inputs_and_strict_levels():
  """The smallest valid counts (one permutation, two continuations) run; a share counts p < alpha
  strictly (alpha = 1: states whose every arrangement ties have p = 1 exactly and count in neither
  the share nor the null share, and the global p counts ties); a state without informative pairs is no state of the AUC."""
  key = jax.random.key(0)
  rng = np.random.default_rng(3)
  success = rng.random((4, 3, 2)) < 0.5
  assert np.asarray(branch_stats.action_relevance(success, key, num_permutations=1, num_shuffles=1).p_value).shape == (4,)
  flat = np.ones((3, 4, 2), bool)
  r = branch_stats.action_relevance(flat, key, num_permutations=20, alpha=1.0, num_shuffles=2)
  np.testing.assert_array_equal(np.asarray(r.p_value), 1.0)
  assert float(r.share) == 0.0 and float(r.null_share) == 0.0 and float(r.null_share_max) == 0.0
  assert float(r.global_p) == 1.0  # every permutation ties the observed total: all count (>=)
  h = branch_stats.selection_headroom(success, key, num_bootstrap=10)  # R = 2: one split each way
  assert np.isfinite(float(h.gain))
  mixed = np.concatenate([np.array([[[1, 1], [0, 0], [1, 0]]], bool), np.ones((3, 3, 2), bool)])
  auc = branch_stats.within_state_auc(rng.normal(size=(4, 3)), mixed, key, num_bootstrap=50)
  assert int(auc.num_states) == 1 and int(auc.num_pairs) == 3
  assert np.isfinite(float(auc.lo)) and np.isfinite(float(auc.hi))


def test_branch_statistics_refuse_each_bad_input_alone():
  """Each input check fires on its own condition (one bad property at a time)."""
  key = jax.random.key(0)
  ok = np.ones((2, 3, 2), bool)
  for bad in (np.ones((2, 3), bool), np.ones((0, 3, 2), bool)):
    with pytest.raises(ValueError, match=r"success must be \(S, N, R\)"):
      branch_stats.action_relevance(bad, key)
  for n in (0, 2.0):
    with pytest.raises(ValueError, match="num_permutations must be a positive integer"):
      branch_stats.action_relevance(ok, key, num_permutations=n)
  with pytest.raises(ValueError, match="num_shuffles must be a non-negative integer"):
    branch_stats.action_relevance(ok, key, num_permutations=5, num_shuffles=-1)
  logit_fn = lambda o, a: jnp.zeros((o.shape[0], 3))
  obs, act, labels = np.zeros((4, 2, 3)), np.zeros((4, 5, 2)), np.zeros(4, int)
  for o, a, y in ((obs[:, 0], act, labels), (obs, act[:, 0], labels), (obs, act[:3], labels), (obs, act, labels[:3])):
    with pytest.raises(ValueError, match="must agree"):
      branch_stats.gradient_anatomy(logit_fn, o, a, y)
  assert branch_stats.gradient_anatomy(logit_fn, obs, act, labels)["SR"]["count"] == 4
