import numpy as np

from ppguide_jax.report import mcnemar_exact, mil_diagnostics, wilson_interval


def test_wilson_and_mcnemar_hand_values():
  lo, hi = wilson_interval(5, 10)
  assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
  a = np.array([1, 1, 1, 0, 0, 0, 0, 0], bool)
  b = np.array([1, 0, 0, 0, 0, 0, 0, 0], bool)
  assert abs(mcnemar_exact(a, b) - 0.5) < 1e-12  # 2 discordant, both one way: 2 * 0.25
  assert mcnemar_exact(a, a) == 1.0


def test_mil_diagnostics_locates_attention_and_labels():
  # Bag 0 succeeds (length 4, attention all on call 0), bag 1 fails (length 2, uniform).
  att = np.array([[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
  mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0]], bool)
  success = np.array([True, False])
  labels = np.full((1, 2, 4), 2)
  labels[0, 0, 0] = 0   # SR at call 0
  labels[0, 0, 3] = 0   # SR at the last call
  labels[0, 1, 1] = 1   # FR at the last call of bag 1
  labels[0, 1, 3] = 1   # padding: must be ignored
  d = mil_diagnostics(att, mask, success, labels, (2.0,))
  assert d["attention_call0_successful"] == 1.0 and d["attention_call0_failed"] == 0.5
  assert d["uniform_share_successful"] == 0.25 and d["uniform_share_failed"] == 0.5
  assert d["z2_SR"] == {"count": 2, "share_at_call0": 0.5, "mean_position": 0.5}
  assert d["z2_FR"] == {"count": 1, "share_at_call0": 0.0, "mean_position": 1.0}
