"""Lane refill: every episode's outcome equals the fixed-batch evaluation's, bitwise.

What holds on CPU (jaxlib 0.10.2, measured while writing this), and why the comparisons below
are set up as they are:

1. Batch size. XLA:CPU sends float32 dots to YNNPACK (``ynn_fusion``) for M >= 2 rows and to a
   matrix-vector path for M = 1, and a row's result depends on M (the batch the dot runs at),
   though not on its position among the rows nor on the other rows' values: ``x @ W`` with W
   (24, 16) gives row 0 differently at M = 1 and M >= 2, with W (16, 32) differently at M <= 32
   and M >= 64. So a chunk sampled at batch 10 differs from the same chunk at batch 3 by ~1e-6.
   (With YNNPACK fusions off, ``xla_cpu_experimental_ynn_fusion_type=""``, Eigen is used and
   depends on M and on the row's position for the 1x1 residual convolution over act_dim = 2
   input channels.) Hence the fixed-batch evaluator runs in chunks of ``num_lanes`` items
   (``run_items(..., chunk=num_lanes)``, the sweep's own chunking) against ``num_lanes`` lanes:
   every policy call is then a batch of ``num_lanes`` in both.
2. The surrounding program. At equal batch and equal inputs, MJX's step compiled inside the
   refill loop and inside make_episode's scan differs in the last bits after one step (first in
   the constraint solve: qfrc_constraint and qacc of the fingers and the nut). The cause is
   XLA:CPU's fusion emitters (``xla_cpu_use_fusion_emitters``, on by default): the same
   fused computation gets different code in the two programs. With them off, the physics is
   bitwise the same (checked: YNNPACK off, FMA off via ``xla_cpu_max_isa=AVX`` and
   ``xla_cpu_enable_platform_dependent_math=false`` each left the difference in place).
   The square test therefore compiles both programs with the fusion emitters off; the toy env
   (no physics) needs nothing.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper

from ppguide_jax import config as config_lib
from ppguide_jax.rollout import lanes
from ppguide_jax import make_env
from ppguide_jax.pipeline import adapters, batches
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyParams, fit_normalizer
from ppguide_jax.diffusion.sampler import make_guide_mask
from ppguide_jax.rollout import make_episode, rollout

from helpers.toy_env import H, Toy
from helpers.random_policy import net_init, tiny_config


def paper_guidance_builder(cfg, policy):
  """The sweep's guidance builder (``adapters.method_policy_args``) over the paper's four item
  arguments (guide_params, z_idx, w_sr, w_fr): raw weights, repulsion -log P(FR)."""
  full = adapters.method_policy_args(cfg, policy, 1)["guidance_builder"]
  return lambda a: full((a[0], a[1], a[2], a[3], jnp.float32(0.0), jnp.asarray(False), None))


def tiny_policy(obs_dim, act_dim, **kw):
  return DiffusionPolicy(tiny_config(obs_dim, act_dim, pred_horizon=4, action_horizon=2, **kw))


def stacked_params(policy, normalizer, n):
  init = net_init(policy)
  return jax.tree.map(lambda *x: jnp.stack(x), *[PolicyParams(net=init(jax.random.key(i)), normalizer=normalizer)
                                                 for i in range(n)])


def random_guides(cfg, policy, n_z):
  c = policy.config
  model = adapters.guide_config(cfg).model()
  init = lambda k: model.init(k, jnp.zeros((1, c.obs_horizon, c.obs_dim)), jnp.zeros((1, c.pred_horizon, c.act_dim)),
                              jnp.zeros((1,), jnp.int32))
  return jax.vmap(init)(jax.random.split(jax.random.key(99), n_z))


def guided_items(n, seed):
  """n evaluator items: raw episode keys (n, 2) and random z index, w_sr, w_fr (n,)."""
  rng = np.random.default_rng(seed)
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(5), n)))
  z_idx = rng.integers(0, 2, n).astype(np.int32)
  w_sr = rng.uniform(0, 0.5, n).astype(np.float32)
  w_fr = rng.uniform(0, 0.5, n).astype(np.float32)
  return keys, z_idx, w_sr, w_fr


def in_chunks(fn, arrays, n, k):
  """fn over items in chunks of k (the last padded with copies of the first item, as
  batches.run_items pads), results concatenated along the item axis ``axis`` = 1."""
  idx = np.concatenate([np.arange(n), np.zeros((-n) % k, int)])
  outs = [jax.device_get(fn(*(a[idx[s:s + k]] for a in arrays))) for s in range(0, idx.size, k)]
  return jax.tree.map(lambda *x: np.concatenate(x, axis=1)[:, :n], *outs)


@pytest.fixture(scope="module")
def toy():
  env = Toy()
  policy = tiny_policy(3, 2)
  norm = fit_normalizer(np.array([[0.0, -3, 0], [H, 3, H + 6]]), np.array([[-1.0, -1], [1.0, 1]]))
  return env, policy, stacked_params(policy, norm, 2)


def test_refill_evaluator_equals_fixed_batch_evaluator(toy):
  """The sweep's evaluator (adapters.make_evaluator through run_items in chunks of K) and the
  refill evaluator with K lanes: the same success per (checkpoint, item), bitwise, and the same
  success step as make_episode's; 10 guided items of different lengths on 4 lanes."""
  env, policy, params = toy
  cfg = config_lib.base_config("square", "ci")
  n, k = 10, 4
  guides = random_guides(cfg, policy, 2)
  keys, z_idx, w_sr, w_fr = guided_items(n, seed=0)
  mask = jnp.asarray(make_guide_mask("alternating", policy.config.num_train_steps))
  fixed = adapters.make_evaluator(cfg, env, policy, 1)
  ref = batches.run_items(fixed, params, guides, mask, keys, z_idx, w_sr, w_fr, k, "fixed")
  refill = lanes.make_refill_evaluator(env, policy, horizon=H, num_lanes=k,
                                       guidance_builder=paper_guidance_builder(cfg, policy), return_result=True)
  res = jax.device_get(refill(params, guides, keys, z_idx, w_sr, w_fr, mask))
  assert res.success.shape == (2, n) and res.success_step.shape == (2, n)
  np.testing.assert_array_equal(res.success, ref)
  # success_step, against make_episode in the evaluator's structure and the same chunks of k.
  ep = make_episode(env, policy, horizon=H, guidance_builder=paper_guidance_builder(cfg, policy))
  one = lambda p, kd, z, a, b: ep(p, jax.random.wrap_key_data(kd), mask, (guides, z, a, b)).success_step
  steps = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0)), in_axes=(0, None, None, None, None)))
  np.testing.assert_array_equal(res.success_step,
                                in_chunks(lambda *a: steps(params, *a), (keys, z_idx, w_sr, w_fr), n, k))
  # The episodes did end at different calls and were refilled: some lane ran several, later.
  assert len(set(res.calls.ravel().tolist())) > 2 and res.success.any() and not res.success.all()
  assert (res.start > 0).any() and (res.calls > 0).all()
  budget = lanes.step_budget(n, k, math.ceil(H / 2))
  assert (res.steps <= budget).all() and (res.steps < budget).any()
  # Outcome per episode: its calls fit between its start and the loop's end.
  assert (res.start + res.calls <= res.steps[:, :1]).all()


