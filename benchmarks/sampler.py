"""Figure 1: action chunks per second of the reference sampler, and the cost of guidance.

    python -m benchmarks.sampler --out=$OUT/sampler.json

Measures, with random (untrained) weights, which is all timing needs:
  1. chunks/s of the unguided DDPM sampler (100 steps) of the reference ConditionalUnet1D at each
     batch of --batches;
  2. at each batch of --guided_batches, the guided sampler (a random GuideClassifier through
     ``make_guidance``) timed side by side with the unguided one: ONE compiled guided sampler
     with a traced per-step mask serves the schedules "none" (the path the sweep runs DP
     through), "constant" (PPGuide-CG) and "alternating" (PPGuide); at --static_mask_batches the
     alternating mask is also baked into a separate compile as a constant, to show whether the
     traced mask costs anything. Ratios guided / unguided are printed next to the targets
     (alternating <= 1.15x, constant <= 1.35x at batch >= 256);
  3. conv_impl "im2col" vs "xla" (unguided) at --conv_batches.
--parts selects 1-2 ("throughput") and 3 ("conv"). --profile_dir wraps one warmed-up guided
(alternating) call at --profile_batch in ``jax.profiler.trace`` (TensorBoard profile plugin or
Perfetto), to explain a missed target.
"""
from __future__ import annotations

import argparse
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from ppguide_jax.diffusion.sampler import make_guide_mask, sample
from ppguide_jax.diffusion.schedule import make_schedule
from ppguide_jax.diffusion.unet import ConditionalUnet1D
from ppguide_jax.guidance.classifier import GuideClassifier
from ppguide_jax.guidance.steer import make_guidance

TARGETS = {"constant": 1.35, "alternating": 1.15}  # guided / unguided time, at batch >= TARGET_MIN_BATCH
TARGET_MIN_BATCH = 256
W_SR, W_FR = 0.03, 0.3  # any values time the same; these are in the paper's range


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--parts", type=common.str_list, default=("throughput", "conv"),
                 help="throughput (unguided table and guided ratios), conv (im2col vs xla)")
  p.add_argument("--batches", type=common.int_list, default=(1, 28, 256, 1024, 4096),
                 help="batch sizes of the unguided throughput table")
  p.add_argument("--guided_batches", type=common.int_list, default=(28, 256, 1024, 4096),
                 help="batch sizes at which guided variants are timed next to the unguided sampler")
  p.add_argument("--static_mask_batches", type=common.int_list, default=(1024,),
                 help="batch sizes at which the alternating mask is also compiled in as a constant")
  p.add_argument("--conv_batches", type=common.int_list, default=(256, 1024),
                 help="batch sizes of the conv_impl im2col vs xla comparison ('' to skip)")
  p.add_argument("--method", default="ddpm", choices=("ddpm", "ddim"))
  p.add_argument("--num_inference_steps", type=int, default=None, help="S (default: all N steps)")
  p.add_argument("--profile_dir", default="", help="if set, jax.profiler.trace of one guided call")
  p.add_argument("--profile_batch", type=int, default=1024, help="batch of the profiled guided call")
  common.add_network_flags(p)
  common.add_timing_flags(p, "sampler", max_group_s=120.0)
  return p.parse_args(argv)


# --- builders (pure factories; shared with benchmarks/ddim.py) -------------------------------------

def make_network(args: argparse.Namespace, conv_impl: str) -> ConditionalUnet1D:
  """The epsilon network at the flag sizes (defaults: the reference, 65,878,279 parameters)."""
  return ConditionalUnet1D(input_dim=args.act_dim, down_dims=tuple(args.down_dims),
                           diffusion_step_embed_dim=args.step_embed_dim, conv_impl=conv_impl)


def init_network(net: ConditionalUnet1D, args: argparse.Namespace, key: jax.Array) -> Any:
  """Random parameters of ``net`` (the same tree for either conv_impl)."""
  return net.init(key, jnp.zeros((1, args.pred_horizon, args.act_dim)), jnp.zeros((1,), jnp.int32),
                  jnp.zeros((1, args.obs_horizon * args.obs_dim)))


