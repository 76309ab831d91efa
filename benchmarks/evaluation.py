"""Evaluation episodes per second, today's evaluator against lane refill and bf16.

    python -m benchmarks.evaluation --out=$OUT/evaluation.json
    python -m benchmarks.evaluation --workdir=workdir/square_full --out=$OUT/evaluation_trained.json

Variants (--variants), timed side by side in interleaved rounds, each call one whole evaluation
of --episodes items per checkpoint (the sweep's test seeds, ``api.episode_keys``):
  fixed        (a) today's evaluator: ``api.make_evaluator`` through ``api.run_items``
               in chunks of at most --chunk items (the sweep's ``eval.chunk``), every episode
               scanned to the full horizon;
  refill       (b) the same evaluator with lane refill (``api.make_evaluator(num_lanes=
               --lanes)``, as the sweep builds it for ``eval.lanes``): one call for all items,
               a lane whose episode ended takes the next one;
  refill_bf16  (c) (b) with ``policy.inference_dtype = "bfloat16"``;
  fixed_bf16   (a) with bf16 (not in the default set).
The target is (c) >= 2.5x (a) in episodes/s (ok / MISS, and by how much). Also printed: each
variant's success share, the refill's loop steps against its budget and lane utilisation
(policy calls of real episodes / (steps x lanes)), and how many per-episode outcomes of (b) and
(c) equal (a)'s.

Weights. Default: a random-weight policy of the flag sizes (the reference U-Net) in ``square``.
A random policy never succeeds, which would leave lane refill nothing to gain, so its episodes
get a SYNTHETIC success (--synthetic share,first,last: with probability ``share`` an episode
succeeds at a step drawn uniformly from [first, last], from its own reset key; default 0.7 at
70..150, square's trained successes end at about 70-150 steps): the cost per episode is then
what a trained policy's would be, and the output says so. --workdir instead loads a finished
sweep's evaluation checkpoints (and its classifiers for a guided --method) and uses its real
successes.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper

from benchmarks import common
from ppguide_jax import config as config_lib
from ppguide_jax.rollout import lanes
from ppguide_jax.pipeline import api
from ppguide_jax import evaluate
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyConfig, PolicyParams
from ppguide_jax.evaluate.methods import METHODS, get_method
from ppguide_jax.rollout import num_calls

TARGET = 2.5  # (c) / (a) episodes/s
VARIANTS = ("fixed", "refill", "refill_bf16", "fixed_bf16")
W_SR, W_FR = 0.03, 0.3  # the cell a guided method runs with (random weights)


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", default="", help="a finished sweep (trained checkpoints); '' = random weights")
  p.add_argument("--variants", type=common.str_list, default=("fixed", "refill", "refill_bf16"))
  p.add_argument("--method", default="DP", choices=tuple(METHODS))
  p.add_argument("--episodes", type=int, default=2048, help="items per checkpoint per evaluation")
  p.add_argument("--lanes", type=int, default=1024, help="lanes of the refill evaluator")
  p.add_argument("--chunk", type=int, default=1024, help="the fixed evaluator's items per call (eval.chunk)")
  p.add_argument("--checkpoints", type=int, default=1, help="random weights: checkpoints evaluated together")
  p.add_argument("--horizon", type=int, default=300, help="random weights: env steps per episode")
  p.add_argument("--synthetic", default="0.7,70,150",
                 help="random weights: 'share,first,last' synthetic success, or 'none'")
  p.add_argument("--down_dims", type=common.int_list, default=common.REFERENCE_DOWN_DIMS)
  p.add_argument("--step_embed_dim", type=int, default=256)
  p.add_argument("--diffusion_steps", type=int, default=100)
  p.add_argument("--pred_horizon", type=int, default=16)
  p.add_argument("--action_horizon", type=int, default=8)
  common.add_timing_flags(p, "evaluation", max_group_s=400.0)
  p.set_defaults(warmup=1, repeats=3)
  return p.parse_args(argv)


class SyntheticSuccess(Wrapper):
  """Adds a success at a per-episode step drawn from the reset key (see the module docstring)."""

  def __init__(self, env, share: float, first: int, last: int):
    super().__init__(env)
    self.share, self.first, self.last = float(share), int(first), int(last)

  def reset(self, rng):
    state = self.env.reset(rng)
    key_share, key_step = jax.random.split(jax.random.fold_in(rng, 19))
    at = jnp.where(jax.random.uniform(key_share) < self.share,
                   jax.random.randint(key_step, (), self.first, self.last + 1), jnp.iinfo(jnp.int32).max)
    return state.replace(info=dict(state.info, synthetic_at=at, synthetic_t=jnp.zeros((), jnp.int32)))

  def step(self, state, action):
    at, t = state.info["synthetic_at"], state.info["synthetic_t"] + 1
    state = self.env.step(state, action)
    success = jnp.maximum(state.metrics["success"], (t >= at).astype(jnp.float32))
    return state.replace(info=dict(state.info, synthetic_at=at, synthetic_t=t),
                         metrics=dict(state.metrics, success=success))


def _random_setup(args):
  cfg = config_lib.base_config("square", "full")
  from ppguide_jax.envs import make_env
  env = make_env("square", episode_length=args.horizon)
  synthetic = None
  if args.synthetic.strip().lower() != "none":
    share, first, last = args.synthetic.split(",")
    synthetic = (float(share), int(first), int(last))
    env = SyntheticSuccess(env, *synthetic)
  policy = DiffusionPolicy(PolicyConfig(
      obs_dim=env.observation_size, act_dim=env.action_size, pred_horizon=args.pred_horizon,
      action_horizon=args.action_horizon, down_dims=tuple(args.down_dims), diffusion_step_embed_dim=args.step_embed_dim,
      num_train_steps=args.diffusion_steps))
  c = policy.config
  ones, zeros = lambda n: jnp.ones((n,), jnp.float32), lambda n: jnp.zeros((n,), jnp.float32)
  norm = Normalizer(ones(c.obs_dim), zeros(c.obs_dim), ones(c.act_dim), zeros(c.act_dim))
  keys = jax.random.split(jax.random.key(args.seed), args.checkpoints)
  params = jax.tree.map(lambda *x: jnp.stack(x), *[PolicyParams(net=policy.init(k), normalizer=norm) for k in keys])
  model = api.guide_config(cfg).model()
  init = lambda k: model.init(k, jnp.zeros((1, c.obs_horizon, c.obs_dim)), jnp.zeros((1, c.pred_horizon, c.act_dim)),
                              jnp.zeros((1,), jnp.int32))
  guides = jax.vmap(init)(jax.random.split(jax.random.key(args.seed + 1), len(cfg.z_grid)))
  return cfg, env, policy, params, guides, synthetic, "random (untrained)"


def _trained_setup(args):
  from ppguide_jax import checkpoint
  cfg, wd = common.open_trained_workdir(args.workdir)
  env = api.make_task_env(cfg)
  policy = DiffusionPolicy(api.policy_config(cfg, env))
  params = api.load_policy_series(policy, wd.done_dir("policy"), tuple(cfg.eval.epochs))
  guides = api.guide_params_like(cfg, policy)
  if get_method(args.method).guided:
    if wd.record("classifiers") is None:
      raise SystemExit(f"--method={args.method} needs the sweep's finished classifiers stage")
    guides = checkpoint.load_tree(os.path.join(wd.done_dir("classifiers"), "params.msgpack"), guides)
  return cfg, env, policy, params, guides, None, f"trained, {args.workdir} epochs {tuple(cfg.eval.epochs)}"


def run(args: argparse.Namespace) -> dict[str, Any]:
  unknown = set(args.variants) - set(VARIANTS)
  if unknown:
    raise ValueError(f"--variants: unknown {sorted(unknown)}; expected some of {VARIANTS}")
  info = common.setup(args, "Evaluation episodes/s: fixed batch vs lane refill vs + bf16 (benchmarks/evaluation.py)")
  cfg, env, policy, params, guides, synthetic, weights = (_trained_setup if args.workdir else _random_setup)(args)
  c = policy.config
  horizon = int(env.episode_length)
  n_ckpt = jax.tree.leaves(params)[0].shape[0]
  policies = {"float32": policy,
              "bfloat16": DiffusionPolicy(dataclasses.replace(c, inference_dtype="bfloat16"))}
  method = get_method(args.method)
  m_steps = method.stochastic_steps(cfg.eval.ss_steps)
  mask = jnp.asarray(method.guide_mask(c.num_train_steps, c.num_inference_steps))
  n = args.episodes
  keys = api.episode_keys(cfg, 1, n)
  z_idx = np.zeros((n,), np.int32)
  w_sr, w_fr = (np.full((n,), W_SR if method.guided else 0.0, np.float32),
                np.full((n,), W_FR if method.guided else 0.0, np.float32))
  n_params = common.param_count(jax.tree.map(lambda x: x[0], params.net))
  print(f"task {cfg.task if args.workdir else 'square'}, horizon {horizon} ({num_calls(horizon, c.action_horizon)} "
        f"calls of T_a {c.action_horizon}), method {args.method} (M = {m_steps}), {n} items x {n_ckpt} checkpoint(s); "
        f"policy ConditionalUnet1D down_dims={c.down_dims}, {n_params:,} parameters, {c.sampler.upper()} "
        f"{c.num_sampling_steps} steps; weights: {weights}.", flush=True)
  if synthetic:
    print(f"SYNTHETIC success: share {synthetic[0]}, at a step uniform in [{synthetic[1]}, {synthetic[2]}] "
          "(the random policy itself never succeeds; see --synthetic).", flush=True)
  print(f"fixed: chunks of at most {args.chunk} items; refill: {args.lanes} lanes, one call.\n", flush=True)

  # Both kinds are the sweep's own evaluator (``api.make_evaluator`` with the method's
  # evaluator key), the refill one with ``num_lanes`` as the sweep builds it for ``eval.lanes``.
  ek = evaluate.evaluator_key(cfg, method)
  make = lambda dtype, **kw: api.make_evaluator(cfg, env, policies[dtype], m_steps, family=ek.family,
                                                     guide=ek.guide, num_candidates=ek.num_candidates, **kw)
  fns, outs = {}, {}
  for v in args.variants:
    dtype = "bfloat16" if v.endswith("bf16") else "float32"
    if v.startswith("fixed"):
      fn = make(dtype)
      call = lambda fn=fn, v=v: api.run_items(fn, params, guides, mask, keys, z_idx, w_sr, w_fr, args.chunk, v)
    else:
      fn = make(dtype, num_lanes=min(args.lanes, n), return_result=True)
      call = lambda fn=fn: fn(params, guides, keys, z_idx, w_sr, w_fr, mask)
    fns[v] = fn

    def record(call=call, v=v):
      out = call()
      outs[v] = out
      return out

    fns[v + "/call"] = record
  variants = [common.Variant(v, fns[v + "/call"], fns[v]) for v in args.variants]
  res = common.run_group(variants, args, label="evaluation")
  result = {"figure": "evaluation", "env": info, "flags": vars(args), "weights": weights, "synthetic": synthetic,
            "horizon": horizon, "items": n, "checkpoints": n_ckpt, "method": args.method, "group": res, "rows": {}}
  success = {}
  for v in args.variants:
    out = jax.device_get(outs[v])
    row = {}
    if v.startswith("fixed"):
      success[v] = np.asarray(out, bool)
    else:
      success[v] = np.asarray(out.success, bool)
      calls = np.asarray(out.calls)
      steps = np.asarray(out.steps).ravel()  # one per checkpoint (and lane group)
      lanes_used = min(args.lanes, n)
      row.update(steps=steps.tolist(), budget=lanes.step_budget(n, lanes_used, num_calls(horizon, c.action_horizon)),
                 mean_calls=float(calls.mean()), utilisation=float(calls.sum() / (steps.sum() * lanes_used)))
    row["success"] = float(success[v].mean())
    row["episodes_per_s"] = n * n_ckpt / res["stats"][v]["median"]
    result["rows"][v] = row
  if "fixed" in success:
    for v in success:
      if v != "fixed":
        result["rows"][v]["same_outcome_as_fixed"] = int((success[v] == success["fixed"]).sum())
  if args.workdir and "refill" in success and "refill_bf16" in success:
    result["bf16_gate"] = bf16_gate(success["refill"], success["refill_bf16"])
  print()
  return common.finish(args.out, result, report(result, args))


GATE_POINTS = 3.0  # bf16 becomes the GPU default only if the paired interval lies within +-3 points
GATE_MIN_SEEDS = 1000  # ... on at least this many test seeds (per checkpoint)


def bf16_gate(f32: np.ndarray, bf16: np.ndarray) -> dict:
  """The bf16 gate on trained checkpoints: paired difference bf16 - float32 over the same episodes.

  f32, bf16: (C, n) bool success of the same n test seeds on each checkpoint (C * n pairs).
  ``passed`` needs n >= GATE_MIN_SEEDS and the 95% interval within +-GATE_POINTS points;
  ``enough_seeds`` says whether n was large enough to be a gate at all.
  """
  from ppguide_jax.analysis import stats
  f32, bf16 = np.asarray(f32), np.asarray(bf16)
  d = stats.paired_difference(f32.ravel(), bf16.ravel())
  inside = -GATE_POINTS / 100 <= d["ci_low"] and d["ci_high"] <= GATE_POINTS / 100
  enough = f32.shape[-1] >= GATE_MIN_SEEDS
  return {**{k: (float(v) if isinstance(v, (float, np.floating)) else int(v)) for k, v in d.items()},
          "seeds": int(f32.shape[-1]), "points": GATE_POINTS, "enough_seeds": bool(enough),
          "passed": bool(inside and enough)}


def report(result: dict, args: argparse.Namespace) -> str:
  env, res = result["env"], result["group"]
  n_total = result["items"] * result["checkpoints"]
  base = "fixed" if "fixed" in result["rows"] else None
  out = [f"## Evaluation episodes/s, {result['method']}, {result['items']} items x {result['checkpoints']} "
         f"checkpoint(s), horizon {result['horizon']}, weights {result['weights']}"
         f"{', SYNTHETIC success ' + str(result['synthetic']) if result['synthetic'] else ''}, on "
         f"{env['device_kind']} ({env['backend']}), jax {env['jax']}", "",
         "Time per whole evaluation: median [min, max] over interleaved rounds (first call, with compilation, "
         "excluded). vs (a): ratio of medians [min, max] of the per-round ratios.", ""]
  rows = []
  for v, row in result["rows"].items():
    st = res["stats"][v]
    ratio = "-"
    if base and v != base:
      r = common.ratio_stats(res["times_s"][base], res["times_s"][v])
      ratio = f"{r['of_medians']:.2f}x [{r['min']:.2f}, {r['max']:.2f}]"
    refill = (f"{sum(row['steps'])} / {row['budget'] * len(row['steps'])} steps, {row['utilisation']:.0%} lanes busy, "
              f"{row['mean_calls']:.1f} calls/episode" if "steps" in row else "-")
    same = f"{row['same_outcome_as_fixed']}/{n_total}" if "same_outcome_as_fixed" in row else "-"
    rows.append([v, common.fmt_spread(st), common.fmt_rate(row["episodes_per_s"]), ratio, f"{row['success']:.3f}",
                 refill, same])
  out.append(common.markdown_table(["variant", "time / evaluation", "episodes / s", "vs (a) fixed", "success",
                                    "refill: loop steps / budget, utilisation", "outcome = (a)'s"], rows))
  if base and "refill_bf16" in result["rows"]:
    r = common.ratio_stats(res["times_s"][base], res["times_s"]["refill_bf16"])["of_medians"]
    verdict = "ok" if r >= TARGET else f"MISS ({TARGET - r:.2f}x short, {r / TARGET:.0%} of the target)"
    out += ["", f"Target (b)+(c) >= {TARGET}x (a): {r:.2f}x, {verdict}."]
  g = result.get("bf16_gate")
  if g:
    out += ["", f"bf16 gate (trained checkpoints, {g['n']} paired test episodes, refill float32 vs refill bf16): "
                f"bf16 - float32 = {100 * g['diff']:+.1f} points [{100 * g['ci_low']:+.1f}, {100 * g['ci_high']:+.1f}] "
                f"({g['n_better']} episodes better, {g['n_worse']} worse): "
                + (f"{'PASS' if g['passed'] else 'FAIL'} (interval within +-{g['points']:g} points)."
                   if g["enough_seeds"] else
                   f"no verdict: {g['seeds']} test seeds per checkpoint, the gate needs {GATE_MIN_SEEDS}.")]
  out += common.group_notes({"evaluation": res})
  return "\n".join(out)


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
