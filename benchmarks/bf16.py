"""The sampler in bfloat16 against float32, and both against the card's limit.

    python -m benchmarks.bf16 --out=$OUT/bf16.json

With random (untrained) weights, which is all timing needs: the policy's own sampling path
(``DiffusionPolicy.sample_chunk``, unguided DDPM, 100 steps, the reference ConditionalUnet1D)
with ``inference_dtype`` "float32" and "bfloat16", timed side by side (interleaved rounds) at
each batch of --batches. Printed per batch: chunks/s of both, the speed-up (target: bf16 >=
1.8x float32 at batch >= 1024, ok / MISS), the max abs difference of the two samplers' chunks
drawn from the same condition and key (normalised actions, in [-1, 1]), and the achieved
TFLOP/s with its share of the card's dense peak for the dtype used (float32 matmuls run as
TF32 under the default matmul precision). The FLOP count is XLA's cost analysis of one float32
U-Net evaluation (XLA counts a loop body once, so the sampler's scan is not analysed as a
whole) times the denoising steps; the bf16 graph does the same matmuls (its own count, a little
higher because converts count as flops, is printed too). --profile_dir traces one warmed-up
bf16 call at --profile_batch, to explain a missed target.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyConfig, PolicyParams

TARGET_SPEEDUP, TARGET_MIN_BATCH = 1.8, 1024
DTYPES = ("float32", "bfloat16")
# Dense (no sparsity) peak TFLOP/s by card; float32 matmuls under the default precision run as TF32.
PEAKS = {"H100 SXM / H200": {"tf32": 494.7, "float32": 66.9, "bfloat16": 989.4},
         "H100 PCIe": {"tf32": 378.0, "float32": 51.2, "bfloat16": 756.0}}


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batches", type=common.int_list, default=(256, 1024, 4096))
  p.add_argument("--method", default="ddpm", choices=("ddpm", "ddim"))
  p.add_argument("--num_inference_steps", type=int, default=None, help="S (default: all N steps)")
  p.add_argument("--profile_dir", default="", help="if set, jax.profiler.trace of one bf16 call")
  p.add_argument("--profile_batch", type=int, default=1024)
  common.add_network_flags(p)
  common.add_timing_flags(p, "bf16", max_group_s=120.0)
  return p.parse_args(argv)


def make_policy(args: argparse.Namespace, dtype: str) -> DiffusionPolicy:
  return DiffusionPolicy(PolicyConfig(
      obs_dim=args.obs_dim, act_dim=args.act_dim, obs_horizon=args.obs_horizon, pred_horizon=args.pred_horizon,
      action_horizon=min(8, args.pred_horizon - args.obs_horizon + 1), down_dims=tuple(args.down_dims),
      diffusion_step_embed_dim=args.step_embed_dim, num_train_steps=args.diffusion_steps, sampler=args.method,
      num_inference_steps=args.num_inference_steps, conv_impl=args.conv_impl, inference_dtype=dtype))


def peak_for(device_kind: str) -> Optional[dict[str, float]]:
  """The dense peaks of a known card (by jax's device_kind), else None."""
  kind = device_kind.upper()
  if "H100" in kind and "PCIE" in kind:
    return PEAKS["H100 PCIe"]
  if "H100" in kind or "H200" in kind:
    return PEAKS["H100 SXM / H200"]
  return None


def unet_flops(policy: DiffusionPolicy, params: PolicyParams, batch: int) -> dict[str, float]:
  """XLA's flop count of one evaluation of the U-Net at ``batch``, float32 and bf16 graphs."""
  c = policy.config
  x = jax.ShapeDtypeStruct((batch, c.pred_horizon, c.act_dim), jnp.float32)
  t = jax.ShapeDtypeStruct((batch,), jnp.int32)
  cond = jax.ShapeDtypeStruct((batch, c.cond_dim), jnp.float32)
  out = {}
  for dtype in DTYPES:
    pol = DiffusionPolicy(dataclasses.replace(c, inference_dtype=dtype))
    net = pol.inference_params(params.net)
    ca = jax.jit(pol.inference_network.apply).lower(net, x, t, cond).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    out[dtype] = float(ca["flops"]) if ca and "flops" in ca else float("nan")
  return out


def run(args: argparse.Namespace) -> dict[str, Any]:
  env = common.setup(args, "bfloat16 vs float32 sampler (benchmarks/bf16.py)")
  key_net, key_cond, key_sample = jax.random.split(jax.random.key(args.seed), 3)
  policies = {d: make_policy(args, d) for d in DTYPES}
  c = policies["float32"].config
  ones, zeros = lambda n: jnp.ones((n,), jnp.float32), lambda n: jnp.zeros((n,), jnp.float32)
  params = PolicyParams(net=policies["float32"].init(key_net),
                        normalizer=Normalizer(ones(c.obs_dim), zeros(c.obs_dim), ones(c.act_dim), zeros(c.act_dim)))
  n_params = common.param_count(params.net)
  steps = c.num_sampling_steps
  print(f"network: ConditionalUnet1D down_dims={c.down_dims}, {n_params:,} parameters (reference: 65,878,279), "
        f"obs {c.obs_dim} x T_o {c.obs_horizon}, action {c.act_dim} x T_p {c.pred_horizon}; {args.method.upper()} "
        f"{steps} steps; RANDOM (untrained) weights: timing only.", flush=True)
  fns = {d: jax.jit(lambda p, cond, k, pol=policies[d]: pol.sample_chunk(p, cond, k)) for d in DTYPES}
  flops_one = unet_flops(policies["float32"], params, 1)
  per_chunk = flops_one['float32'] * steps
  print(f"XLA cost analysis: one U-Net evaluation = {flops_one['float32'] / 1e9:.4g} GFLOP per sample (float32 "
        f"graph; bf16 graph {flops_one['bfloat16'] / 1e9:.4g}, converts included), one {steps}-step chunk = "
        f"{per_chunk / 1e9:.4g} GFLOP.\n", flush=True)
  peaks = peak_for(env["device_kind"]) if env["backend"] == "gpu" else None
  f32_peak_key = "float32" if args.matmul_precision == "highest" else "tf32"
  result = {"figure": "bf16", "env": env, "flags": vars(args), "num_params": n_params, "weights": "random (untrained)",
            "flops_per_unet_eval_per_sample": flops_one, "flops_per_chunk": per_chunk, "peaks": peaks,
            "f32_peak": f32_peak_key, "groups": {}}
  for b in args.batches:
    cond = common.random_cond(key_cond, b, c.cond_dim)
    variants = [common.Variant(d, lambda d=d, cond=cond: fns[d](params, cond, key_sample), fns[d]) for d in DTYPES]
    res = common.run_group(variants, args, label=f"batch {b}")
    a32, a16 = (np.asarray(fns[d](params, cond, key_sample)) for d in DTYPES)
    res["max_abs_diff"] = float(np.max(np.abs(a16 - a32)))
    res["rms_diff"] = float(np.sqrt(np.mean((a16 - a32) ** 2)))
    res["out_dtype"] = str(a16.dtype)
    # FLOPs of a call: the batch-1 count times the batch. XLA's cost analysis of the batch-b program
    # itself undercounts on the GPU (2.8e11 at batch 1024 against 6.1e13, on an H100): it is kept
    # beside, not used.
    flops_b = per_chunk * b
    res["flops_per_call"] = flops_b
    res["flops_per_call_cost_analysis"] = unet_flops(policies["float32"], params, b)["float32"] * steps
    res["tflops"] = {d: flops_b / res["stats"][d]["median"] / 1e12 for d in DTYPES}
    res["compiled_bytes"] = {d: common.compiled_bytes(fns[d], params, cond, key_sample) for d in DTYPES}
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["groups"][str(b)] = res
    r = common.ratio_stats(res["times_s"]["float32"], res["times_s"]["bfloat16"])
    print(f"batch {b}: float32 {common.fmt_rate(b / res['stats']['float32']['median'])} chunks/s, bfloat16 "
          f"{common.fmt_rate(b / res['stats']['bfloat16']['median'])} chunks/s ({r['of_medians']:.2f}x), max abs "
          f"diff {res['max_abs_diff']:.4f}", flush=True)
    common.write_json(args.out, result)
  if args.profile_dir:
    result["profile"] = profile(args, fns["bfloat16"], params, c.cond_dim, key_cond, key_sample)
  print()
  return common.finish(args.out, result, report(result, args))


def profile(args, fn, params, cond_dim, key_cond, key_sample) -> dict:
  b = args.profile_batch
  cond = common.random_cond(key_cond, b, cond_dim)
  call = lambda: fn(params, cond, key_sample)
  common.timed_call(call)  # compiled outside the trace
  try:
    with jax.profiler.trace(args.profile_dir):
      seconds = common.timed_call(call)
  except Exception as e:  # a missing profiler backend must not lose the figures
    print(f"profile: failed ({type(e).__name__}: {e})", flush=True)
    return {"dir": args.profile_dir, "batch": b, "error": repr(e)}
  print(f"profile: one bf16 call at batch {b} ({common.fmt_s(seconds)}) traced to {args.profile_dir}", flush=True)
  return {"dir": args.profile_dir, "batch": b, "seconds": seconds}


def _share(tflops: float, peaks: Optional[dict], key: str) -> str:
  if not peaks:
    return f"{tflops:.2f}"
  return f"{tflops:.1f} ({tflops / peaks[key]:.0%} of {peaks[key]:.0f})"


def report(result: dict, args: argparse.Namespace) -> str:
  env, peaks = result["env"], result["peaks"]
  steps = args.num_inference_steps or args.diffusion_steps
  f32_key = result["f32_peak"]
  out = [f"## Sampler float32 vs bfloat16: {args.method.upper()} {steps} steps, ConditionalUnet1D "
         f"{result['num_params']:,} params (random weights), on {env['device_kind']} ({env['backend']}), jax {env['jax']}",
         "", f"FLOPs (XLA cost analysis, float32 graph): {result['flops_per_chunk'] / 1e9:.4g} GFLOP per chunk. "
         f"Dense peaks used: {'float32 as ' + f32_key.upper() + ', bfloat16' if peaks else 'none known for this device'}"
         f"{' ' + str(peaks) if peaks else ''}.", "",
         "Time per call: median [min, max] over interleaved rounds. Speed-up = float32 time / bf16 time "
         f"(ratio of medians [min, max] of the per-round ratios); target >= {TARGET_SPEEDUP}x at batch >= "
         f"{TARGET_MIN_BATCH}. Max abs diff: the two samplers' chunks from the same condition and key.", ""]
  rows = []
  for b, g in result["groups"].items():
    st, t = g["stats"], g["times_s"]
    r = common.ratio_stats(t["float32"], t["bfloat16"])
    verdict = ""
    if int(b) >= TARGET_MIN_BATCH:
      short = "" if r["of_medians"] >= TARGET_SPEEDUP else f", {TARGET_SPEEDUP - r['of_medians']:.2f}x short"
      verdict = f" ({'ok' if r['of_medians'] >= TARGET_SPEEDUP else 'MISS'}{short})"
    rows.append([b, common.fmt_spread(st["float32"]), common.fmt_rate(int(b) / st["float32"]["median"]),
                 common.fmt_spread(st["bfloat16"]), common.fmt_rate(int(b) / st["bfloat16"]["median"]),
                 f"{r['of_medians']:.2f}x [{r['min']:.2f}, {r['max']:.2f}]{verdict}",
                 f"{g['max_abs_diff']:.4f} (rms {g['rms_diff']:.4f})",
                 _share(g["tflops"]["float32"], peaks, f32_key), _share(g["tflops"]["bfloat16"], peaks, "bfloat16"),
                 g["rounds"]])
  out.append(common.markdown_table(
      ["batch", "float32 time", "float32 chunks/s", "bf16 time", "bf16 chunks/s", "speed-up", "max abs diff",
       "float32 TFLOP/s (share of peak)", "bf16 TFLOP/s (share of peak)", "rounds"], rows))
  out += common.group_notes(result["groups"])
  return "\n".join(out)


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
