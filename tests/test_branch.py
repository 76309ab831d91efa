"""Counterfactual branch rollouts (replay = the rollout's bags, common random numbers, a scripted
good vs bad chunk) and the diagnostics computed from their outcomes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from ppguide_jax import get_expert, make_env
from ppguide_jax.rollout.branch import (expert_continuation, make_branch_fn, run_branches, run_branches_at,
                                       select_states)
from ppguide_jax.analysis.branch_stats import action_relevance, gradient_anatomy, within_state_auc
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams, fit_normalizer
from ppguide_jax.envs.base import OPEN
from ppguide_jax.mil.relabel import FR, IR, SR
from ppguide_jax.rollout import StepCarry, initial_carry, make_env_step, num_calls, rollout

from helpers.random_policy import net_init, tiny_config

HORIZON = 12  # 3 policy calls of T_a = 4
EPISODES = 4
N, R = 3, 4


class Drift(Env):
  """A cheap env whose state depends on the actions: success once obs[0] (starting at 0) > 0.25.

  A random policy succeeds in some branches and fails in others, so outcomes can differ."""
  observation_size = 3
  action_size = 2
  backend = "toy"

  def reset(self, rng):
    obs = jnp.concatenate([jnp.zeros(1), jax.random.normal(rng, (2,))])
    return State(pipeline_state=None, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()),
                 metrics={"success": jnp.zeros(())}, info={})

  def step(self, state, action):
    o = state.obs
    o = jnp.stack([o[0] + 0.1 * action[0], jnp.tanh(o[1] + action[1]), 0.9 * o[2] + jnp.sin(action[0])])
    return state.replace(obs=o, metrics={"success": (o[0] > 0.25).astype(jnp.float32)})


def tiny_policy(obs_dim: int, act_dim: int):
  policy = DiffusionPolicy(tiny_config(obs_dim, act_dim))
  rng = np.random.default_rng(0)
  # Actions in [-1, 1] give the identity action normaliser (scale 1, offset 0): scripted raw
  # actions pass through a normalised chunk exactly.
  norm = fit_normalizer(rng.normal(size=(50, obs_dim)), np.stack([-np.ones(act_dim), np.ones(act_dim)]))
  init = net_init(policy)
  params = [PolicyParams(net=init(jax.random.key(i)), normalizer=norm) for i in range(2)]
  return policy, params, jax.tree.map(lambda *x: jnp.stack(x), *params)


def branch_every_state(env, policy, stacked, horizon: int, episodes: int, batch: int):
  """A rollout of 2 checkpoints x ``episodes`` that records every call's carry and reports its
  progress (as the rollouts stage's does), then every (checkpoint, episode, call) branched."""
  key = jax.random.key(7)
  calls = tuple(range(num_calls(horizon, policy.config.action_horizon)))
  seen = []
  res = jax.device_get(jax.jit(lambda p, k: rollout(env, policy, p, k, episodes, horizon=horizon, stacked_params=True,
                                                    record_calls=calls, progress=seen.append))(stacked, key))
  jax.effects_barrier()
  fn = make_branch_fn(env, policy, horizon=horizon, num_candidates=N, num_continuations=R)
  ci, ei, calls = (a.ravel() for a in np.meshgrid(np.arange(2), np.arange(episodes), np.arange(fn.num_calls),
                                                  indexing="ij"))
  episode_keys = jax.random.split(key, episodes)[ei]
  branch_key = jax.random.key(11)
  out = run_branches(fn, stacked, episode_keys, calls, branch_key, ckpt_index=ci, batch=batch)
  return dict(res=res, fn=fn, ci=ci, ei=ei, calls=calls, episode_keys=episode_keys, branch_key=branch_key, out=out,
              progress=sorted(int(c) for c in seen))


@pytest.fixture(scope="module")
def drift():
  env = Drift()
  policy, params, stacked = tiny_policy(env.observation_size, env.action_size)
  return dict(env=env, policy=policy, params=params, stacked=stacked,
              **branch_every_state(env, policy, stacked, HORIZON, EPISODES, batch=5))


@pytest.fixture(scope="module")
def env():
  return make_env("square", episode_length=HORIZON)


def test_replayed_state_equals_the_rollout_bag(drift):
  policy, res, out, ci, ei, calls = (drift[k] for k in ("policy", "res", "out", "ci", "ei", "calls"))
  c = policy.config
  S = calls.size
  assert drift["fn"].num_calls == num_calls(HORIZON, c.action_horizon) == 3
  assert out.success.shape == (S, N, R) and out.success_step.shape == (S, N, R)
  assert out.cand_chunks.shape == (S, N, c.pred_horizon, c.act_dim)
  assert out.obs.shape == (S, c.obs_horizon, c.obs_dim) and out.final_obs.shape == (S, N, R, c.obs_dim)
  # The prefix replay is the rollout's own computation with its own keys: the same state up to
  # XLA:CPU's batch-shape rounding (bit for bit on the CI machine of 2026-12-15; up to 2.3e-6 on an
  # AMD EPYC on 2026-12-17, whose dots round by row count differently).
  np.testing.assert_allclose(out.obs, res.bags.obs_chunks[ci, ei, calls], rtol=0, atol=1e-5)
  np.testing.assert_array_equal(out.valid, res.bags.mask[ci, ei, calls])
  assert np.all(np.isfinite(out.cand_chunks)) and np.all(np.isfinite(out.final_obs))
  # Branches of a call after the episode's success keep its success (and its step).
  assert out.success[~out.valid].all()
  np.testing.assert_array_equal(out.success_step[~out.valid],
                                np.broadcast_to(res.success_step[ci, ei][~out.valid, None, None],
                                                out.success_step[~out.valid].shape))
  # Outcomes vary between branches of valid states, and every outcome is within the horizon.
  live = out.success[out.valid]
  assert live.any() and not live.all()
  assert np.all(out.success == (out.success_step <= HORIZON))
  t_call = np.broadcast_to((calls * c.action_horizon)[:, None, None], out.success.shape)
  live_success = out.success & out.valid[:, None, None]
  assert np.all(out.success_step[live_success] > t_call[live_success])  # counted from the episode start
  assert not np.allclose(out.cand_chunks[:, 0], out.cand_chunks[:, 1])
  # Executing the bags' recorded chunks replays the same states.
  stored = run_branches(drift["fn"], drift["stacked"], drift["episode_keys"], calls, drift["branch_key"],
                        ckpt_index=ci, prefix_chunks=res.bags.act_chunks[ci, ei], batch=5)
  np.testing.assert_allclose(stored.obs, out.obs, rtol=0, atol=1e-5)  # (re-sampling is what rounds)
  np.testing.assert_array_equal(stored.obs, res.bags.obs_chunks[ci, ei, calls])
  np.testing.assert_array_equal(stored.success_step, out.success_step)
  # Shared params give the same branches as the checkpoint's slot of the stacked ones.
  first = ci == 0
  shared = run_branches(drift["fn"], drift["params"][0], drift["episode_keys"][first], calls[first],
                        drift["branch_key"], batch=5)
  for a, b in zip(jax.tree.leaves(shared), jax.tree.leaves(jax.tree.map(lambda x: x[first], out))):
    np.testing.assert_array_equal(a, b)


def test_branches_from_recorded_states_start_from_the_bag_exactly(drift):
  """The rollout records its carries (``record_calls``) and reports its progress once per call; the
  branches run from those carries start at the bags' own conditions exactly and, where the replay is
  exact (this toy env), equal the replayed branches. That recording leaves the bags as they are:
  the replay of the recorded chunks, a program that records nothing, gives the same observations
  to the bit (test_replayed_state_equals_the_rollout_bag)."""
  res, out, ci, ei, calls = (drift[k] for k in ("res", "out", "ci", "ei", "calls"))
  assert drift["progress"] == [0, 1, 2]
  assert res.states.history.shape[:3] == (2, EPISODES, 3)
  states = jax.tree.map(lambda x: x[ci, ei, calls], res.states)
  at = jax.device_get(run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"], ckpt_index=ci,
                                      batch=5))
  np.testing.assert_array_equal(at.obs, res.bags.obs_chunks[ci, ei, calls])
  np.testing.assert_array_equal(at.valid, res.bags.mask[ci, ei, calls])
  np.testing.assert_array_equal(at.success_step, out.success_step)
  # The same candidate keys; the sampler runs in another compiled program, which rounds differently.
  np.testing.assert_allclose(at.cand_chunks, out.cand_chunks, rtol=0, atol=1e-3)
  with pytest.raises(ValueError, match="leading axis S=2"):
    run_branches_at(drift["fn"], drift["stacked"], states, calls[:2], drift["branch_key"], ckpt_index=ci[:2])
  with pytest.raises(ValueError, match="record_calls"):
    rollout(drift["env"], drift["policy"], drift["params"][0], jax.random.key(0), 1, horizon=HORIZON, record_calls=(3,))


