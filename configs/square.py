"""Square (nut over a square peg, the MJX re-creation of Robomimic Square).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py.
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  c = base_config("square", arg or "full")
  return c
