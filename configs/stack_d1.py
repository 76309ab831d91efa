"""stack_d1: the MJX re-creation of the paper's task of that name (see README's task table).

get_config("full") (default), "hetero", "smoke" or "ci"; see ppguide_jax/config.py; smoke / ci keep
the task's default horizon (square's shorter CPU horizons would cut its longer expert).

DP is out of range at the full preset: on one H200 (2026-12-24, results/table/h200_2026-12-24_dp_check/,
100 episodes per checkpoint) the policy trained on 20 of 200 demos succeeds 3-7% at epochs 250-450
and 9% / 8% at the evaluation checkpoints 500 / 550 (the paper's DP: 92%). No preset change has been
measured yet (more demonstrations or epochs are the levers); the table's Table I row for this task
is below range until one is.
"""
from ppguide_jax.config import base_config


def get_config(arg: str = "full"):
  return base_config("stack_d1", arg or "full")
