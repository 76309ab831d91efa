"""Figure 3: env steps per second of the MJX ``square`` task, alone and with the policy in the loop.

    python -m benchmarks.rollout --parts=physics --out=$OUT/rollout_physics.json
    python -m benchmarks.rollout --parts=policy --out=$OUT/rollout_policy.json

Parts (``--parts``, comma-separated):
  physics  vmapped ``env.reset`` + one ``lax.scan`` of ``env.step`` with random (or zero) actions,
           at each batch of --physics_batches, --physics_horizon control steps (steps/s does not
           depend on the horizon of a jitted scan; a shorter one keeps the run short).
  policy   closed-loop episodes of --horizon steps at each batch of --policy_batches, with a
           randomly initialised policy of the flag sizes (default: the reference U-Net, 100 DDPM
           steps). Variants (--policy_variants), timed side by side:
             dp        ``ppguide_jax.rollout.rollout`` without guidance;
             ppguide   PPGuide: alternating guidance from --num_classifiers random
                       GuideClassifiers through ``make_guidance``, built per episode exactly as
                       ``adapters.make_evaluator`` does (episodes vmapped with their own z index
                       and weights; classifier params and the mask shared);
             dp_sweep  the same compiled evaluator with the "none" mask (how the sweep runs DP);
             ppguide_cg the same with the "constant" mask.
Prints steps/s, the wall time of one episode batch (target: a 400-step batch of 1024 episodes
under 60 s with PPGuide on one H100) and the peak device memory.
"""
from __future__ import annotations

import argparse
from typing import Any, Callable

import jax
import jax.numpy as jnp

from benchmarks import common
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyConfig, PolicyParams
from ppguide_jax.diffusion.sampler import make_guide_mask
from ppguide_jax.guidance.classifier import GuideClassifier
from ppguide_jax.guidance.steer import make_guidance
from ppguide_jax.rollout import make_episode, rollout

PPGUIDE_TARGET_S = 60.0  # one 400-step batch of 1024 PPGuide episodes on one H100
TARGET_BATCH, TARGET_HORIZON = 1024, 400
VARIANT_MASKS = {"dp_sweep": "none", "ppguide_cg": "constant", "ppguide": "alternating"}
W_SR, W_FR = 0.03, 0.3


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--parts", type=common.str_list, default=("physics", "policy"))
  p.add_argument("--env", default="square")
  p.add_argument("--horizon", type=int, default=400, help="control steps per episode of the policy part")
  p.add_argument("--physics_batches", type=common.int_list, default=(256, 1024, 4096))
  p.add_argument("--physics_horizon", type=int, default=100, help="control steps of the physics-only scan")
  p.add_argument("--physics_actions", default="random", choices=("random", "zero"))
  p.add_argument("--policy_batches", type=common.int_list, default=(1024,))
  p.add_argument("--policy_variants", type=common.str_list, default=("dp", "ppguide"),
                 help="any of dp, ppguide, dp_sweep, ppguide_cg")
  p.add_argument("--policy_warmup", type=int, default=1,
                 help="warm-up calls of the policy variants (one jit with fixed input types: a retrace "
                      "would show as 'recompiled'; raise to 2 to be sure)")
  p.add_argument("--action_horizon", type=int, default=8, help="T_a")
  p.add_argument("--num_classifiers", type=int, default=4,
                 help="z classifiers evaluated per guidance call (the sweep's full z grid has 4)")
  _add_policy_flags(p)
  common.add_timing_flags(p, "rollout", max_group_s=180.0)
  return p.parse_args(argv)


def _add_policy_flags(p: argparse.ArgumentParser) -> None:
  """Policy sizes (obs and action sizes come from the env); defaults: the reference U-Net."""
  p.add_argument("--down_dims", type=common.int_list, default=common.REFERENCE_DOWN_DIMS)
  p.add_argument("--step_embed_dim", type=int, default=256)
  p.add_argument("--obs_horizon", type=int, default=2, help="T_o")
  p.add_argument("--pred_horizon", type=int, default=16, help="T_p")
  p.add_argument("--diffusion_steps", type=int, default=100)
  p.add_argument("--conv_impl", default="im2col", choices=("im2col", "xla"))
  p.add_argument("--guide_hidden", type=common.int_list, default=(256, 256))