def test_outcome_evaluator_keeps_the_success_evaluators_numbers(toy):
  """make_evaluator(outcomes=True), the program experiments.control runs: the same success per
  (checkpoint, item) as the success-only evaluator, bitwise, through run_items in batches; its
  first chunk is the episode's first sampled chunk (make_episode's bags), and with measure_shift
  the unguided items' every-call shift is 0 and the guided ones' is not."""
  env, policy, params = toy
  cfg = config_lib.base_config("square", "ci")
  n, k = 6, 4
  guides = random_guides(cfg, policy, 2)
  keys, z_idx, w_sr, w_fr = guided_items(n, seed=1)
  w_sr[::2], w_fr[::2] = 0.0, 0.0  # every other item unguided
  mask = jnp.asarray(make_guide_mask("alternating", policy.config.num_train_steps))
  want = batches.run_items(adapters.make_evaluator(cfg, env, policy, 1), params, guides, mask, keys, z_idx, w_sr,
                           w_fr, k, "success")
  fn = adapters.make_evaluator(cfg, env, policy, 1, outcomes=True, measure_shift=True)
  got = batches.run_items(fn, params, guides, mask, keys, z_idx, w_sr, w_fr, k, "outcomes")
  np.testing.assert_array_equal(got["success"], want)
  assert got["first_chunk"].shape == (2, n, policy.config.pred_horizon, 2) and "route" not in got
  ep = make_episode(env, policy, horizon=H, guidance_builder=paper_guidance_builder(cfg, policy))
  one = lambda p, kd, z, a, b: ep(p, jax.random.wrap_key_data(kd), mask, (guides, z, a, b)).bags.act_chunks[0]
  first = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0)), in_axes=(0, None, None, None, None)))
  # Another program (this vmap nest, without the shift pass): equal up to float32 rounding (4e-5 seen).
  np.testing.assert_allclose(got["first_chunk"], in_chunks(lambda *a: first(params, *a), (keys, z_idx, w_sr, w_fr),
                                                           n, k), atol=2e-4)
  shift = np.where(got["call_valid"], got["call_shift"], 0.0).max(axis=-1)  # (C, n)
  guided = np.asarray(w_fr) > 0
  assert (shift[:, ~guided] == 0).all() and (shift[:, guided] > 0).all()
  with pytest.raises(ValueError, match="measure_shift needs outcomes"):
    adapters.make_evaluator(cfg, env, policy, 1, measure_shift=True)


