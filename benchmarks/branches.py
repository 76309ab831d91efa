"""Branch episodes per second against the evaluation's, side by side in one run.

    python -m benchmarks.branches --out=$OUT/branches.json                       # random weights
    python -m benchmarks.branches --workdir=workdir/square_full --out=...       # a finished policy

Variants (--variants), timed in interleaved rounds after a warm-up call each (compile excluded):
  evaluation      the sweep's refill evaluator (DP, ``api.make_evaluator(num_lanes=--lanes)``)
                  on --episodes fresh episodes, one call;
  branches        the branches stage's runner as the full presets run it
                  (``run_branches_at``, lanes 0): --states recorded states in compiled calls of
                  --chunk states, each call one vmapped loop of chunk x N x R branches that lasts
                  as long as its longest branch;
  branches_refill the same states and keys on --lanes refilled lanes (``branches.lanes``),
                  --refill_chunk states per call.
Printed per variant: episodes / s, policy calls / s (a branch starts at its state's call, so its
episodes are shorter than the evaluation's: calls / s is the like-for-like unit), the ratio to the
evaluation (the target: branches within 1.5x of its episodes / s), the first call's seconds
(compile included) and, for the branches, how many outcomes the two runners share.

The states: a rollout of --source_episodes episodes recording the carries before --calls (the
stage's ``calls``), S states spread over the episodes, N = --candidates x R =
--continuations branches each. Weights: a random-weight policy of the flag sizes in ``square``
with a SYNTHETIC success (``benchmarks.evaluation.SyntheticSuccess``: with probability share an
episode succeeds at a step uniform in [first, last], from its reset key; a branch inherits its
episode's step, so candidates do not differ but the cost per branch is a trained policy's), or a
finished sweep's policy at its ``branches.epoch`` with its real successes (--workdir).
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks.evaluation import SyntheticSuccess
from ppguide_jax import config as config_lib
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyConfig, PolicyParams
from ppguide_jax.pipeline import api
from ppguide_jax.rollout import num_calls, rollout
from ppguide_jax.rollout.branch import make_branch_fn, run_branches_at

VARIANTS = ("evaluation", "branches", "branches_refill")
TARGET = 1.5  # evaluation episodes/s over branch episodes/s, at most


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", default="", help="a sweep with a finished policy stage; '' = random weights")
  p.add_argument("--variants", type=common.str_list, default=VARIANTS)
  p.add_argument("--episodes", type=int, default=2048, help="evaluation episodes per call")
  p.add_argument("--lanes", type=int, default=1024, help="lanes of the evaluation and of branches_refill")
  p.add_argument("--states", type=int, default=512, help="branch states S")
  p.add_argument("--chunk", type=int, default=64, help="branches: states per compiled call (branches.chunk)")
  p.add_argument("--refill_chunk", type=int, default=256, help="branches_refill: states per compiled call")
  p.add_argument("--candidates", type=int, default=8)
  p.add_argument("--continuations", type=int, default=2)
  p.add_argument("--calls", type=common.int_list, default=tuple(range(9)), help="call indices of the states")
  p.add_argument("--source_episodes", type=int, default=64, help="recorded episodes the states come from")
  p.add_argument("--horizon", type=int, default=300, help="random weights: env steps per episode")
  p.add_argument("--synthetic", default="0.5,70,200", help="random weights: 'share,first,last' synthetic success")
  p.add_argument("--down_dims", type=common.int_list, default=common.REFERENCE_DOWN_DIMS)
  p.add_argument("--diffusion_steps", type=int, default=100)
  common.add_timing_flags(p, "branches", max_group_s=400.0)
  p.set_defaults(warmup=1, repeats=2)
  return p.parse_args(argv)


def _setup(args):
  """(config, env, policy, params of one checkpoint, description of the weights)."""
  if args.workdir:
    cfg, wd = common.open_trained_workdir(args.workdir)
    env = api.make_task_env(cfg)
    policy = DiffusionPolicy(api.policy_config(cfg, env))
    params = jax.tree.map(lambda x: x[0], api.load_policy_series(policy, wd.done_dir("policy"),
                                                                 (int(cfg.branches.epoch),)))
    return cfg, env, policy, params, f"trained, {args.workdir} epoch {cfg.branches.epoch}"
  from ppguide_jax.envs import make_env
  cfg = config_lib.base_config("square", "full")
  share, first, last = args.synthetic.split(",")
  env = SyntheticSuccess(make_env("square", episode_length=args.horizon), float(share), int(first), int(last))
  policy = DiffusionPolicy(PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size,
                                        down_dims=tuple(args.down_dims), num_train_steps=args.diffusion_steps))
  c = policy.config
  ones, zeros = lambda n: jnp.ones((n,), jnp.float32), lambda n: jnp.zeros((n,), jnp.float32)
  norm = Normalizer(ones(c.obs_dim), zeros(c.obs_dim), ones(c.act_dim), zeros(c.act_dim))
  params = PolicyParams(net=policy.init(jax.random.key(args.seed)), normalizer=norm)
  return cfg, env, policy, params, f"random (untrained), SYNTHETIC success {args.synthetic}"


def _states(env, policy, params, args):
  """(carries (S, ...), calls (S,)): state i is episode i mod E at the recorded call (i // E) mod
  len(calls), so the states spread over all E source episodes."""
  if args.states > args.source_episodes * len(args.calls):
    raise SystemExit(f"--states={args.states}: only {args.source_episodes * len(args.calls)} recorded states "
                     "(--source_episodes x --calls)")
  res = jax.device_get(jax.jit(lambda p, k: rollout(env, policy, p, k, args.source_episodes,
                                                    record_calls=tuple(args.calls)))(params, jax.random.key(args.seed + 3)))
  i = np.arange(args.states)
  e, k = i % args.source_episodes, (i // args.source_episodes) % len(args.calls)
  return jax.tree.map(lambda x: np.asarray(x)[e, k], res.states), np.asarray(args.calls)[k].astype(np.int32)


def branch_calls(success_step: np.ndarray, calls: np.ndarray, valid: np.ndarray, horizon: int, t_a: int) -> int:
  """Policy calls the branches made: from each state's call to the call that ended the episode
  (its success step, else the horizon); none from a state whose episode had ended."""
  end = np.ceil(np.minimum(success_step, horizon) / t_a).astype(np.int64)
  return int(np.sum(np.maximum(end - calls[:, None, None], 1) * valid[:, None, None]))


def run(args: argparse.Namespace):
  unknown = set(args.variants) - set(VARIANTS)
  if unknown:
    raise SystemExit(f"--variants: unknown {sorted(unknown)}; expected some of {VARIANTS}")
  info = common.setup(args, "Branch episodes/s against the evaluation's (benchmarks/branches.py)")
  cfg, env, policy, params, weights = _setup(args)
  c, horizon = policy.config, int(env.episode_length)
  carries, calls = _states(env, policy, params, args)
  n, r = args.candidates, args.continuations
  fn = make_branch_fn(env, policy, horizon=horizon, num_candidates=n, num_continuations=r)
  key = jax.random.key(args.seed + 5)
  keys = api.episode_keys(cfg, 1, args.episodes)
  ev = api.make_evaluator(cfg, env, policy, 1, num_lanes=min(args.lanes, args.episodes), return_result=True)
  zeros = np.zeros((args.episodes,), np.float32)
  guides, mask = api.guide_params_like(cfg, policy), jnp.zeros((c.num_sampling_steps,), bool)
  stacked = jax.tree.map(lambda x: x[None], params)
  outs = {}
  calls_of = {
      "evaluation": lambda: ev(stacked, guides, keys, np.zeros((args.episodes,), np.int32), zeros, zeros, mask),
      "branches": lambda: run_branches_at(fn, params, carries, calls, key, batch=args.chunk),
      "branches_refill": lambda: run_branches_at(fn, params, carries, calls, key, batch=args.refill_chunk,
                                                 lanes=args.lanes)}

  def variant(v):
    def call():
      outs[v] = calls_of[v]()
      return outs[v]
    return common.Variant(v, call)

  print(f"horizon {horizon} ({num_calls(horizon, c.action_horizon)} calls of T_a {c.action_horizon}), "
        f"{args.episodes} evaluation episodes on {args.lanes} lanes; {args.states} states at calls {args.calls} x "
        f"{n} candidates x {r} continuations = {args.states * n * r} branch episodes (chunk {args.chunk}; refill "
        f"{args.refill_chunk} states on {args.lanes} lanes); weights: {weights}.\n", flush=True)
  res = common.run_group([variant(v) for v in args.variants], args, label="branches")
  rows = {}
  for v in args.variants:
    out = jax.device_get(outs[v])
    t = res["stats"][v]["median"]
    if v == "evaluation":
      episodes, made, success = args.episodes, int(np.sum(out.calls)), float(np.mean(out.success))
    else:
      episodes, success = args.states * n * r, float(np.mean(out.success))
      made = branch_calls(np.asarray(out.success_step), calls, np.asarray(out.valid), horizon, c.action_horizon)
    rows[v] = {"episodes": episodes, "calls": made, "success": success, "episodes_per_s": episodes / t,
               "calls_per_s": made / t, "first_call_s": res["warmup_s"][v][0]}
  if "branches" in outs and "branches_refill" in outs:
    a, b = (np.asarray(jax.device_get(outs[k]).success_step) for k in ("branches", "branches_refill"))
    rows["branches_refill"]["same_success_step"] = int((a == b).sum())
  result = {"figure": "branches", "env": info, "flags": vars(args), "weights": weights, "horizon": horizon,
            "group": res, "rows": rows}
  return common.finish(args.out, result, report(result))


def report(result: dict) -> str:
  env, rows = result["env"], result["rows"]
  ev = rows.get("evaluation")
  out = [f"## Branch episodes/s against the evaluation's, horizon {result['horizon']}, weights {result['weights']}, "
         f"on {env['device_kind']} ({env['backend']}), jax {env['jax']}", "",
         "Median seconds per call over interleaved rounds (the first call, with compilation, excluded). "
         "evaluation / variant: the evaluation's episodes/s over the variant's (target <= "
         f"{TARGET}x for the branches).", ""]
  table = []
  for v, row in rows.items():
    ratio = f"{ev['episodes_per_s'] / row['episodes_per_s']:.2f}x" if ev and v != "evaluation" else "-"
    same = (f"{row['same_success_step']}/{row['episodes']}" if "same_success_step" in row else "-")
    table.append([v, row["episodes"], common.fmt_spread(result["group"]["stats"][v]),
                  common.fmt_rate(row["episodes_per_s"]), common.fmt_rate(row["calls_per_s"]), ratio,
                  f"{row['first_call_s']:.1f}", f"{row['success']:.3f}", same])
  out.append(common.markdown_table(["variant", "episodes", "time / call", "episodes / s", "policy calls / s",
                                    "evaluation / variant", "first call s", "success", "success step = branches'"],
                                   table))
  out += common.group_notes({"branches": result["group"]})
  return "\n".join(out)


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