# --- builders --------------------------------------------------------------------------------------

def make_task_env(name: str, episode_length: int):
  """The MJX task via the registry (falls back to the square class if the registry is missing)."""
  try:
    from ppguide_jax.envs import make_env
  except ImportError:
    make_env = None
  if make_env is not None:
    return make_env(name, episode_length=episode_length)
  if name != "square":
    raise ValueError(f"no env registry available and no fallback for {name!r}")
  from ppguide_jax.envs import square
  cfg = square.default_config()
  cfg.episode_length = episode_length
  return square.Square(cfg)


def make_physics(env, batch: int, horizon: int, actions: str) -> Callable:
  """jit ``fn(key) -> (final obs (B, obs_dim), success (B,))``: reset + ``horizon`` steps, vmapped."""
  step = jax.vmap(env.step)

  def fn(key):
    key_reset, key_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(key_reset, batch))

    def body(state, k):
      if actions == "random":
        a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
      else:
        a = jnp.zeros((batch, env.action_size))
      return step(state, a), None

    state, _ = jax.lax.scan(body, state, jax.random.split(key_act, horizon))
    return state.obs, state.metrics["success"]

  return jax.jit(fn)


def make_policy(env, args: argparse.Namespace) -> DiffusionPolicy:
  return DiffusionPolicy(PolicyConfig(
      obs_dim=env.observation_size, act_dim=env.action_size, obs_horizon=args.obs_horizon,
      pred_horizon=args.pred_horizon, action_horizon=args.action_horizon, down_dims=tuple(args.down_dims),
      diffusion_step_embed_dim=args.step_embed_dim, num_train_steps=args.diffusion_steps,
      conv_impl=args.conv_impl))


def random_policy_params(policy: DiffusionPolicy, key: jax.Array) -> PolicyParams:
  """Random network weights and an identity normaliser (actions stay in [-1, 1])."""
  c = policy.config
  ones = lambda n: jnp.ones((n,), jnp.float32)
  zeros = lambda n: jnp.zeros((n,), jnp.float32)
  normalizer = Normalizer(ones(c.obs_dim), zeros(c.obs_dim), ones(c.act_dim), zeros(c.act_dim))
  return PolicyParams(net=policy.init(key), normalizer=normalizer)


def random_guides(policy: DiffusionPolicy, args: argparse.Namespace, key: jax.Array) -> tuple[Callable, Any]:
  """``num_classifiers`` random GuideClassifiers stacked on a leading (N_z,) axis, and their apply."""
  c = policy.config
  model = GuideClassifier(hidden_dims=tuple(args.guide_hidden))
  init = lambda k: model.init(k, jnp.zeros((1, c.obs_horizon, c.obs_dim)), jnp.zeros((1, c.pred_horizon, c.act_dim)),
                              jnp.zeros((1,), jnp.int32))
  return model.apply, jax.vmap(init)(jax.random.split(key, args.num_classifiers))


def make_dp(env, policy: DiffusionPolicy, batch: int, horizon: int) -> Callable:
  """jit ``fn(params, key) -> RolloutResult``: unguided episodes through ``rollout``."""
  return jax.jit(lambda params, key: rollout(env, policy, params, key, batch, horizon=horizon))


def make_guided_evaluator(env, policy: DiffusionPolicy, classifier_apply: Callable, horizon: int) -> Callable:
  """jit ``fn(params, guide_params (N_z,...), keys (B,), z_idx (B,), w_sr (B,), w_fr (B,), mask (S,))``.

  The per-episode structure of ``adapters.make_evaluator`` (without its checkpoint axis): every z
  classifier is evaluated and the episode's one selected; the mask is shared, so steps it turns
  off skip the classifier entirely.
  """
  c = policy.config
  abar = policy.schedule.alphas_cumprod

  def builder(guide_args):
    guide_params, z_idx, w_sr, w_fr = guide_args
    apply_z = lambda p, o, a, k: jax.vmap(classifier_apply, in_axes=(0, None, None, None))(p, o, a, k)[z_idx]
    return make_guidance(apply_z, guide_params, w_sr, w_fr, alphas_cumprod=abar,
                         obs_shape=(c.obs_horizon, c.obs_dim))

  episode = make_episode(env, policy, horizon=horizon, guidance_builder=builder)

  def one(params, guide_params, key, z_idx, w_sr, w_fr, mask):
    return episode(params, key, mask, (guide_params, z_idx, w_sr, w_fr))

  return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, None)))


