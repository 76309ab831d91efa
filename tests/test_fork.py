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
from ppguide_jax.evaluate.grid import Cell
from ppguide_jax.evaluate.shift import match_scale, pooled_shift
from ppguide_jax.guidance.controls import make_call_random_direction, make_random_direction, rms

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


def _cosines(a, b):
  a, b = np.asarray(a).reshape(a.shape[0], -1), np.asarray(b).reshape(b.shape[0], -1)
  return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def test_call_random_direction_holds_its_direction_over_a_calls_steps():
  b, t, a = 256, 16, 2
  key = jax.random.key(0)
  cond = jax.random.normal(jax.random.key(2), (b, 4))
  x3, x7 = (jax.random.normal(jax.random.key(i), (b, t, a)) for i in (1, 5))
  control = make_call_random_direction(_toy_guidance, key)
  out3, out7 = control(cond, x3, 3), control(cond, x7, 7)
  # Each step has the guide's per-sample RMS of that step.
  np.testing.assert_allclose(rms(out3), rms(_toy_guidance(cond, x3, 3)), rtol=1e-5)
  np.testing.assert_allclose(rms(out7), rms(_toy_guidance(cond, x7, 7)), rtol=1e-5)
  # The same condition (one call) at another step and another x_k: the same direction exactly.
  np.testing.assert_allclose(_cosines(out3, out7), 1.0, atol=1e-5)
  # Another call (another condition): an independent direction; the per-step control instead
  # changes direction between the two steps of one call.
  other = control(jax.random.normal(jax.random.key(9), (b, 4)), x3, 3)
  assert abs(_cosines(out3, other).mean()) < 4 / np.sqrt(b * t * a)
  fresh = make_random_direction(_toy_guidance, key)
  assert abs(_cosines(fresh(cond, x3, 3), fresh(cond, x7, 7)).mean()) < 4 / np.sqrt(b * t * a)
  # Not the guide's direction.
  assert abs(_cosines(out3, _toy_guidance(cond, x3, 3)).mean()) < 4 / np.sqrt(b * t * a)


def test_held_direction_moves_a_chunk_further_than_fresh_ones_at_the_same_step_size():
  """Summed over S steps of equal size, a held direction adds up to S times the step, fresh ones
  to about sqrt(S) times: the reason a per-step control can move the chunk less than its guide."""
  b, t, a, steps = 512, 16, 2, 16
  cond = jax.random.normal(jax.random.key(2), (b, 4))
  unit = lambda c_, x_, k_: jnp.ones_like(x_)
  total = {}
  for name, make in (("held", make_call_random_direction), ("fresh", make_random_direction)):
    control = make(unit, jax.random.key(0))
    x0 = jax.random.normal(jax.random.key(3), (b, t, a))  # distinct samples (the fresh keys hash x_k)
    x = x0
    for k in range(steps):
      x = x + control(cond, x, k)
    total[name] = float(np.sqrt(np.mean(np.square(np.asarray(x - x0)))))
  assert total["held"] == pytest.approx(steps, rel=1e-4)
  assert total["fresh"] == pytest.approx(np.sqrt(steps), rel=0.1)


def test_match_scale_finds_the_strength_of_a_known_shift():
  # Proportional: one rescale is exact.
  scale, got, rounds = match_scale(lambda c: 0.05 * c, 0.2)
  assert scale == pytest.approx(4.0) and got == pytest.approx(0.2) and rounds == 1
  # Sub-linear (a saturating shift): converges to the known root c = (0.2 / 0.05) ** (1 / 0.6).
  scale, got, _ = match_scale(lambda c: 0.05 * c ** 0.6, 0.2, rtol=1e-4, max_rounds=50)
  assert scale == pytest.approx(4.0 ** (1 / 0.6), rel=1e-3) and got == pytest.approx(0.2, rel=1e-4)
  # Already matched: no rescale.
  assert match_scale(lambda c: 0.2 * c, 0.2) == (1.0, 0.2, 0)
  # A shift that cannot reach the target stops after max_rounds, off the target (the caller checks).
  scale, got, rounds = match_scale(lambda c: min(0.1, 0.05 * c), 0.2, max_rounds=5)
  assert rounds == 5 and got == pytest.approx(0.1)
  with pytest.raises(ValueError, match="must be > 0"):
    match_scale(lambda c: c, 0.0)
  with pytest.raises(ValueError, match="nothing to rescale"):
    match_scale(lambda c: 0.0, 0.2)