@pytest.mark.parametrize("lanes", [1, 7, 1000])
def test_lane_refill_branches_equal_the_vmapped_batch(drift, lanes):
  """``lanes`` K > 0: the batch's S x N x R branches on K refilled lanes give the vmapped batch's
  outcomes (success steps equal, final observations and candidates to rounding), with one lane,
  fewer lanes than branches and more; states whose episode had ended (valid False) included."""
  res, ci, ei, calls = (drift[k] for k in ("res", "ci", "ei", "calls"))
  states = jax.tree.map(lambda x: x[ci, ei, calls], res.states)
  kw = dict(ckpt_index=ci, batch=5)
  fixed = jax.device_get(run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"], **kw))
  refill = jax.device_get(run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"],
                                          lanes=lanes, **kw))
  assert not fixed.valid.all() and fixed.success.any() and not fixed.success.all()
  np.testing.assert_array_equal(refill.success_step, fixed.success_step)
  np.testing.assert_array_equal(refill.success, fixed.success)
  np.testing.assert_array_equal(refill.valid, fixed.valid)
  np.testing.assert_allclose(refill.obs, fixed.obs, rtol=0, atol=1e-6)
  np.testing.assert_allclose(refill.cand_chunks, fixed.cand_chunks, rtol=0, atol=1e-5)
  np.testing.assert_allclose(refill.final_obs, fixed.final_obs, rtol=0, atol=1e-4)  # the sampler rounds differently
  with pytest.raises(ValueError, match="lanes must be a non-negative integer"):
    run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"], lanes=-1, **kw)