# --- parts -----------------------------------------------------------------------------------------

def run_physics(env, args, key, result) -> None:
  result["physics"] = {}
  for b in sorted(args.physics_batches):
    fn = make_physics(env, b, args.physics_horizon, args.physics_actions)
    res = common.run_group([common.Variant("physics", lambda: fn(key), fn)], args, label=f"physics batch {b}")
    res["steps_per_s"] = b * args.physics_horizon / res["stats"]["physics"]["median"]
    res["compiled_bytes"] = common.compiled_bytes(fn, key)
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["physics"][str(b)] = res
    print(f"physics batch {b}: {common.fmt_spread(res['stats']['physics'])} per {args.physics_horizon}-step scan, "
          f"{common.fmt_rate(res['steps_per_s'])} env steps/s", flush=True)
    common.write_json(args.out, result)


def run_policy(env, args, key, result) -> None:
  unknown = set(args.policy_variants) - {"dp", *VARIANT_MASKS}
  if unknown:
    raise ValueError(f"--policy_variants: unknown {sorted(unknown)}; expected dp, {', '.join(VARIANT_MASKS)}")
  key_net, key_guide, key_ep = jax.random.split(key, 3)
  policy = make_policy(env, args)
  params = random_policy_params(policy, key_net)
  cls_apply, guide_params = random_guides(policy, args, key_guide)
  c = policy.config
  n_params = common.param_count(params.net)
  print(f"policy: ConditionalUnet1D down_dims={c.down_dims}, {n_params:,} parameters, obs {c.obs_dim} x T_o "
        f"{c.obs_horizon}, action {c.act_dim} x T_p {c.pred_horizon}, T_a {c.action_horizon}, DDPM "
        f"{c.num_train_steps} steps; {args.num_classifiers} guide classifiers {tuple(args.guide_hidden)}; "
        f"RANDOM (untrained) weights: timing only.", flush=True)
  evaluator = None
  if set(args.policy_variants) & set(VARIANT_MASKS):
    evaluator = make_guided_evaluator(env, policy, cls_apply, args.horizon)
  result["policy"] = {"num_params": n_params}
  for b in sorted(args.policy_batches):
    keys = jax.random.split(key_ep, b)
    z_idx = jnp.arange(b, dtype=jnp.int32) % args.num_classifiers
    w_sr, w_fr = jnp.full((b,), W_SR, jnp.float32), jnp.full((b,), W_FR, jnp.float32)
    variants = []
    dp = make_dp(env, policy, b, args.horizon)
    for name in args.policy_variants:
      if name == "dp":
        variants.append(common.Variant("dp", lambda dp=dp: dp(params, key_ep), dp))
      else:
        mask = jnp.asarray(make_guide_mask(VARIANT_MASKS[name], c.num_train_steps))
        variants.append(common.Variant(name, lambda m=mask: evaluator(params, guide_params, keys, z_idx, w_sr, w_fr, m),
                                       evaluator))
    res = common.run_group(variants, args, warmup=args.policy_warmup, label=f"policy batch {b}")
    res["steps_per_s"] = {n: b * args.horizon / st["median"] for n, st in res["stats"].items()}
    res["compiled_bytes"] = {}
    if "dp" in args.policy_variants:
      res["compiled_bytes"]["dp"] = common.compiled_bytes(dp, params, key_ep)
    if evaluator is not None:
      res["compiled_bytes"]["guided"] = common.compiled_bytes(
          evaluator, params, guide_params, keys, z_idx, w_sr, w_fr, jnp.asarray(make_guide_mask("none", c.num_train_steps)))
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["policy"][str(b)] = res
    for n, st in res["stats"].items():
      print(f"policy batch {b} {n}: {common.fmt_spread(st)} per {args.horizon}-step episode batch, "
            f"{common.fmt_rate(res['steps_per_s'][n])} env steps/s (first call {common.fmt_s(res['warmup_s'][n][0])})",
            flush=True)
    common.write_json(args.out, result)


