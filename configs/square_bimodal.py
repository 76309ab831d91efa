"""square_bimodal: square whose scripted expert has two strategies, drawn per demonstration.

Mode A is square's expert; mode B carries the nut without turning it to the peg's quarter turn,
aims off the peg's axis and does not retry (ppguide_jax/envs/square.py, ``bimodal_config``), like a
dataset from operators of unequal skill. The demos are the successful episodes of both modes
(about half each at the default mode-B probability). If the failure is caused by the choice of
strategy, guidance should move the policy toward mode A; the ``ceiling`` variant trains on mode-A
demos only (``env.expert_mode_b_prob = 0``).

get_config("full") (default), "hetero", "smoke" or "ci", each optionally followed by ",ceiling"
(e.g. ``configs/square_bimodal.py:full,ceiling``) and / or ",decisions" (``config.decision_data``:
the branches stage at the scale of the guides' learning curve); see ppguide_jax/config.py.
"""
from ppguide_jax.config import base_config, decision_data


def get_config(arg: str = "full"):
  preset, _, variant = (arg or "full").partition(",")
  c = base_config("square_bimodal", preset or "full")
  for v in filter(None, variant.split(",")):
    if v == "ceiling":
      c.env.expert_mode_b_prob = 0.0
    elif v == "decisions":
      c = decision_data(c)
    else:
      raise ValueError(f"unknown variant {v!r} of square_bimodal; expected 'ceiling' or 'decisions' "
                       "(e.g. full,ceiling)")
  return c
