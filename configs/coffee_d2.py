"""coffee_d2: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py; smoke / ci keep
the task's default horizon (square's shorter CPU horizons would cut its longer expert).

DP at the full preset, one H200 (2026-12-24, results/table/h200_2026-12-24_dp_check/, 100 episodes
per checkpoint): 17-24% at epochs 250-450 and 23% / 22% at the evaluation checkpoints 500 / 550,
inside 20-80% at its lower edge (the paper's DP: 54% / 46%).
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("coffee_d2", arg or "full")
