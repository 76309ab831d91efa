"""Config sections -> library objects, the PRNG streams, and the pipeline's one printing function.

Every stage builds its library objects (PolicyConfig, TrainConfig, MILConfig, GuideTrainConfig,
the task env, the evaluator) from the run's typed config (``sections.RunConfig``; a ConfigDict with
the same fields reads the same) through these, so a config field means the same in
every stage; every stage draws its randomness from its own named stream of ``cfg.seed``.
"""
from __future__ import annotations

import jax
import numpy as np

from ppguide_jax import envs, evaluate
from ppguide_jax.diffusion.policy import PolicyConfig
from ppguide_jax.diffusion.train import TrainConfig
from ppguide_jax.guidance.classifier import GuideTrainConfig, classifier_mode_config
from ppguide_jax.mil.train import MILConfig
from ppguide_jax.sections import RunConfig


def log(msg: str) -> None:
  from tqdm.auto import tqdm
  tqdm.write(msg)  # a line of its own even while (or just after) a progress bar draws


def policy_config(cfg: RunConfig, env) -> PolicyConfig:
  p = cfg.policy
  return PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size, obs_horizon=p.obs_horizon,
                      pred_horizon=p.pred_horizon, action_horizon=p.action_horizon,
                      down_dims=tuple(p.down_dims), diffusion_step_embed_dim=p.diffusion_step_embed_dim,
                      kernel_size=p.kernel_size, n_groups=p.n_groups, num_train_steps=p.num_train_steps,
                      schedule=p.schedule, sampler=p.sampler, num_inference_steps=p.num_inference_steps,
                      conv_impl=p.conv_impl, inference_dtype=p.inference_dtype)


def train_config(cfg: RunConfig) -> TrainConfig:
  t = cfg.train
  return TrainConfig(num_epochs=t.num_epochs, checkpoint_epochs=tuple(t.checkpoint_epochs),
                     batch_size=t.batch_size, learning_rate=t.learning_rate, weight_decay=t.weight_decay,
                     warmup_steps=t.warmup_steps, resume_every=t.resume_every)


def mil_config(cfg: RunConfig) -> MILConfig:
  return MILConfig(encoder_dims=tuple(cfg.mil.encoder_dims), attention_dim=cfg.mil.attention_dim,
                   steps=cfg.mil.num_steps)


def guide_config(cfg: RunConfig) -> GuideTrainConfig:
  """The z classifiers' GuideTrainConfig."""
  c = cfg.classifier
  return classifier_mode_config(c.mode, hidden_dims=tuple(c.hidden_dims), steps=c.num_steps,
                                batch_size=c.batch_size, imbalance=c.imbalance, noise_actions=c.noise_actions)


def value_guide_config(cfg: RunConfig) -> GuideTrainConfig:
  """The action-value guide's GuideTrainConfig: the classifiers' mode, its own widths and steps."""
  c, b = cfg.classifier, cfg.branches
  return classifier_mode_config(c.mode, hidden_dims=tuple(b.value_hidden_dims),
                                steps=b.value_steps, batch_size=c.batch_size, imbalance="none",
                                noise_actions=c.noise_actions)


def make_task_env(cfg: RunConfig):
  return envs.make_env(cfg.task, **dict(cfg.env))


# The named PRNG streams of a sweep: stream i is fold_in(key(cfg.seed), i). The random-direction
# controls and the guidance probe share stream 7 (neither feeds another stage).
STREAMS = {"demos": 0, "policy": 1, "rollouts": 2, "mil": 3, "classifiers": 4, "episodes": 5, "branches": 6,
           "controls": 7, "probe": 7}


def stage_key(cfg: RunConfig, name: str) -> jax.Array:
  """The PRNG key of stream ``name`` (see STREAMS) of the sweep's seed."""
  return jax.random.fold_in(jax.random.key(cfg.seed), STREAMS[name])


def episode_keys(cfg: RunConfig, split: int, n: int) -> np.ndarray:
  """(n, 2) uint32 raw keys of the sweep's episodes of ``split`` (0 validation, 1 test): episode i
  of a split gets the same key in every method and cell (paired evaluation)."""
  return evaluate.episode_keys(stage_key(cfg, "episodes"), split, n)


def _guide_apply(cfg: RunConfig, guide: str):
  return (guide_config(cfg) if guide == "mil" else value_guide_config(cfg)).model().apply


def method_policy_args(cfg: RunConfig, policy, stochastic_steps: int, *, family: str = "gradient", guide: str = "mil",
                       num_candidates: int = 1, direction: str = "guide") -> dict:
  """``evaluate.policy_args`` with the config's guide ("mil": the z classifiers, "value": the
  action-value guide), sigma scaling and control stream."""
  return evaluate.policy_args(policy, stochastic_steps, guide_apply=_guide_apply(cfg, guide),
                              scale_by_sigma=cfg.eval.scale_by_sigma, control_key=stage_key(cfg, "controls"),
                              family=family, num_candidates=num_candidates, direction=direction)


def make_evaluator(cfg: RunConfig, env, policy, stochastic_steps: int, *, family: str = "gradient", guide: str = "mil",
                   num_candidates: int = 1, num_lanes: int = 0, num_groups: int = 1, return_result: bool = False,
                   direction: str = "guide"):
  """``evaluate.make_evaluator`` with the config's guide, sigma scaling and control stream."""
  return evaluate.make_evaluator(env, policy, stochastic_steps, guide_apply=_guide_apply(cfg, guide),
                                 scale_by_sigma=cfg.eval.scale_by_sigma, control_key=stage_key(cfg, "controls"),
                                 family=family, num_candidates=num_candidates, num_lanes=num_lanes,
                                 num_groups=num_groups, return_result=return_result, direction=direction)
