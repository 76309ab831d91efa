"""How much could choosing among the policy's own chunks help at these states?

Reads workdir_files/branches/branches.npz (the branches stage of this run: success of each of 8
candidate chunks at 200 states under 4 continuation seeds) and prints
`ppguide_jax.branch_stats.selection_headroom` of it (this run's report predates it):
- a variance decomposition of the branch outcome: between states, between the candidates of a
  state, and continuation noise, with the between-candidate variance that noise alone gives;
- a split-half oracle: pick each state's best candidate on 2 of the 4 continuation seeds and score
  it on the other 2 (averaged over the 6 splits): what a perfect ranker of 8 policy samples would
  add to the mean candidate's success, without the optimism of picking and scoring on the same
  seeds, with its bootstrap 95% interval over states;
and, per call position, the share of states whose outcomes are not all the same.
  python results/square/h100_2026-12-17/headroom.py
"""
import os

import jax
import numpy as np

from ppguide_jax import branch_stats

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
  b = np.load(os.path.join(HERE, "workdir_files", "branches", "branches.npz"))
  s = b["success"].astype(bool)
  S, N, R = s.shape
  h = branch_stats.selection_headroom(s, jax.random.key(0))
  print(f"{S} states x {N} candidates x {R} continuations; branch success {s.mean():.3f}")
  print(f"variance of the outcome {h.var_total:.4f}: between states {h.var_states:.4f} "
        f"({h.var_states / h.var_total:.0%}), between candidates {h.var_candidates:.4f}, "
        f"continuation noise {h.var_noise:.4f}")
  print(f"between-candidate variance from continuation noise alone (no effect of the action): "
        f"{h.var_candidates_null:.4f}")
  print(f"split-half oracle: {100 * h.gain:+.1f} points over the mean candidate "
        f"[95% CI {100 * h.lo:+.1f}, {100 * h.hi:+.1f}]")
  pos = b["position"]
  for q in np.unique(pos):
    m = np.isclose(pos, q)
    flat = s[m].reshape(m.sum(), -1)
    mixed = (flat.min(1) != flat.max(1)).mean()
    print(f"  position {q:g}: {m.sum()} states, success {s[m].mean():.3f}, states with mixed outcomes {mixed:.0%}, "
          f"oracle gain {100 * h.state_gain[m].mean():+.1f} points")


if __name__ == "__main__":
  main()
