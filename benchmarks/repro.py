"""Reproducibility of closed-loop rollouts, and what deterministic GPU kernels cost.

    python -m benchmarks.repro --deterministic=true  --out=$OUT/repro_det_1.json
    python -m benchmarks.repro --deterministic=true  --out=$OUT/repro_det_2.json
    python -m benchmarks.repro --deterministic=false --out=$OUT/repro_nondet_1.json
    python -m benchmarks.repro --compare $OUT/repro_*.json      # table: digests and times

One process runs the same compiled PPGuide evaluator (the sweep's per-episode structure:
alternating guidance through the classifier gradient, reference U-Net, random weights from
--seed, ``square``, --batch episodes of --horizon steps) --calls times on the same keys and
records, per call, the wall time (the first includes compilation) and a SHA-256 digest of
everything the rollout returns (success, success step, every bag's observation and action
chunks). Identical digests across calls and processes mean bitwise-identical episodes.

``--xla_gpu_deterministic_ops`` must be set before JAX starts, so the two kernel choices run in
separate processes: their time ratio is a ratio of medians across processes, not interleaved
rounds (say so when quoting it). On CPU the flag has no effect.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import time
from typing import Any


def parse_args(argv=None) -> argparse.Namespace:
  from benchmarks import common
  from benchmarks import rollout as rollout_bench
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--deterministic", type=common.bool_flag, default=True,
                 help="--xla_gpu_deterministic_ops=true (the sweep's default config.deterministic)")
  p.add_argument("--env", default="square")
  p.add_argument("--batch", type=int, default=1024, help="parallel episodes")
  p.add_argument("--horizon", type=int, default=100, help="control steps per episode")
  p.add_argument("--calls", type=int, default=3, help="calls of the compiled evaluator in this process")
  p.add_argument("--action_horizon", type=int, default=8, help="T_a")
  p.add_argument("--num_classifiers", type=int, default=4)
  p.add_argument("--compare", nargs="*", default=None, metavar="JSON",
                 help="print the comparison table of earlier runs' JSON files and exit (no JAX)")
  rollout_bench._add_policy_flags(p)
  common.add_timing_flags(p, "repro", max_group_s=0.0)
  return p.parse_args(argv)


def digest(tree: Any) -> str:
  """SHA-256 over the bytes, shapes and dtypes of every leaf of ``tree`` (fixed leaf order)."""
  import jax
  import numpy as np
  h = hashlib.sha256()
  for leaf in jax.tree_util.tree_leaves(tree):
    a = np.asarray(leaf)
    h.update(f"{a.shape}{a.dtype}".encode())
    h.update(np.ascontiguousarray(a).tobytes())
  return h.hexdigest()


def run(args: argparse.Namespace) -> dict[str, Any]:
  if args.deterministic:  # before JAX starts
    from ppguide_jax import runtime
    runtime.request_deterministic_gpu()
  import jax
  import jax.numpy as jnp
  import numpy as np

  from benchmarks import common
  from benchmarks import rollout as rollout_bench
  from ppguide_jax.diffusion.sampler import make_guide_mask

  if args.calls < 2:
    raise SystemExit(f"--calls must be >= 2 to compare calls, got {args.calls}")
  env_info = common.setup(args, "Rollout reproducibility and deterministic kernels (benchmarks/repro.py)")
  env = rollout_bench.make_task_env(args.env, args.horizon)
  key_net, key_guide, key_ep = jax.random.split(jax.random.key(args.seed), 3)
  policy = rollout_bench.make_policy(env, args)
  params = rollout_bench.random_policy_params(policy, key_net)
  cls_apply, guide_params = rollout_bench.random_guides(policy, args, key_guide)
  evaluator = rollout_bench.make_guided_evaluator(env, policy, cls_apply, args.horizon)
  b = args.batch
  keys = jax.random.split(key_ep, b)
  z_idx = jnp.arange(b, dtype=jnp.int32) % args.num_classifiers
  w_sr = jnp.full((b,), rollout_bench.W_SR, jnp.float32)
  w_fr = jnp.full((b,), rollout_bench.W_FR, jnp.float32)
  mask = jnp.asarray(make_guide_mask("alternating", policy.config.num_train_steps))
  result = {"figure": "repro", "env": env_info, "flags": vars(args), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "weights": "random (untrained)", "calls": []}
  for i in range(args.calls):
    start = time.perf_counter()
    out = jax.block_until_ready(evaluator(params, guide_params, keys, z_idx, w_sr, w_fr, mask))
    wall = time.perf_counter() - start
    d = digest(out)
    result["calls"].append({"wall_s": wall, "digest": d, "success_rate": float(np.asarray(out.success).mean())})
    print(f"call {i}: {wall:.2f} s{' (incl. compile)' if i == 0 else ''}, digest {d[:16]}", flush=True)
    common.write_json(args.out, result)
  digests = {c["digest"] for c in result["calls"]}
  result["same_within_process"] = len(digests) == 1
  later = [c["wall_s"] for c in result["calls"][1:]]
  result["median_s_after_first"] = statistics.median(later)
  print(f"deterministic={args.deterministic}: {len(digests)} distinct digest(s) over {args.calls} calls; "
        f"median {result['median_s_after_first']:.2f} s per {b} x {args.horizon}-step batch after the first")
  common.write_json(args.out, result)
  return result


def compare(paths) -> str:
  """Markdown table of earlier runs: kernels, digests per call, median time; cross-process checks."""
  runs = []
  for p in paths:
    with open(p) as f:
      runs.append((os.path.basename(p), json.load(f)))
  if not runs:
    raise SystemExit("--compare: no JSON files given")
  rows = ["| run | kernels | device | calls | distinct digests | first digest | median s after the first call |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
  by_kind: dict[bool, list] = {True: [], False: []}
  for name, r in runs:
    det = bool(r["flags"]["deterministic"])
    ds = [c["digest"] for c in r["calls"]]
    med = r.get("median_s_after_first")
    by_kind[det].append((ds, med))
    rows.append(f"| {name} | {'deterministic' if det else 'XLA default'} | {r['env']['device_kind']} | {len(ds)} | "
                f"{len(set(ds))} | {ds[0][:16]} | {'-' if med is None else f'{med:.2f}'} |")
  lines = rows + [""]
  for det, items in by_kind.items():
    if items:
      every = {d for ds, _ in items for d in ds}
      lines.append(f"- {'deterministic' if det else 'XLA default'} kernels: {len(every)} distinct digest(s) over "
                   f"{sum(len(ds) for ds, _ in items)} calls in {len(items)} process(es)")
  meds = {det: [m for _, m in items if m is not None] for det, items in by_kind.items()}
  if meds[True] and meds[False]:
    ratio = statistics.median(meds[True]) / statistics.median(meds[False])
    lines.append(f"- deterministic / default time: {ratio:.3f}x (medians of separate processes)")
  return "\n".join(lines)


def main(argv=None) -> None:
  args = parse_args(argv)
  if args.compare is not None:
    print(compare(args.compare))
    return
  run(args)


if __name__ == "__main__":
  main(sys.argv[1:])
