"""Figure 2: DDIM with 10 and 16 steps against DDPM with 100: speed, and success on trained checkpoints.

    python -m benchmarks.ddim --out=$OUT/ddim.json                                  # speed
    python -m benchmarks.ddim --parts=success --workdir=workdir/square_full --out=$OUT/ddim_success.json
    python -m benchmarks.ddim --parts=success --workdir=workdir/square_full --ddim_steps= [--deterministic=false]
                                                 # DDPM only: a rerun of the sweep's DP test episodes

speed: the reference ConditionalUnet1D with random (untrained) weights, unguided, at each batch
of --batches; the samplers are timed side by side (interleaved) in one process.

success: the trained evaluation checkpoints of a sweep's work directory (its config.json and
policy series), unguided (DP), each sampler on the same test episodes (the sweep's test seeds,
so the DDPM row equals the sweep's DP test numbers when the sweep ran DDPM), with 95% Wilson
intervals and the exact McNemar p-value against DDPM on the paired episodes.
"""
from __future__ import annotations

import argparse
import os
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import common
from benchmarks import sampler as sampler_bench

NOTE = ("Success rates on trained checkpoints: python -m benchmarks.ddim --parts=success "
        "--workdir=<a finished sweep's workdir>.")


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batches", type=common.int_list, default=(256, 1024))
  p.add_argument("--ddim_steps", type=common.int_list, default=(10, 16), help="DDIM inference step counts")
  p.add_argument("--parts", type=common.str_list, default=("speed",), help="speed, success (comma-separated)")
  p.add_argument("--workdir", default=None, help="success: a sweep's work directory with a trained policy series")
  p.add_argument("--episodes", type=int, default=0, help="success: test episodes per checkpoint (0 = the "
                 "sweep's eval.test_episodes)")
  p.add_argument("--deterministic", type=common.bool_flag, default=True,
                 help="success: deterministic XLA:GPU kernels, as the sweep's default config.deterministic; "
                 "false measures XLA's default kernels (speed, and whether the episodes change)")
  common.add_network_flags(p)
  common.add_timing_flags(p, "ddim", max_group_s=120.0)
  return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict[str, Any]:
  unknown = set(args.parts) - {"speed", "success"}
  if unknown:
    raise SystemExit(f"--parts: unknown {sorted(unknown)}; expected speed and/or success")
  if "success" in args.parts and not args.workdir:
    raise SystemExit("--parts=success needs --workdir=<a sweep's work directory>")
  if "success" in args.parts and args.deterministic:  # before JAX starts (ppguide_jax/runtime.py)
    from ppguide_jax import runtime
    runtime.request_deterministic_gpu()
  result = {}
  if "speed" in args.parts:
    result["speed"] = run_speed(args)
  if "success" in args.parts:
    result["success"] = run_success(args)
  return result


def run_speed(args: argparse.Namespace) -> dict[str, Any]:
  env = common.setup(args, "DDIM vs DDPM sampling speed (benchmarks/ddim.py)")
  key_net, key_cond, key_sample = jax.random.split(jax.random.key(args.seed), 3)
  net = sampler_bench.make_network(args, args.conv_impl)
  params = sampler_bench.init_network(net, args, key_net)
  n_params = common.param_count(params)
  print(f"network: ConditionalUnet1D down_dims={tuple(args.down_dims)}, {n_params:,} parameters, "
        f"RANDOM (untrained) weights: timing only. {NOTE}\n", flush=True)
  fns = {f"DDPM {args.diffusion_steps}": sampler_bench.make_unguided(net.apply, args, method="ddpm",
                                                                    num_inference_steps=None)}
  for s in args.ddim_steps:
    fns[f"DDIM {s}"] = sampler_bench.make_unguided(net.apply, args, method="ddim", num_inference_steps=s)
  result = {"figure": "ddim", "env": env, "flags": vars(args), "num_params": n_params,
            "weights": "random (untrained)", "note": NOTE, "groups": {}}
  for b in sorted(args.batches):
    cond = common.random_cond(key_cond, b, args.obs_horizon * args.obs_dim)
    variants = [common.Variant(name, lambda f=f, c=cond: f(params, c, key_sample), f) for name, f in fns.items()]
    res = common.run_group(variants, args, label=f"batch {b}")
    res["peak_bytes_so_far"] = common.peak_bytes()
    result["groups"][str(b)] = res
    common.write_json(args.out, result)
  result["peak_bytes"] = common.peak_bytes()
  return common.finish(args.out, result, report(result, args))


