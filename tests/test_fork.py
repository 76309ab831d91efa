"""The fork positive control: the task's stated rates, its mechanics, the random-direction control
and the clustered paired difference on synthetic data with a known answer. The end-to-end check
that a guide which knows the decision steers it runs on the shared sweep of test_pipeline.py.
"""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import envs
from ppguide_jax.analysis import stats
from ppguide_jax.data.demos import generate_demos
from ppguide_jax.envs import fork
from ppguide_jax.guidance.controls import make_random_direction, rms

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _binomial_ok(k, n, p, sigmas=4.0):
  """|k/n - p| within `sigmas` binomial standard errors (a false alarm about 6e-5 per check)."""
  return abs(k / n - p) <= sigmas * np.sqrt(p * (1 - p) / n)


def _routes(env, demos):
  """(N,) +1 / -1 / 0 route of each episode from its last observation."""
  last = np.asarray(demos.obs)[:, -1]
  reached = last[:, 0] >= env.config.fork_x
  return np.where(reached, np.sign(last[:, 1]), 0.0)


def test_expert_takes_each_route_at_its_rate_and_route_b_fails_at_its_rate():
  env = envs.make_env("fork")
  c = env.config
  n = 4000
  demos = generate_demos(env, envs.get_expert("fork"), jax.random.key(3), n, 0.1)
  route, success = _routes(env, demos), np.asarray(demos.success) > 0
  assert np.all(route != 0), "every expert episode passes the fork"
  b = route < 0
  assert _binomial_ok(b.sum(), n, c.expert_route_b_prob), b.mean()
  assert success[~b].mean() == 1.0, "route A always gets through"
  assert _binomial_ok(success[b].sum(), b.sum(), 1.0 - c.block_prob), success[b].mean()
  a_share = (~b & success).sum() / success.sum()
  assert _binomial_ok((~b & success).sum(), success.sum(), fork.route_mix(c)), (a_share, fork.route_mix(c))


def _run(env, key, action_fn, steps):
  state = env.reset(key)
  for _ in range(steps):
    state = env.step(state, action_fn(state))
  return state


def test_route_latches_block_stops_route_b_and_reset_is_deterministic():
  env = envs.make_env("fork", block_prob=1.0)
  c = env.config
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  s0, s1 = reset(jax.random.key(5)), reset(jax.random.key(5))
  assert np.array_equal(s0.obs, s1.obs) and s0.obs.shape == (2,)
  # Route B: down to the fork, then try to come back up: the corridor holds y <= -corridor_min,
  # and the block stops x at block_x; the episode fails.
  s = s0
  for t in range(env.episode_length):
    s = step(s, jnp.array([1.0, -1.0 if t < 6 else 1.0]))
  assert float(s.metrics["route"]) == fork.ROUTE_B
  assert float(s.obs[1]) <= -c.corridor_min + 1e-6
  assert float(s.obs[0]) == pytest.approx(c.block_x) and float(s.metrics["success"]) == 0.0
  assert 0 < int(s.info["fork_step"]) <= 6
  # Route A with the same (certain) block: it is only route B's.
  s = s0
  for _ in range(env.episode_length):
    s = step(s, jnp.array([1.0, 1.0]))
  assert float(s.metrics["route"]) == fork.ROUTE_A and float(s.metrics["success"]) == 1.0
  with pytest.raises(ValueError, match="fork_x < block_x < goal_x"):
    envs.make_env("fork", block_x=2.0)


def _toy_guidance(cond, x_k, k):
  """A deterministic 'guide' whose correction depends on the inputs (B, T, A)."""
  del k
  return jnp.tanh(x_k * 3.0 + cond[:, None, :1]) * (1.0 + jnp.arange(x_k.shape[0]))[:, None, None]


def test_random_direction_has_the_guides_rms_and_not_its_direction():
  b, t, a = 512, 16, 2
  key = jax.random.key(0)
  x = jax.random.normal(jax.random.key(1), (b, t, a))
  cond = jax.random.normal(jax.random.key(2), (b, 4))
  guide = _toy_guidance(cond, x, 3)
  control = make_random_direction(_toy_guidance, key)
  out = control(cond, x, 3)
  assert out.shape == guide.shape
  np.testing.assert_allclose(rms(out), rms(guide), rtol=1e-5)
  # Direction: the cosine with the guide's correction is that of two independent Gaussian vectors
  # of dimension T*A (mean 0, sd 1/sqrt(T*A)); a control that leaked the guide's direction would
  # have a mean cosine near 1.
  flat_g, flat_o = np.asarray(guide).reshape(b, -1), np.asarray(out).reshape(b, -1)
  cos = (flat_g * flat_o).sum(1) / np.linalg.norm(flat_g, axis=1) / np.linalg.norm(flat_o, axis=1)
  assert abs(cos.mean()) < 4 / np.sqrt(b * t * a), cos.mean()
  assert cos.std() == pytest.approx(1 / np.sqrt(t * a), rel=0.2)
  # Same key and inputs: same numbers; another step k or another sample: another direction.
  np.testing.assert_array_equal(control(cond, x, 3), out)
  other_k = np.asarray(control(cond, x, 4)).reshape(b, -1)
  assert np.abs((other_k * flat_o).sum(1) / np.linalg.norm(other_k, axis=1) / np.linalg.norm(flat_o, axis=1)).mean() < 0.5
  # A zero correction stays zero (the schedule's unguided steps keep their size).
  zero = make_random_direction(lambda c_, x_, k_: jnp.zeros_like(x_), key)(cond, x, 3)
  assert np.all(np.asarray(zero) == 0)