def init_classifier(args: argparse.Namespace, key: jax.Array) -> tuple[Callable, Any]:
  """A random GuideClassifier (apply, params) on (T_o, obs_dim) x (T_p, act_dim) chunks."""
  model = GuideClassifier(hidden_dims=tuple(args.guide_hidden))
  params = model.init(key, jnp.zeros((1, args.obs_horizon, args.obs_dim)),
                      jnp.zeros((1, args.pred_horizon, args.act_dim)), jnp.zeros((1,), jnp.int32))
  return model.apply, params


def make_unguided(apply_fn: Callable, args: argparse.Namespace, *, method: str,
                  num_inference_steps: int | None) -> Callable:
  """jit ``fn(params, cond (B, C), key) -> chunks (B, T_p, A)`` without guidance."""
  schedule = make_schedule("squaredcos_cap_v2", args.diffusion_steps)

  def fn(params, cond, key):
    return sample(apply_fn, params, cond, key, schedule, action_shape=(args.pred_horizon, args.act_dim),
                  method=method, num_inference_steps=num_inference_steps)

  return jax.jit(fn)


def make_guided(apply_fn: Callable, classifier_apply: Callable, args: argparse.Namespace, *, method: str,
                num_inference_steps: int | None, static_mask: np.ndarray | None = None) -> Callable:
  """jit ``fn(params, guide_params, w_sr, w_fr, cond, key, mask (S,)) -> chunks``.

  Classifier parameters and weights are traced, as in the sweep's evaluator. With
  ``static_mask`` the mask argument is ignored and that numpy mask is compiled in as a constant.
  """
  schedule = make_schedule("squaredcos_cap_v2", args.diffusion_steps)
  obs_shape = (args.obs_horizon, args.obs_dim)

  def fn(params, guide_params, w_sr, w_fr, cond, key, mask):
    guidance = make_guidance(classifier_apply, guide_params, w_sr, w_fr, obs_shape=obs_shape)
    mask = jnp.asarray(static_mask) if static_mask is not None else mask
    return sample(apply_fn, params, cond, key, schedule, action_shape=(args.pred_horizon, args.act_dim),
                  method=method, num_inference_steps=num_inference_steps, guidance=guidance, guide_mask=mask)

  return jax.jit(fn)


# --- figure ----------------------------------------------------------------------------------------

def _masks(args) -> dict[str, np.ndarray]:
  return {k: make_guide_mask(k, args.diffusion_steps, args.num_inference_steps)
          for k in ("none", "constant", "alternating")}


