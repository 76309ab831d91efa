"""Stage mil: gated-attention MIL on the rollout bags, with a seeded held-out split."""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.mil.train import bag_loss, fit_mil, mil_predict
from ppguide_jax.pipeline.adapters import log, mil_config, stage_key
from ppguide_jax.pipeline.artifacts import load_bags
from ppguide_jax.sections import RunConfig


def mil_split(num_bags: int, val_fraction: float, key: jax.Array,
              groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """A seeded split of bag indices into (train, held-out), each sorted.

  ``groups`` (num_bags,) ints: bags of one group go to the same side (the rollouts' bags of one
  episode seed share their initial state and noise keys across checkpoints, so a held-out bag
  whose seed also trains would measure memory, not generalisation). None: every bag its own group.
  ``round(val_fraction * G)`` of the G groups are held out, but never all of them (at least one
  trains) and none when ``val_fraction`` is 0.
  """
  groups = np.arange(num_bags) if groups is None else np.asarray(groups)
  ids = np.unique(groups)
  n_val = min(int(round(val_fraction * ids.size)), ids.size - 1) if val_fraction > 0 else 0
  perm = ids[np.asarray(jax.random.permutation(key, ids.size))]
  held = np.isin(groups, perm[:n_val])
  return np.flatnonzero(~held), np.flatnonzero(held)


# Fewer bags than this of the rarer outcome: the MIL's contrast (and its attention) means little.
MIN_MINORITY_BAGS = 10


def stage_mil(cfg: RunConfig, rollouts_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  n_success = int(np.sum(bags.success))
  minority = min(n_success, bags.num_bags - n_success)
  if minority == 0:
    log(f"[mil] warning: all {bags.num_bags} rollout bags have the same label "
        f"(success={bool(bags.success[0])}); the MIL has nothing to contrast")
  elif minority < MIN_MINORITY_BAGS:
    log(f"[mil] warning: only {minority} of {bags.num_bags} rollout bags are "
        f"{'successful' if n_success == minority else 'failed'}: too few for the MIL's attention (and its "
        f"labels) to mean anything; use more rollout episodes or better checkpoints")
  mc = mil_config(cfg)
  key = stage_key(cfg, "mil")
  key_train, key_split = jax.random.split(key)
  # Bag i is episode i % n of its checkpoint: one group per episode seed (same initial state).
  seeds = np.arange(bags.num_bags) % int(cfg.rollouts.episodes_per_checkpoint)
  train_idx, val_idx = mil_split(bags.num_bags, float(mc.val_fraction), key_split, groups=seeds)
  select = str(mc.select)
  train_bags = jax.tree.map(lambda a: a[train_idx], bags)
  val_bags = jax.tree.map(lambda a: a[val_idx], bags) if val_idx.size else None
  params, history = fit_mil(key_train, train_bags, mc, val_bags=val_bags)  # mc's select and rates
  losses, val_curve = np.asarray(history.train_loss), np.asarray(history.val_loss)
  logits, attention = mil_predict(params, bags, mc)
  logits, success = np.asarray(logits), np.asarray(bags.success, bool)
  correct = (logits > 0) == success
  summary = {"final_loss": float(losses[-1]), "train_bag_accuracy": float(correct[train_idx].mean()),
             "num_val_bags": int(val_idx.size), "select": select,
             "selected_step": int(history.selected_step)}
  if val_idx.size:
    val_loss = float(bag_loss(jnp.asarray(logits[val_idx]), jnp.asarray(success[val_idx]), jnp.asarray(bags.mask[val_idx])))
    majority = float(max(success[val_idx].mean(), 1.0 - success[val_idx].mean()))
    best = int(history.best_step)
    # The held-out BCE curve's minimum: far below the selected parameters' loss (with select
    # "last") means the MIL trained past the point where it generalised best.
    summary.update(val_bag_accuracy=float(correct[val_idx].mean()), val_loss=val_loss,
                   val_majority_accuracy=majority, val_loss_min=float(val_curve[best]),
                   val_loss_min_step=best + 1)
    if majority >= 1.0:
      log(f"[mil] warning: the {val_idx.size} held-out bags all have one label: their accuracy says nothing "
          "about whether the MIL generalises")
    elif summary["val_bag_accuracy"] <= majority + 0.05 and summary["train_bag_accuracy"] >= 0.95:
      log(f"[mil] warning: train bag accuracy {summary['train_bag_accuracy']:.2f} but held-out "
          f"{summary['val_bag_accuracy']:.2f} (majority class {majority:.2f}): the MIL memorised its bags")
  checkpoint.save_tree(os.path.join(out, "params.msgpack"), params)
  checkpoint.save_arrays(os.path.join(out, "attention.npz"),
                         {"attention": attention, "logits": logits, "loss": losses, "val_loss": val_curve,
                          "val_index": val_idx})
  return summary


def about(cfg: RunConfig, env) -> str:
  n = len(tuple(cfg.rollouts.epochs)) * cfg.rollouts.episodes_per_checkpoint
  return (f"gated-attention MIL on the {n} rollout bags ({cfg.mil.val_fraction:g} held out), "
          f"{cfg.mil.num_steps} steps")
