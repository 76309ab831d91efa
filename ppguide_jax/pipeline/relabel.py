"""Stage relabel: the MIL attention, z-scored per trajectory, labels instances SR/FR/IR per z."""
from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.mil.relabel import class_counts, relabel, too_short_to_label
from ppguide_jax.pipeline.artifacts import load_bags
from ppguide_jax.sections import RunConfig


def stage_relabel(cfg: RunConfig, rollouts_dir: str, mil_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  attention = checkpoint.load_arrays(os.path.join(mil_dir, "attention.npz"))["attention"]
  z = jnp.asarray(cfg.z_grid, jnp.float32)
  rule = dict(rule=cfg.mil.relabel_rule, fraction=cfg.mil.reachable_fraction)
  labels = np.asarray(relabel(jnp.asarray(attention), jnp.asarray(bags.mask), jnp.asarray(bags.success), z, **rule))
  counts = np.asarray(class_counts(jnp.asarray(labels), jnp.asarray(bags.mask)))
  checkpoint.save_arrays(os.path.join(out, "labels.npz"), {"labels": labels, "counts": counts, "z": np.asarray(z)})
  # Bags that no attention could label at a z (too few valid calls, see too_short_to_label), as
  # (successful, failed): the paper's rule cannot give them an SR / FR instance at that threshold.
  short = np.asarray(too_short_to_label(jnp.asarray(bags.mask), z, **rule))
  succ = np.asarray(bags.success, bool)
  too_short = {str(zz): [int(np.sum(short[i] & succ)), int(np.sum(short[i] & ~succ))] for i, zz in enumerate(cfg.z_grid)}
  return {"counts_SR_FR_IR": {str(zz): counts[i].tolist() for i, zz in enumerate(cfg.z_grid)},
          "too_short_bags_successful_failed": too_short}


def about(cfg: RunConfig, env) -> str:
  rule = "" if cfg.mil.relabel_rule == "paper" else (f" (rule 'reachable': threshold at most "
                                                     f"{cfg.mil.reachable_fraction:g} x each bag's largest z)")
  return f"labels every instance SR / FR / IR from the MIL attention, for z in {tuple(cfg.z_grid)}{rule}"
