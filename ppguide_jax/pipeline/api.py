"""What experiments and benchmarks use of a sweep: its work directory, outputs and evaluator.

The mains under ``experiments/`` and ``benchmarks/`` import this module (and ``ppguide_jax.pipeline``
for ``run``, ``errors.run_app`` for their one-line errors), never the pipeline's internal modules,
so those can change without breaking them. Everything here reads or runs exactly as the sweep
does, so a number measured through it is comparable with the sweep's.

A finished work directory (``require_stages(wd, root, stages)`` refuses one without them in one line):
  ``open_workdir(root) -> (cfg, wd)``: the config its config.json holds (migrated, see
    ``config.config_from_dict``) and its ``Workdir`` (``wd.done_dir(stage)``, ``wd.record(stage)``
    None unless the stage is finished for that config); ``workdir_of(cfg, root)`` for a config
    given on the command line; ``fingerprints(cfg)``; ``file_checksums(folder)``.
  The stages' outputs: ``load_policy_series`` (params stacked over checkpoints), ``load_bags``,
    ``load_classifiers``, ``load_value_guide``, ``load_guides``, ``guide_params_like``.
Objects built from the config as every stage builds them: ``make_task_env``, ``policy_config``,
  ``guide_config``, ``stage_key`` (a named PRNG stream), ``episode_keys`` (the paired evaluation
  seeds), ``method_policy_args``, ``make_evaluator`` and ``method_evaluator`` (the compiled
  evaluator of a method, by its ``evaluate.EvaluatorKey``).
Running items (cell x episode) on an evaluator, in batches of at most ``max_items`` (the config's
  ``eval.chunk``), resumable from a cache prefix: ``run_items``, ``run_cell`` and ``run_method_cell``
  (one ``evaluate.Cell`` of a method, its guided-step mask and repulsion form as the evaluation
  uses them; ``clear_batches`` removes a finished cache). ``method_evaluator(..., outcomes=True)`` makes them return a dict of outcomes (success,
  the first chunk, the fork's route, with ``measure_shift`` the chunk shift at every call) instead
  of success alone.
Whether the guides rank actions at states none trained on: ``trained_guides(cfg, policy, wd)`` (every
  guide a work directory has, by label) and ``fresh_state_aucs`` (their within-state AUCs on branches
  of fresh episodes of a checkpoint); ``learning_curve`` with ``curve_setup(cfg, policy)`` (the
  guides' held-out AUC against the number of training states, from branch arrays).
An experiment's own results, resumable cell by cell: ``CellStore`` (a folder with the run's
  identity and one file per finished cell).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import json
import os
from typing import Callable

from ppguide_jax import checkpoint
from ppguide_jax.evaluate import Cell, Method, evaluator_key
from ppguide_jax.pipeline.adapters import (episode_keys, guide_config, make_evaluator, make_task_env,
                                           method_policy_args, policy_config, stage_key, value_guide_config)
from ppguide_jax.pipeline.artifacts import (guide_params_like, load_bags, load_classifiers, load_guides,
                                            load_policy_series, load_value_guide)
from ppguide_jax.pipeline.batches import clear_batches, run_cell, run_items
from ppguide_jax.pipeline.branches import fresh_state_aucs, trained_guides
from ppguide_jax.pipeline.learning_curve import CurveSetup, learning_curve
from ppguide_jax.pipeline.workdir import Workdir, file_checksums, fingerprints, open_workdir

__all__ = ["CellStore", "CurveSetup", "Workdir", "clear_batches", "curve_setup", "episode_keys", "file_checksums",
           "fingerprints", "fresh_state_aucs", "guide_config", "guide_params_like", "learning_curve", "load_bags",
           "load_classifiers", "load_guides", "load_policy_series", "load_value_guide", "make_evaluator",
           "make_task_env", "method_evaluator", "method_policy_args", "open_workdir", "policy_config",
           "require_stages", "run_cell", "run_items", "run_method_cell", "stage_key", "trained_guides", "workdir_of"]


def require_stages(wd: Workdir, root: str, stages, hint: str = "run experiments.sweep first") -> None:
  """Raises FileNotFoundError (one line naming the first missing stage and ``hint``) unless every
  stage of ``stages`` is finished in ``wd`` for its config."""
  for stage in stages:
    if wd.record(stage) is None:
      raise FileNotFoundError(f"{root}: stage '{stage}' is not done for this config; {hint}")


def workdir_of(cfg, root: str) -> Workdir:
  """The Workdir of ``root`` under ``cfg``'s fingerprints (a stage counts as finished only if it
  ran with this config)."""
  return Workdir(root, fingerprints(cfg))


def method_evaluator(cfg, env, policy, method: Method, **kw):
  """The sweep's compiled evaluator of ``method`` (``make_evaluator`` with its EvaluatorKey);
  ``kw``: num_lanes, num_groups, return_result, outcomes, measure_shift as ``make_evaluator`` takes them."""
  ek = evaluator_key(cfg, method)
  return make_evaluator(cfg, env, policy, ek.stochastic_steps, family=ek.family, guide=ek.guide,
                        num_candidates=ek.num_candidates, direction=ek.direction, **kw)


def run_method_cell(fn, params, guides: dict, policy, method: Method, cell: Cell, keys: np.ndarray,
                    max_items: int, desc: str, *, batch: int | None = None, cache: str | None = None) -> np.ndarray:
  """``method`` at ``cell`` on every episode key, as the evaluation's test split runs it.

  Args:
    fn: ``method_evaluator`` of the method (or of one with the same EvaluatorKey).
    params: PolicyParams stacked over C checkpoints; guides: ``load_guides``' dict.
    keys: (n, 2) uint32 raw episode keys (``episode_keys``).
    max_items, batch, cache: as ``run_items`` (a cache prefix makes the run resumable).

  Returns:
    (C, n) bool success; an outcome evaluator's dict of (C, n, ...) arrays.
  """
  mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
  return run_cell(fn, params, guides[method.guide], mask, keys, cell.z_index, cell.w_sr, cell.w_fr, max_items, desc,
                  shift=cell.shift, rep_alt=method.repulsion == "log_not_p", batch=batch, cache=cache)


class CellStore:
  """An experiment's finished cells in ``folder``, so that a run cut by a time limit resumes.

  ``folder/run.json`` holds the run's identity (a JSON dict of what every cell's outcome depends on
  besides its own label: stage fingerprints, seeds, flags); ``folder/cells/<label>.npz`` one
  finished cell's arrays, written atomically. Opening a folder whose run.json holds another
  identity raises ValueError (one line naming the differing keys) and leaves its cells in place.

  Args:
    folder: the run's folder (created).
    identity: the run's identity.
    migrate: maps an older run.json's dict onto today's keys before the comparison.
  """

  def __init__(self, folder: str, identity: dict, migrate: Callable[[dict], dict] | None = None):
    self.folder = folder
    path = os.path.join(folder, "run.json")
    if os.path.exists(path):
      with open(path) as f:
        old = json.load(f)
      old = migrate(old) if migrate else old
      if old != identity:
        diff = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
        raise ValueError(f"{folder} holds cells of another run (differs in {', '.join(diff)}); move it aside or "
                         "use the same flags")
    os.makedirs(os.path.join(folder, "cells"), exist_ok=True)
    checkpoint.save_text(path, json.dumps(identity, indent=1))

  def path(self, label: str) -> str:
    """The file of cell ``label`` (its characters outside [A-Za-z0-9-_.=] as '_')."""
    name = "".join(c if c.isalnum() or c in "-_.=" else "_" for c in label)
    return os.path.join(self.folder, "cells", name + ".npz")

  def load(self, label: str) -> dict | None:
    """The arrays of finished cell ``label``, None if it has not finished."""
    f = self.path(label)
    return checkpoint.load_arrays(f) if os.path.exists(f) else None

  def save(self, label: str, arrays: dict) -> None:
    """Cell ``label``'s arrays (None values left out), atomically."""
    checkpoint.save_arrays(self.path(label), {k: v for k, v in arrays.items() if v is not None})


def curve_setup(cfg, policy) -> CurveSetup:
  """The learning curve's training settings as the sweep's stages train those guides: the action-value
  guide's config (``branches.value_*``), the branch-label classifier's (the ``classifier`` section),
  the policy's noise schedule, the classifiers' step size and ``branches.label_margin``."""
  return CurveSetup(value_config=value_guide_config(cfg), label_config=guide_config(cfg),
                    alphas_cumprod=np.asarray(policy.schedule.alphas_cumprod),
                    learning_rate=float(cfg.classifier.learning_rate), label_margin=float(cfg.branches.label_margin))
