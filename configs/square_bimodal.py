"""square_bimodal: square whose scripted expert has two strategies, drawn per demonstration.

Mode A is square's expert; mode B carries the nut without turning it to the peg's quarter turn,
aims off the peg's axis and does not retry (ppguide_jax/envs/square.py, ``bimodal_config``), like a
dataset from operators of unequal skill. The demos are the successful episodes of both modes
(about half each at the default ``env.expert_mode_b_prob``). If the failure is caused by the choice
of strategy, guidance should move the policy toward mode A; `--config.env.expert_mode_b_prob=0`
trains on mode-A demos only (the ceiling).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py.
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("square_bimodal", arg or "full")
