"""A sweep's evaluation grid: each method's cells, its evaluator key, the call shape and the
paired episode keys. Functions of the config (``z_grid`` and the ``eval`` section) and nothing else.

The grid of a method (``method_cells``): raw-weight gradient methods z x w_sr x w_fr, shift methods
z x shift (direction w_sr : w_fr = eval.sr_fr_ratio : 1), re-ranking z only; z over
``eval.z_choices`` (all of ``z_grid`` when empty), the Value-* methods one z-free guide. DP and
DP-SS run on the validation seeds too (``eval.baselines_on_val``), one "cell" each.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax.evaluate.methods import Method
from ppguide_jax.mil.relabel import nearest_z_index
from ppguide_jax.rollout.batching import even_batches


VAL_SPLIT, TEST_SPLIT = 0, 1  # the episode-key splits: validation seeds choose cells, test seeds report


def episode_keys(base_key: jax.Array, split: int, n: int) -> np.ndarray:
  """(n, 2) uint32 raw keys of a split's episodes under ``base_key`` (the sweep's episode stream):
  episode i of a split gets the same key in every method and cell (paired evaluation)."""
  base = jax.random.fold_in(base_key, split)
  return np.asarray(jax.random.key_data(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))))


def method_cells(cfg, method: Method) -> np.ndarray:
  """(G, 5) float32 grid cells of a method: (z index, z, w_sr, w_fr, shift); shift 0 = raw weights.

  DP and DP-SS: one cell of zeros. The Value-* methods: z index 0 and z NaN (one guide).
  """
  if not method.guided:
    return np.zeros((1, 5), np.float32)
  z_grid = [float(z) for z in cfg.z_grid]
  choices = tuple(cfg.eval.z_choices) or tuple(z_grid)
  if method.guide == "value":
    zs = [(0, float("nan"))]
  else:
    zs = [(nearest_z_index(z_grid, z), float(z)) for z in choices]
  if method.family == "rerank":
    pairs = [(0.0, 0.0, 0.0)]
  elif method.strength == "shift":
    ratio = float(cfg.eval.sr_fr_ratio)
    pairs = [(ratio, 1.0, float(s)) for s in cfg.eval.shift_grid]
  else:
    pairs = [(float(a), float(b), 0.0) for a in cfg.eval.w_sr_grid for b in cfg.eval.w_fr_grid]
  return np.asarray([(zi, z, a, b, s) for zi, z in zs for a, b, s in pairs], np.float32)


def evaluator_key(cfg, method: Method) -> tuple:
  """(stochastic steps, family, guide, candidates, direction): methods with the same key share one
  compiled evaluator."""
  n = int(cfg.eval.rerank_candidates) if method.family == "rerank" else 1
  family = "gradient" if method.family == "none" else method.family
  return (method.stochastic_steps(cfg.eval.ss_steps), family, method.guide, n, method.direction)


def call_shape(cfg, n_test: int, ndev: int) -> tuple[int, int]:
  """(items per compiled call, lanes per checkpoint and call) of the sweep's evaluation.

  Validation and test items of a method share the batch size of the n_test test items (one
  compile each); lanes are at most the call's items and a multiple of the devices (one lane pool
  per device).
  """
  batch, _ = even_batches(n_test, cfg.eval.chunk, ndev)
  return batch, min(-(-int(cfg.eval.lanes) // ndev) * ndev, batch)


def method_episodes(cfg, method: Method) -> int:
  """Episodes a method runs: its validation cells (if any; none for a ``cell_of`` method) and the test
  cell, on every eval checkpoint."""
  on_val = (method.guided and not method.cell_of) or (not method.guided and bool(cfg.eval.baselines_on_val))
  cells = method_cells(cfg, method).shape[0] if on_val else 0
  return len(tuple(cfg.eval.epochs)) * (cells * cfg.eval.val_episodes + cfg.eval.test_episodes)
