import pytest
import numpy as np

from ppguide_jax.analysis import stats
from ppguide_jax.report import mcnemar_exact, mil_diagnostics, wilson_interval


def test_wilson_and_mcnemar_hand_values():
  lo, hi = wilson_interval(5, 10)
  assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
  a = np.array([1, 1, 1, 0, 0, 0, 0, 0], bool)
  b = np.array([1, 0, 0, 0, 0, 0, 0, 0], bool)
  assert abs(mcnemar_exact(a, b) - 0.5) < 1e-12  # 2 discordant, both one way: 2 * 0.25
  assert mcnemar_exact(a, a) == 1.0


def _exact_two_sided(n01, n10):
  """The exact McNemar p in rational arithmetic: 2 P(X <= min) for X ~ Bin(n, 1/2), capped at 1."""
  from fractions import Fraction
  from math import comb
  n, k = n01 + n10, min(n01, n10)
  return float(min(Fraction(1), Fraction(2 * sum(comb(n, i) for i in range(k + 1)), 2 ** n)))


@pytest.mark.parametrize("n01,n10", [(3, 9), (640, 711), (20, 1480), (700, 700), (0, 2000)])
def test_mcnemar_exact_at_large_n(n01, n10):
  """Pools of 4 checkpoints x 1000 seeds have over 1024 discordant pairs (the float form 2.0 ** n
  overflowed there); the p-value must equal the exact rational one at any n."""
  n_same = 4000 - n01 - n10
  a = np.concatenate([np.zeros(n01, bool), np.ones(n10, bool), np.ones(n_same // 2, bool), np.zeros(n_same - n_same // 2, bool)])
  b = np.concatenate([np.ones(n01, bool), np.zeros(n10, bool), np.ones(n_same // 2, bool), np.zeros(n_same - n_same // 2, bool)])
  p = mcnemar_exact(a, b)
  assert p == pytest.approx(_exact_two_sided(n01, n10), rel=1e-9, abs=1e-300)
  assert p == mcnemar_exact(b, a)


def test_mil_diagnostics_locates_attention_and_labels():
  # Bag 0 succeeds (length 4, attention all on call 0), bag 1 fails (length 2, uniform).
  att = np.array([[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
  mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0]], bool)
  success = np.array([True, False])
  labels = np.full((1, 2, 4), 2)
  labels[0, 0, 0] = 0   # SR at call 0
  labels[0, 0, 3] = 0   # SR at the last call
  labels[0, 1, 1] = 1   # FR at the last call of bag 1
  labels[0, 1, 3] = 1   # padding: must be ignored
  d = mil_diagnostics(att, mask, success, labels, (2.0,))
  assert d["attention_call0_successful"] == 1.0 and d["attention_call0_failed"] == 0.5
  assert d["uniform_share_successful"] == 0.25 and d["uniform_share_failed"] == 0.5
  assert d["z2_SR"] == {"count": 2, "share_at_call0": 0.5, "mean_position": 0.5}
  assert d["z2_FR"] == {"count": 1, "share_at_call0": 0.0, "mean_position": 1.0}


def test_paired_difference_and_holm():
  from ppguide_jax.analysis import stats
  base = np.array([1, 0, 1, 0, 1, 0, 1, 0] * 25, bool)
  other = base.copy()
  other[:20] = True  # 10 base failures turned into successes
  r = stats.paired_difference(base, other)
  assert r["n"] == 200 and r["n_better"] == 10 and r["n_worse"] == 0
  assert abs(r["diff"] - 0.05) < 1e-12
  d = other.astype(float) - base.astype(float)
  se = d.std(ddof=1) / np.sqrt(200)
  assert abs(r["ci_low"] - (0.05 - 1.959964 * se)) < 1e-12 and r["ci_low"] > 0
  assert abs(r["mde"] - (1.959964 + 0.841621) * max(d.std(ddof=1), np.sqrt(0.05)) / np.sqrt(200)) < 1e-12
  same = stats.paired_difference(base, base)
  assert same["diff"] == 0 and same["ci_low"] == 0 == same["ci_high"]
  assert same["mde"] > 0  # floored: a run without discordance still states a size
  # Holm: sorted p 0.01, 0.02, 0.04 times 3, 2, 1 -> 0.03, 0.04, 0.04 (monotone), NaN kept.
  adj = stats.holm([0.04, 0.01, float("nan"), 0.02])
  assert np.isnan(adj[2])
  np.testing.assert_allclose([adj[1], adj[3], adj[0]], [0.03, 0.04, 0.04])
  with pytest.raises(ValueError, match="paired"):
    stats.paired_difference(base, other[:10])


def test_replay_summary_counts_diverged_states_by_position_and_bag():
  from ppguide_jax.analysis.branch_summary import replay_summary as _replay_summary
  from ppguide_jax.report import _replay_lines
  err = np.array([0.0, 1e-7, 0.5, 30.0])
  positions = np.array([0.1, 0.1, 0.9, 0.9])
  success = np.zeros((4, 2, 2), bool)
  success[0] = True  # a matched state of a successful bag: branch success 1
  success[2, 0] = True  # a diverged state of a successful bag: 0.5
  bag = np.array([True, False, True, False])
  r = _replay_summary(err, positions, success, bag)
  assert r["states_beyond_tol"] == 2 and r["median"] == pytest.approx(0.25)
  assert r["by_position"]["0.1"] == {"states": 2, "beyond_tol": 0, "median": pytest.approx(5e-8)}
  assert r["by_position"]["0.9"]["beyond_tol"] == 2
  bs = r["branch_success"]
  assert bs["successful bags, replay matched"] == {"states": 1, "success": 1.0}
  assert bs["successful bags, replay diverged"] == {"states": 1, "success": 0.5}
  assert bs["failed bags, replay diverged"] == {"states": 1, "success": 0.0}
  text = "\n".join(_replay_lines(r))
  assert "2 states beyond 0.001" in text and "| successful bags, replay diverged | 1 | 50.0% |" in text
  assert _replay_lines(None) == []  # a work directory from before the summary


def test_selection_headroom_of_a_decisive_and_an_irrelevant_action():
  import jax
  import pytest
  from ppguide_jax.analysis import branch_stats
  from ppguide_jax.analysis.branch_summary import headroom_summary as _headroom_summary
  from ppguide_jax.report import _headroom_lines
  key = jax.random.key(0)
  # Candidate 2 of every state always succeeds, the other three never: a perfect pick adds 1 - 1/4.
  decisive = np.zeros((6, 4, 4), bool)
  decisive[:, 2] = True
  h = branch_stats.selection_headroom(decisive, key)
  assert h.gain == pytest.approx(0.75) and h.lo == pytest.approx(0.75) and h.hi == pytest.approx(0.75)
  assert h.var_noise == 0 and h.var_candidates == pytest.approx(0.1875)
  # The outcome depends on the state and the continuation seed only: nothing to gain, no candidate variance.
  rng = np.random.default_rng(0)
  irrelevant = np.repeat(rng.random((50, 1, 4)) < 0.5, 8, axis=1)
  h = branch_stats.selection_headroom(irrelevant, key)
  assert h.gain == 0 and h.var_candidates == 0
  # Independent coin flips: the oracle's pick does not carry over to the other seeds, so the gain
  # is unbiased around 0 (sd about 0.013 per draw of 400 states; a 95% CI misses 0 in 1 draw of 20).
  gains = [float(branch_stats.selection_headroom(rng.random((400, 8, 4)) < 0.5, jax.random.key(i),
                                                 num_bootstrap=10).gain) for i in range(20)]
  assert abs(np.mean(gains)) < 0.01 and max(abs(g) for g in gains) < 0.06
  coins = rng.random((400, 8, 4)) < 0.5
  h = branch_stats.selection_headroom(coins, key)
  assert h.lo < h.gain < h.hi
  assert h.var_total == pytest.approx(h.var_states + h.var_candidates + h.var_noise)
  # The null of the between-candidate variance, E = s2 / R x (N - 1) / N with s2 = p (1 - p) = 1/4
  # here, derived by hand (not the code's formula in var_noise): 1/4 / 4 x 7/8 = 0.02734. Without
  # the (N - 1) / N factor it would read 0.03125, 14% off.
  many = rng.random((4000, 8, 4)) < 0.5
  h_many = branch_stats.selection_headroom(many, key, num_bootstrap=10)
  assert h_many.var_candidates_null == pytest.approx(0.25 / 4 * 7 / 8, rel=0.01)
  assert h_many.var_candidates == pytest.approx(0.25 / 4 * 7 / 8, rel=0.03)
  # Bounds bracket the perfect re-ranker's gain (0 for coins): split-half about 0, same seeds above
  # it (the expected max of 8 Binomial(4, 1/2) / 4 means minus 1/2 is 0.2549 by enumeration below).
  from math import comb
  cdf = lambda k: sum(comb(4, j) for j in range(k + 1)) / 16
  e_max = sum(k / 4 * (cdf(k) ** 8 - (cdf(k - 1) if k else 0.0) ** 8) for k in range(5))
  assert h_many.gain_same_seeds == pytest.approx(e_max - 0.5, abs=0.005) and abs(h_many.gain) < 0.01
  assert h.gain_same_seeds > h.gain
  assert branch_stats.selection_headroom(decisive, key).gain_same_seeds == pytest.approx(0.75)
  with pytest.raises(ValueError, match="at least 2 continuations"):
    branch_stats.selection_headroom(coins[..., :1], key)
  positions = np.repeat([0.1, 0.5], 3)
  summary = _headroom_summary(decisive, positions, key)
  assert summary["by_position"]["0.1"] == {"states": 3, "gain": pytest.approx(0.75)}
  assert _headroom_summary(decisive[..., :1], positions, key) is None
  text = "\n".join(_headroom_lines(summary))
  assert "adds +75.0 points [95% CI +75.0, +75.0]" in text and "0.1: +75.0, 0.5: +75.0" in text
  assert _headroom_lines(None) == []


def test_episodes_for_mde_gives_80_percent_power_by_simulation():
  """At n = episodes_for_mde(0.1), a true paired difference of 0.1 (a third of the pairs
  discordant) is detected by the paired interval in about 80% of simulated runs."""
  n = stats.episodes_for_mde(0.10)
  assert n == 262  # ((1.96 + 0.84) sqrt(1/3) / 0.1)^2 = 261.6
  rng = np.random.default_rng(0)
  better, worse = (1 / 3 + 0.1) / 2, (1 / 3 - 0.1) / 2
  hits = 0
  for _ in range(2000):
    u = rng.random(n)
    base = np.ones(n, bool)
    other = np.ones(n, bool)
    other[u < worse] = False
    base[(u >= worse) & (u < worse + better)] = False
    hits += stats.paired_difference(base, other)["ci_low"] > 0
  assert 0.76 <= hits / 2000 <= 0.84, hits / 2000
  with pytest.raises(ValueError):
    stats.episodes_for_mde(0.0)


def test_report_size_line_flags_a_smoke_run_and_not_a_powered_one():
  from ppguide_jax import report
  from test_config import preset_config  # tests/ is on sys.path under pytest
  ci = " ".join(report._size_lines(preset_config("square", "ci")))
  assert "smoke check of the pipeline" in ci and "not a finding" in ci
  full = " ".join(report._size_lines(preset_config("square", "full")))
  assert "smoke check" not in full and full.startswith("Size: ")


def _pooled_rows(base, other):
  import ml_collections
  from ppguide_jax import report
  cfg = ml_collections.ConfigDict({"task": "toy", "eval": {"epochs": tuple(range(1, len(base) + 1))}})
  results = {"DP": {"test": base}, "PPGuide": {"test": other}}
  return {(r["epoch"], r["method"]): r for r in report.table_rows(cfg, results)}


def test_pooled_rows_cluster_by_seed():
  """Two checkpoints with the same outcome on every seed carry one checkpoint's information: the
  pooled interval must be as wide as one checkpoint's (not narrower by sqrt(2)); with independent
  checkpoints it is the pooled paired interval; on correlated draws it covers the truth ~95%."""
  rng = np.random.default_rng(7)
  b1, o1 = rng.random(600) < 0.5, rng.random(600) < 0.6
  rows = _pooled_rows(np.stack([b1, b1]), np.stack([o1, o1]))
  one, pooled = rows[("1", "PPGuide")], rows[("all", "PPGuide")]
  assert pooled["diff_vs_dp"] == pytest.approx(one["diff_vs_dp"])
  assert pooled["diff_high"] - pooled["diff_low"] == pytest.approx(one["diff_high"] - one["diff_low"], rel=1e-3)
  assert pooled["ci_high"] - pooled["ci_low"] == pytest.approx(one["ci_high"] - one["ci_low"], rel=0.02)
  b2, o2 = rng.random((2, 600)) < 0.5, rng.random((2, 600)) < 0.6
  ind = _pooled_rows(b2, o2)[("all", "PPGuide")]
  naive = stats.paired_difference(b2.reshape(-1), o2.reshape(-1))
  assert ind["diff_high"] - ind["diff_low"] == pytest.approx(naive["ci_high"] - naive["ci_low"], rel=0.1)
  hits = 0
  for _ in range(300):  # each seed's state sets p for both checkpoints; the method adds +0.05
    p = rng.uniform(0.1, 0.8, 300)
    base = rng.random((2, 300)) < p
    other = rng.random((2, 300)) < p + 0.05
    r = _pooled_rows(base, other)[("all", "PPGuide")]
    hits += r["diff_low"] <= 0.05 <= r["diff_high"]
  assert 0.92 <= hits / 300 <= 0.98, hits / 300


def test_table_of_4_checkpoints_x_1000_with_a_third_discordant_renders():
  """The hetero preset's size: 4 checkpoints x 1000 paired test episodes, about a third of the pairs
  discordant (over 1,300 pooled, where the float McNemar overflowed): every row has a p-value in
  (0, 1] and the exact binomial one where it can be checked."""
  rng = np.random.default_rng(3)
  base = rng.random((4, 1000)) < 0.5
  flip = rng.random((4, 1000)) < 1 / 3
  other = np.where(flip, ~base, base)
  rows = _pooled_rows(base, other)
  assert len(rows) == 2 * 5
  pooled = rows[("all", "PPGuide")]
  assert int(np.sum(base != other)) > 1300
  for r in rows.values():
    if r["method"] == "PPGuide":
      assert 0 < r["p_vs_dp"] <= 1 and 0 < r["p_holm"] <= 1 and np.isfinite(r["diff_low"]) and np.isfinite(r["diff_high"])
  n01, n10 = int(np.sum(~base[0] & other[0])), int(np.sum(base[0] & ~other[0]))
  assert rows[("1", "PPGuide")]["p_vs_dp"] == pytest.approx(_exact_two_sided(n01, n10), rel=1e-9)
  assert pooled["diff_low"] < pooled["diff_vs_dp"] < pooled["diff_high"]


def test_identical_outcomes_are_named_once_per_group():
  from ppguide_jax.report import _identical_lines
  rng = np.random.default_rng(0)
  a, b = rng.random((2, 50)) < 0.5, rng.random((2, 50)) < 0.5
  results = {"DP": {"test": a}, "PPGuide": {"test": b}, "PPGuide-CG": {"test": b.copy()}, "Rerank": {"test": a.copy()}}
  lines = [l for l in _identical_lines(results) if l]
  assert len(lines) == 2
  assert lines[0].startswith("DP, Rerank: the same outcome on every test episode (DP included")
  assert lines[1].startswith("PPGuide, PPGuide-CG: the same outcome") and "DP included" not in lines[1]
  flipped = b.copy()
  flipped[0, 0] = ~flipped[0, 0]
  assert _identical_lines({"PPGuide": {"test": b}, "PPGuide-CG": {"test": flipped}}) == []