@pytest.mark.slow  # ~22 s; the evaluator's equality below covers the sweep's use
def test_refill_rollout_bags_equal_rollout_under_mask(toy):
  """refill_rollout (3 lanes, 7 episodes, stochastic sampling M = 2) against rollout() in chunks of
  3 episodes: bags equal where the mask is True, the mask itself equal, and the padding zero."""
  env, policy, params = toy
  e, k = 7, 3
  key = jax.random.key(3)
  res = jax.jit(lambda p: lanes.refill_rollout(env, policy, p, key, e, num_lanes=k, stochastic_steps=2,
                                               stacked_params=True))(params)
  ep = make_episode(env, policy, horizon=H, stochastic_steps=2)
  mask_s = jnp.zeros((policy.config.num_sampling_steps,), bool)
  fixed = jax.jit(jax.vmap(jax.vmap(ep, in_axes=(None, 0, None, None)), in_axes=(0, None, None, None)))
  ref = in_chunks(lambda kk: fixed(params, kk, mask_s, None), (jax.random.split(key, e),), e, k)
  np.testing.assert_array_equal(res.success_step, ref.success_step)
  np.testing.assert_array_equal(res.bags.mask, ref.bags.mask)
  m = np.asarray(ref.bags.mask)[..., None, None]
  np.testing.assert_array_equal(res.bags.act_chunks, np.where(m, ref.bags.act_chunks, 0))
  np.testing.assert_array_equal(res.bags.obs_chunks, np.where(m, ref.bags.obs_chunks, 0))
  np.testing.assert_array_equal(res.bags.success, ref.success)
  # Checkpoints are independent: each has its own schedule of lanes.
  assert res.steps.shape == (2,)


class EefMoved(Wrapper):
  """square, succeeding once the gripper is DIST from where it started: random actions reach it
  at different steps (or not), so the physics decides when each episode ends."""
  DIST = 0.02

  def reset(self, rng):
    state = self.env.reset(rng)
    info = dict(state.info, eef0=state.info["features"]["eef_pos"])
    return state.replace(info=info, metrics=dict(state.metrics, success=jnp.zeros(())))

  def step(self, state, action):
    state = self.env.step(state, action)
    moved = jnp.linalg.norm(state.info["features"]["eef_pos"] - state.info["eef0"]) > self.DIST
    return state.replace(metrics=dict(state.metrics, success=jnp.maximum(state.metrics["success"], moved)))