def run(args: argparse.Namespace) -> dict[str, Any]:
  env = common.setup(args, "Sampler throughput and guidance overhead (benchmarks/sampler.py)")
  key = jax.random.key(args.seed)
  key_net, key_cls, key_cond, key_sample = jax.random.split(key, 4)
  nets = {impl: make_network(args, impl) for impl in ("im2col", "xla")}
  params = init_network(nets["im2col"], args, key_net)
  cls_apply, guide_params = init_classifier(args, key_cls)
  n_params = common.param_count(params)
  steps = args.num_inference_steps or args.diffusion_steps
  print(f"network: ConditionalUnet1D down_dims={tuple(args.down_dims)}, {n_params:,} parameters "
        f"(reference: 65,878,279), obs {args.obs_dim} x T_o {args.obs_horizon}, action {args.act_dim} x "
        f"T_p {args.pred_horizon}; {args.method.upper()} {steps} steps; RANDOM (untrained) weights of the "
        f"U-Net and of the guide classifier {tuple(args.guide_hidden)}: timing only.\n", flush=True)
  masks = _masks(args)
  w_sr, w_fr = jnp.float32(W_SR), jnp.float32(W_FR)
  sampler_kw = dict(method=args.method, num_inference_steps=args.num_inference_steps)
  unguided = {impl: make_unguided(nets[impl].apply, args, **sampler_kw) for impl in nets}
  guided = make_guided(nets[args.conv_impl].apply, cls_apply, args, **sampler_kw)
  static_alt = make_guided(nets[args.conv_impl].apply, cls_apply, args, static_mask=masks["alternating"],
                           **sampler_kw)
  cond_dim = args.obs_horizon * args.obs_dim
  result = {"figure": "sampler", "env": env, "flags": vars(args), "num_params": n_params,
            "weights": "random (untrained)", "groups": {}, "conv": {}, "memory": {}}

  unknown = set(args.parts) - {"throughput", "conv"}
  if unknown:
    raise ValueError(f"--parts: unknown {sorted(unknown)}; expected throughput, conv")
  batches = sorted(set(args.batches) | set(args.guided_batches) | set(args.static_mask_batches))
  if "throughput" not in args.parts:
    batches = []
  for b in batches:
    cond = common.random_cond(key_cond, b, cond_dim)
    base = unguided[args.conv_impl]
    variants = [common.Variant("unguided", lambda c=cond: base(params, c, key_sample), base)]
    if b in args.guided_batches or b in args.static_mask_batches:
      for kind in ("none", "constant", "alternating"):
        m = jnp.asarray(masks[kind])
        variants.append(common.Variant(
            f"guided/{kind}", lambda c=cond, m=m: guided(params, guide_params, w_sr, w_fr, c, key_sample, m),
            guided))
    if b in args.static_mask_batches:
      variants.append(common.Variant(
          "guided/alternating (static mask)",
          lambda c=cond: static_alt(params, guide_params, w_sr, w_fr, c, key_sample, None), static_alt))
    res = common.run_group(variants, args, label=f"batch {b}")
    res["compiled_bytes"] = {"unguided": common.compiled_bytes(base, params, cond, key_sample)}
    if len(variants) > 1:
      res["compiled_bytes"]["guided"] = common.compiled_bytes(
          guided, params, guide_params, w_sr, w_fr, cond, key_sample, jnp.asarray(masks["constant"]))
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["groups"][str(b)] = res
    med = res["stats"]["unguided"]["median"]
    print(f"batch {b}: unguided {common.fmt_spread(res['stats']['unguided'])} per call, "
          f"{common.fmt_rate(b / med)} chunks/s", flush=True)
    common.write_json(args.out, result)

  for b in (args.conv_batches if "conv" in args.parts else ()):
    cond = common.random_cond(key_cond, b, cond_dim)
    variants = [common.Variant(impl, lambda c=cond, f=unguided[impl]: f(params, c, key_sample), unguided[impl])
                for impl in ("im2col", "xla")]
    res = common.run_group(variants, args, label=f"conv batch {b}")
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["conv"][str(b)] = res
    common.write_json(args.out, result)

  result["memory"] = {"peak_bytes": common.peak_bytes(),
                      "largest_batch": max(batches + list(args.conv_batches if "conv" in args.parts else ()), default=0)}
  if args.profile_dir:
    result["profile"] = profile_guided(args, guided, params, guide_params, w_sr, w_fr, key_cond, key_sample,
                                       masks["alternating"])
  print()
  return common.finish(args.out, result, report(result, args))


def profile_guided(args, guided, params, guide_params, w_sr, w_fr, key_cond, key_sample, mask) -> dict:
  """One warmed-up guided (alternating) call at --profile_batch under ``jax.profiler.trace``."""
  b = args.profile_batch
  cond = common.random_cond(key_cond, b, args.obs_horizon * args.obs_dim)
  call = lambda: guided(params, guide_params, w_sr, w_fr, cond, key_sample, jnp.asarray(mask))
  common.timed_call(call)  # compiled outside the trace
  try:
    with jax.profiler.trace(args.profile_dir):
      seconds = common.timed_call(call)
  except Exception as e:  # a missing profiler backend (e.g. CUPTI) must not lose the figures
    print(f"profile: failed ({type(e).__name__}: {e})", flush=True)
    return {"dir": args.profile_dir, "batch": b, "error": repr(e)}
  print(f"profile: one guided/alternating call at batch {b} ({common.fmt_s(seconds)}) traced to "
        f"{args.profile_dir}", flush=True)
  return {"dir": args.profile_dir, "batch": b, "seconds": seconds}


