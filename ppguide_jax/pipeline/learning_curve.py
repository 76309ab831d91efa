"""Learning curves of the guides trained on branch outcomes: would more decision data help?

From branch arrays (a branches stage's ``branches.npz``: per state the observation history, the N
candidate chunks, their N x R continuation outcomes and the episode the state came from), the
episodes are split once into training, validation and test episodes (``episode_split``: the states
of one episode, which share their history, never sit in two parts). For each training size n, the
first n training states (whole episodes in a fixed random order, ``training_subset``) train:

- the action-value guide (the Value-* methods' guide), its Adam steps chosen by early stopping on
  the validation states' held-out loss (the lowest of ``value_steps``; it is then retrained to that
  step from the same key, which gives the same parameters);
- the branch-label classifier (the PPGuide-branch methods' guide: the paper's 3-class classifier
  on SR / FR / IR from ``branch_labels``), at its configured steps (its training has no held-out
  loss to stop on).

Each is scored on the test states: the pooled within-state AUC of its score against the
candidates' continuation success, with a bootstrap 95% interval over states. A curve that rises
with n says more states would help; a flat one at 0.5 says they would not, at these sizes.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ppguide_jax.analysis.branch_summary import auc_summary
from ppguide_jax.guidance.classifier import GuideTrainConfig, train_guide_classifiers, train_value_guide
from ppguide_jax.pipeline.branch_labels import branch_labels
from ppguide_jax.pipeline.branches import score_classifiers, value_rows

SPLITS = ("train", "val", "test")


def episode_split(bag: np.ndarray, key: jax.Array, val_fraction: float = 0.2,
                  test_fraction: float = 0.3) -> np.ndarray:
  """(S,) int: 0 training, 1 validation, 2 test, by episode.

  Args:
    bag: (S,) the episode of each state.
    key: PRNG key of the episodes' order.
    val_fraction, test_fraction: shares of the episodes (rounded, at least one each when there are
      three episodes or more).
  """
  if not (0.0 < val_fraction and 0.0 < test_fraction and val_fraction + test_fraction < 1.0):
    raise ValueError(f"val_fraction and test_fraction must be > 0 with a sum below 1, got {val_fraction}, "
                     f"{test_fraction}")
  ids = np.unique(np.asarray(bag))
  if ids.size < 3:
    raise ValueError(f"an episode split needs at least 3 episodes, got {ids.size}")
  order = ids[np.asarray(jax.random.permutation(key, ids.size))]
  n_val = max(1, int(round(val_fraction * ids.size)))
  n_test = max(1, int(round(test_fraction * ids.size)))
  part = np.zeros(ids.size, np.int64)
  part[:n_test], part[n_test:n_test + n_val] = 2, 1
  part_of = np.empty(ids.size, np.int64)
  part_of[np.searchsorted(ids, order)] = part  # part_of[i]: the part of episode ids[i]
  return part_of[np.searchsorted(ids, np.asarray(bag))]


def training_subset(bag: np.ndarray, split: np.ndarray, n: int, key: jax.Array) -> np.ndarray:
  """(S,) bool: the states of whole training episodes, in a fixed random order of the episodes, until
  at least ``n`` states (or all of them); a larger n takes a superset of a smaller one's episodes."""
  train_ids = np.unique(np.asarray(bag)[split == 0])
  order = train_ids[np.asarray(jax.random.permutation(key, train_ids.size))]
  counts = np.asarray([np.sum((bag == e) & (split == 0)) for e in order])
  take = order[:int(np.searchsorted(np.cumsum(counts), n)) + 1]
  return (split == 0) & np.isin(bag, take)


@dataclasses.dataclass(frozen=True)
class CurveSetup:
  """What the curve's guides train with: their GuideTrainConfigs, the schedule's alphas_cumprod (K,),
  the Adam step size and the branch labels' margin."""
  value_config: GuideTrainConfig
  label_config: GuideTrainConfig
  alphas_cumprod: np.ndarray
  learning_rate: float
  label_margin: float


