"""Fork: the physics-free positive control (ppguide_jax/envs/fork.py), the whole pipeline on a CPU.

One early choice decides the outcome: route A always succeeds, route B is blocked near its end
with probability 0.7 whatever the policy does; the demos are about half A, half B (successful
episodes of an expert that takes B 77% of the time). If every link of the chain works, guidance
moves the choice toward A and success toward the route-A ceiling.

get_config("smoke") (default: 17 min 37 s on 2 CPU cores, 12.7 min of it the evaluation, whose
Rerank and Value-rerank with 8 candidates per call take 9.4 min), "ci" (the end-to-end test's size:
about 3.5 min up to the branches) or "full" (more episodes per cell, for a GPU or a long CPU run).
"""
from ppguide_jax.config import base_config, did_you_mean


def _fork(c):
  """The fork's fields at every preset, over ppguide_jax/config.py's CPU 'smoke' or 'ci'."""
  c.demos.num_episodes = 400
  c.demos.noise_std = 0.1
  c.demos.batch_size = 0
  c.train.batch_size = 64
  c.train.num_epochs = 150
  c.train.checkpoint_epochs = (50, 75, 100, 125, 150)
  c.train.warmup_steps = 50
  c.rollouts.epochs = (50, 75, 100)
  c.rollouts.episodes_per_checkpoint = 64
  c.mil.num_steps = 500
  c.classifier.num_steps = 500
  c.z_grid = (1.5, 2.0)
  # Branch at the fork (call 0 holds the choice) and after it, on the first rollout checkpoint's bags.
  c.branches.enabled = True
  c.branches.epoch = 100
  c.branches.num_states = 64
  c.branches.num_candidates = 8
  c.branches.num_continuations = 4
  c.branches.positions = (0.0, 0.5)
  c.branches.chunk = 64
  c.branches.value_steps = 500
  c.branches.value_hidden_dims = (64, 64)
  c.eval.epochs = (125, 150)
  c.eval.methods = ("DP", "PPGuide", "PPGuide-CG", "PPGuide-shift", "Rerank", "Value-shift", "Value-rerank")
  c.eval.w_sr_grid = (0.03,)
  c.eval.w_fr_grid = (0.25, 1.0)
  c.eval.shift_grid = (0.1, 0.3)
  c.eval.rerank_candidates = 8
  c.eval.z_choices = (2.0,)
  c.eval.val_episodes = 64
  c.eval.test_episodes = 256
  c.eval.chunk = 256
  c.eval.lanes = 0
  return c


def _smoke(c):
  """The fork's default: `_fork` as it is."""
  return c


def _ci(c):
  """The end-to-end test's size."""
  c.demos.num_episodes = 200
  c.train.num_epochs = 60
  c.train.checkpoint_epochs = (20, 40, 60)
  c.rollouts.epochs = (20, 40)
  c.rollouts.episodes_per_checkpoint = 32
  c.mil.num_steps = 200
  c.classifier.num_steps = 200
  c.branches.epoch = 40
  c.branches.num_states = 16
  c.branches.chunk = 16
  c.branches.value_steps = 200
  c.eval.epochs = (40, 60)
  c.eval.methods = ("DP", "PPGuide", "Value-shift")
  c.eval.val_episodes = 32
  c.eval.test_episodes = 64
  c.eval.chunk = 64
  return c


def _full(c):
  """Smoke's training, more episodes per cell."""
  c.eval.val_episodes = 500
  c.eval.test_episodes = 1000
  c.eval.chunk = 1000
  return c


# preset -> (the ppguide_jax/config.py preset it starts from, the overrides after `_fork`).
PRESET_TABLE = {"smoke": ("smoke", _smoke), "ci": ("ci", _ci), "full": ("smoke", _full)}
PRESETS = tuple(PRESET_TABLE)


def get_config(arg: str = "smoke"):
  preset = arg or "smoke"
  if preset not in PRESET_TABLE:
    raise ValueError(f"unknown preset {preset!r}{did_you_mean(preset, PRESETS)} for configs/fork.py; "
                     f"expected one of {PRESETS}")
  base, overrides = PRESET_TABLE[preset]
  c = overrides(_fork(base_config("fork", base)))
  c.preset = preset
  return c
