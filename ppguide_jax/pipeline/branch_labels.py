"""Stage branch_labels: the paper's guide classifier trained on labels from branch outcomes.

A method beyond the paper, for any task, with no oracle: at each branched state the N candidate
chunks were each continued under R seeds (stage ``branches``); a candidate is SR when its
continuation success is above its state's mean by more than ``branches.label_margin``, FR when
below it by more, IR otherwise (``branch_labels``). The paper's 3-class classifier (the
classifiers stage's config) learns them on (state, candidate), and the PPGuide-branch methods guide
with it by the paper's rule.

Its within-state AUC (log P(SR) - log P(FR) against the candidates' branch success) is measured out
of fold: the states split in two by episode, each half scored by the classifier trained on the
other, so no state of a scored episode was trained on. The deployed classifier trains on all states.
Writes ``branch_guide.msgpack`` (a stack of one classifier), ``labels.npz`` and the summary.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.analysis.branch_summary import auc_summary
from ppguide_jax.guidance.classifier import train_guide_classifiers
from ppguide_jax.mil.relabel import FR, IR, SR
from ppguide_jax.pipeline.adapters import guide_config, stage_key
from ppguide_jax.pipeline.branches import score_classifiers, value_folds, value_rows
from ppguide_jax.sections import RunConfig


def branch_labels(success: np.ndarray, margin: float) -> np.ndarray:
  """(S, N) SR / FR / IR of each candidate from its branch outcomes.

  Args:
    success: (S, N, R) bool, candidate n of state s continued under R seeds.
    margin: a candidate is SR when its success rate over the R seeds exceeds its state's mean rate
      (over the N candidates) by more than ``margin``, FR when it falls short by more, IR otherwise.
      A state whose candidates all succeed or all fail has no SR or FR.
  """
  rate = np.asarray(success, np.float64).mean(-1)
  dev = rate - rate.mean(-1, keepdims=True)
  return np.where(dev > margin, SR, np.where(dev < -margin, FR, IR)).astype(np.int32)


def _fit(cfg, policy, obs, cands, labels, key):
  """The paper's classifier on the (state, candidate) rows of ``labels`` (S, N); a stack of one."""
  o, a, _ = value_rows(obs, cands, np.zeros(labels.shape, np.float32))
  params, losses = train_guide_classifiers(key, o, a, labels.reshape(1, -1), guide_config(cfg),
                                           alphas_cumprod=policy.schedule.alphas_cumprod,
                                           learning_rate=cfg.classifier.learning_rate)
  return params, losses


def stage_branch_labels(cfg: RunConfig, policy, branches_dir: str, out: str) -> dict:
  b = checkpoint.load_arrays(os.path.join(branches_dir, "branches.npz"))
  succ, obs, cands = np.asarray(b["success"], bool), np.asarray(b["obs"]), np.asarray(b["cand_chunks"])
  labels = branch_labels(succ, float(cfg.branches.label_margin))
  counts = [int(np.sum(labels == c)) for c in (SR, FR, IR)]
  if counts[SR] + counts[FR] == 0:
    raise ValueError(f"no candidate's branch success differs from its state's mean by more than "
                     f"branches.label_margin={cfg.branches.label_margin:g}: nothing to learn SR / FR from")
  key = jax.random.fold_in(stage_key(cfg, "classifiers"), 2)  # its own stream (the truth guide has 1)
  s = succ.shape[0]
  fold = value_folds(np.asarray(b["bag"]), s, jax.random.fold_in(key, 0))
  apply = guide_config(cfg).model().apply
  oof = np.full(labels.shape, np.nan, np.float32)
  for f in (0, 1):
    train, test = fold != f, fold == f
    if not test.any() or not train.any() or not np.isin(labels[train], (SR, FR)).any():
      continue
    p, _ = _fit(cfg, policy, obs[train], cands[train], labels[train], jax.random.fold_in(key, 1 + f))
    oof[test] = score_classifiers(apply, p, obs[test], cands[test])[0]
  scored = ~np.isnan(oof).any(-1)
  auc = (auc_summary(oof[scored], succ[scored], jax.random.fold_in(key, 3)) if scored.sum() >= 2
         else {"auc": float("nan"), "states": int(scored.sum())})
  params, losses = _fit(cfg, policy, obs, cands, labels, jax.random.fold_in(key, 9))
  checkpoint.save_tree(os.path.join(out, "branch_guide.msgpack"), params)
  checkpoint.save_arrays(os.path.join(out, "labels.npz"), {"labels": labels, "oof_scores": oof,
                                                           "fold": fold.astype(np.int32),
                                                           "loss": np.asarray(losses)})
  return {"counts_SR_FR_IR": counts, "states": int(s), "margin": float(cfg.branches.label_margin),
          "auc_out_of_fold": auc, "final_loss": float(np.asarray(losses)[0, -1])}


def about(cfg: RunConfig, env) -> str:
  return (f"trains the paper's guide classifier on branch-outcome labels (SR / FR: a candidate's success "
          f"{cfg.branches.label_margin:g} above / below its state's mean), {cfg.classifier.num_steps} steps")
