"""stack_d1: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py. Untuned:
only square's presets have been run end to end; smoke / ci keep the task's default horizon
(square's shorter CPU horizons would cut its longer expert).
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("stack_d1", arg or "full")
