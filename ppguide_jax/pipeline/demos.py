"""Stage demos: scripted-expert demonstrations (or a robomimic-format file); the base policy trains
on a seeded subset.

With ``demos.hdf5_path`` set, the demonstrations are read from that low-dim robomimic-format file
(``data.robomimic.load_robomimic``: ``demos.hdf5_obs_keys`` in that order, or the order the file
stores; ``demos.hdf5_filter_key`` to read one ``mask/`` split) instead of generated: their
observation and action sizes must be the task env's. The stage's fingerprint covers the path,
not the file's content: its sha256 is in the stage summary, and a file changed under the same
path needs ``demos/`` (and what follows) deleted, or a new path.
"""
from __future__ import annotations

import os
import time

import jax
import numpy as np

from ppguide_jax import envs
from ppguide_jax.data import demos as demos_lib
from ppguide_jax.pipeline.adapters import log, stage_key
from ppguide_jax.sections import RunConfig


def hdf5_path(cfg) -> str:
  return str(cfg.demos.hdf5_path or "")


def load_hdf5_demos(cfg, env) -> demos_lib.Demos:
  """The demonstrations of ``demos.hdf5_path``, checked against the env's sizes."""
  from ppguide_jax.data.robomimic import RobomimicFormatError, load_robomimic
  path = hdf5_path(cfg)
  keys = tuple(cfg.demos.hdf5_obs_keys) or None
  demos = load_robomimic(path, keys, action_size=env.action_size,
                         filter_key=str(cfg.demos.hdf5_filter_key or "") or None)
  if demos.obs.shape[-1] != env.observation_size:
    raise RobomimicFormatError(
        f"{path}: observations {keys or 'as stored'} have {demos.obs.shape[-1]} values per step, the {cfg.task} "
        f"env's have {env.observation_size}; set config.demos.hdf5_obs_keys to the keys (in order) that make them")
  return demos


def _sha256(path: str) -> str:
  import hashlib
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def stage_demos(cfg: RunConfig, env, out: str) -> dict:
  key = stage_key(cfg, "demos")
  key_gen, key_subset = jax.random.split(key)
  extra = {}
  if hdf5_path(cfg):
    demos = load_hdf5_demos(cfg, env)
    extra = {"source": hdf5_path(cfg), "source_sha256": _sha256(hdf5_path(cfg))}
  else:
    expert = envs.get_expert(cfg.task)
    n, b = int(cfg.demos.num_episodes), int(cfg.demos.batch_size)
    how = f"in batches of at most {b} (a line after each)" if 0 < b < n else "in one call (no progress until it returns)"
    log(f"[demos] compiling the expert's episode, then {n} episodes {how}")
    start = time.time()
    demos = demos_lib.generate_demos(env, expert, key_gen, n, cfg.demos.noise_std, batch_size=b,
                                     on_batch=lambda done, total: log(f"[demos] {done}/{total} episodes "
                                                                      f"({time.time() - start:.0f} s)"))
  ok = demos_lib.keep_successful(demos)
  if ok.obs.shape[0] == 0:
    if extra:
      raise RuntimeError(f"{hdf5_path(cfg)}: none of its {demos.obs.shape[0]} demos is marked successful")
    raise RuntimeError(f"the {cfg.task} expert succeeded in 0 of {cfg.demos.num_episodes} demos at "
                       f"noise_std={cfg.demos.noise_std}; lower config.demos.noise_std")
  train = demos_lib.subset(ok, cfg.demos.fraction, key_subset)
  demos_lib.save_demos(os.path.join(out, "all.npz"), demos)
  demos_lib.save_demos(os.path.join(out, "train.npz"), train)
  return {"expert_success": float(np.mean(np.asarray(demos.success))), "num_successful": int(ok.obs.shape[0]),
          "num_train_demos": int(train.obs.shape[0]), "mean_length": float(np.mean(np.asarray(train.length))),
          **extra}


def about(cfg: RunConfig, env) -> str:
  if hdf5_path(cfg):
    return (f"demonstrations read from {hdf5_path(cfg)} (robomimic format; the policy trains on "
            f"{cfg.demos.fraction:g} of the successful ones)")
  return (f"scripted-expert demonstrations, {cfg.demos.num_episodes} episodes of up to {env.episode_length} steps "
          f"(the policy trains on {cfg.demos.fraction:g} of the successful ones)")
