"""coffee_prep_d1: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py. Untuned:
only square's presets have been run end to end; smoke / ci keep the task's default horizon
(square's shorter CPU horizons would cut its longer expert).
DP is below range at the full preset: on one H200 (2026-12-25,
results/table/h200_2026-12-25_dp_check_coffee_prep_kitchen/, 100 episodes per checkpoint, one
training seed) 1% / 1% at epochs 500 / 550 (0-2% over 250-550; the paper's DP: 16% / 16%). No
preset change has been tried yet.
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("coffee_prep_d1", arg or "full")
