"""A sweep's evaluation grid: each method's cells, its evaluator key, the call shape and the
paired episode keys. Functions of the config (``z_grid`` and the ``eval`` section) and nothing else.

The grid of a method (``method_cells``): raw-weight gradient methods z x w_sr x w_fr, shift methods
z x shift (direction w_sr : w_fr = eval.sr_fr_ratio : 1), re-ranking z only; z over
``eval.z_choices`` (all of ``z_grid`` when empty), the Value-* methods one z-free guide. DP and
DP-SS run on the validation seeds too (``eval.baselines_on_val``), one "cell" each.
"""
from __future__ import annotations

import dataclasses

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


@dataclasses.dataclass(frozen=True)
class Cell:
  """One grid cell of a method: the guidance its items run with.

  Attributes:
    z_index: index of the guide on the classifiers' z axis (0 for the Value-* guide and DP).
    z: the z threshold of that guide (NaN: the Value-* guide, one z-free guide; 0: DP).
    w_sr, w_fr: the guidance weights (the direction's mix for a shift method).
    shift: the RMS change of the predicted clean chunk per guided step; 0 = raw weights.
  """
  z_index: int
  z: float
  w_sr: float
  w_fr: float
  shift: float

  def scaled(self, factor: float) -> "Cell":
    """The cell at ``factor`` times its strength: the shift for a shift cell (its w_sr : w_fr is a
    direction), both weights otherwise (the guidance's correction is linear in them)."""
    if self.shift > 0:
      return dataclasses.replace(self, shift=self.shift * factor)
    return dataclasses.replace(self, w_sr=self.w_sr * factor, w_fr=self.w_fr * factor)


@dataclasses.dataclass(frozen=True)
class Cells:
  """A method's G grid cells, one (G,) array per column: z_index int32, the others float32 (the
  precision the evaluation runs and stores them at)."""
  z_index: np.ndarray
  z: np.ndarray
  w_sr: np.ndarray
  w_fr: np.ndarray
  shift: np.ndarray

  def __len__(self) -> int:
    return int(self.z.shape[0])

  def cell(self, i: int) -> Cell:
    """Cell ``i`` as Python numbers (the float32 values, widened)."""
    return Cell(z_index=int(self.z_index[i]), z=float(self.z[i]), w_sr=float(self.w_sr[i]),
                w_fr=float(self.w_fr[i]), shift=float(self.shift[i]))

  def values(self) -> np.ndarray:
    """(G, 4) float32 (z, w_sr, w_fr, shift): the evaluation's ``cell_values``."""
    return np.stack([self.z, self.w_sr, self.w_fr, self.shift], axis=1).astype(np.float32)

  def repeat(self, n: int) -> "Cells":
    """Each cell n times in a row: the columns of G * n items, item = cell * n + episode."""
    return Cells(**{f.name: np.repeat(getattr(self, f.name), n) for f in dataclasses.fields(self)})


def _cells(rows: list[tuple[int, float, float, float, float]]) -> Cells:
  z_index, z, w_sr, w_fr, shift = (np.asarray(col) for col in zip(*rows))
  f32 = lambda a: a.astype(np.float32)
  return Cells(z_index=z_index.astype(np.int32), z=f32(z), w_sr=f32(w_sr), w_fr=f32(w_fr), shift=f32(shift))


def method_cells(cfg, method: Method) -> Cells:
  """The grid cells of a method (``Cells``); shift 0 = raw weights.

  DP and DP-SS: one cell of zeros. The Value-*, truth and branch-label methods: z index 0 and z NaN
  (one guide).
  """
  if not method.guided:
    return _cells([(0, 0.0, 0.0, 0.0, 0.0)])
  z_grid = [float(z) for z in cfg.z_grid]
  choices = tuple(cfg.eval.z_choices) or tuple(z_grid)
  if method.guide in ("value", "truth", "branch"):  # one z-free guide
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
  return _cells([(zi, z, a, b, s) for zi, z in zs for a, b, s in pairs])


@dataclasses.dataclass(frozen=True)
class EvaluatorKey:
  """What a method's compiled evaluator depends on: methods with the same key share one.

  Attributes:
    stochastic_steps: the stochastic-sampling steps (0: none).
    family: "gradient", "x0" or "rerank" (``evaluate.make_evaluator``; DP's "none" runs as "gradient").
    guide: "mil" (the z classifiers) or "value" (the action-value guide).
    num_candidates: chunks sampled per call (the Rerank methods; 1 otherwise).
    direction: "guide", "random" or "random_call" (the random-direction controls).
  """
  stochastic_steps: int
  family: str
  guide: str
  num_candidates: int
  direction: str


def evaluator_key(cfg, method: Method) -> EvaluatorKey:
  """The method's ``EvaluatorKey`` under the config's stochastic steps and rerank candidates."""
  n = int(cfg.eval.rerank_candidates) if method.family == "rerank" else 1
  family = "gradient" if method.family == "none" else method.family
  return EvaluatorKey(stochastic_steps=method.stochastic_steps(cfg.eval.ss_steps), family=family,
                      guide=method.guide, num_candidates=n, direction=method.direction)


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
  cells = len(method_cells(cfg, method)) if on_val else 0
  return len(tuple(cfg.eval.epochs)) * (cells * cfg.eval.val_episodes + cfg.eval.test_episodes)