def _value_point(setup: CurveSetup, arrays: dict, train, val, test, key) -> dict:
  """The action-value guide on ``train`` states, early-stopped on ``val``, scored on ``test``."""
  obs, cands, rate = arrays["obs"], arrays["cand_chunks"], arrays["success"].mean(-1)
  kw = dict(alphas_cumprod=setup.alphas_cumprod, learning_rate=setup.learning_rate)
  rows = lambda m: value_rows(obs[m], cands[m], rate[m])
  _, (_, held) = train_value_guide(key, *rows(train), setup.value_config, val=rows(val), **kw)
  best = int(np.argmin(np.asarray(held))) + 1
  vc = dataclasses.replace(setup.value_config, steps=best)
  params, _ = train_value_guide(key, *rows(train), vc, **kw)
  scores = score_classifiers(vc.model().apply, jax.tree.map(lambda x: x[None], params), obs[test], cands[test])[0]
  return dict(auc_summary(scores, arrays["success"][test], jax.random.fold_in(key, 1)), steps=best,
              held_out_loss=float(np.asarray(held)[best - 1]))


def _label_point(setup: CurveSetup, arrays: dict, train, test, key) -> dict:
  """The branch-label classifier on ``train`` states, scored on ``test``."""
  obs, cands, succ = arrays["obs"], arrays["cand_chunks"], arrays["success"]
  labels = branch_labels(succ[train], setup.label_margin)
  o, a, _ = value_rows(obs[train], cands[train], np.zeros(labels.shape, np.float32))
  params, _ = train_guide_classifiers(key, o, a, labels.reshape(1, -1), setup.label_config,
                                      alphas_cumprod=setup.alphas_cumprod, learning_rate=setup.learning_rate)
  scores = score_classifiers(setup.label_config.model().apply, params, obs[test], cands[test])[0]
  counts = [int(np.sum(labels == c)) for c in range(3)]
  return dict(auc_summary(scores, succ[test], jax.random.fold_in(key, 1)), counts_SR_FR_IR=counts)


def learning_curve(setup: CurveSetup, arrays: dict, sizes, key: jax.Array, guides=("value", "branch labels"),
                   val_fraction: float = 0.2, test_fraction: float = 0.3) -> dict:
  """Held-out within-state AUC of each guide against the number of training states.

  Args:
    setup: the guides' training settings.
    arrays: "obs" (S, T_o, obs_dim), "cand_chunks" (S, N, T_p, A), "success" (S, N, R) bool and
      "bag" (S,) the episode of each state (a branches stage's ``branches.npz``).
    sizes: training sizes in states; those above the training states available are capped there.
    key: PRNG key (split, training order, training, bootstrap).
    guides: which curves: "value" (the action-value guide) and / or "branch labels".

  Returns:
    {"split": {"train", "val", "test": states (episodes)}, "rows": [{"guide", "size", "states",
    "episodes", "auc", "lo", "hi", ...}] in size order per guide}.
  """
  bag, succ = np.asarray(arrays["bag"]), np.asarray(arrays["success"], bool)
  arrays = dict(arrays, success=succ, obs=np.asarray(arrays["obs"], np.float32),
                cand_chunks=np.asarray(arrays["cand_chunks"], np.float32))
  split = episode_split(bag, jax.random.fold_in(key, 0), val_fraction, test_fraction)
  val, test = split == 1, split == 2
  out = {"split": {name: {"states": int(np.sum(split == i)), "episodes": int(np.unique(bag[split == i]).size)}
                   for i, name in enumerate(SPLITS)}, "rows": []}
  for guide in guides:
    seen = set()
    for size in sorted(int(s) for s in sizes):
      train = training_subset(bag, split, size, jax.random.fold_in(key, 1))
      if int(train.sum()) in seen:  # capped: the same states as a smaller size
        continue
      seen.add(int(train.sum()))
      k = jax.random.fold_in(key, 2 + size)
      point = (_value_point(setup, arrays, train, val, test, k) if guide == "value"
               else _label_point(setup, arrays, train, test, k))
      out["rows"].append(dict(point, guide=guide, size=size, states=int(train.sum()),
                              episodes=int(np.unique(bag[train]).size)))
  return out