def test_clustered_difference_on_synthetic_outcomes():
  rng = np.random.default_rng(0)
  c_, e = 2, 400
  base = rng.random((c_, e)) < 0.5
  # No effect: the same outcomes.
  d = stats.clustered_difference(base, base)
  assert d["diff"] == 0.0 and d["ci_low"] == 0.0 == d["ci_high"]
  # A decisive effect: every episode fails under one, succeeds under the other.
  d = stats.clustered_difference(np.zeros((c_, e), bool), np.ones((c_, e), bool))
  assert d["diff"] == 1.0 and d["se"] == 0.0
  # C = 1 is the ordinary paired difference (its interval's centre and width).
  other = rng.random((1, e)) < 0.6
  one, paired = stats.clustered_difference(base[:1], other), stats.paired_difference(base[0], other[0])
  assert one["diff"] == pytest.approx(paired["diff"])
  # Perfectly correlated checkpoints (the same outcomes twice) carry the information of one: the
  # standard error must not shrink by sqrt(2), as it would if the 2E pairs were independent.
  twice = stats.clustered_difference(np.repeat(base[:1], 2, 0), np.repeat(other, 2, 0))
  assert twice["se"] == pytest.approx(one["se"])
  # Coverage under coin flips with checkpoints that share the seed's effect (correlation about
  # 0.5): the 95% interval of a true difference of +0.1 covers it in about 95% of 400 draws.
  hits = 0
  for _ in range(400):
    seed_effect = rng.random(e)
    p_base = 0.3 + 0.4 * seed_effect
    b = rng.random((c_, e)) < p_base
    o = rng.random((c_, e)) < p_base + 0.1
    r = stats.clustered_difference(b, o)
    hits += r["ci_low"] <= 0.1 <= r["ci_high"]
  assert 0.92 <= hits / 400 <= 0.98, hits / 400


def test_control_table_averages_the_shift_over_executed_calls_only():
  """experiments.control's rows on synthetic cells: the every-call shift is the mean over the calls
  that ran (huge values on the masked calls would show), NaN for a cell saved without it, and the
  table gets its column only when some cell has it."""
  from experiments import control
  c_, e, l, tp, a = 2, 6, 5, 4, 2
  ok = np.ones((c_, e), bool)
  valid = np.zeros((c_, e, l), bool)
  valid[..., :3] = True  # 3 of 5 calls ran
  shift = np.where(valid, 0.2, 1e6).astype(np.float32)
  shift[0, 0, 0] = 0.8  # one call moved more: mean (0.8 + 35 x 0.2) / 36
  first = np.zeros((c_, e, tp, a), np.float32)
  results = {"DP": {"success": ok, "route": None, "first_chunk": first, "call_shift": np.zeros_like(shift),
                    "call_valid": valid},
             "PPGuide w_fr=1": {"success": ok, "route": None, "first_chunk": first + 0.5, "call_shift": shift,
                                "call_valid": valid},
             "PPGuide-random w_fr=1": {"success": ok, "route": None, "first_chunk": first}}
  cells = [control.Cell("DP", "DP"), control.Cell("PPGuide w_fr=1", "PPGuide", w_fr=1.0),
           control.Cell("PPGuide-random w_fr=1", "PPGuide-random", w_fr=1.0)]
  rows = {r["cell"]: r for r in control.summarise(cells, results)}
  assert rows["DP"]["call_shift"] == 0.0
  assert rows["PPGuide w_fr=1"]["call_shift"] == pytest.approx((0.8 + 35 * 0.2) / 36, rel=1e-6)
  assert rows["PPGuide w_fr=1"]["measured_shift"] == pytest.approx(0.5)
  assert np.isnan(rows["PPGuide-random w_fr=1"]["call_shift"])
  text = control.markdown(list(rows.values()), c_, e, "toy")
  assert "| shift | shift, every call |" in text and "| 0.500 | 0.217 |" in text and "| 0.000 | nan |" in text
  del results["DP"]["call_shift"], results["PPGuide w_fr=1"]["call_shift"]
  plain = control.markdown(control.summarise(cells, results), c_, e, "toy")
  assert "every call" not in plain


def test_ground_truth_labels_mark_the_choice_of_each_route():
  """SR on route A's fork calls, FR on failed route B's fork calls, IR elsewhere (successful route B
  bags, calls after the fork, bags that never reached it), padding ignored."""
  from ppguide_jax.mil.relabel import FR, IGNORE, IR, SR
  route = np.array([fork.ROUTE_A, fork.ROUTE_B, fork.ROUTE_B, 0.0])
  success = np.array([True, False, True, False])
  mask = np.array([[1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 0, 0]], bool)
  fork_call = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]], bool)
  labels = fork.decision_instance_labels(route, fork_call, success, mask)
  np.testing.assert_array_equal(labels, [[SR, IR, IR, IGNORE], [FR, FR, IR, IR], [IR, IR, IR, IR],
                                         [IR, IR, IGNORE, IGNORE]])
