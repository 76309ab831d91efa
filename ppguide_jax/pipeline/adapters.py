"""Config sections -> library objects, the PRNG streams, and the pipeline's one printing function.

The run's typed config (``sections.RunConfig``) holds the library's PolicyConfig, TrainConfig and
MILConfig as its sections; these add what a section cannot know (the env's sizes) and build the
rest (GuideTrainConfig, the task env, the evaluator) the same way in every stage (a ConfigDict
with the same fields reads the same); every stage draws its randomness from its own named stream
of ``cfg.seed``.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ppguide_jax import envs, evaluate
from ppguide_jax.diffusion.policy import PolicyConfig
from ppguide_jax.diffusion.train import TrainConfig
from ppguide_jax.guidance.classifier import GuideTrainConfig
from ppguide_jax.mil.train import MILConfig
from ppguide_jax.sections import RunConfig


def log(msg: str) -> None:
  from tqdm.auto import tqdm
  tqdm.write(msg)  # a line of its own even while (or just after) a progress bar draws


def policy_config(cfg: RunConfig, env) -> PolicyConfig:
  """The run's PolicyConfig (its ``policy`` section) with the env's observation and action sizes."""
  return dataclasses.replace(RunConfig.of(cfg).policy, obs_dim=env.observation_size, act_dim=env.action_size)


def train_config(cfg: RunConfig) -> TrainConfig:
  return RunConfig.of(cfg).train


def mil_config(cfg: RunConfig) -> MILConfig:
  return RunConfig.of(cfg).mil


def guide_config(cfg: RunConfig) -> GuideTrainConfig:
  """The z classifiers' GuideTrainConfig."""
  return RunConfig.of(cfg).classifier.train_config()


def value_guide_config(cfg: RunConfig) -> GuideTrainConfig:
  """The action-value guide's GuideTrainConfig: the classifiers' mode, its own widths and steps."""
  run = RunConfig.of(cfg)
  b = run.branches
  return run.classifier.train_config(hidden_dims=b.value_hidden_dims, num_steps=b.value_steps, imbalance="none")


def make_task_env(cfg: RunConfig):
  return envs.make_env(cfg.task, **dict(cfg.env))


# The named PRNG streams of a sweep: stream i is fold_in(key(cfg.seed), i). The random-direction
# controls and the guidance probe share stream 7 (neither feeds another stage); stream 8 draws the fresh
# episodes of experiments.guide_auc.
STREAMS = {"demos": 0, "policy": 1, "rollouts": 2, "mil": 3, "classifiers": 4, "episodes": 5, "branches": 6,
           "controls": 7, "probe": 7, "guide_auc": 8}


def stage_key(cfg: RunConfig, name: str) -> jax.Array:
  """The PRNG key of stream ``name`` (see STREAMS) of the sweep's seed."""
  return jax.random.fold_in(jax.random.key(cfg.seed), STREAMS[name])


def episode_keys(cfg: RunConfig, split: int, n: int) -> np.ndarray:
  """(n, 2) uint32 raw keys of the sweep's episodes of ``split`` (0 validation, 1 test): episode i
  of a split gets the same key in every method and cell (paired evaluation)."""
  return evaluate.episode_keys(stage_key(cfg, "episodes"), split, n)


def _guide_apply(cfg: RunConfig, guide: str):
  # The truth guide (the fork's ground-truth labels) and the branch-label guide are the paper's
  # classifier, as the MIL's.
  return (value_guide_config(cfg) if guide == "value" else guide_config(cfg)).model().apply


def method_policy_args(cfg: RunConfig, policy, stochastic_steps: int, *, family: str = "gradient", guide: str = "mil",
                       num_candidates: int = 1, direction: str = "guide") -> dict:
  """``evaluate.policy_args`` with the config's guide ("mil": the z classifiers, "value": the
  action-value guide), sigma scaling and control stream."""
  return evaluate.policy_args(policy, stochastic_steps, guide_apply=_guide_apply(cfg, guide),
                              scale_by_sigma=cfg.eval.scale_by_sigma, control_key=stage_key(cfg, "controls"),
                              family=family, num_candidates=num_candidates, direction=direction)


def make_evaluator(cfg: RunConfig, env, policy, stochastic_steps: int, *, family: str = "gradient", guide: str = "mil",
                   num_candidates: int = 1, num_lanes: int = 0, num_groups: int = 1, return_result: bool = False,
                   direction: str = "guide", outcomes: bool = False, measure_shift: bool = False):
  """``evaluate.make_evaluator`` with the config's guide, sigma scaling and control stream."""
  return evaluate.make_evaluator(env, policy, stochastic_steps, guide_apply=_guide_apply(cfg, guide),
                                 scale_by_sigma=cfg.eval.scale_by_sigma, control_key=stage_key(cfg, "controls"),
                                 family=family, num_candidates=num_candidates, num_lanes=num_lanes,
                                 num_groups=num_groups, return_result=return_result, direction=direction,
                                 outcomes=outcomes, measure_shift=measure_shift)