def report(result: dict, args: argparse.Namespace) -> str:
  """Markdown table: batch x sampler -> time, chunks/s, speed-up over DDPM."""
  env = result["env"]
  ddpm = f"DDPM {args.diffusion_steps}"
  rows = []
  for b, g in result["groups"].items():
    for name, st in g["stats"].items():
      r = common.ratio_stats(g["times_s"][ddpm], g["times_s"][name])
      rows.append([b, name, common.fmt_spread(st), common.fmt_rate(int(b) / st["median"]),
                   f"{r['of_medians']:.2f}x [{r['min']:.2f}, {r['max']:.2f}]", g["rounds"]])
  out = [f"## DDIM vs DDPM, ConditionalUnet1D {result['num_params']:,} params (random weights), unguided, "
         f"on {env['device_kind']} ({env['backend']}), jax {env['jax']}", "",
         common.markdown_table(["batch", "sampler", "time / call (median [min, max])", "chunks / s",
                                "speed-up vs DDPM (median [min, max])", "rounds"], rows),
         "", f"Peak device memory in use: {common.fmt_bytes(result['peak_bytes'])}.", "", f"Note: {NOTE}"]
  out += common.group_notes(result["groups"])
  return "\n".join(out)


def run_success(args: argparse.Namespace) -> dict[str, Any]:
  """DP success of the sweep's evaluation checkpoints with each sampler, on the same test episodes."""
  import time

  import numpy as np

  from ppguide_jax import checkpoint
  from ppguide_jax.diffusion.policy import DiffusionPolicy
  from ppguide_jax.pipeline import api
  from ppguide_jax import report as report_lib
  from ppguide_jax.evaluate.methods import get_method

  env_info = common.setup(args, "DDIM vs DDPM success on trained checkpoints (benchmarks/ddim.py)")
  cfg, wd = common.open_trained_workdir(args.workdir)
  base_sampler = (cfg.policy.sampler, cfg.policy.num_inference_steps)
  n = args.episodes or cfg.eval.test_episodes
  epochs = tuple(cfg.eval.epochs)
  keys = api.episode_keys(cfg, 1, n)  # the sweep's test seeds
  env = api.make_task_env(cfg)
  variants = [("ddpm", None)] + [("ddim", s) for s in args.ddim_steps]
  result = {"figure": "ddim_success", "env": env_info, "flags": vars(args), "task": cfg.task, "epochs": epochs,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "episodes": n, "sweep_sampler": list(base_sampler), "rows": {}}
  success = {}
  for sampler, steps in variants:
    name = f"DDPM {cfg.policy.num_train_steps}" if sampler == "ddpm" else f"DDIM {steps}"
    with cfg.unlocked():
      cfg.policy.sampler, cfg.policy.num_inference_steps = sampler, steps
    policy = DiffusionPolicy(api.policy_config(cfg, env))
    params = api.load_policy_series(policy, wd.done_dir("policy"), epochs)
    guide = api.guide_params_like(cfg, policy)  # zeros: DP never calls the classifier
    fn = api.make_evaluator(cfg, env, policy, 1)
    mask = jnp.asarray(get_method("DP").guide_mask(cfg.policy.num_train_steps, steps))
    start = time.perf_counter()
    out = api.run_cell(fn, params, guide, mask, keys, 0, 0.0, 0.0, cfg.eval.chunk, name)
    wall = time.perf_counter() - start
    success[name] = out
    result["rows"][name] = {"success_by_epoch": out.mean(axis=1).tolist(), "wall_s_incl_compile": wall,
                            "success": out.astype(int).tolist()}
    print(f"{name}: success {out.mean():.3f} over {out.size} episodes in {wall:.1f} s (incl. compile)", flush=True)
    common.write_json(args.out, result)
  ref = next(iter(success))
  sweep_dp = os.path.join(wd.done_dir("evaluation"), "DP.npz")
  if base_sampler == ("ddpm", None) and wd.record("evaluation") is not None and os.path.exists(sweep_dp):
    same = bool(np.array_equal(checkpoint.load_arrays(sweep_dp)["test"][:, :n].astype(bool), success[ref][:, :n]))
    result["ddpm_equals_sweep_dp"] = same
    print(f"{ref} rows equal the sweep's DP test results: {same}")
  rows = []
  for ci, epoch in enumerate(epochs):
    for name, out in success.items():
      k = int(out[ci].sum())
      lo, hi = report_lib.wilson_interval(k, n)
      p = report_lib.mcnemar_exact(success[ref][ci], out[ci]) if name != ref else float("nan")
      rows.append([epoch, name, f"{k}/{n}", f"{k / n:.1%}", f"[{lo:.1%}, {hi:.1%}]",
                   f"{(k - int(success[ref][ci].sum())) / n:+.1%}", "-" if name == ref else f"{p:.3f}",
                   f"{result['rows'][name]['wall_s_incl_compile']:.1f}"])
  table = [f"## DP success with DDPM vs DDIM, {cfg.task}, trained checkpoints of {args.workdir}, "
           f"on {env_info['device_kind']} ({env_info['backend']}), jax {env_info['jax']}", "",
           common.markdown_table(["epoch", "sampler", "successes", "rate", "95% Wilson", f"vs {ref}",
                                  f"McNemar p vs {ref}", "wall s, all epochs (incl. compile)"], rows)]
  return common.finish(args.out, result, "\n".join(table))


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
