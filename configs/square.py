"""Square (nut over a square peg, the MJX re-creation of Robomimic Square).

get_config("full") (default), "hetero", "smoke" or "ci", each optionally followed by ",decisions"
(``config.decision_data``: the branches stage at the scale of the guides' learning curve); see
ppguide_jax/config.py.
"""
from ppguide_jax.config import base_config, decision_data


def get_config(arg: str = "full"):
  preset, _, variant = (arg or "full").partition(",")
  c = base_config("square", preset or "full")
  if variant == "decisions":
    c = decision_data(c)
  elif variant:
    raise ValueError(f"unknown variant {variant!r} of square; expected 'decisions' (e.g. full,decisions)")
  return c