NO_FUSION_EMITTERS = {"xla_cpu_use_fusion_emitters": False}  # see the module docstring, 2.


@pytest.mark.slow  # ~2.5 min of MJX compiles on 2 cores; the toy-env tests cover identity in the default run
def test_refill_on_square_equals_fixed_batch():
  """MJX square with a random tiny policy: 6 episodes on 4 lanes vs make_episode in chunks of 4."""
  horizon = 12
  env = EefMoved(make_env("square", episode_length=horizon))
  policy = tiny_policy(env.observation_size, env.action_size)
  c = policy.config
  ones, zeros = jnp.ones, jnp.zeros
  params = PolicyParams(net=net_init(policy)(jax.random.key(0)),
                        normalizer=Normalizer(ones(c.obs_dim), zeros(c.obs_dim), ones(c.act_dim), zeros(c.act_dim)))
  e, k = 6, 4
  key = jax.random.key(11)
  opts = NO_FUSION_EMITTERS if jax.default_backend() == "cpu" else {}
  res = jax.device_get(jax.jit(lambda p: lanes.refill_rollout(env, policy, p, key, e, num_lanes=k, horizon=horizon),
                               compiler_options=opts)(params))
  ep = jax.jit(jax.vmap(make_episode(env, policy, horizon=horizon), in_axes=(None, 0, None, None)),
               compiler_options=opts)
  mask_s = jnp.zeros((c.num_sampling_steps,), bool)
  ref = in_chunks(lambda kk: jax.tree.map(lambda x: x[None], ep(params, kk, mask_s, None)),
                  (jax.random.split(key, e),), e, k)
  ref = jax.tree.map(lambda x: x[0], ref)
  np.testing.assert_array_equal(res.success_step, ref.success_step)
  m = np.asarray(ref.bags.mask)[..., None, None]
  np.testing.assert_array_equal(res.bags.act_chunks, np.where(m, ref.bags.act_chunks, 0))
  np.testing.assert_array_equal(res.bags.obs_chunks, np.where(m, ref.bags.obs_chunks, 0))
  assert len(set(res.calls.tolist())) > 1, res.calls  # episodes of different lengths
  assert (res.start > 0).any()  # and some ran in a refilled lane


def test_step_budget_bounds_greedy_refill():
  """Episodes handed out in order to the first free lane finish within ceil(E / K) * L steps."""
  rng = np.random.default_rng(0)
  for _ in range(200):
    e, k, l = int(rng.integers(1, 40)), int(rng.integers(1, 9)), int(rng.integers(1, 8))
    lengths = rng.integers(1, l + 1, e)
    free = np.zeros(k, int)
    for length in lengths:
      j = int(np.argmin(free))  # the earliest free lane (ties: any; the bound holds for all)
      free[j] += length
    assert free.max() <= lanes.step_budget(e, k, l)


@pytest.mark.slow  # edge cases of the lane count: 14-19 s each on 2 cores
def test_more_lanes_than_episodes_and_one_lane(toy):
  env, policy, params = toy
  one = jax.tree.map(lambda x: x[0], params)
  key = jax.random.key(4)
  a = jax.jit(lambda p: lanes.refill_rollout(env, policy, p, key, 3, num_lanes=8, record_bags=False))(one)
  b = jax.jit(lambda p: lanes.refill_rollout(env, policy, p, key, 3, num_lanes=1, record_bags=False))(one)
  assert a.success.shape == (3,) and a.bags is None
  assert (a.lane == np.arange(3)).all() and (a.start == 0).all()  # lanes capped at E: one episode each
  assert (b.lane == 0).all() and int(b.steps) == int(b.calls.sum())  # one lane runs them back to back
  assert (b.calls > 0).all()
  ref = jax.jit(lambda p: rollout(env, policy, p, key, 3))(one)  # batch 3, as the capped lanes
  np.testing.assert_array_equal(a.success_step, ref.success_step)
  with pytest.raises(ValueError, match="num_lanes"):
    lanes.make_refill_evaluator(env, policy, horizon=H, num_lanes=3, num_groups=2)


