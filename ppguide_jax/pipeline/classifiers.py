"""Stage classifiers: one guide classifier per z threshold, all trained in one vmap."""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.mil.bags import flatten_instances
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.guidance.classifier import train_guide_classifiers
from ppguide_jax.pipeline.adapters import guide_config, stage_key
from ppguide_jax.pipeline.artifacts import load_bags
from ppguide_jax.sections import RunConfig


def stage_classifiers(cfg: RunConfig, policy: DiffusionPolicy, rollouts_dir: str, relabel_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  labels = checkpoint.load_arrays(os.path.join(relabel_dir, "labels.npz"))["labels"]
  params, losses, recall = fit_guides(cfg, policy, bags, labels, stage_key(cfg, "classifiers"))
  checkpoint.save_tree(os.path.join(out, "params.msgpack"), params)
  checkpoint.save_arrays(os.path.join(out, "losses.npz"), {"loss": losses})
  return {"final_loss": float(np.asarray(losses)[:, -1].mean()),
          "train_recall_SR_FR_IR": {str(zz): recall[i] for i, zz in enumerate(cfg.z_grid)}}


def fit_guides(cfg: RunConfig, policy: DiffusionPolicy, bags, labels, key) -> tuple:
  """The config's guide classifiers, one per label set, trained in one vmap on the bags' instances.

  labels: (K, N, L) SR / FR / IR per instance (-1 padding). Returns (params with a leading K
  axis, losses (K, steps), recall: K lists of the per-class recall SR, FR, IR on the clean
  training instances, NaN for an absent class).
  """
  obs, act, _ = flatten_instances(bags)
  labels = np.asarray(labels).reshape(labels.shape[0], -1)
  gc = guide_config(cfg)
  params, losses = train_guide_classifiers(key, obs, act, labels, gc,
                                           alphas_cumprod=policy.schedule.alphas_cumprod,
                                           learning_rate=cfg.classifier.learning_rate)
  logits = jax.vmap(lambda p: gc.model().apply(p, jnp.asarray(obs), jnp.asarray(act), None))(params)
  pred = np.asarray(jnp.argmax(logits, -1))
  recall = [[float(np.mean(pred[i][labels[i] == c] == c)) if np.any(labels[i] == c) else float("nan")
             for c in range(3)] for i in range(labels.shape[0])]
  return params, losses, recall


def about(cfg: RunConfig, env) -> str:
  return f"trains {len(cfg.z_grid)} guide classifiers (one per z) in one vmap, {cfg.classifier.num_steps} steps"
