"""Every registered task: builds, jits reset and step, declares its observation size, stays
finite, and its scripted expert solves it.

MJX traces and compiles are slow on CPU, so each task compiles one function: its expert's episode
(``ppguide_jax.data.demos.expert_episode``, reset and step inside it), unbatched: on 2 cores, first
in its process, kitchen's traced in 4-4.5 s and compiled in 15-19 s, against 10 s and 20 s vmapped
over two episodes; the few episodes then run one after the other. Horizons are cut to what the
noise-free expert needs (with margin), not the episode length.

Three cases per task:
  trace    reset and step trace with the declared shapes (no compile): in the default run for
           every task without an expert case (the variants and square_bimodal);
  expert   the shapes, then a few noise-free expert episodes, each of which must succeed: in the
           default run for every base task;
  rollout  32 noise-free episodes in one vmapped call (the demos' generator), >= 90% success, and
           no success at reset nor in 4 do-nothing episodes (zero actions), every task
           (`pytest -m slow`).
In every case with episodes, success is 0 after the first control step.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import envs
from ppguide_jax.data.demos import expert_episode, generate_demos

# Control steps the noise-free experts get in this test: their longest episodes, with margin.
TEST_HORIZON = {"square": 110, "stack": 130, "stack_three": 200, "transport": 300, "coffee": 130,
                "coffee_prep": 300, "mug_cleanup": 200, "kitchen": 330}
NUM_EPISODES = 32  # the slow rollout case
EXPERT_EPISODES = 2  # the expert case: mostly its trace and compile, the episodes cost 1-4 s each
# The physics-free positive control (2-D point, action size 2, no MJX): tests/test_fork.py.
PHYSICS_FREE = {"fork"}
MJX_TASKS = [n for n in envs.list_envs() if n not in PHYSICS_FREE]
# square_bimodal's expert fails in part of its episodes by design (its mode B): its per-mode success
# is tests/test_square_bimodal.py's; here it only traces.
TWO_STRATEGIES = {"square_bimodal"}


def _task(name: str) -> str:
  return name.rsplit("_d", 1)[0] if name[-3:-1] == "_d" else name


BASE_TASKS = [n for n in MJX_TASKS if _task(n) == n and n not in TWO_STRATEGIES]
# Each expert case costs 26-52 s of compiling on 2 cores: the default run keeps square's (the main
# job's task) and traces the others (their shapes); their expert episodes run with -m slow.
SLOW_EXPERTS = {"coffee", "coffee_prep", "kitchen", "mug_cleanup", "stack", "stack_three", "transport"}
CASES = ([pytest.param(n, "trace", id=f"{n}-trace") for n in MJX_TASKS if n not in BASE_TASKS or n in SLOW_EXPERTS]
         + [pytest.param(n, "expert", id=f"{n}-expert", marks=[pytest.mark.slow] if n in SLOW_EXPERTS else [])
            for n in BASE_TASKS]
         + [pytest.param(n, "rollout", id=f"{n}-rollout", marks=[pytest.mark.slow])
            for n in MJX_TASKS if n not in TWO_STRATEGIES])


def test_every_task_has_a_default_run_case():
  """Every MJX task has one case in the default run (an expert or a trace), and every base task an
  expert case (in the default run but for SLOW_EXPERTS)."""
  assert set(TEST_HORIZON) == set(BASE_TASKS) and SLOW_EXPERTS <= set(BASE_TASKS)
  default = [p.values[0] for p in CASES if not p.marks]
  assert sorted(default) == sorted(MJX_TASKS)
  assert {p.values[0] for p in CASES if p.values[1] == "expert"} == set(BASE_TASKS)
  assert {p.values[0] for p in CASES if p.values[1] == "expert" and not p.marks} == set(BASE_TASKS) - SLOW_EXPERTS


@pytest.mark.parametrize("name,mode", CASES)
def test_env(name, mode):
  """trace: the declared shapes (no compile). expert: the jitted expert episode keeps the declared
  shapes, stays finite and in bounds, and succeeds in each of a few noise-free episodes. rollout:
  >= 90% of 32 in the demos' vmapped generator."""
  env = envs.make_env(name)
  key = jax.random.key(0)
  state = jax.eval_shape(env.reset, key)
  assert state.obs.shape == (env.observation_size,)
  assert jax.tree.map(lambda s: (s.shape, s.dtype), env.feature_shapes) == jax.tree.map(
      lambda s: (s.shape, s.dtype), state.info["features"])
  assert env.action_size == 5
  if mode == "trace":
    next_state = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((env.action_size,), jnp.float32))
    assert next_state.obs.shape == (env.observation_size,)
    assert next_state.metrics["success"].shape == ()
    return
  horizon = TEST_HORIZON[_task(name)]
  n = NUM_EPISODES if mode == "rollout" else EXPERT_EPISODES
  if mode == "expert":  # the step's shapes are the episode's: obs after each step, a scalar success
    episode = jax.jit(expert_episode(env, envs.get_expert(name), horizon))
    demos = jax.tree.map(lambda *x: np.stack(x), *[jax.device_get(episode(k, 0.0)) for k in jax.random.split(key, n)])
  else:
    demos = generate_demos(env, envs.get_expert(name), key, n, 0.0, horizon=horizon)
  assert demos.obs.shape == (n, horizon, env.observation_size) and demos.success.shape == (n,)
  assert demos.actions.shape == (n, horizon, env.action_size)
  assert np.isfinite(np.asarray(demos.obs)).all(), f"{name}: non-finite observations"
  assert np.all(np.abs(np.asarray(demos.actions)) <= 1.0)
  success = np.asarray(demos.success)
  # Success is earned: not yet there after the first control step (a success test that holds at the
  # reset state would end every episode at length 1).
  assert np.all(np.asarray(demos.length) > 1), f"{name}: success after the first step ({demos.length})"
  if mode == "expert":
    assert success.all(), f"{name}: the noise-free expert failed episodes {np.flatnonzero(~success)} of {n}"
  else:
    rate = float(np.mean(success))
    assert rate >= 0.9, f"{name}: expert success {rate:.2f} < 0.9 over {n} episodes"
    idle = np.asarray(jax.jit(jax.vmap(lambda k: _idle_success(env, k, horizon)))(jax.random.split(key, 4)))
    assert not idle.any(), f"{name}: success at reset or in a do-nothing episode (steps {np.argwhere(idle)})"


