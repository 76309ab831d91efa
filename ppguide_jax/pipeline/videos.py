"""Stage videos: a few test episodes of each method, rendered with MuJoCo's renderer.

For each method of ``videos.methods`` (those the evaluation ran), the first ``videos.per_outcome``
successful and failed test episodes on the first evaluation checkpoint are re-run with the
method's chosen cell (same episode key, same guidance), replayed in the env to collect MuJoCo
positions (``data.replay``), and rendered in a child process (``video.render_videos_isolated``:
the sweep's own mujoco is imported before any GL backend could be chosen) with EGL, else OSMesa,
or the backend that ``MUJOCO_GL`` names.

The re-run is one episode at a time (batch of the picked episodes), not the evaluation's batch,
so on an accelerator its last bits can differ and, rarely, its outcome: ``videos.json`` records
for each video the evaluation's outcome and the re-run's, and the file is named after the
re-run's (what the video shows). Without a GL backend nothing is rendered and ``videos.json``
gives the reason, which the report prints; the backends are probed first (a tiny frame each, in a
child process), so without one the re-runs are not computed and the rows list the picked episodes
with ``file``, ``rerun_success`` and ``steps`` None. Such a stage is finished (the report can be
written) but not for good: a later run that finds a backend rendering re-runs it (``stale``), and
the report with it.
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax import video as video_lib
from ppguide_jax.data.replay import executed_actions, replay_episodes
from ppguide_jax.evaluate import TEST_SPLIT, GuideItem, evaluator_key, get_method, method_cells
from ppguide_jax.pipeline import artifacts
from ppguide_jax.pipeline.adapters import episode_keys, log, method_policy_args
from ppguide_jax.rollout import make_episode
from ppguide_jax.sections import RunConfig

VIDEOS_FILE = "videos.json"


def _methods(cfg) -> list[str]:
  return [m for m in cfg.videos.methods if m in tuple(cfg.eval.methods)]


def _picked(cfg, evaluation_dir: str, name: str) -> tuple[dict, np.ndarray]:
  """A method's evaluation arrays and the test indices (int32) of the episodes to show on the
  first evaluation checkpoint (``video.pick_episodes``)."""
  r = checkpoint.load_arrays(os.path.join(evaluation_dir, f"{name}.npz"))
  picks = video_lib.pick_episodes(r["test"][0], int(cfg.videos.per_outcome))
  return r, np.asarray(list(picks.values()), np.int32)


def stage_videos(cfg: RunConfig, env, policy, policy_dir: str, classifiers_dir: str, evaluation_dir: str, out: str,
                 branches_dir: str | None = None, *, truth_dir: str | None = None,
                 branch_labels_dir: str | None = None) -> dict:
  """Renders the picked test episodes of every method into ``out``; writes ``videos.json``.

  videos.json: {"epoch", "skipped" (None or the reason), "videos": [{"method", "file" (None when
  skipped), "episode" (test index), "eval_success", "rerun_success", "steps" (both None when no
  GL backend could render, so nothing was re-run)}]}.
  """
  v = cfg.videos
  epoch = int(cfg.eval.epochs[0])
  backends, no_gl = video_lib.usable_backends()
  if no_gl:
    rows = []
    for name in _methods(cfg):
      r, idx = _picked(cfg, evaluation_dir, name)
      rows.extend({"method": name, "episode": int(i), "eval_success": bool(r["test"][0, i]), "rerun_success": None,
                   "steps": None, "file": None} for i in idx)
    return _write(out, epoch, no_gl, rows)
  params = jax.tree.map(lambda x: x[0], artifacts.load_policy_series(policy, policy_dir, (epoch,)))
  methods = [get_method(name) for name in _methods(cfg)]
  guides = artifacts.load_guides(cfg, policy, classifiers_dir, branches_dir, methods, truth_dir=truth_dir,
                                 branch_labels_dir=branch_labels_dir)
  test_keys = episode_keys(cfg, TEST_SPLIT, cfg.eval.test_episodes)
  horizon = int(env.episode_length)
  episodes_fns = {}
  rows, qpos, lengths, fields = [], [], [], []
  for name in _methods(cfg):
    method = get_method(name)
    r, idx = _picked(cfg, evaluation_dir, name)
    if not idx.size:
      continue
    cell = method_cells(cfg, method).cell(int(r.get("best", 0)))
    ek = evaluator_key(cfg, method)
    if ek not in episodes_fns:
      episode = make_episode(env, policy, horizon=horizon, **method_policy_args(
          cfg, policy, ek.stochastic_steps, family=ek.family, guide=ek.guide, num_candidates=ek.num_candidates,
          direction=ek.direction))
      run = lambda p, kd, m, a, episode=episode: episode(p, jax.random.wrap_key_data(kd), m, GuideItem(*a, p.net))
      episodes_fns[ek] = jax.jit(jax.vmap(run, in_axes=(None, 0, None, None)))
    mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
    args = (guides[method.guide], jnp.int32(cell.z_index), jnp.float32(cell.w_sr), jnp.float32(cell.w_fr),
            jnp.float32(cell.shift),
            jnp.asarray(method.repulsion == "log_not_p"))
    res = episodes_fns[ek](params, jnp.asarray(test_keys[idx]), mask, args)
    actions = executed_actions(policy, params, res.bags.act_chunks, horizon)
    reset_keys = jax.vmap(lambda kd: jax.random.split(jax.random.wrap_key_data(kd))[0])(jnp.asarray(test_keys[idx]))
    replay = replay_episodes(env, reset_keys, actions)
    if replay.qpos is None:
      return _write(out, epoch, "videos skipped: the task's env has no MuJoCo positions to render", [])
    success, steps = np.asarray(res.success), np.asarray(res.success_step)
    for j, i in enumerate(idx):
      rows.append({"method": name, "episode": int(i), "eval_success": bool(r["test"][0, i]),
                   "rerun_success": bool(success[j]), "steps": int(min(steps[j], horizon))})
    qpos.append(np.asarray(replay.qpos))
    lengths.extend(int(min(s, horizon)) for s in steps)
    fields.append({k: np.asarray(a) for k, a in (replay.model_fields or {}).items()})
  if not rows:
    return _write(out, epoch, None, [])
  names = {}
  for n, row in enumerate(rows):
    label = "success" if row["rerun_success"] else "failure"
    names[f"{row['method']}_{label}_ep{row['episode']}"] = n
  merged = {k: np.concatenate([f[k] for f in fields]) for k in fields[0]} if fields and fields[0] else None
  log(f"[videos] rendering {len(rows)} episodes ({', '.join(_methods(cfg))}) at epoch {epoch}")
  result = video_lib.render_videos_isolated(out, env.mj_model, np.concatenate(qpos), names, backends=backends,
                                            lengths=lengths,
                                            model_fields=merged, fps=float(v.fps), stride=int(v.stride),
                                            width=int(v.width), height=int(v.height))
  for name, n in names.items():
    path = result.paths.get(name)
    rows[n]["file"] = os.path.basename(path) if path else None
  return _write(out, epoch, result.skipped, rows)


def _write(out: str, epoch: int, skipped, rows: list) -> dict:
  checkpoint.save_text(os.path.join(out, VIDEOS_FILE), json.dumps({"epoch": epoch, "skipped": skipped, "videos": rows},
                                                                 indent=1))
  if skipped:
    log(f"[videos] {skipped}")
  return {"videos": sum(1 for r in rows if r.get("file")), "skipped": skipped or ""}


def stale(videos_dir: str, rec: dict) -> str | None:
  """Why the finished videos stage in ``videos_dir`` (its stage.json ``rec``) runs again: no OpenGL
  backend rendered when it ran, so nothing was re-run or drawn, and one renders now (probed in child
  processes, about a second). None otherwise: videos written, skipped for another reason (a task
  without MuJoCo positions), or a backend that passed the probe and then failed (no re-run loop)."""
  skipped = str(rec.get("summary", {}).get("skipped") or "")
  if not skipped.startswith(video_lib.NO_GL):
    return None
  try:
    rows = load_videos(videos_dir)["videos"]
  except (OSError, ValueError, KeyError):
    return None  # its files check out (stage.json's checksums), so this is not expected
  if any(r.get("rerun_success") is not None for r in rows):
    return None
  backends, _ = video_lib.usable_backends()
  if not backends:
    return None
  return f"the videos were skipped for want of an OpenGL backend, and MUJOCO_GL={backends[0]} renders now"


def load_videos(videos_dir: str) -> dict:
  with open(os.path.join(videos_dir, VIDEOS_FILE)) as f:
    return json.load(f)


def about(cfg: RunConfig, env) -> str:
  return (f"renders {cfg.videos.per_outcome} successful and failed test episode(s) of "
          f"{', '.join(_methods(cfg)) or 'no method'} (MuJoCo renderer, EGL or OSMesa)")
