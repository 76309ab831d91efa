"""ppguide_jax: PPGuide (Performance Predictive Guidance) for diffusion policies in pure JAX.

Public API (pure functions and linen modules; docs/architecture.md describes the layout):
  make_schedule, ddpm_step, ddim_step, NoiseSchedule      -- diffusion/schedule.py
  ConditionalUnet1D                                         -- diffusion/unet.py
  sample, make_guide_mask                                   -- diffusion/sampler.py
  DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer -- diffusion/policy.py
  TrainConfig, train_policy                                 -- diffusion/train.py
  GatedAttentionMIL, train_mil, fit_mil, mil_attention, relabel -- mil/
  GuideClassifier, train_guide_classifiers, make_guidance   -- guidance/
  METHODS, get_method                                       -- evaluate/methods.py
  make_env, list_envs, get_expert                           -- envs/
  rollout, RolloutResult, Bags                              -- rollout/episode.py, mil/bags.py
"""
from ppguide_jax.mil.bags import Bags
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyConfig, PolicyParams, fit_normalizer
from ppguide_jax.diffusion.sampler import make_guide_mask, sample
from ppguide_jax.diffusion.schedule import NoiseSchedule, ddim_step, ddpm_step, make_schedule
from ppguide_jax.diffusion.train import TrainConfig, train_policy
from ppguide_jax.diffusion.unet import ConditionalUnet1D
from ppguide_jax.envs import get_expert, list_envs, make_env
from ppguide_jax.guidance.classifier import GuideClassifier, GuideTrainConfig, train_guide_classifiers
from ppguide_jax.guidance.steer import make_guidance
from ppguide_jax.evaluate.methods import METHODS, get_method
from ppguide_jax.mil.model import GatedAttentionMIL
from ppguide_jax.mil.relabel import FR, IR, SR, class_counts, relabel
from ppguide_jax.mil.train import MILConfig, MILHistory, fit_mil, mil_attention, train_mil
from ppguide_jax.rollout import RolloutResult, rollout

__version__ = "0.1.0"

__all__ = [
    "Bags", "ConditionalUnet1D", "DiffusionPolicy", "FR", "GatedAttentionMIL", "GuideClassifier",
    "GuideTrainConfig", "IR", "METHODS", "MILConfig", "MILHistory", "Normalizer", "NoiseSchedule", "PolicyConfig",
    "PolicyParams", "RolloutResult", "SR", "TrainConfig", "class_counts", "ddim_step", "ddpm_step",
    "fit_mil", "fit_normalizer", "get_expert", "get_method", "list_envs", "make_env", "make_guidance",
    "make_guide_mask", "make_schedule", "mil_attention", "relabel", "rollout", "sample",
    "train_guide_classifiers", "train_mil", "train_policy",
]