def _idle_success(env, key, horizon):
  """(horizon + 1,) success at the reset state and after each of ``horizon`` zero actions."""
  state = env.reset(key)

  def body(state, _):
    state = env.step(state, jnp.zeros((env.action_size,), jnp.float32))
    return state, state.metrics["success"]

  _, success = jax.lax.scan(body, state, None, length=horizon)
  return jnp.concatenate([state.metrics["success"][None], success]) > 0


def test_registry_errors_name_the_problem():
  with pytest.raises(ValueError, match="valid names: .*square"):
    envs.make_env("no_such_task")
  with pytest.raises(ValueError, match="no_such_task"):
    envs.get_default_config("no_such_task")
  with pytest.raises(ValueError, match="'no_such_key'"):
    envs.make_env("square", no_such_key=1.0)
  with pytest.raises(ValueError, match="no expert"):
    envs.get_expert("no_such_task")


def test_overrides_apply_and_do_not_leak():
  env = envs.make_env("square", episode_length=50, peg_height=0.08)
  assert env.episode_length == 50 and env.config.peg_height == 0.08
  config = envs.get_default_config("square")
  config.episode_length = 7
  assert envs.get_default_config("square").episode_length != 7
  assert envs.make_env("square").episode_length != 50


def test_d1_variants_widen_randomisation():
  assert (envs.get_default_config("stack_d1").placement_half
          > envs.get_default_config("stack").placement_half)
  assert envs.get_expert("stack_d1") is envs.get_expert("stack")


@pytest.mark.slow
def test_square_weld_grasp_engages_and_releases():
  env = envs.make_env("square", grasp="weld")
  expert = envs.get_expert("square")

  def episode(key):
    state = env.reset(key)

    def body(carry, _):
      state, expert_state, key = carry
      key, key_act = jax.random.split(key)
      expert_state, action = expert.step(expert_state, state, key_act, 0.0)
      state = env.step(state, action)
      return (state, expert_state, key), state.pipeline_state.eq_active[0]

    (state, _, _), active = jax.lax.scan(body, (state, expert.init(state), key), None, length=100)
    return state.metrics["success"], active

  success, active = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(0), 4))
  active = np.asarray(active)
  assert np.all(np.asarray(success) == 1.0)
  assert active.any(axis=1).all(), "the weld never switched on"
  assert not active[:, -1].any(), "the weld is still on after the release"


@pytest.mark.slow
def test_kitchen_success_needs_the_cooking_latch():
  """The served end state (bread in the pot on the mat, stove off) counts only once the bread has
  been in the pot on the lit stove; ``info['cooked']`` latches that."""
  env = envs.make_env("kitchen")
  c = env.config
  model = env.mj_model
  adr = {j: int(model.jnt_qposadr[model.joint(j).id]) for j in ("pot_free", "bread_free", "switch_slide")}
  step = jax.jit(env.step)
  hold = jnp.array([0.0, 0.0, 0.0, 0.0, -1.0])

  def place(state, pot_xy, pot_z, switch):
    qpos = state.pipeline_state.qpos
    pot = jnp.array([pot_xy[0], pot_xy[1], pot_z])
    bread = pot + jnp.array([0.0, 0.0, c.pot_floor + c.bread_size[0]])
    qpos = qpos.at[adr["pot_free"]:adr["pot_free"] + 7].set(jnp.concatenate([pot, jnp.array([1.0, 0, 0, 0])]))
    qpos = qpos.at[adr["bread_free"]:adr["bread_free"] + 7].set(
        jnp.concatenate([bread, jnp.array([1.0, 0, 0, 0])]))
    qpos = qpos.at[adr["switch_slide"]].set(switch)
    return state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos, qvel=jnp.zeros_like(
        state.pipeline_state.qvel)))

  state = jax.jit(env.reset)(jax.random.key(0))
  assert not bool(state.info["cooked"]) and float(state.metrics["success"]) == 0.0
  served = (c.serving_pos, c.pot_floor, 0.0)
  skipped = step(place(state, *served), hold)
  assert not bool(skipped.info["cooked"]) and float(skipped.metrics["success"]) == 0.0
  cooking = step(place(state, c.stove_pos, 2 * c.stove_half[1] + c.pot_floor, c.switch_travel), hold)
  assert bool(cooking.info["cooked"]) and float(cooking.metrics["success"]) == 0.0
  done = step(place(cooking, *served), hold)
  assert bool(done.info["cooked"]) and float(done.metrics["success"]) == 1.0
