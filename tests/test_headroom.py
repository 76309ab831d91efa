"""experiments.headroom: its analysis of a tiny branches.npz whose answer is known."""
import numpy as np
import pytest

from experiments import headroom


def test_headroom_of_a_decisive_and_an_irrelevant_half(tmp_path):
  """6 states where candidate 0 always succeeds and the 3 others never do, 6 where every branch fails:
  the oracle gains 0.75 at each decisive state (0.375 over all), and only those states are undecided."""
  success = np.zeros((12, 4, 4), bool)
  success[:6, 0] = True
  path = tmp_path / "branches.npz"
  np.savez(path, success=success, position=np.tile([0.1, 0.5], 6))
  lines = headroom.report(str(path)).splitlines()
  assert lines[0] == "12 states x 4 candidates x 4 continuations; branch success 0.125"
  assert lines[1].startswith("variance of the outcome ") and lines[2].startswith("between-candidate variance")
  assert lines[3].startswith("split-half oracle (lower bound): +37.5 points over the mean candidate [95% CI ")
  assert lines[3].endswith("same seeds (upper bound): +37.5")
  assert lines[4] == "  on the 6 states whose outcomes are not all equal: split-half +75.0, same seeds +75.0 points"
  assert lines[5].startswith("action-relevant states (p < 0.05): ")
  assert lines[6:] == ["  position 0.1: 6 states, success 0.125, states with mixed outcomes 50%, oracle gain +37.5 points",
                       "  position 0.5: 6 states, success 0.125, states with mixed outcomes 50%, oracle gain +37.5 points"]
  with pytest.raises(FileNotFoundError, match="no.npz: no such file"):
    headroom.report(str(tmp_path / "no.npz"))
