"""Does guidance move the actions? A probe of a finished (or classifiers-complete) work directory.

  python -m experiments.probe_guidance --config=configs/square.py --workdir=workdir/square_full \
      --w_fr=0.3,1,3,10,30 --success_episodes=200

Samples --num_obs observation histories from the rollouts stage with the policy checkpoint of
--epoch, unguided and with PPGuide's alternating guidance at each w_fr (w_sr = --w_sr_ratio x
w_fr) from the same noise, and scores every chunk with the guide classifier of --z. With
--success_episodes > 0 it also runs that many of the sweep's test seeds per weight on every
evaluation checkpoint, DP first, as the sweep runs them (so DP's row equals the sweep's). Writes <workdir>/probe/probe.json and probe.md (atomically) and prints
the table. Needs the stages up to `classifiers`; it never reruns or changes them.
"""
import dataclasses
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags, logging
from ml_collections import config_flags

from ppguide_jax import checkpoint, runtime
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.evaluate import TEST_SPLIT, get_method
from ppguide_jax.guidance.probe import guidance_effect
from ppguide_jax.mil.relabel import nearest_z_index
from ppguide_jax.pipeline import api
from ppguide_jax.pipeline.errors import run_app
from ppguide_jax.mil.bags import flatten_instances

_CONFIG = config_flags.DEFINE_config_file("config", None, "Task config file, e.g. configs/square.py.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "The sweep's work directory (stages up to classifiers done).")
_EPOCH = flags.DEFINE_integer("epoch", None, "Policy checkpoint; default: the first of config.eval.epochs.")
_Z = flags.DEFINE_float("z", None, "Guide classifier's z threshold; default: PPGuide's chosen z if the "
                        "evaluation stage is done, else config.z_grid[0].")
_W_FR = flags.DEFINE_list("w_fr", ["0.3", "1", "3", "10", "30"], "FR repulsion strengths to probe.")
_W_SR_RATIO = flags.DEFINE_float("w_sr_ratio", 0.1, "w_sr = ratio x w_fr (the paper keeps w_sr << w_fr).")
_REPULSION = flags.DEFINE_enum("repulsion", "log_p", ["log_p", "log_not_p"],
                               "Repulsion objective: the paper's -log P(FR) or log(1 - P(FR)).")
_SHIFT = flags.DEFINE_list("shift", [], "Strengths in units of the x0 shift (make_guidance's shift) to probe "
                           "instead of raw weights; each row then has w_fr 1, w_sr = w_sr_ratio.")
_METHOD = flags.DEFINE_string("method", "PPGuide", "Whose guide mask to use (PPGuide, PPGuide-CG).")
_NUM_OBS = flags.DEFINE_integer("num_obs", 1024, "Observation histories sampled from the rollouts.")
_EPISODES = flags.DEFINE_integer("success_episodes", 0, "Test-seed episodes per weight (0: no rollouts).")
flags.mark_flags_as_required(["config", "workdir"])


@dataclasses.dataclass(frozen=True)
class Probe:
  """The probe's validated inputs: checkpoint, classifier, strengths and guide mask."""
  epoch: int
  z_i: int
  w_sr: np.ndarray                  # (W,) float32
  w_fr: np.ndarray                  # (W,) float32
  w_fr_values: list                 # (W,) as given
  shift_values: list                # (W,) or [] (raw weights)
  method: Any                       # evaluate.Method


def parse_probe(cfg, wd, root: str) -> Probe:
  """The flags checked against the work directory; raises ValueError / FileNotFoundError naming the flag."""
  api.require_stages(wd, root, ("policy", "rollouts", "classifiers"))
  epoch = int(_EPOCH.value if _EPOCH.value is not None else cfg.eval.epochs[0])
  saved = checkpoint.saved_steps(os.path.join(wd.done_dir("policy"), "series"))
  if epoch not in saved:
    raise ValueError(f"--epoch {epoch}: no such policy checkpoint; saved epochs are {saved}")
  z_grid = [float(z) for z in cfg.z_grid]
  z = _Z.value
  if z is None:
    ev = os.path.join(wd.done_dir("evaluation"), "PPGuide.npz")
    z = float(checkpoint.load_arrays(ev)["z"]) if wd.record("evaluation") and os.path.exists(ev) else z_grid[0]
  z_i = nearest_z_index(z_grid, z)
  if abs(z - z_grid[z_i]) > 1e-6:
    raise ValueError(f"--z {z}: not in config.z_grid {tuple(z_grid)}")
  shift_values = [float(v) for v in _SHIFT.value]
  if shift_values and (any(v <= 0 for v in shift_values) or not np.all(np.isfinite(shift_values))):
    raise ValueError(f"--shift must be finite positive strengths, got {_SHIFT.value}")
  w_fr_values = [1.0] * len(shift_values) if shift_values else [float(w) for w in _W_FR.value]  # as given
  w_fr = np.asarray(w_fr_values, np.float32)
  if w_fr.size == 0 or np.any(w_fr < 0) or not np.all(np.isfinite(w_fr)):
    raise ValueError(f"--w_fr must be finite non-negative strengths, got {_W_FR.value}")
  method = get_method(_METHOD.value)
  if not method.guided or method.stochastic_steps(cfg.eval.ss_steps) != 1:
    raise ValueError(f"--method {_METHOD.value}: expected a guided method without stochastic sampling")
  return Probe(epoch, z_i, (_W_SR_RATIO.value * w_fr).astype(np.float32), w_fr, w_fr_values, shift_values, method)


def probe_effect(cfg, wd, policy, probe: Probe, all_guides) -> tuple:
  """The chunk-level effect of guidance on --num_obs observation histories: (effect, from_success
  (O,) bool, wall seconds)."""
  c = policy.config
  params = jax.tree.map(lambda x: x[0], api.load_policy_series(policy, wd.done_dir("policy"), (probe.epoch,)))
  guide = jax.tree.map(lambda x: x[probe.z_i], all_guides)
  apply = api.guide_config(cfg).model().apply
  mask = jnp.asarray(probe.method.guide_mask(c.num_train_steps, c.num_inference_steps))
  bags = api.load_bags(wd.done_dir("rollouts"), cfg.mil.skip_calls)
  obs, _, valid = flatten_instances(bags)
  outcome = np.repeat(np.asarray(bags.success), bags.mask.shape[1])
  idx = np.flatnonzero(np.asarray(valid))
  key_pick, key_sample = jax.random.split(api.stage_key(cfg, "probe"))
  pick = np.sort(np.asarray(jax.random.choice(key_pick, idx, (min(_NUM_OBS.value, idx.size),), replace=False)))
  cond = jnp.asarray(np.asarray(obs)[pick].reshape(pick.size, c.cond_dim))
  shifts = np.asarray(probe.shift_values, np.float32) if probe.shift_values else None
  start = time.time()
  # Parameters as arguments, not closed over: XLA would embed 65M weights as constants.
  effect = jax.jit(lambda p, g, cd, k, a, b, m, sh: guidance_effect(
      policy, p, apply, g, cd, k, a, b, m, scale_by_sigma=cfg.eval.scale_by_sigma, repulsion=_REPULSION.value,
      shift=sh))(params, guide, cond, key_sample, jnp.asarray(probe.w_sr), jnp.asarray(probe.w_fr), mask,
                 None if shifts is None else jnp.asarray(shifts))
  return jax.device_get(effect), outcome[pick], time.time() - start


def effect_result(cfg, probe: Probe, effect, from_success, probe_s: float) -> dict:
  """probe.json's content: a row per strength and the unguided probabilities."""
  failed = lambda p: float(p[~from_success, 1].mean()) if np.any(~from_success) else float("nan")
  base = effect.base_probs
  rows = []
  for i in range(probe.w_fr.size):
    p = effect.probs[i]
    rows.append({"w_sr": _W_SR_RATIO.value * probe.w_fr_values[i], "w_fr": probe.w_fr_values[i],
                 "x0_shift": probe.shift_values[i] if probe.shift_values else float("nan"),
                 "shift_rms": float(effect.shift_rms[i].mean()),
                 "shift_over_spread": float(effect.shift_rms[i].mean() / effect.spread_rms.mean()),
                 "shift_rms_p90": float(np.quantile(effect.shift_rms[i], 0.9)),
                 "exec_shift_rms": float(effect.exec_shift_rms[i].mean()),
                 "p_sr": float(p[:, 0].mean()), "p_fr": float(p[:, 1].mean()), "p_fr_failed_bags": failed(p),
                 "class_changed": float(np.mean(p.argmax(-1) != base.argmax(-1)))})
  return {"epoch": probe.epoch, "z": float(cfg.z_grid[probe.z_i]), "method": probe.method.name,
          "num_obs": int(from_success.size), "repulsion": _REPULSION.value, "spread_rms": float(effect.spread_rms.mean()),
          "num_obs_from_failed_bags": int(np.sum(~from_success)), "scale_by_sigma": bool(cfg.eval.scale_by_sigma),
          "base_p_sr": float(base[:, 0].mean()), "base_p_fr": float(base[:, 1].mean()),
          "base_p_fr_failed_bags": failed(base), "rows": rows, "probe_wall_s": probe_s,
          "device": jax.devices()[0].device_kind, "jax": jax.__version__}


def success_rates(cfg, wd, env, policy, probe: Probe, all_guides, n: int) -> dict:
  """DP and each strength on the sweep's first ``n`` test seeds, as the sweep runs them.

  Every evaluation checkpoint stacked in one call, DP with the "none" mask. Closed-loop episodes
  turn last-bit differences of another program (one checkpoint instead of two, a zero-weight
  guided step instead of none) into other episodes, so only this form gives the sweep's DP row back.
  """
  c = policy.config
  w = probe.w_fr.size
  eval_epochs = [int(e) for e in cfg.eval.epochs]
  eval_params = api.load_policy_series(policy, wd.done_dir("policy"), eval_epochs)
  fn = api.make_evaluator(cfg, env, policy, 1)
  keys = api.episode_keys(cfg, TEST_SPLIT, n)  # the sweep's test seeds
  dp_mask = jnp.asarray(get_method("DP").guide_mask(c.num_train_steps, c.num_inference_steps))
  mask = jnp.asarray(probe.method.guide_mask(c.num_train_steps, c.num_inference_steps))
  start = time.time()
  dp = api.run_cell(fn, eval_params, all_guides, dp_mask, keys, 0, 0.0, 0.0, cfg.eval.chunk, "probe DP")
  items = lambda v: np.repeat(v, n)
  shifts = np.asarray(probe.shift_values, np.float32) if probe.shift_values else np.zeros_like(probe.w_fr)
  guided = api.run_items(fn, eval_params, all_guides, mask, np.concatenate([keys] * w),
                            np.full((w * n,), probe.z_i, np.int32), items(probe.w_sr), items(probe.w_fr),
                            cfg.eval.chunk, "probe guided",
                            extra=(items(shifts), np.full((w * n,), _REPULSION.value == "log_not_p", bool))
                            ).reshape(len(eval_epochs), w, n)
  rate = np.concatenate([dp.mean(axis=1)[:, None], guided.mean(axis=2)], axis=1)  # (C, 1 + W)
  return {"epochs": eval_epochs, "w_fr": [0.0] + probe.w_fr_values, "rate": rate.tolist(), "episodes": n,
          "wall_s": time.time() - start}


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  cfg = _CONFIG.value
  if cfg.deterministic:
    runtime.request_deterministic_gpu()
  root = os.path.abspath(_WORKDIR.value)
  if not os.path.isdir(root):
    raise FileNotFoundError(f"--workdir {root}: no such work directory")
  wd = api.workdir_of(cfg, root)
  probe = parse_probe(cfg, wd, root)
  env = api.make_task_env(cfg)
  policy = DiffusionPolicy(api.policy_config(cfg, env))
  all_guides = api.load_classifiers(cfg, policy, wd.done_dir("classifiers"))
  result = effect_result(cfg, probe, *probe_effect(cfg, wd, policy, probe, all_guides))
  write(root, result)  # before the episodes: a run cut short keeps the probe itself
  if _EPISODES.value > 0:
    result["success"] = success_rates(cfg, wd, env, policy, probe, all_guides, _EPISODES.value)
  write(root, result)


def write(root: str, result: dict) -> None:
  out = os.path.join(root, "probe")
  checkpoint.save_text(os.path.join(out, "probe.json"), json.dumps(result, indent=1))
  md = report_md(result)
  checkpoint.save_text(os.path.join(out, "probe.md"), md)
  print(md, flush=True)


def report_md(r: dict) -> str:
  lines = [f"# Guidance probe: {r['method']}, epoch {r['epoch']}, z {r['z']} ({r['device']}, jax {r['jax']})", "",
           f"{r['num_obs']} observation histories from the rollouts ({r['num_obs_from_failed_bags']} from failed "
           f"bags), one sampler noise for every row; chunks in normalised units ([-1, 1]); classifier "
           f"probabilities of the final chunk at k = 0. Unguided: P(SR) {r['base_p_sr']:.3f}, P(FR) "
           f"{r['base_p_fr']:.3f} (failed bags: {r['base_p_fr_failed_bags']:.3f}). Repulsion "
           f"{r.get('repulsion', 'log_p')}; the policy's own seed-to-seed spread (RMS between two unguided "
           f"chunks of one condition) is {r.get('spread_rms', float('nan')):.4f}.", "",
           "| w_sr | w_fr | x0 shift | chunk shift RMS (mean, p90) | shift / spread | executed shift RMS | P(SR) | P(FR) | P(FR), failed bags | argmax changed |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for row in r["rows"]:
    x0 = f"{row['x0_shift']:g}" if np.isfinite(row.get("x0_shift", float("nan"))) else ""
    lines.append(f"| {row['w_sr']:g} | {row['w_fr']:g} | {x0} | {row['shift_rms']:.4f}, {row['shift_rms_p90']:.4f} | "
                 f"{row.get('shift_over_spread', float('nan')):.3f} | "
                 f"{row['exec_shift_rms']:.4f} | {row['p_sr']:.3f} | {row['p_fr']:.3f} | "
                 f"{row['p_fr_failed_bags']:.3f} | {row['class_changed']:.3f} |")
  if "success" in r:
    s = r["success"]
    lines += ["", f"Success on the sweep's first {s['episodes']} test seeds per weight and evaluation checkpoint "
              f"({s['wall_s']:.1f} s incl. compile; w_fr 0 is DP, run as the sweep runs it):", "",
              "| w_fr | " + " | ".join(f"epoch {e}" for e in s["epochs"]) + " |",
              "| --- |" + " --- |" * len(s["epochs"])]
    for j, w in enumerate(s["w_fr"]):
      lines.append(f"| {w:g}{' (DP)' if w == 0 else ''} | " + " | ".join(f"{row[j]:.3f}" for row in s["rate"]) + " |")
  return "\n".join(lines) + "\n"


if __name__ == "__main__":
  run_app(main)  # one line per error, flag parsing included
