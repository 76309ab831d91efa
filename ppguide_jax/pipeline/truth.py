"""Stage truth (the fork only): the paper's guide classifier trained on ground-truth labels.

The link of the chain that the MIL supplies is replaced by the task's own truth
(``envs.fork.decision_labels``): SR at the fork calls of route-A bags, FR at the fork calls of
failed route-B bags, IR elsewhere; the classifier, its objective and the guidance rule are the
paper's (the classifiers stage's config). The PPGuide-truth methods guide with it: if they steer,
the mechanism works and what breaks on the fork is the MIL's labels.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.envs import fork
from ppguide_jax.mil.relabel import class_counts
from ppguide_jax.pipeline.adapters import stage_key
from ppguide_jax.pipeline.classifiers import fit_guides
from ppguide_jax.pipeline.artifacts import load_bags, load_policy_series
from ppguide_jax.sections import RunConfig


def instance_labels(cfg: RunConfig, env, policy, policy_dir: str, bags) -> np.ndarray:
  """(N, L) ground-truth SR / FR / IR labels of the rollouts' bags (the fork's decision calls)."""
  norm = load_policy_series(policy, policy_dir, tuple(cfg.rollouts.epochs)[:1]).normalizer
  scale, offset = np.asarray(norm.obs_scale)[0], np.asarray(norm.obs_offset)[0]
  low, high = (-1.0 - offset) / scale, (1.0 - offset) / scale  # the raw values that normalise to -1 and 1
  route, fork_call = fork.decision_labels(np.asarray(bags.obs_chunks), np.asarray(bags.mask), env.config, low, high)
  return fork.decision_instance_labels(route, fork_call, np.asarray(bags.success), np.asarray(bags.mask))


def stage_truth(cfg: RunConfig, env, policy, policy_dir: str, rollouts_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  labels = instance_labels(cfg, env, policy, policy_dir, bags)
  # Its own stream, folded from the classifiers' (which train the MIL-labelled guides unchanged).
  key = jax.random.fold_in(stage_key(cfg, "classifiers"), 1)
  params, losses, recall = fit_guides(cfg, policy, bags, labels[None], key)
  checkpoint.save_tree(os.path.join(out, "truth.msgpack"), params)  # leading axis 1: the evaluator's guide stack
  checkpoint.save_arrays(os.path.join(out, "labels.npz"), {"labels": labels, "loss": np.asarray(losses)})
  return {"counts_SR_FR_IR": np.asarray(class_counts(jnp.asarray(labels), jnp.asarray(bags.mask))).tolist(),
          "train_recall_SR_FR_IR": recall[0], "final_loss": float(np.asarray(losses)[0, -1])}


def about(cfg: RunConfig, env) -> str:
  return (f"trains the paper's guide classifier on the fork's ground-truth labels (SR: route A's fork calls, "
          f"FR: failed route B's), {cfg.classifier.num_steps} steps")