def test_a_held_control_needs_its_source():
  from ppguide_jax.evaluate.methods import Method
  with pytest.raises(ValueError, match="needs cell_of"):
    Method("X-random-call", True, "alternating", False, direction="random_call")


def test_pooled_shift_and_scaled_cells():
  assert pooled_shift(np.array([[3.0, 4.0]])) == pytest.approx(np.sqrt(12.5))
  weights = Cell(z_index=1, z=1.5, w_sr=0.03, w_fr=1.0, shift=0.0).scaled(2.0)
  assert (weights.w_sr, weights.w_fr, weights.shift, weights.z_index) == (0.06, 2.0, 0.0, 1)
  shift = Cell(z_index=0, z=float("nan"), w_sr=0.1, w_fr=1.0, shift=0.3).scaled(0.5)
  assert (shift.w_sr, shift.w_fr, shift.shift) == (0.1, 1.0, 0.15)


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


@pytest.mark.slow  # ~25 s; the shared fork sweep checks the matched shift end to end (test_pipeline)
def test_first_call_shift_is_zero_unguided_and_the_chunk_difference_guided():
  """``evaluate.shift.make_first_call_shift`` on the fork with a random tiny policy: zero where no
  step is guided; with a constant correction on every step, the RMS difference of the first call's
  chunk from the unguided one, computed here independently from the same reset and key."""
  from helpers.random_policy import random_policy, tiny_config

  from ppguide_jax.evaluate.shift import make_first_call_shift
  from ppguide_jax.rollout.episode import initial_carry, num_calls

  env = envs.make_env("fork")
  policy, (params,) = random_policy(tiny_config(env.observation_size, env.action_size))
  stack = jax.tree.map(lambda x: jnp.asarray(x)[None], params)
  push = lambda cond, x_k, k: 0.3 * jnp.ones_like(x_k)
  args = {"stochastic_steps": 1, "guidance_builder": lambda item: push}
  fn = make_first_call_shift(env, policy, args)
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(4), 6)))
  s = policy.config.num_sampling_steps
  scalars = (jnp.int32(0), jnp.float32(0.0), jnp.float32(1.0), jnp.float32(0.0), jnp.bool_(False))
  off = fn(stack, None, jnp.asarray(keys), *scalars, jnp.zeros((s,), bool))
  np.testing.assert_array_equal(off, 0.0)
  on = np.asarray(fn(stack, None, jnp.asarray(keys), *scalars, jnp.ones((s,), bool)))
  assert on.shape == (1, 6) and np.all(on > 0)
  c = policy.config

  @jax.jit
  def by_hand(key_data):
    key_reset, key_policy = jax.random.split(jax.random.wrap_key_data(key_data))
    carry = initial_carry(env, key_reset, obs_horizon=c.obs_horizon, horizon=env.episode_length)
    cond = policy.cond_from_obs(params, carry.history[None])
    key_call = jax.random.split(key_policy, num_calls(env.episode_length, c.action_horizon))[0]
    guided = policy.sample_chunk(params, cond, key_call, guidance=push, guide_mask=jnp.ones((s,), bool))
    return jnp.sqrt(jnp.mean(jnp.square(guided - policy.sample_chunk(params, cond, key_call))))

  assert on[0, 2] == pytest.approx(float(by_hand(jnp.asarray(keys[2]))), rel=1e-5)


def test_videos_of_a_truth_or_branch_guided_method_read_those_guides_stages():
  """The videos stage re-runs the evaluated methods' episodes: with a PPGuide-truth or PPGuide-branch
  method it reads the truth / branch_labels stage (their guides), as the evaluation does."""
  from ppguide_jax import config as config_lib
  from ppguide_jax.pipeline.stages import STAGE_BY_NAME
  cfg = config_lib.base_config("fork", "ci")
  reads = STAGE_BY_NAME["videos"].reads
  assert "truth" not in reads(cfg) and "branch_labels" not in reads(cfg)
  cfg.eval.methods = ("DP", "PPGuide-truth", "PPGuide-branch")
  assert {"truth", "branch_labels", "evaluation"} <= set(reads(cfg))
