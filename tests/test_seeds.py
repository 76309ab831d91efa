"""Comparisons over master seeds (analysis.seeds) on synthetic outcome files with known answers."""
import numpy as np
import pytest

from ppguide_jax.analysis import seeds, stats


def _write(tmp_path, name, arrays):
  d = tmp_path / name
  d.mkdir()
  for m, test in arrays.items():
    np.savez(d / f"{m}.npz", test=test)
  return str(d)


def test_pooled_difference_concatenates_each_runs_seeds_as_clusters(tmp_path):
  rng = np.random.default_rng(0)
  runs, a, b = [], [], []
  for i in range(3):
    base = rng.random((2, 50)) < 0.5
    other = base | (rng.random((2, 50)) < 0.3)  # a real gain
    runs.append(seeds.load_tests(_write(tmp_path, f"s{i}", {"DP": base, "G": other}), ["DP", "G", "missing"]))
    a.append(base), b.append(other)
  c = seeds.compare(runs, "G", "DP")
  want = stats.clustered_difference(np.concatenate(a, 1), np.concatenate(b, 1))
  assert c["runs"] == 3 and c["pooled"] == pytest.approx(want)
  assert c["pooled"]["n"] == 150  # 3 runs x 50 seeds, not 3 x 2 x 50 episodes
  assert all(d["diff"] > 0 for d in c["per_seed"]) and c["pooled"]["ci_low"] > 0
  # No effect: identical outcomes give zero with a zero-width interval.
  same = seeds.compare([{"DP": r["DP"], "G": r["DP"]} for r in runs], "G", "DP")
  assert same["pooled"]["diff"] == 0.0 and same["pooled"]["ci_low"] == 0.0
  # A run without the method is left out of the pool and shown as missing.
  partial = seeds.compare(runs[:2] + [{"DP": runs[2]["DP"]}], "G", "DP")
  assert partial["runs"] == 2 and partial["per_seed"][2] is None
  lines = seeds.markdown(runs, [("G", "DP")], [0, 1, 2])
  assert lines[2].startswith("| G - DP | +") and len(lines) == 3


def test_coin_flip_methods_cover_zero_about_95_percent_of_the_time():
  """Two independent coin-flip methods on the same seeds (no effect): the pooled 95% interval
  contains 0 in about 95% of 400 synthetic experiments."""
  rng = np.random.default_rng(1)
  covered = 0
  for _ in range(400):
    runs = [{"DP": {"test": rng.random((2, 64)) < 0.5}, "G": {"test": rng.random((2, 64)) < 0.5}} for _ in range(3)]
    p = seeds.compare(runs, "G", "DP")["pooled"]
    covered += p["ci_low"] <= 0 <= p["ci_high"]
  assert 0.92 <= covered / 400 <= 0.98, covered


def test_route_share_is_compared_like_success_and_only_where_stored(tmp_path):
  """The route-A outcome (test_route > 0): a guide that moves the route shows a positive pooled
  difference of the share while its success may not move; runs without a stored route have none."""
  rng = np.random.default_rng(3)
  runs = []
  for i in range(3):
    d = tmp_path / f"r{i}"
    d.mkdir()
    route_dp = np.where(rng.random((2, 80)) < 0.4, 1.0, -1.0)
    route_g = np.where(rng.random((2, 80)) < 0.3, 1.0, route_dp)  # more episodes take route A
    success = rng.random((2, 80)) < 0.5
    np.savez(d / "DP.npz", test=success, test_route=route_dp)
    np.savez(d / "G.npz", test=success, test_route=route_g)
    runs.append(seeds.load_tests(str(d), ["DP", "G"]))
  route = seeds.compare(runs, "G", "DP", "route_a")
  want = stats.clustered_difference(np.concatenate([r["DP"]["test_route"] > 0 for r in runs], 1),
                                    np.concatenate([r["G"]["test_route"] > 0 for r in runs], 1))
  assert route["pooled"] == pytest.approx(want) and route["pooled"]["ci_low"] > 0
  assert seeds.compare(runs, "G", "DP")["pooled"]["diff"] == 0.0  # same success arrays
  assert seeds.has_outcome(runs, "route_a")
  plain = [{m: {"test": a["test"]} for m, a in r.items()} for r in runs]
  assert not seeds.has_outcome(plain, "route_a") and seeds.compare(plain, "G", "DP", "route_a")["runs"] == 0
  lines = seeds.route_lines(runs, ["DP", "G", "absent"])
  assert len(lines) == 4 and lines[2].startswith("| DP | ")  # one row per method with routes
  dp_a = np.concatenate([r["DP"]["test_route"].ravel() > 0 for r in runs])
  assert f"| {100 * dp_a.mean():.1f}% |" in lines[2] and lines[2].endswith("| 0.0% |")
  with pytest.raises(ValueError, match="outcome must be one of"):
    seeds.outcome(runs[0]["DP"], "length")
