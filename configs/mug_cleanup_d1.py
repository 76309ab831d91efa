"""mug_cleanup_d1: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py. Untuned:
only square's presets have been run end to end; smoke / ci keep the task's default horizon
(square's shorter CPU horizons would cut its longer expert).

DP is in range at the full preset: on one H200 (2026-12-24,
results/table/h200_2026-12-24_dp_check_stack_three_mug/, 100 episodes per checkpoint, one training
seed) 47% / 41% at epochs 500 / 550 (38-48% over 250-550; the paper's DP: 26% / 26%).
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("mug_cleanup_d1", arg or "full")
