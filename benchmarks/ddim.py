"""Figure 2 (speed half): DDIM with 10 and 16 steps against DDPM with 100, chunks per second.

    python -m benchmarks.ddim --out=$OUT/ddim.json

The reference ConditionalUnet1D with random (untrained) weights, unguided, at each batch of
--batches; the samplers are timed side by side (interleaved) in one process. The success-rate
half of the figure comes from the sweep, not from here (see NOTE).
"""
from __future__ import annotations

import argparse
from typing import Any

import jax

from benchmarks import common
from benchmarks import sampler as sampler_bench

NOTE = ("Success rates of DDIM vs DDPM are not measured here: they come from the sweep on trained "
        "checkpoints, e.g. python -m experiments.sweep --config=configs/square.py "
        "--config.policy.sampler=ddim --config.policy.num_inference_steps=10 --workdir=workdir/square_ddim10 "
        "(and =16), against the DDPM run of configs/square.py.")


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batches", type=common.int_list, default=(256, 1024))
  p.add_argument("--ddim_steps", type=common.int_list, default=(10, 16), help="DDIM inference step counts")
  common.add_network_flags(p)
  common.add_timing_flags(p, "ddim", max_group_s=120.0)
  return p.parse_args(argv)


def run(args: argparse.Namespace) -> dict[str, Any]:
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
  print(report(result, args))
  common.write_json(args.out, result)
  print(f"\nwrote {args.out}")
  return result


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
  notes = [f"batch {b}: {g['note']}" for b, g in result["groups"].items() if g["note"]]
  if notes:
    out += ["", "Notes: " + "; ".join(notes)]
  return "\n".join(out)


def main(argv=None):
  run(parse_args(argv))


if __name__ == "__main__":
  main()
