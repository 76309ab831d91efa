"""The bf16 success gate: DP success with a bfloat16 U-Net against float32, on the sweep's own test seeds.

    python -m benchmarks.bf16_gate --workdir=workdir/square_full --out=$OUT/bf16_gate.json

DP runs exactly as the sweep's evaluation runs it (``api.make_evaluator`` with the config's
lanes, chunk and test seeds) on the trained evaluation checkpoints of --workdir, with
``policy.inference_dtype`` bfloat16; the float32 outcomes are the sweep's finished DP results
(``DP.npz`` of its evaluation, finished or partial, when it holds the same test seeds), or are run
here when there are none. Printed: the paired difference bf16 - float32 with its 95% interval
(``benchmarks.evaluation.bf16_gate``: PASS when it lies within +-3 points on >= 1000 test seeds per
checkpoint), and each run's episodes/s (compile included).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks.evaluation import bf16_gate
from ppguide_jax import checkpoint
from ppguide_jax.pipeline import api
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.evaluate.methods import get_method
from ppguide_jax.evaluate import call_shape


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", required=True, help="a sweep whose policy stage is finished")
  p.add_argument("--episodes", type=int, default=0, help="test seeds per checkpoint (0: the config's eval.test_episodes)")
  p.add_argument("--rerun_float32", type=common.bool_flag, default=False,
                 help="run float32 here even when the sweep has DP's test outcomes")
  p.add_argument("--matmul_precision", default="default", choices=("default", "high", "highest"))
  p.add_argument("--out", default=os.path.join("benchmarks", "results", "bf16_gate.json"))
  return p.parse_args(argv)


def _sweep_dp(wd, cfg, n: int):
  """The sweep's DP test outcomes (C, n) if its evaluation (finished, else partial) has them for n seeds."""
  folder = wd.current_dir("evaluation")
  path = os.path.join(folder, "DP.npz") if folder else ""
  if path and os.path.exists(path):
    test = checkpoint.load_arrays(path)["test"]
    if test.shape == (len(tuple(cfg.eval.epochs)), n):
      return np.asarray(test, bool), path
  return None, ""


def run(args: argparse.Namespace) -> dict:
  info = common.setup(args, "bf16 gate: DP success, bfloat16 U-Net vs float32, the sweep's test seeds")
  cfg, wd = common.open_trained_workdir(args.workdir)
  n = int(args.episodes or cfg.eval.test_episodes)
  epochs = tuple(cfg.eval.epochs)
  env = api.make_task_env(cfg)
  base = api.policy_config(cfg, env)
  method = get_method("DP")
  ndev = len(jax.local_devices())
  batch, lanes = call_shape(cfg, n, ndev)
  keys = api.episode_keys(cfg, 1, n)
  outcomes, runs = {}, {}
  f32, source = (None, "") if args.rerun_float32 else _sweep_dp(wd, cfg, n)
  if f32 is not None:
    outcomes["float32"] = f32
    runs["float32"] = {"source": source}
    print(f"float32: the sweep's DP test outcomes ({source})", flush=True)
  for dtype in ("float32", "bfloat16"):
    if dtype in outcomes:
      continue
    policy = DiffusionPolicy(dataclasses.replace(base, inference_dtype=dtype))
    params = api.load_policy_series(policy, wd.done_dir("policy"), epochs)
    guides = api.guide_params_like(cfg, policy)
    mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
    fn = api.make_evaluator(cfg, env, policy, method.stochastic_steps(cfg.eval.ss_steps),
                                 num_lanes=lanes, num_groups=ndev if lanes else 1)
    start = time.time()
    out = api.run_cell(fn, params, guides, mask, keys, 0, 0.0, 0.0, cfg.eval.chunk, f"DP {dtype}", batch=batch)
    wall = time.time() - start
    outcomes[dtype] = np.asarray(out, bool)
    runs[dtype] = {"source": "run here", "wall_s": wall, "episodes_per_s": out.size / wall}
    print(f"{dtype}: {out.size} episodes in {wall:.1f} s ({out.size / wall:.1f} episodes/s, compile included), "
          f"success {out.mean():.3f}", flush=True)
  gate = bf16_gate(outcomes["float32"], outcomes["bfloat16"])
  success = {k: [float(x) for x in v.mean(axis=1)] for k, v in outcomes.items()}
  result = {"figure": "bf16_gate", "env": info, "flags": vars(args), "workdir": os.path.abspath(args.workdir),
            "epochs": list(epochs), "seeds": n, "lanes": lanes, "chunk": int(cfg.eval.chunk), "runs": runs,
            "success_by_epoch": success, "gate": gate}
  verdict = (("PASS" if gate["passed"] else "FAIL") if gate["enough_seeds"]
             else f"no verdict (needs >= 1000 seeds per checkpoint, has {n})")
  lines = [f"## bf16 gate on {args.workdir}: DP on {n} test seeds x checkpoints {epochs}, on {info['device_kind']}, "
           f"jax {info['jax']}", "",
           "| dtype | success by checkpoint | source |", "| --- | --- | --- |"]
  for k in ("float32", "bfloat16"):
    lines.append(f"| {k} | {' / '.join(f'{100 * s:.1f}%' for s in success[k])} | {runs[k]['source']} |")
  lines += ["", f"bf16 - float32 = {100 * gate['diff']:+.1f} points [{100 * gate['ci_low']:+.1f}, "
                f"{100 * gate['ci_high']:+.1f}] over {gate['n']} pairs ({gate['n_better']} better, {gate['n_worse']} "
                f"worse): {verdict} (interval within +-{gate['points']:g} points)."]
  return common.finish(args.out, result, "\n".join(lines))


main = common.main_of(parse_args, run)


if __name__ == "__main__":
  main()