# --- report ----------------------------------------------------------------------------------------

def report(result: dict, args: argparse.Namespace) -> str:
  """The markdown tables of the figure."""
  env = result["env"]
  steps = args.num_inference_steps or args.diffusion_steps
  out = [f"## Sampler: {args.method.upper()} {steps} steps, ConditionalUnet1D {result['num_params']:,} params "
         f"(random weights), conv_impl {args.conv_impl}, on {env['device_kind']} ({env['backend']}), jax {env['jax']}",
         "", "Time per call: median [min, max] over the timed rounds; first call includes compilation.", ""]
  rows = []
  for b, g in result["groups"].items():
    st = g["stats"]["unguided"]
    mem = (g["compiled_bytes"] or {}).get("unguided") or {}
    rows.append([b, common.fmt_spread(st), common.fmt_rate(int(b) / st["median"]),
                 common.fmt_s(g["warmup_s"]["unguided"][0]), common.fmt_bytes(mem.get("temp")),
                 common.fmt_bytes(g["peak_bytes_so_far"]), g["rounds"]])
  out.append(common.markdown_table(
      ["batch", "time / call", "chunks / s", "first call", "XLA temp memory", "peak device memory so far",
       "rounds"], rows))

  rows = []
  for b, g in result["groups"].items():
    if "guided/constant" not in g["times_s"]:
      continue
    t = g["times_s"]
    row = [b, common.fmt_spread(g["stats"]["unguided"])]
    for kind in ("none", "constant", "alternating"):
      r = common.ratio_stats(t[f"guided/{kind}"], t["unguided"])
      target = TARGETS.get(kind)
      verdict = ""
      if target is not None and int(b) >= TARGET_MIN_BATCH:
        verdict = " ok" if r["of_medians"] <= target else " MISS"
      row.append(f"{r['of_medians']:.3f}x [{r['min']:.3f}, {r['max']:.3f}]"
                 + (f" (<= {target}{verdict})" if target is not None and int(b) >= TARGET_MIN_BATCH else ""))
    static = "guided/alternating (static mask)"
    if static in t:
      r = common.ratio_stats(t[static], t["unguided"])
      row.append(f"{r['of_medians']:.3f}x [{r['min']:.3f}, {r['max']:.3f}]")
    else:
      row.append("-")
    rows.append(row)
  if rows:
    out += ["", "Guided / unguided time (ratio of medians [min, max] of the per-round ratios); one compiled "
            "guided sampler with a traced mask serves none / constant / alternating. Targets at batch >= "
            f"{TARGET_MIN_BATCH}: alternating <= {TARGETS['alternating']}x, constant <= {TARGETS['constant']}x.", ""]
    out.append(common.markdown_table(
        ["batch", "unguided time", "mask none", "constant (PPGuide-CG)", "alternating (PPGuide)",
         "alternating, static mask"], rows))

  rows = []
  for b, g in result["conv"].items():
    t = g["times_s"]
    r = common.ratio_stats(t["xla"], t["im2col"])
    rows.append([b, common.fmt_spread(g["stats"]["im2col"]), common.fmt_spread(g["stats"]["xla"]),
                 f"{r['of_medians']:.3f}x [{r['min']:.3f}, {r['max']:.3f}]",
                 "im2col" if r["of_medians"] > 1 else "xla"])
  if rows:
    out += ["", "conv_impl, unguided sampler (same parameters):", ""]
    out.append(common.markdown_table(["batch", "im2col", "xla", "xla / im2col", "faster"], rows))
  mem = result["memory"]
  out += ["", f"Peak device memory in use (allocator, whole process, up to batch {mem['largest_batch']}): "
          f"{common.fmt_bytes(mem['peak_bytes'])}."]
  out += common.group_notes(result["groups"])
  return "\n".join(out)


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