def test_lane_refill_bound_and_a_stored_batch_of_the_other_runner(drift):
  """The refill's loop bound ceil(E / K) * L; a batch stored by the vmapped runner is not taken by
  the refill (the digest names the runner), so each runner's batches are its own."""
  from ppguide_jax.rollout.branch import BatchStore
  from ppguide_jax.rollout.lanes import step_budget  # the bound branch_lanes uses
  assert step_budget(24, 7, 3) == 12 and step_budget(24, 24, 3) == 3 and step_budget(1, 4, 5) == 5
  res, ci, ei, calls = (drift[k] for k in ("res", "ci", "ei", "calls"))
  states = jax.tree.map(lambda x: x[ci, ei, calls], res.states)
  kept = {}
  store = BatchStore(load=lambda i, d: kept.get((i, d)), save=lambda i, d, a: kept.__setitem__((i, d), a))
  run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"], ckpt_index=ci, batch=5,
                  store=store)
  n = len(kept)
  run_branches_at(drift["fn"], drift["stacked"], states, calls, drift["branch_key"], ckpt_index=ci, batch=5,
                  store=store, lanes=4)
  assert n > 0 and len(kept) == 2 * n


def test_an_interrupted_branch_run_resumes_from_its_stored_batches(drift, tmp_path):
  """``store``: every batch run is saved; a second run with the same arguments takes them all back
  (nothing saved again) and gives the same result; other branch keys (other per-state arguments)
  run again. The pipeline's store keeps them as files and ignores one cut short or of another run."""
  from ppguide_jax.pipeline.branches import batch_store
  from ppguide_jax.rollout.branch import BatchStore
  res, ci, ei, calls = (drift[k] for k in ("res", "ci", "ei", "calls"))
  states = jax.tree.map(lambda x: x[ci, ei, calls], res.states)
  kept, saves, loads = {}, [], []

  def load(i, digest):
    loads.append(i)
    return kept.get((i, digest))

  def save(i, digest, arrays):
    saves.append(i)
    kept[(i, digest)] = arrays
  store = BatchStore(load=load, save=save)
  run = lambda key, store: jax.device_get(run_branches_at(drift["fn"], drift["stacked"], states, calls, key,
                                                          ckpt_index=ci, batch=5, store=store))
  plain, first = run(drift["branch_key"], None), run(drift["branch_key"], store)
  n_batches = len(saves)
  assert n_batches >= 2 and sorted(saves) == list(range(n_batches))
  again = run(drift["branch_key"], store)
  assert len(saves) == n_batches and len(loads) == 2 * n_batches
  for a, b, c in zip(jax.tree.leaves(plain), jax.tree.leaves(first), jax.tree.leaves(again)):
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
  run(jax.random.key(12), store)
  assert len(saves) == 2 * n_batches
  files = batch_store(str(tmp_path))
  arrays = {k: np.asarray(v) for k, v in kept[next(iter(kept))].items()}
  files.save(0, "abc", arrays)
  back = files.load(0, "abc")
  assert back is not None and all(np.array_equal(back[k], arrays[k]) for k in arrays)
  assert files.load(0, "other") is None and files.load(1, "abc") is None
  (tmp_path / "chunks" / "0000.npz").write_bytes(b"cut short")
  assert files.load(0, "abc") is None