def run(args: argparse.Namespace) -> dict[str, Any]:
  unknown = set(args.parts) - {"physics", "policy"}
  if unknown:
    raise ValueError(f"--parts: unknown {sorted(unknown)}; expected physics, policy")
  env_info = common.setup(args, "Rollout throughput (benchmarks/rollout.py)")
  env = make_task_env(args.env, args.horizon)
  print(f"env {args.env}: observation_size {env.observation_size}, action_size {env.action_size}, "
        f"episode_length {env.episode_length}\n", flush=True)
  key_phys, key_pol = jax.random.split(jax.random.key(args.seed))
  result = {"figure": "rollout", "env": env_info, "flags": vars(args), "task": args.env,
            "weights": "random (untrained)"}
  if "physics" in args.parts:
    run_physics(env, args, key_phys, result)
  if "policy" in args.parts:
    run_policy(env, args, key_pol, result)
  result["peak_bytes"] = common.peak_bytes()
  print()
  return common.finish(args.out, result, report(result, args))


# --- report ----------------------------------------------------------------------------------------

def report(result: dict, args: argparse.Namespace) -> str:
  env = result["env"]
  out = [f"## Rollouts of `{result['task']}` on {env['device_kind']} ({env['backend']}), jax {env['jax']}"]
  if "physics" in result:
    rows = []
    for b, g in result["physics"].items():
      mem = g["compiled_bytes"] or {}
      rows.append([b, common.fmt_spread(g["stats"]["physics"]), common.fmt_rate(g["steps_per_s"]),
                   common.fmt_s(g["warmup_s"]["physics"][0]), common.fmt_bytes(mem.get("temp")),
                   common.fmt_bytes(g["peak_bytes_so_far"]), g["rounds"]])
    out += ["", f"(a) Physics alone: vmapped reset + lax.scan of {args.physics_horizon} env.step, "
            f"{args.physics_actions} actions; time per scan median [min, max]:", "",
            common.markdown_table(["episodes", "time / scan", "env steps / s", "first call", "XLA temp memory",
                                   "peak device memory so far", "rounds"], rows)]
  if "policy" in result:
    rows = []
    for b, g in result["policy"].items():
      if b == "num_params":
        continue
      base = g["times_s"].get("dp")
      mem = g["compiled_bytes"]
      for n, st in g["stats"].items():
        ratio = common.ratio_stats(g["times_s"][n], base) if base is not None else None
        target = ""
        if n == "ppguide" and int(b) == TARGET_BATCH and args.horizon == TARGET_HORIZON:
          target = f"{'ok' if st['median'] < PPGUIDE_TARGET_S else 'MISS'} (< {PPGUIDE_TARGET_S:g} s)"
        rows.append([b, n, common.fmt_spread(st), common.fmt_rate(g["steps_per_s"][n]),
                     f"{ratio['of_medians']:.3f}x" if ratio else "-", target, common.fmt_s(g["warmup_s"][n][0]),
                     common.fmt_bytes((mem.get("dp" if n == "dp" else "guided") or {}).get("temp")),
                     common.fmt_bytes(g["peak_bytes_so_far"]), g["rounds"]])
    out += ["", f"(b, c) Policy in the loop: {args.horizon}-step episodes, T_a {args.action_horizon}, "
            f"{result['policy']['num_params']:,}-parameter U-Net with random weights; time per episode batch "
            "median [min, max]:", "",
            common.markdown_table(["episodes", "variant", f"time / {args.horizon}-step batch", "env steps / s",
                                   "vs dp", "target", "first call", "XLA temp memory", "peak device memory so far",
                                   "rounds"], rows)]
  out += ["", f"Peak device memory in use (allocator, whole process, largest batch last): "
          f"{common.fmt_bytes(result['peak_bytes'])}."]
  for part in ("physics", "policy"):
    out += common.group_notes(result.get(part, {}), prefix=f"{part} ")
  return "\n".join(out)


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
