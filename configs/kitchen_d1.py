"""kitchen_d1: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py. Untuned:
only square's presets have been run end to end. Smoke and ci use a 400-step horizon (the task's
default is 500; the expert needs ~250-380 steps). Smoke also generates 64 demonstrations instead of 100 (15% of them
train, ~10 as in square's smoke): on 2 CPU cores with jaxlib 0.10.2 a vmapped kitchen rollout of
100 or more episodes deadlocks in the batched LAPACK Cholesky of MJX's Newton solver (64 runs).

DP is just below range at the full preset: on one H200 (2026-12-25,
results/table/h200_2026-12-25_dp_check_coffee_prep_kitchen/, 100 episodes per checkpoint, one
training seed) 17% / 18% at epochs 500 / 550, falling with training (23% at epoch 250; the
paper's DP: 52% / 52%). No preset change has been tried yet.
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  c = base_config("kitchen_d1", arg or "full")
  if c.preset in ("smoke", "ci"):
    c.env.episode_length = 400
  if c.preset == "smoke":
    c.demos.num_episodes = 64
    c.demos.fraction = 0.15
  return c