def fn_step(d):
  return d["policy"].config.action_horizon


def test_common_random_numbers_and_given_batches(drift):
  """Identical candidates give identical branches; continuation seeds differ; from_chunks with the
  sampled candidates reproduces the branch."""
  fn, out, ci, calls, params = (drift[k] for k in ("fn", "out", "ci", "calls", "params"))
  from_chunks = jax.jit(fn.from_chunks)
  # A state and candidate whose branches all go on past the candidate's call.
  going_on = out.success_step > ((calls + 1) * fn_step(drift))[:, None, None]
  s, n = map(int, np.argwhere(going_on.all(-1) & (calls == 0)[:, None])[0])
  ek = drift["episode_keys"][s]
  p = params[int(ci[s])]
  again = jax.device_get(from_chunks(p, ek, jnp.int32(calls[s]), jnp.asarray(out.cand_chunks[s]),
                                     jax.random.fold_in(drift["branch_key"], s)))
  np.testing.assert_allclose(again.obs, out.obs[s], atol=1e-6)
  np.testing.assert_array_equal(again.success_step, out.success_step[s])
  np.testing.assert_allclose(again.final_obs, out.final_obs[s], atol=1e-5)

  x, y = out.cand_chunks[s, n], -out.cand_chunks[s, n]
  same = jax.device_get(from_chunks(p, ek, jnp.int32(calls[s]), jnp.asarray(np.stack([x, x, y])), jax.random.key(3)))
  np.testing.assert_array_equal(same.final_obs[0], same.final_obs[1])
  np.testing.assert_array_equal(same.success_step[0], same.success_step[1])
  assert not np.allclose(same.final_obs[0, 0], same.final_obs[0, 1])  # continuation seeds matter
  assert not np.allclose(same.final_obs[0], same.final_obs[2])        # and so does the chunk


@pytest.mark.slow
def test_replay_on_square_matches_the_rollout_bag(env):
  """On the MJX task, re-sampled and recorded prefixes, at a batch size other than the rollout's:
  equal to the last bits that XLA:CPU rounds differently in the branch program (~1e-7)."""
  policy, _, stacked = tiny_policy(env.observation_size, env.action_size)
  d = branch_every_state(env, policy, stacked, HORIZON, 2, batch=6)
  out, res = d["out"], d["res"]
  bag_obs = res.bags.obs_chunks[d["ci"], d["ei"], d["calls"]]
  np.testing.assert_allclose(out.obs, bag_obs, rtol=0, atol=1e-5)
  np.testing.assert_array_equal(out.obs[d["calls"] == 0], bag_obs[d["calls"] == 0])  # the reset
  np.testing.assert_array_equal(out.valid, res.bags.mask[d["ci"], d["ei"], d["calls"]])
  stored = run_branches(d["fn"], stacked, d["episode_keys"], d["calls"], d["branch_key"], ckpt_index=d["ci"],
                        prefix_chunks=res.bags.act_chunks[d["ci"], d["ei"]], batch=6)
  np.testing.assert_allclose(stored.obs, bag_obs, rtol=0, atol=1e-5)