@pytest.mark.slow  # lane pools per device: 14-19 s each on 2 cores
def test_lane_groups(toy):
  """num_groups = 2: two independent pools of 2 lanes over 5 items each; every item completes."""
  env, policy, params = toy
  cfg = config_lib.base_config("square", "ci")
  n = 10
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(5), n)))
  zeros = np.zeros((n,), np.float32)
  mask = jnp.zeros((policy.config.num_sampling_steps,), bool)
  fn = lanes.make_refill_evaluator(env, policy, horizon=H, num_lanes=4, num_groups=2,
                                   guidance_builder=paper_guidance_builder(cfg, policy), return_result=True)
  res = jax.device_get(fn(params, random_guides(cfg, policy, 2), keys, np.zeros((n,), np.int32), zeros, zeros, mask))
  assert res.success.shape == (2, n) and res.steps.shape == (2, 2)
  assert (res.calls > 0).all() and set(res.lane.ravel().tolist()) <= {0, 1}
  # Group g runs items 5g..5g+4: its first two items start at step 0 in lanes 0 and 1.
  np.testing.assert_array_equal(res.start[:, [0, 1, 5, 6]], 0)


@pytest.mark.parametrize("family", ["gradient", pytest.param("rerank", marks=pytest.mark.slow)])
def test_sweep_evaluator_with_lanes_equals_fixed(toy, family):
  """adapters.make_evaluator(num_lanes=K) through run_items, as the sweep calls it (calls of 8
  items, the last one mostly padding, on K = 4 lanes; shift and alternative repulsion per item),
  against the fixed-batch evaluator in chunks of K: the same success per (checkpoint, item)."""
  env, policy, params = toy
  cfg = config_lib.base_config("square", "ci")
  n, k = 10, 4
  guides = random_guides(cfg, policy, 2)
  keys, z_idx, w_sr, w_fr = guided_items(n, seed=1)
  extra = (np.where(np.arange(n) % 2, 0.1, 0.0).astype(np.float32), np.arange(n) % 3 == 0)
  mask = jnp.asarray(make_guide_mask("alternating", policy.config.num_train_steps))
  kw = dict(family=family, num_candidates=2 if family == "rerank" else 1)
  fixed = adapters.make_evaluator(cfg, env, policy, 1, **kw)
  refill = adapters.make_evaluator(cfg, env, policy, 1, num_lanes=k, **kw)
  assert fixed.num_lanes == 0 and refill.num_lanes == k
  ref = batches.run_items(fixed, params, guides, mask, keys, z_idx, w_sr, w_fr, k, "fixed", extra=extra)
  got = batches.run_items(refill, params, guides, mask, keys, z_idx, w_sr, w_fr, 8, "refill", extra=extra, batch=8)
  assert got.shape == (2, n)
  np.testing.assert_array_equal(got, ref)
  assert got.any() and not got.all()


@pytest.mark.slow  # the padding's lanes: 14-19 s each on 2 cores
def test_refill_never_runs_items_beyond_num_valid(toy):
  """num_valid = 5 of 9 keys: items 5..8 are never started (calls 0, lane -1), the others equal
  the run over the first 5 keys alone."""
  env, policy, params = toy
  one = jax.tree.map(lambda x: x[0], params)
  run = lanes.make_policy_refill(env, policy, horizon=H, num_lanes=3)
  keys = jax.random.split(jax.random.key(3), 9)
  mask = jnp.zeros((policy.config.num_sampling_steps,), bool)
  part = jax.device_get(jax.jit(lambda p, kk: run(p, kk, mask, None, jnp.int32(5)))(one, keys))
  alone = jax.device_get(jax.jit(lambda p, kk: run(p, kk, mask, None))(one, keys[:5]))
  assert (part.calls[5:] == 0).all() and (part.lane[5:] == -1).all() and not part.success[5:].any()
  np.testing.assert_array_equal(part.success[:5], alone.success)
  np.testing.assert_array_equal(part.success_step[:5], alone.success_step)
  assert int(part.steps) == int(alone.steps)