def test_scripted_route_chunk_decides_the_fork():
  """The physics-free fork, branched at call 0 (the choice) of an episode whose route B is blocked:
  a chunk that crosses the fork on the A side succeeds under every continuation, one that crosses
  on the B side never does, whatever the (scripted expert) continuation does after the choice."""
  env = make_env("fork")
  policy, params, _ = tiny_policy(env.observation_size, env.action_size)
  c = policy.config
  key = next(k for k in jax.random.split(jax.random.key(5), 16) if bool(env.reset(k).info["blocked"]))
  steps = c.action_horizon
  start = c.obs_horizon - 1
  chunks = np.zeros((3, c.pred_horizon, c.act_dim), np.float32)
  chunks[0, start:start + steps] = [1.0, 1.0]  # 4 steps of 0.05: x reaches fork_x 0.2 at y > 0 (route A)
  chunks[1, start:start + steps] = [1.0, 1.0]
  chunks[2, start:start + steps] = [1.0, -1.0]  # route B, blocked in this episode
  fn = make_branch_fn(env, policy, horizon=env.episode_length, num_candidates=3, num_continuations=2,
                      continuation=expert_continuation(get_expert("fork")))
  carry = initial_carry(env, key, obs_horizon=c.obs_horizon, horizon=env.episode_length)
  res = jax.device_get(jax.jit(fn.from_state)(params[0], carry, jnp.int32(0), jnp.asarray(chunks), jax.random.key(0)))
  np.testing.assert_array_equal(res.success, [[True, True], [True, True], [False, False]])
  np.testing.assert_array_equal(res.success_step[0], res.success_step[1])  # same chunk, same continuation
  assert np.all(res.success_step[0] < env.episode_length)


@pytest.mark.slow  # ~2.5 min of MJX compiles on 2 cores; the fork test above covers the same path
def test_scripted_good_chunk_succeeds_and_bad_chunk_fails(env):
  """A noise-free expert carries the nut toward the peg; at one call we branch. Good chunk: the
  expert's own next T_a actions (the expert then goes on from its phase): the expert's episode
  again, success at its own step (to a step or so) counted from the episode start. Bad chunk: open the gripper
  and pull away (the nut drops): the expert starts over and cannot finish within the horizon."""
  policy, params, _ = tiny_policy(env.observation_size, env.action_size)
  c = policy.config
  expert = get_expert("square")
  steps = 84
  env_step = make_env_step(env, horizon=steps)

  @jax.jit
  def record(key):
    carry = initial_carry(env, key, obs_horizon=c.obs_horizon, horizon=steps)

    def one(x, k):
      es, cr = x
      es2, a = expert.step(es, cr.state, k, jnp.float32(0.0))
      cr2, _ = env_step(cr, a)
      return (es2, cr2), (cr, es, a)

    (_, final), trace = jax.lax.scan(one, (expert.init(carry.state), carry), jax.random.split(key, steps))
    return final.success_step, trace

  success_step, (carries, estates, actions) = jax.device_get(record(jax.random.key(3)))
  success_step = int(success_step)
  assert success_step < steps - 8, success_step
  phases = np.asarray(estates.phase)
  # A call boundary while carrying (phase 4) at least 12 steps before success.
  t0 = int(next(t for t in range(0, success_step - 12, c.action_horizon) if phases[t] == 4))
  start = c.obs_horizon - 1
  good = np.zeros((c.pred_horizon, c.act_dim), np.float32)
  good[start:start + c.action_horizon] = actions[t0:t0 + c.action_horizon]
  bad = np.zeros_like(good)
  bad[start:start + c.action_horizon] = np.array([-1.0, 0.0, 1.0, 0.0, OPEN])
  horizon = success_step + 8
  after_good = jax.tree.map(lambda a: a[t0 + c.action_horizon], estates)
  cont = expert_continuation(expert, init=lambda env_state: after_good)
  fn = make_branch_fn(env, policy, horizon=horizon, num_candidates=3, num_continuations=2, continuation=cont)
  carry = jax.tree.map(lambda a: a[t0], carries)
  assert isinstance(carry, StepCarry) and int(carry.t) == t0
  carry = carry.replace(success_step=jnp.int32(horizon + 1))
  res = jax.device_get(jax.jit(fn.from_state)(params[0], carry, jnp.int32(t0 // c.action_horizon),
                                              jnp.asarray(np.stack([good, good, bad])), jax.random.key(0)))
  np.testing.assert_array_equal(res.success, [[True, True], [True, True], [False, False]])
  # The expert's own episode, up to MJX's last bits in another program (a step or so).
  assert np.all(np.abs(res.success_step[:2] - success_step) <= 2), (res.success_step, success_step)
  np.testing.assert_array_equal(res.final_obs[0], res.final_obs[1])


def test_bad_arguments_name_the_argument():
  env = Drift()
  policy, params, stacked = tiny_policy(env.observation_size, env.action_size)
  for name in ("horizon", "num_candidates", "num_continuations"):
    kw = dict(horizon=HORIZON, num_candidates=2, num_continuations=2) | {name: 0}
    with pytest.raises(ValueError, match=name):
      make_branch_fn(env, policy, **kw)
  fn = make_branch_fn(env, policy, horizon=HORIZON, num_candidates=2, num_continuations=2)
  keys = jax.random.split(jax.random.key(0), 2)
  with pytest.raises(ValueError, match="call=3"):
    fn(params[0], keys[0], 3, jax.random.key(1))
  with pytest.raises(ValueError, match="calls"):
    run_branches(fn, params[0], keys, np.array([0, 3]), jax.random.key(1))
  with pytest.raises(ValueError, match="calls"):
    run_branches(fn, params[0], keys[:0], np.zeros((0,), int), jax.random.key(1))
  with pytest.raises(ValueError, match="valid calls"):
    run_branches(fn, params[0], keys, np.array([0, 2]), jax.random.key(1), valid_length=np.array([3, 2]))
  with pytest.raises(ValueError, match="ckpt_index"):
    run_branches(fn, stacked, keys, np.array([0, 1]), jax.random.key(1), ckpt_index=np.array([0, 2]))
  with pytest.raises(ValueError, match="episode_keys"):
    run_branches(fn, params[0], keys[:1], np.array([0, 1]), jax.random.key(1))
  with pytest.raises(ValueError, match="cand_chunks"):
    fn.from_chunks(params[0], keys[0], 0, jnp.zeros((3, 8, 2)), jax.random.key(1))
  mask = np.ones((4, 5), bool)
  with pytest.raises(ValueError, match="num_states"):
    select_states(np.array([True, False, True, False]), mask, 0, 0)
  with pytest.raises(ValueError, match="num_states"):
    select_states(np.array([True, False, True, False]), mask, 21, 0)
  with pytest.raises(ValueError, match="positions"):
    select_states(np.array([True, False, True, False]), mask, 2, 0, positions=[0.5, 1.0])
  zeros = np.zeros((0, 2, 2), bool)
  with pytest.raises(ValueError, match="success"):
    action_relevance(zeros, jax.random.key(0))
  with pytest.raises(ValueError, match="success"):
    within_state_auc(np.zeros((2, 0)), np.zeros((2, 0, 2), bool), jax.random.key(0))
  with pytest.raises(ValueError, match="scores"):
    within_state_auc(np.zeros((2, 3)), np.zeros((2, 4, 2), bool), jax.random.key(0))


def test_select_states_spread_and_balanced():
  lengths = np.array([10, 4, 7, 1, 9, 6, 3])
  success = np.array([True, True, False, False, False, True, False])
  mask = np.arange(10)[None, :] < lengths[:, None]
  sel = select_states(success, mask, 10, jax.random.key(0))
  assert sel.bag.shape == sel.call.shape == sel.position.shape == sel.success.shape == (10,)
  assert sel.success.sum() == 5  # half and half
  np.testing.assert_array_equal(sel.success, success[sel.bag])
  assert np.all(sel.call < lengths[sel.bag]) and np.all(mask[sel.bag, sel.call])
  assert len(set(zip(sel.bag.tolist(), sel.call.tolist()))) == 10
  assert set(sel.bag.tolist()) == set(range(7))  # every bag before any twice
  np.testing.assert_array_equal(sel.call, np.minimum(np.floor(sel.position * lengths[sel.bag]), lengths[sel.bag] - 1))
  again = select_states(success, mask, 10, jax.random.key(0))
  np.testing.assert_array_equal(again.call, sel.call)
  # One class only: all from it; a short class hands its share to the other.
  only = select_states(np.ones(7, bool), mask, 6, 1)
  assert only.success.all()
  few = select_states(np.array([True, False, False]), np.ones((3, 4), bool), 6, 2, positions=[0.1, 0.6])
  assert few.success.sum() == 2 and (~few.success).sum() == 4  # 1 successful bag x 2 distinct calls


def test_within_state_auc_perfect_reversed_random():
  rng = np.random.default_rng(0)
  S, n, r = 200, 8, 4
  p = rng.uniform(size=(S, n, 1))
  success = rng.uniform(size=(S, n, r)) < p
  y = success.mean(-1)
  key = jax.random.key(0)
  perfect = within_state_auc(y, success, key)
  assert perfect.auc == 1.0 and perfect.lo == 1.0
  assert within_state_auc(-y, success, key).auc == 0.0
  rand = within_state_auc(rng.normal(size=(S, n)), success, key, num_bootstrap=500)
  assert rand.lo < 0.5 < rand.hi and abs(rand.auc - 0.5) < 0.05 and rand.lo < rand.auc < rand.hi
  # Ties in the score count 1/2; all-equal candidates give no pairs.
  assert within_state_auc(np.zeros((S, n)), success, key).auc == 0.5
  flat = within_state_auc(rng.normal(size=(3, 4)), np.ones((3, 4, 2), bool), key)
  assert flat.num_pairs == 0 and flat.num_states == 0 and np.isnan(flat.auc)
  # Hand-worked: rates (1, .5, 0) and scores (3, 1, 2): pairs (0>1 ok), (0>2 ok), (1>2 wrong) -> 2/3.
  hand = within_state_auc(np.array([[3.0, 1.0, 2.0]]), np.array([[[1, 1], [1, 0], [0, 0]]], bool), key)
  assert hand.num_pairs == 3 and hand.num_states == 1 and abs(hand.auc - 2 / 3) < 1e-12


def test_action_relevance_equal_vs_different_candidates():
  key = jax.random.key(0)
  S, n, r = 20, 8, 8
  rng = np.random.default_rng(1)
  equal = np.broadcast_to(rng.uniform(size=(S, 1, r)) < 0.5, (S, n, r))  # every candidate the same outcomes
  rel = action_relevance(equal, key, num_permutations=200)
  assert float(rel.share) == 0.0 and np.all(np.asarray(rel.spread) == 0)
  different = np.zeros((S, n, r), bool)
  different[:, : n // 2] = True
  rel = action_relevance(different, key, num_permutations=200)
  assert float(rel.share) == 1.0 and np.all(np.asarray(rel.spread) == 1)
  assert np.all(np.asarray(rel.p_value) == 1 / 201)
  # Under no action effect the share is about alpha or less, and the excess variance about 0.
  null = rng.uniform(size=(300, 4, 4)) < rng.uniform(size=(300, 1, 1))
  rel = action_relevance(null, key, num_permutations=200)
  assert float(rel.share) <= 0.08, float(rel.share)
  assert abs(float(np.mean(rel.excess_variance))) < 0.01
  assert rel.rate.shape == (300, 4) and rel.p_value.shape == (300,)


def test_action_relevance_null_share_and_global_test():
  """The share is read against the within-state shuffle of the same data, not against alpha."""
  key = jax.random.key(0)
  rng = np.random.default_rng(2)
  # No action effect, and two thirds of the states decided (all 0 or all 1): such states never
  # reject, so the share and its null are both well below 5%, and close to each other.
  p_state = np.concatenate([np.zeros(100), np.ones(100), rng.uniform(0.2, 0.8, 100)])
  null = rng.uniform(size=(300, 8, 4)) < p_state[:, None, None]
  rel = action_relevance(null, key, num_permutations=200, num_shuffles=10)
  assert float(rel.null_share) < 0.03 and float(rel.share) < 0.03
  assert float(rel.null_share_max) >= float(rel.null_share)
  assert float(rel.global_p) > 0.01, float(rel.global_p)
  # A decisive action at a few undecided states only: the share stays small, but exceeds its null
  # and the one global test rejects.
  effect = null.copy()
  effect[200:230, 0] = True
  effect[200:230, 1] = False
  rel_e = action_relevance(effect, key, num_permutations=200, num_shuffles=10)
  assert float(rel_e.share) > float(rel_e.null_share_max) and float(rel_e.global_p) <= 2 / 201
  # Coin flips at every state: the share of a valid test is at most alpha, and its null says so.
  coins = rng.uniform(size=(400, 8, 4)) < 0.5
  rel_c = action_relevance(coins, key, num_permutations=200, num_shuffles=10)
  assert abs(float(rel_c.share) - float(rel_c.null_share)) < 0.03 and float(rel_c.null_share) <= 0.06
  assert np.isnan(float(action_relevance(coins, key, num_permutations=20, num_shuffles=0).null_share))


def test_gradient_anatomy_hand_worked():
  a, b = 2.0, 3.0
  logit_fn = lambda o, x: jnp.stack([a * x.sum((1, 2)), b * o.sum((1, 2)), jnp.zeros(o.shape[0])], -1)
  M = 6
  obs, act = np.zeros((M, 2, 4)), np.zeros((M, 8, 5))
  labels = np.array([SR, SR, FR, IR, IR, -1])
  out = gradient_anatomy(logit_fn, obs, act, labels)
  # At zero inputs P = 1/3 each: d log P(SR)/d act = a (1 - 1/3), d/d obs = -b/3; log P(FR) mirrors.
  for cls, count in (("SR", 2), ("FR", 1), ("IR", 2), ("all", 5)):
    d = out[cls]
    assert d["count"] == count
    np.testing.assert_allclose([d["p_sr"], d["p_fr"]], [1 / 3, 1 / 3], rtol=1e-6)
    np.testing.assert_allclose(d["grad_log_p_sr"]["act"], 2 * a / 3, rtol=1e-6)
    np.testing.assert_allclose(d["grad_log_p_sr"]["obs"], b / 3, rtol=1e-6)
    np.testing.assert_allclose(d["grad_log_p_fr"]["act"], a / 3, rtol=1e-6)
    np.testing.assert_allclose(d["grad_log_p_fr"]["obs"], 2 * b / 3, rtol=1e-6)
  empty = gradient_anatomy(logit_fn, obs, act, np.full(M, IR))
  assert empty["SR"]["count"] == 0 and np.isnan(empty["SR"]["grad_log_p_sr"]["act"])


def test_select_states_at_call_indices():
  lengths = np.array([10, 4, 7, 1, 9, 6, 3])
  success = np.array([True, True, False, False, False, True, False])
  mask = np.arange(10)[None, :] < lengths[:, None]
  sel = select_states(success, mask, 8, jax.random.key(0), calls=(0, 2, 5))
  assert set(sel.call.tolist()) <= {0, 2, 5} and np.all(mask[sel.bag, sel.call])
  np.testing.assert_array_equal(sel.position, sel.call)  # the call index is the group label
  assert len(set(zip(sel.bag.tolist(), sel.call.tolist()))) == 8
  # Bag 3 (one valid call) can only give call 0; a call past every bag gives no state.
  assert set(sel.call[sel.bag == 3].tolist()) <= {0}
  with pytest.raises(ValueError, match="exceeds"):
    select_states(success, mask, 3, 0, calls=(12,))
  with pytest.raises(ValueError, match="call indices"):
    select_states(success, mask, 3, 0, calls=(1.5,))


def test_undecided_states_and_their_statistics():
  from ppguide_jax.analysis.branch_summary import headroom_summary, relevance_summary, undecided
  rng = np.random.default_rng(3)
  decided = np.zeros((6, 4, 4), bool)
  decided[:3] = True  # three states all success, three all failure
  decisive = np.zeros((6, 4, 4), bool)
  decisive[:, :2] = True  # the first two candidates always succeed
  success = np.concatenate([decided, decisive])
  u = undecided(success)
  np.testing.assert_array_equal(u, [False] * 6 + [True] * 6)
  positions = np.zeros(12)
  _, rel = relevance_summary(success, positions, np.ones(12, bool), jax.random.key(0))
  assert rel["by_outcome"]["undecided"]["states"] == 6 and rel["by_outcome"]["undecided"]["share"] == 1.0
  assert rel["by_outcome"]["decided"]["share"] == 0.0
  h = headroom_summary(success, positions, jax.random.key(1))
  # On the decisive states the best candidate succeeds always, the mean one half the time: +0.5.
  assert h["undecided"]["states"] == 6 and h["undecided"]["gain"] == 0.5 and h["undecided"]["gain_same_seeds"] == 0.5
  assert abs(h["gain"] - 0.25) < 1e-12
  coin = rng.uniform(size=(50, 4, 4)) < 0.5
  assert undecided(coin).mean() > 0.99
